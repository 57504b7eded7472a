"""The P-REx wind against the site monitor's (Perera et al. 2021, figure 10), as ``prex layers``
and ``prex survey`` report it: one convention, one place."""

from __future__ import annotations

import math

from prex_ctrl.estimation.wind_fit import WindEstimate


def _wrap_deg(angle: float) -> float:
    """An angle difference in [-180, 180), deg."""
    return (angle + 180.0) % 360.0 - 180.0


def site_comparison(estimate: WindEstimate, site_speed_m_s: float | None, site_from_deg: float | None,
                    sky_rotation_deg: float = 0.0) -> dict:
    """The P-REx wind against the site monitor's (Perera et al. 2021, figure 10).

    The conventions of ``prex survey``: the site monitor gives the direction the wind blows
    *from*, deg North through East; P-REx the direction the turbulence moves *towards*, deg
    counter-clockwise from the WFS +x axis, turned to the sky by ``sky_rotation_deg``. So

        direction_minus_site_deg = wrap(direction_deg + sky_rotation_deg - (site_from_deg + 180))

    wrapped to [-180, 180).

    Parameters
    ----------
    estimate : WindEstimate
        P-REx's single-layer wind.
    site_speed_m_s : float or None
        Site monitor's speed, m/s (None: the data carry none).
    site_from_deg : float or None
        Where the site wind comes from, deg North through East (None: unknown).
    sky_rotation_deg : float
        WFS +x axis to North through East, deg.

    Returns
    -------
    dict
        ``site_speed_m_s``, ``site_from_deg``, ``sky_rotation_deg``, ``speed_minus_site_m_s``
        (m/s) and ``direction_minus_site_deg`` (deg); a difference is None where either wind
        is missing or the fit gave no wind.

    Raises
    ------
    ValueError
        When ``sky_rotation_deg`` is not finite.
    """
    if not math.isfinite(sky_rotation_deg):
        raise ValueError(f"--sky-rotation-deg: expected a number, got {sky_rotation_deg}")
    speed_diff = direction_diff = None
    if site_speed_m_s is not None and math.isfinite(estimate.speed_m_s):
        speed_diff = estimate.speed_m_s - site_speed_m_s
        if site_from_deg is not None and math.isfinite(estimate.direction_deg):
            towards_sky = estimate.direction_deg + sky_rotation_deg
            direction_diff = _wrap_deg(towards_sky - (site_from_deg + 180.0))
    return {"site_speed_m_s": site_speed_m_s, "site_from_deg": site_from_deg,
            "sky_rotation_deg": sky_rotation_deg, "speed_minus_site_m_s": speed_diff,
            "direction_minus_site_deg": direction_diff}
