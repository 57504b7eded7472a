"""The slope units a driver may receive, and their factor to OPD gradients in m/m.

Residual slopes reach the controller in m/m (an OPD gradient in m/m is the wavefront tilt
in radians). Every driver that receives slopes converts them once, on receipt: the RTC
client (the static data's ``slope_units``, docs/protocol.md section 2), the AOT reader and
the ESO reader (the file's unit). This is the one table of names they accept.

The conversion is

    s [m/m] = f(unit) * s [unit],  f(rad) = 1,  f(arcsec) = pi / 648000,
    f(pixel) = p * pi / 648000

with ``p`` the WFS detector pixel scale in arcsec per pixel.
"""

from __future__ import annotations

import math

__all__ = ["ARCSEC_RAD", "ANGLE_UNITS", "PIXEL_UNITS", "slope_unit_factor", "is_pixel_unit"]

#: One arcsecond, rad.
ARCSEC_RAD = math.pi / (180.0 * 3600.0)
#: Angle units (lower case) -> rad (= m/m of OPD gradient) per unit.
ANGLE_UNITS: dict[str, float] = {
    "rad": 1.0, "radian": 1.0, "radians": 1.0, "m/m": 1.0, "mrad": 1e-3, "urad": 1e-6,
    "arcsec": ARCSEC_RAD, "mas": 1e-3 * ARCSEC_RAD, "deg": math.pi / 180.0,
}
#: Names (lower case) of detector pixels, whose factor needs the pixel scale.
PIXEL_UNITS = frozenset({"pix", "pixel", "pixels", "px"})


def is_pixel_unit(unit: str | None) -> bool:
    """True if ``unit`` names detector pixels (its factor needs a pixel scale)."""
    return unit is not None and str(unit).strip().lower() in PIXEL_UNITS


def slope_unit_factor(unit: str | None, pixel_scale_arcsec: float | None = None) -> float:
    """Factor that turns slopes in ``unit`` into OPD gradients, m/m.

    Parameters
    ----------
    unit : str
        ``rad``/``m/m`` (factor 1: theta rad of wavefront tilt = theta m/m of OPD
        gradient), an angle (``arcsec``, ``mas``, ``deg``, ``mrad``, ``urad``), or
        detector pixels (``pix``, ``pixel``), which need ``pixel_scale_arcsec``; case and
        surrounding blanks are ignored.
    pixel_scale_arcsec : float, optional
        WFS detector pixel scale, arcsec per pixel (> 0, finite).

    Returns
    -------
    float
        Multiply slopes in ``unit`` by this to get m/m.

    Raises
    ------
    ValueError
        For a missing or unknown unit, or pixels without a valid pixel scale.
    """
    if unit is None or not str(unit).strip():
        raise ValueError("slope unit missing: pass slope_unit= (e.g. 'pix', 'arcsec', 'rad')")
    key = str(unit).strip().lower()
    if key in ANGLE_UNITS:
        return ANGLE_UNITS[key]
    if key in PIXEL_UNITS:
        if pixel_scale_arcsec is None:
            raise ValueError(f"slopes are in '{unit}' but no WFS pixel scale is known: "
                             f"pass pixel_scale_arcsec=")
        scale = float(pixel_scale_arcsec)
        if not (scale > 0 and math.isfinite(scale)):
            raise ValueError(f"pixel_scale_arcsec: expected a positive number, got {pixel_scale_arcsec!r}")
        return scale * ARCSEC_RAD
    raise ValueError(f"unknown slope unit '{unit}'; expected one of "
                     f"{sorted(ANGLE_UNITS) + sorted(PIXEL_UNITS)}")
