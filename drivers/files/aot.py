"""Telemetry in the Adaptive Optics Telemetry (AOT) FITS standard, through ``aotpy``.

`write_aot` and `read_aot` map a `TelemetryRecord` onto an `aotpy.AOSystem` and back
(`build_aosystem` and `record_from_aosystem` do it in memory);
`write_atmospheric_estimate` appends P-REx's layer estimates to an existing AOT file
(`atmospheric_estimate` and `add_atmospheric_estimate` to an in-memory system, which
`write_aosystem` writes).

Mapping (record <-> aotpy):

==================================  ==========================================================
``telescope``                       ``MainTelescope.uid``
``telescope_diameter_m``            ``MainTelescope.enclosing_diameter`` (= inscribed: circular)
``central_obstruction_m``           ``MainTelescope.obstruction_diameter``
``subap_pitch_m``                   ``enclosing_diameter / N`` (AOT's ``subaperture_size``
                                    is in detector pixels, so it is not used)
``subap_mask``                      ``ShackHartmann.subaperture_mask``: -1 invalid, else the
                                    index into the valid sequence (any order on read,
                                    row-major on write)
``residual_slopes``                 ``ShackHartmann.measurements`` (T, 2, V), unit ``rad``
``pol_slopes`` (only if no loop)    the same, with the loop flagged open
``wfs_wavelength_m``                ``ShackHartmann.wavelength``
``pixel_scale_arcsec``              ``Detector.pixel_scale`` (rad/pix)
``dm_commands``                     ``ControlLoop.commands`` of each loop, concatenated
``interaction_matrix``              ``ControlLoop.interaction_matrix`` (V, 2, A_loop), unit
                                    ``rad`` (slope per command unit), concatenated
``frame_rate_hz``                   ``ControlLoop.framerate``
``loop_delay_frames``               ``ControlLoop.delay`` (frames)
``frame_counter``, ``timestamp_s``  ``Time.frame_numbers``, ``Time.timestamps``
``r0_m`` (500 nm)                   ``AtmosphericParameters.r0`` at its ``wavelength``
``L0_m``                            ``AtmosphericParameters.layers_l0``
``layer_*``                         ``layers_height``, ``layers_relative_weight``,
                                    ``layers_wind_speed``, ``layers_wind_direction``
==================================  ==========================================================

Correctors: by default all A commands go to one `aotpy.DeformableMirror` driven by one
`aotpy.ControlLoop`, which is lossless whatever the actuators are. With
``tip_tilt_columns=2`` the last two columns go to an `aotpy.TipTiltMirror` with its own
loop, as ESO's CIAO is recorded (HODM loop then TT loop). On reading, the commands and
interaction matrices of every control loop fed by the WFS are concatenated in file order.

Units, converted here and nowhere else: slopes inside are OPD gradients in m/m. A
wavefront tilt of theta radians is an OPD gradient of theta m/m, and it moves a
Shack-Hartmann spot by theta radians on the sky, so ``rad`` and ``m/m`` need no factor;
``arcsec`` (and ``mas``, ``deg``, ``mrad``, ``urad``) are angles converted to radians;
``pix`` is multiplied by the WFS pixel scale (``Detector.pixel_scale``, or the
``pixel_scale_arcsec`` argument; CIAO: 0.5 arcsec/pix). Wind directions: AOT counts
degrees from North through East; the record counts degrees counter-clockwise from the
WFS +x axis. ``aot = (wfs + sky_rotation_deg) mod 360``; with the default 0 the WFS frame
is written as if it were the sky frame. Directions are those the layers move towards.

Not stored in AOT (the standard has no place for them; use the ``.npz`` file):
``true_piston_m``, ``ft_opd_m``, ``ft_time_s``, and ``pol_slopes`` when the loop triple is
present (they are derived from it). ``frame_counter`` passes through AOT's float64 lists,
exact below 2**53.
"""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np

from drivers.files.record import TelemetryRecord

__all__ = ["write_aot", "read_aot", "verify_aot", "build_aosystem", "write_atmospheric_estimate",
           "read_atmospheric_estimate", "ESTIMATE_UID", "slope_unit_factor",
           "record_from_aosystem", "atmospheric_estimate", "add_atmospheric_estimate",
           "write_aosystem", "read_aosystem", "aot_subaperture_mask"]

ESTIMATE_UID = "P-REx estimate"
"""UID of the `aotpy.AtmosphericParameters` entry that holds P-REx's estimates."""

_ATMOSPHERE_UID = "Atmosphere"
# aotpy's ESO translators' site-monitor entry (= drivers.files.eso.SITE_MONITOR_UID; not
# imported, since that module imports this one). Its layer wind blows *from* North through
# East, not towards the record's frame, so it never supplies layers by default.
SITE_MONITOR_UID = "ESO ASM (Astronomical Site Monitor)"
_SITE_MONITOR_UID = SITE_MONITOR_UID
_UNNAMED_TELESCOPE = "Unnamed telescope"
_R0_WAVELENGTH_M = 500e-9
_ARCSEC_RAD = np.pi / (180.0 * 3600.0)
_ANGLE_UNITS = {"rad": 1.0, "radian": 1.0, "radians": 1.0, "m/m": 1.0, "mrad": 1e-3,
                "urad": 1e-6, "arcsec": _ARCSEC_RAD, "mas": 1e-3 * _ARCSEC_RAD,
                "deg": np.pi / 180.0}
_PIXEL_UNITS = {"pix", "pixel", "pixels", "px"}


def _aotpy():
    # Imported lazily: aotpy pulls in astropy, which the NPZ path does not need.
    import aotpy
    return aotpy


def slope_unit_factor(unit: str | None, pixel_scale_arcsec: float | None = None) -> float:
    """Factor that turns slopes in ``unit`` into OPD gradients, m/m.

    Parameters
    ----------
    unit : str
        ``rad``/``m/m`` (factor 1: theta rad of wavefront tilt = theta m/m of OPD
        gradient), an angle (``arcsec``, ``mas``, ``deg``, ``mrad``, ``urad``), or
        detector pixels (``pix``), which need ``pixel_scale_arcsec``.
    pixel_scale_arcsec : float, optional
        WFS detector pixel scale, arcsec per pixel.

    Returns
    -------
    float
        Multiply slopes in ``unit`` by this to get m/m.
    """
    if unit is None or not str(unit).strip():
        raise ValueError("slope unit missing: pass slope_unit= (e.g. 'pix', 'arcsec', 'rad')")
    key = str(unit).strip().lower()
    if key in _ANGLE_UNITS:
        return _ANGLE_UNITS[key]
    if key in _PIXEL_UNITS:
        if pixel_scale_arcsec is None:
            raise ValueError(f"slopes are in '{unit}' but no WFS pixel scale is known: "
                             f"pass pixel_scale_arcsec=")
        return float(pixel_scale_arcsec) * _ARCSEC_RAD
    raise ValueError(f"unknown slope unit '{unit}'; expected one of "
                     f"{sorted(_ANGLE_UNITS) + sorted(_PIXEL_UNITS)}")


# -- writing ----------------------------------------------------------------------------


def _time_object(record: TelemetryRecord):
    aotpy = _aotpy()
    if record.frame_counter is None and record.timestamp_s is None:
        return None  # AOT_TIME rows need at least one of the two lists
    return aotpy.Time(
        "Loop time",
        timestamps=[] if record.timestamp_s is None else record.timestamp_s.astype(float).tolist(),
        frame_numbers=[] if record.frame_counter is None else record.frame_counter.tolist())


def _layers_image(name: str, values: np.ndarray):
    # AOT layer quantities are (t, l); a recording has one time row.
    return _aotpy().Image(name, np.asarray(values, dtype=np.float64).reshape(1, -1))


def _atmosphere_object(record: TelemetryRecord, sky_rotation_deg: float):
    aotpy = _aotpy()
    layer_arrays = [record.layer_altitudes_m, record.layer_weights, record.layer_wind_speeds_m_s,
                    record.layer_wind_directions_deg]
    if record.r0_m is None and record.L0_m is None and all(a is None for a in layer_arrays):
        return None
    n_layers = next((len(a) for a in layer_arrays if a is not None), 1)
    atm = aotpy.AtmosphericParameters(_ATMOSPHERE_UID, wavelength=_R0_WAVELENGTH_M)
    if record.r0_m is not None:
        atm.r0 = [record.r0_m]
    if record.L0_m is not None:
        atm.layers_l0 = _layers_image("ATMOSPHERE LAYERS L0", np.full(n_layers, record.L0_m))
    if record.layer_altitudes_m is not None:
        atm.layers_height = _layers_image("ATMOSPHERE LAYERS HEIGHT", record.layer_altitudes_m)
    if record.layer_weights is not None:
        atm.layers_relative_weight = _layers_image("ATMOSPHERE LAYERS WEIGHT",
                                                   record.layer_weights)
    if record.layer_wind_speeds_m_s is not None:
        atm.layers_wind_speed = _layers_image("ATMOSPHERE LAYERS WIND SPEED",
                                              record.layer_wind_speeds_m_s)
    if record.layer_wind_directions_deg is not None:
        atm.layers_wind_direction = _layers_image(
            "ATMOSPHERE LAYERS WIND DIRECTION",
            np.mod(record.layer_wind_directions_deg + sky_rotation_deg, 360.0))
    return atm


def aot_subaperture_mask(subap_mask: np.ndarray) -> np.ndarray:
    """AOT's ``subaperture_mask`` of a boolean map: -1 invalid, else the row-major index."""
    mask = np.full(subap_mask.shape, -1, dtype=np.int32)
    mask[subap_mask] = np.arange(int(subap_mask.sum()), dtype=np.int32)  # row-major
    return mask


def _aot_im(record: TelemetryRecord) -> np.ndarray:
    """(2V, A) with x rows then y rows -> AOT's (V, 2, A)."""
    n_valid = record.n_valid
    return record.interaction_matrix.reshape(2, n_valid, -1).transpose(1, 0, 2).copy()


def build_aosystem(record: TelemetryRecord, *, tip_tilt_columns: int = 0,
                   sky_rotation_deg: float = 0.0):
    """Build the `aotpy.AOSystem` that `write_aot` writes (see the module docstring).

    Parameters
    ----------
    record : TelemetryRecord
        The recording.
    tip_tilt_columns : {0, 2}
        Number of trailing command columns that drive a separate tip-tilt mirror.
    sky_rotation_deg : float
        Added to the record's wind directions (deg CCW from WFS +x) to get AOT's
        North-through-East directions, deg.

    Returns
    -------
    aotpy.AOSystem
    """
    aotpy = _aotpy()
    n = record.subap_mask.shape[0]
    diameter = record.telescope_diameter_m if record.telescope_diameter_m is not None \
        else n * record.subap_pitch_m
    if not np.isclose(diameter / n, record.subap_pitch_m, rtol=1e-9, atol=0.0):
        raise ValueError(f"telescope_diameter_m / N = {diameter / n} m differs from subap_pitch_m "
                         f"= {record.subap_pitch_m} m; AOT gives the pitch as enclosing_diameter/N")
    if tip_tilt_columns not in (0, 2):
        raise ValueError(f"tip_tilt_columns: expected 0 or 2, got {tip_tilt_columns}")
    if tip_tilt_columns and (not record.has_loop_data or record.n_actuators <= tip_tilt_columns):
        raise ValueError("tip_tilt_columns: needs DM commands with more than 2 columns")

    telescope = aotpy.MainTelescope(
        record.telescope or _UNNAMED_TELESCOPE,
        enclosing_diameter=diameter, inscribed_diameter=diameter,
        obstruction_diameter=record.central_obstruction_m)
    source = aotpy.NaturalGuideStar("NGS")
    detector = None
    if record.pixel_scale_arcsec is not None:
        detector = aotpy.Detector("WFS detector", pixel_scale=record.pixel_scale_arcsec * _ARCSEC_RAD,
                                  frame_rate=record.frame_rate_hz)
    time = _time_object(record)
    slopes = record.residual_slopes if record.has_loop_data else record.pol_slopes
    measurements = np.ascontiguousarray(slopes[:, :, record.subap_mask])  # (T, 2, V) row-major
    wfs = aotpy.ShackHartmann(
        "WFS", source=source, n_valid_subapertures=record.n_valid,
        measurements=aotpy.Image("WFS MEASUREMENTS", measurements, unit="rad", time=time),
        subaperture_mask=aotpy.Image("WFS SUBAPERTURE MASK", aot_subaperture_mask(record.subap_mask)),
        wavelength=record.wfs_wavelength_m, detector=detector)

    correctors, loops = [], []
    if record.has_loop_data:
        n_act = record.n_actuators
        im = _aot_im(record)
        split = n_act - tip_tilt_columns
        groups = [("DM", slice(0, split))]
        if tip_tilt_columns:
            groups.append(("TTM", slice(split, n_act)))
        for name, cols in groups:
            if name == "TTM":
                corrector = aotpy.TipTiltMirror("Tip-tilt mirror", telescope=telescope)
            else:
                corrector = aotpy.DeformableMirror("Deformable mirror", telescope=telescope,
                                                   n_valid_actuators=cols.stop - cols.start)
            correctors.append(corrector)
            loops.append(aotpy.ControlLoop(
                f"{name} loop", input_sensor=wfs, commanded_corrector=corrector, time=time,
                closed=True, framerate=record.frame_rate_hz,
                delay=float(record.loop_delay_frames),
                commands=aotpy.Image(f"{name} COMMANDS",
                                     np.ascontiguousarray(record.dm_commands[:, cols]), time=time),
                interaction_matrix=aotpy.Image(f"{name} INTERACTION MATRIX",
                                               np.ascontiguousarray(im[:, :, cols]), unit="rad")))
    else:
        # POL-only record: open-loop measurements are the full turbulence; the corrector is a
        # placeholder that AOT's loop table needs (its actuator count is unknown).
        corrector = aotpy.DeformableMirror("Deformable mirror", telescope=telescope,
                                           n_valid_actuators=None)
        correctors.append(corrector)
        loops.append(aotpy.ControlLoop("DM loop", input_sensor=wfs, commanded_corrector=corrector,
                                       time=time, closed=False, framerate=record.frame_rate_hz))

    atmosphere = _atmosphere_object(record, sky_rotation_deg)
    return aotpy.AOSystem(
        ao_mode="SCAO", main_telescope=telescope, sources=[source], wavefront_sensors=[wfs],
        wavefront_correctors=correctors, loops=loops,
        atmosphere_params=[] if atmosphere is None else [atmosphere])


def write_aot(record: TelemetryRecord, path: str | os.PathLike, *, tip_tilt_columns: int = 0,
              sky_rotation_deg: float = 0.0, overwrite: bool = False,
              verify: bool = False) -> None:
    """Write a record as an AOT FITS file.

    Parameters
    ----------
    record : TelemetryRecord
        The recording (see the module docstring for what is and is not stored).
    path : str or path-like
        Destination FITS file (any extension).
    tip_tilt_columns : {0, 2}
        0: all commands to one deformable mirror. 2: the last two columns drive a separate
        tip-tilt mirror and loop.
    sky_rotation_deg : float
        Angle added to wind directions to express them North through East, deg.
    overwrite : bool
        Replace an existing file.
    verify : bool
        Re-read the file with `verify_aot` and raise ValueError on any reported issue.
    """
    system = build_aosystem(record, tip_tilt_columns=tip_tilt_columns,
                            sky_rotation_deg=sky_rotation_deg)
    system.write_to_file(path, file_type="fits", overwrite=overwrite)
    if verify:
        issues = verify_aot(path)
        if issues:
            raise ValueError(f"{path}: aotpy.verify_file reported: " + "; ".join(issues))


def verify_aot(path: str | os.PathLike) -> list[str]:
    """Run `aotpy.verify_file` and return its findings.

    Parameters
    ----------
    path : str or path-like
        AOT FITS file.

    Returns
    -------
    list of str
        Every issue aotpy reports, from PEDANTIC to CRITICAL; empty when it finds none.
    """
    aotpy = _aotpy()
    buffer = io.StringIO()
    try:
        with contextlib.redirect_stdout(buffer), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            aotpy.verify_file(path, externals="disallow", memmap=False)
    except Exception as exc:  # aotpy raises its own exception for CRITICAL findings
        return [f"{type(exc).__name__}: {exc}"]
    lines = [line for line in buffer.getvalue().splitlines() if line.strip()]
    if lines == ["No errors found."]:
        return []
    return [line for line in lines if line != "Some errors were found:"]


# -- reading ----------------------------------------------------------------------------


def _read_system(path: str | os.PathLike):
    """`aotpy.AOSystem.read_from_file`, offline, with errors as ValueError."""
    aotpy = _aotpy()
    from astropy.utils.data import conf as astropy_data_conf
    try:
        # No URL references are fetched (nothing downloads at run time), and a missing
        # external file is an error rather than aotpy's interactive file dialog.
        with astropy_data_conf.set_temp("allow_internet", False):
            return aotpy.AOSystem.read_from_file(
                path, file_type="fits", externals="enforce",
                externals_directory=str(Path(path).parent), memmap=False)
    except FileNotFoundError:
        raise
    except Exception as exc:
        raise ValueError(f"{path}: not a readable AOT FITS file ({type(exc).__name__}: {exc})") \
            from None


def _native(data) -> np.ndarray:
    """Copy to a native-byte-order array (FITS is big-endian; numba wants native)."""
    arr = np.asarray(data)
    return arr.astype(arr.dtype.newbyteorder("="), copy=True)


def _select(items, uid: str | None, what: str, path):
    if uid is not None:
        found = [x for x in items if x.uid == uid]
        if not found:
            raise ValueError(f"{path}: no {what} with uid '{uid}'; found {[x.uid for x in items]}")
        return found[0]
    if len(items) != 1:
        raise ValueError(f"{path}: expected one {what}, found {[x.uid for x in items]}: "
                         f"choose one by uid")
    return items[0]


def _grid_index(mask_data: np.ndarray, n_valid: int, path) -> tuple[np.ndarray, np.ndarray]:
    """Return the boolean mask and, for each row-major valid cell, its AOT index."""
    mask = np.asarray(mask_data)
    if mask.ndim != 2 or mask.shape[0] != mask.shape[1]:
        raise ValueError(f"{path}: subaperture_mask: expected a square (N, N) image, "
                         f"got {mask.shape}")
    valid = mask != -1
    order = mask[valid].astype(np.int64)  # row-major walk of the valid cells
    if order.size != n_valid or not np.array_equal(np.sort(order), np.arange(n_valid)):
        raise ValueError(f"{path}: subaperture_mask: expected -1 or a permutation of "
                         f"0..{n_valid - 1} (n_valid_subapertures = {n_valid})")
    return valid, order


def _frames(time, n_frames: int, path):
    if time is None:
        return None, None
    counter = stamps = None
    if time.frame_numbers:
        fn = np.asarray(time.frame_numbers, dtype=np.float64)
        if fn.shape != (n_frames,):
            raise ValueError(f"{path}: Time '{time.uid}': {fn.size} frame numbers for "
                             f"{n_frames} frames")
        if not (np.isfinite(fn).all() and np.array_equal(fn, np.round(fn))):
            raise ValueError(f"{path}: Time '{time.uid}': frame numbers are not integers")
        counter = fn.astype(np.int64)
    if time.timestamps:
        ts = np.asarray(time.timestamps, dtype=np.float64)
        if ts.shape != (n_frames,):
            raise ValueError(f"{path}: Time '{time.uid}': {ts.size} timestamps for "
                             f"{n_frames} frames")
        stamps = ts
    return counter, stamps


def _im_slope_factor(unit: str | None, default: float, scale: float | None, uid: str,
                     path) -> float:
    """Slope factor of an interaction matrix whose unit is "<slope unit>[/<command unit>]"."""
    if unit is None or not str(unit).strip():
        return default  # same slope unit as the measurements
    unit = str(unit).strip()
    candidates = [unit] + ([unit.rsplit("/", 1)[0]] if "/" in unit else [])
    for candidate in candidates:
        try:
            return slope_unit_factor(candidate, scale)
        except ValueError:
            continue
    raise ValueError(f"{path}: loop '{uid}' interaction_matrix: unit '{unit}' is not a slope "
                     f"unit per command unit; pass slope_unit=")


def _first_row(image) -> np.ndarray | None:
    if image is None:
        return None
    data = _native(image.data).astype(np.float64)
    return data.reshape(-1) if data.ndim < 2 else data[0]


def _atmosphere_fields(system, atmosphere_uid: str | None, sky_rotation_deg: float,
                       path) -> dict:
    """r0, L0 and layer fields of the chosen AtmosphericParameters entry (`read_aot`)."""
    layers = True
    if atmosphere_uid is not None:
        entries = [a for a in system.atmosphere_params if a.uid == atmosphere_uid]
        if not entries:
            raise ValueError(f"{path}: no AtmosphericParameters with uid '{atmosphere_uid}'")
    else:
        entries = [a for a in system.atmosphere_params
                   if a.uid not in (ESTIMATE_UID, _SITE_MONITOR_UID)]
        if not entries:
            # The site monitor alone still gives r0 from its seeing, but no layers.
            entries = [a for a in system.atmosphere_params if a.uid == _SITE_MONITOR_UID]
            layers = False
    if not entries:
        return {}
    atm = entries[0]
    wavelength = atm.wavelength if atm.wavelength is not None else _R0_WAVELENGTH_M
    out: dict = {}
    r0 = [v for v in atm.r0 if v is not None]
    seeing = [v for v in atm.seeing if v is not None]
    if r0:
        r0_at_wl = float(np.mean(r0))
    elif seeing:  # FWHM = 0.98 lambda / r0
        r0_at_wl = 0.98 * wavelength / (float(np.mean(seeing)) * _ARCSEC_RAD)
    else:
        r0_at_wl = None
    if r0_at_wl is not None:
        out["r0_m"] = r0_at_wl * (_R0_WAVELENGTH_M / wavelength) ** 1.2  # r0 ~ lambda^(6/5)
    if not layers:
        return out
    l0 = _first_row(atm.layers_l0)
    if l0 is not None and l0.size:
        out["L0_m"] = float(np.mean(l0))
    for attr, field in (("layers_height", "layer_altitudes_m"),
                        ("layers_relative_weight", "layer_weights"),
                        ("layers_wind_speed", "layer_wind_speeds_m_s"),
                        ("layers_wind_direction", "layer_wind_directions_deg")):
        row = _first_row(getattr(atm, attr))
        if row is not None:
            out[field] = row
    if "layer_wind_directions_deg" in out:
        out["layer_wind_directions_deg"] = np.mod(out["layer_wind_directions_deg"]
                                                  - sky_rotation_deg, 360.0)
    return out


def read_aot(path: str | os.PathLike, *, wfs_uid: str | None = None,
             loop_uids: list[str] | None = None, slope_unit: str | None = None,
             pixel_scale_arcsec: float | None = None, loop_delay_frames: int | None = None,
             subap_pitch_m: float | None = None, subap_mask: np.ndarray | None = None,
             atmosphere_uid: str | None = None,
             sky_rotation_deg: float = 0.0) -> TelemetryRecord:
    """Read one Shack-Hartmann's telemetry from an AOT FITS file.

    Parameters
    ----------
    path : str or path-like
        AOT FITS file; read offline (external images must be local files).
    wfs_uid : str, optional
        Shack-Hartmann to read; needed only when the file has several.
    loop_uids : list of str, optional
        Control loops whose commands and interaction matrices are concatenated, in this
        order; default: every control loop fed by the WFS, in file order.
    slope_unit : str, optional
        Unit of the measurements and, unless it states its own, of the interaction matrix's
        slopes; overrides the images' ``BUNIT`` (needed when the file has none, as in
        aotpy's CIAO translation: ``'pix'``).
    pixel_scale_arcsec : float, optional
        WFS pixel scale, arcsec/pix; overrides ``Detector.pixel_scale``.
    loop_delay_frames : int, optional
        Overrides ``ControlLoop.delay`` (which is rounded to whole frames, with a warning
        when it is not whole).
    subap_pitch_m : float, optional
        Overrides ``enclosing_diameter / N``.
    subap_mask : ndarray of bool, shape (N, N), optional
        Valid subapertures, used only when the WFS has no ``subaperture_mask`` (aotpy's
        CIAO translation has none); the measurements are then taken as row-major.
    atmosphere_uid : str, optional
        AtmosphericParameters entry for r0, L0 and layers; default: the first one that is
        neither `ESTIMATE_UID` nor the ESO site monitor's
        (`drivers.files.eso.SITE_MONITOR_UID`, whose wind is the direction it blows
        *from*, North through East); the site monitor alone gives only r0, from its
        seeing. Layer values are taken from the entry's first time row.
    sky_rotation_deg : float
        Subtracted from AOT's North-through-East wind directions to get the record's
        directions (deg CCW from WFS +x).

    Returns
    -------
    TelemetryRecord
        With ``residual_slopes``/``dm_commands``/``interaction_matrix`` when a loop is
        closed, else with ``pol_slopes`` (an open loop measures the full turbulence).
    """
    return record_from_aosystem(
        _read_system(path), source=path, wfs_uid=wfs_uid, loop_uids=loop_uids,
        slope_unit=slope_unit, pixel_scale_arcsec=pixel_scale_arcsec,
        loop_delay_frames=loop_delay_frames, subap_pitch_m=subap_pitch_m, subap_mask=subap_mask,
        atmosphere_uid=atmosphere_uid, sky_rotation_deg=sky_rotation_deg)


def record_from_aosystem(system, *, source: str | os.PathLike = "<AOSystem>",
                         wfs_uid: str | None = None, loop_uids: list[str] | None = None,
                         slope_unit: str | None = None, pixel_scale_arcsec: float | None = None,
                         loop_delay_frames: int | None = None, subap_pitch_m: float | None = None,
                         subap_mask: np.ndarray | None = None, atmosphere_uid: str | None = None,
                         sky_rotation_deg: float = 0.0) -> TelemetryRecord:
    """One Shack-Hartmann's telemetry from an in-memory `aotpy.AOSystem`.

    What `read_aot` does after reading the file; also the path of aotpy's translations of
    raw recordings (`drivers.files.eso`), which never touch an AOT file.

    Parameters
    ----------
    system : aotpy.AOSystem
        The system.
    source : str or path-like
        Where it came from, for error messages.
    wfs_uid, loop_uids, slope_unit, pixel_scale_arcsec, loop_delay_frames, subap_pitch_m, \
subap_mask, atmosphere_uid, sky_rotation_deg
        As in `read_aot`.

    Returns
    -------
    TelemetryRecord
    """
    aotpy = _aotpy()
    path = source
    sensors = [w for w in system.wavefront_sensors if isinstance(w, aotpy.ShackHartmann)]
    if not sensors:
        raise ValueError(f"{path}: no Shack-Hartmann wavefront sensor")
    wfs = _select(sensors, wfs_uid, "Shack-Hartmann wavefront sensor", path)
    if wfs.measurements is None:
        raise ValueError(f"{path}: WFS '{wfs.uid}' has no measurements")
    if wfs.subaperture_mask is not None:
        mask_data = wfs.subaperture_mask.data
    elif subap_mask is not None:
        mask_data = aot_subaperture_mask(np.asarray(subap_mask, dtype=bool))
    else:
        raise ValueError(f"{path}: WFS '{wfs.uid}' has no subaperture_mask: pass subap_mask=")

    n_valid = int(wfs.n_valid_subapertures)
    valid, order = _grid_index(mask_data, n_valid, path)
    meas = _native(wfs.measurements.data)
    if meas.ndim != 3 or meas.shape[1:] != (2, n_valid):
        raise ValueError(f"{path}: WFS '{wfs.uid}' measurements: expected shape (T, 2, "
                         f"{n_valid}), got {meas.shape}")
    if not np.issubdtype(meas.dtype, np.floating):
        meas = meas.astype(np.float64)
    n_frames, n = meas.shape[0], valid.shape[0]

    detector_scale = None
    if wfs.detector is not None and wfs.detector.pixel_scale is not None:
        detector_scale = wfs.detector.pixel_scale / _ARCSEC_RAD
    scale = pixel_scale_arcsec if pixel_scale_arcsec is not None else detector_scale
    unit = slope_unit if slope_unit is not None else wfs.measurements.unit
    try:
        factor = slope_unit_factor(unit, scale)
    except ValueError as exc:
        raise ValueError(f"{path}: WFS '{wfs.uid}' measurements: {exc}") from None
    grid = np.full((n_frames, 2, n, n), np.nan, dtype=meas.dtype)
    grid[:, :, valid] = meas[:, :, order] * factor

    loops = [lp for lp in system.loops
             if isinstance(lp, aotpy.ControlLoop) and lp.input_sensor is not None
             and lp.input_sensor.uid == wfs.uid]
    if loop_uids is not None:
        by_uid = {lp.uid: lp for lp in loops}
        missing = [u for u in loop_uids if u not in by_uid]
        if missing:
            raise ValueError(f"{path}: no control loop(s) {missing} fed by WFS '{wfs.uid}'; "
                             f"found {list(by_uid)}")
        loops = [by_uid[u] for u in loop_uids]
    closed = [lp for lp in loops if lp.closed is not False]

    kwargs: dict = {}
    if closed:
        commands, ims = [], []
        for lp in closed:
            if lp.commands is None or lp.interaction_matrix is None:
                raise ValueError(f"{path}: closed loop '{lp.uid}' lacks commands or "
                                 f"interaction_matrix; choose loops with loop_uids=")
            cmd = _native(lp.commands.data)
            if cmd.ndim == 1:
                cmd = cmd[:, None]
            if cmd.ndim != 2 or cmd.shape[0] != n_frames:
                raise ValueError(f"{path}: loop '{lp.uid}' commands: expected shape "
                                 f"({n_frames}, A), got {cmd.shape}")
            im = _native(lp.interaction_matrix.data)
            if im.ndim != 3 or im.shape[:2] != (n_valid, 2) or im.shape[2] != cmd.shape[1]:
                raise ValueError(f"{path}: loop '{lp.uid}' interaction_matrix: expected shape "
                                 f"({n_valid}, 2, {cmd.shape[1]}), got {im.shape}")
            im_factor = factor if slope_unit is not None else \
                _im_slope_factor(lp.interaction_matrix.unit, factor, scale, lp.uid, path)
            # AOT (V, 2, A) in AOT order -> (2V, A): x rows then y rows, row-major cells.
            ims.append(im[order].transpose(1, 0, 2).reshape(2 * n_valid, -1) * im_factor)
            commands.append(cmd)
        kwargs.update(residual_slopes=grid, dm_commands=np.concatenate(commands, axis=1),
                      interaction_matrix=np.concatenate(ims, axis=1))
        if loop_delay_frames is None:
            delays = {lp.delay for lp in closed}
            if None in delays or len(delays) != 1:
                raise ValueError(f"{path}: loop delay {sorted(map(str, delays))} is missing or "
                                 f"differs between loops: pass loop_delay_frames=")
            delay = float(delays.pop())
            loop_delay_frames = int(round(delay))
            if loop_delay_frames != delay:
                warnings.warn(f"{path}: loop delay {delay} frames rounded to "
                              f"{loop_delay_frames}", stacklevel=2)
        kwargs["loop_delay_frames"] = loop_delay_frames
    else:
        kwargs["pol_slopes"] = grid

    rates = {lp.framerate for lp in loops if lp.framerate is not None}
    if len(rates) > 1:
        raise ValueError(f"{path}: loops disagree on framerate: {sorted(rates)} Hz")
    if not rates and wfs.detector is not None and wfs.detector.frame_rate is not None:
        rates = {wfs.detector.frame_rate}
    if not rates:
        raise ValueError(f"{path}: no loop framerate nor detector frame_rate")
    frame_rate = float(rates.pop())

    tel = system.main_telescope
    diameter = None if tel is None else tel.enclosing_diameter
    if subap_pitch_m is None:
        if diameter is None:
            raise ValueError(f"{path}: main telescope has no enclosing_diameter: "
                             f"pass subap_pitch_m=")
        subap_pitch_m = diameter / n

    time = wfs.measurements.time or next((lp.time for lp in loops if lp.time is not None), None)
    counter, stamps = _frames(time, n_frames, path)
    kwargs.update(
        frame_rate_hz=frame_rate, subap_pitch_m=subap_pitch_m, subap_mask=valid,
        frame_counter=counter, timestamp_s=stamps,
        telescope="" if tel is None or tel.uid == _UNNAMED_TELESCOPE else tel.uid,
        telescope_diameter_m=diameter,
        central_obstruction_m=None if tel is None else tel.obstruction_diameter,
        wfs_wavelength_m=wfs.wavelength, pixel_scale_arcsec=scale)
    kwargs.update(_atmosphere_fields(system, atmosphere_uid, sky_rotation_deg, path))
    try:
        return TelemetryRecord(**kwargs)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


# -- P-REx estimates back into AOT ----------------------------------------------------


def _per_layer(name: str, value, shape: tuple[int, ...] | None) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(value, dtype=np.float64))
    if arr.ndim == 1:
        arr = arr[None, :]  # one time row
    if arr.ndim != 2:
        raise ValueError(f"{name}: expected shape (L,) or (t, L), got {np.shape(value)}")
    if shape is not None and arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape} like speed_m_s, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: expected finite values")
    return arr


def atmospheric_estimate(speed_m_s, direction_deg, weights=None, *, heights_m=None,
                         timestamps_s=None, sky_rotation_deg: float = 0.0,
                         uid: str = ESTIMATE_UID):
    """P-REx's wind/layer estimates as an `aotpy.AtmosphericParameters` entry.

    Parameters
    ----------
    speed_m_s : array_like, shape (L,) or (t, L)
        Wind speed of each layer, m/s -> ``layers_wind_speed``.
    direction_deg : array_like, same shape
        Direction each layer moves towards, deg CCW from the WFS +x axis; written as
        ``(direction + sky_rotation_deg) mod 360`` -> ``layers_wind_direction``.
    weights : array_like, same shape, optional
        Fractional strength of each layer -> ``layers_relative_weight``.
    heights_m : array_like, same shape, optional
        Layer altitudes, m -> ``layers_height``.
    timestamps_s : array_like, shape (t,), optional
        Time of each estimate row, s -> the entry's ``Time``.
    sky_rotation_deg : float
        WFS-to-sky rotation, deg.
    uid : str
        UID of the entry.

    Returns
    -------
    aotpy.AtmosphericParameters
    """
    aotpy = _aotpy()
    speed = _per_layer("speed_m_s", speed_m_s, None)
    atm = aotpy.AtmosphericParameters(uid)
    atm.layers_wind_speed = aotpy.Image(f"{uid} LAYERS WIND SPEED", speed, unit="m/s")
    direction = _per_layer("direction_deg", direction_deg, speed.shape)
    atm.layers_wind_direction = aotpy.Image(f"{uid} LAYERS WIND DIRECTION",
                                            np.mod(direction + sky_rotation_deg, 360.0), unit="deg")
    if weights is not None:
        atm.layers_relative_weight = aotpy.Image(f"{uid} LAYERS REL WEIGHT",
                                                 _per_layer("weights", weights, speed.shape))
    if heights_m is not None:
        atm.layers_height = aotpy.Image(f"{uid} LAYERS HEIGHT",
                                        _per_layer("heights_m", heights_m, speed.shape), unit="m")
    if timestamps_s is not None:
        stamps = np.asarray(timestamps_s, dtype=np.float64).reshape(-1)
        if stamps.shape != (speed.shape[0],):
            raise ValueError(f"timestamps_s: expected {speed.shape[0]} values, got {stamps.size}")
        atm.time = aotpy.Time(f"{uid} time", timestamps=stamps.tolist())
    return atm


def add_atmospheric_estimate(system, estimate) -> None:
    """Put an estimate entry into ``system``, replacing any entry with its uid (idempotent).

    Parameters
    ----------
    system : aotpy.AOSystem
        Changed in place.
    estimate : aotpy.AtmosphericParameters
        From `atmospheric_estimate`.
    """
    system.atmosphere_params = [a for a in system.atmosphere_params
                                if a.uid != estimate.uid] + [estimate]


def write_aosystem(system, path: str | os.PathLike) -> None:
    """Write an `aotpy.AOSystem` as AOT FITS, atomically (the old file stays until done).

    Parameters
    ----------
    system : aotpy.AOSystem
        The system (read from a file, translated from a raw recording or built).
    path : str or path-like
        Destination; replaced if it exists.
    """
    out = Path(path)
    # Write beside the destination, then rename: the destination may be the source.
    fd, tmp = tempfile.mkstemp(suffix=".fits", dir=out.parent)
    os.close(fd)
    try:
        system.write_to_file(tmp, file_type="fits", overwrite=True)
        os.replace(tmp, out)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_atmospheric_estimate(path_in: str | os.PathLike, path_out: str | os.PathLike,
                               speed_m_s, direction_deg, weights=None, *, heights_m=None,
                               timestamps_s=None, sky_rotation_deg: float = 0.0,
                               uid: str = ESTIMATE_UID) -> None:
    """Copy an AOT file, adding P-REx's wind/layer estimates as AtmosphericParameters.

    An existing entry with the same ``uid`` is replaced, so re-running is idempotent.

    Parameters
    ----------
    path_in, path_out : str or path-like
        Source AOT file and destination (may be the same file; it is replaced atomically).
    speed_m_s, direction_deg, weights, heights_m, timestamps_s, sky_rotation_deg, uid
        As in `atmospheric_estimate`.
    """
    estimate = atmospheric_estimate(speed_m_s, direction_deg, weights, heights_m=heights_m,
                                    timestamps_s=timestamps_s, sky_rotation_deg=sky_rotation_deg,
                                    uid=uid)
    system = _read_system(path_in)
    add_atmospheric_estimate(system, estimate)
    write_aosystem(system, path_out)


def read_aosystem(path: str | os.PathLike):
    """`aotpy.AOSystem.read_from_file`, offline, errors as ValueError naming the file."""
    return _read_system(path)


def read_atmospheric_estimate(path: str | os.PathLike, *, uid: str = ESTIMATE_UID,
                              sky_rotation_deg: float = 0.0) -> dict[str, np.ndarray | None]:
    """Read back what `write_atmospheric_estimate` wrote.

    Returns
    -------
    dict
        ``speed_m_s``, ``direction_deg`` (CCW from WFS +x), ``weights``, ``heights_m``:
        arrays of shape (t, L) or None; ``timestamps_s``: (t,) or None.
    """
    system = _read_system(path)
    found = [a for a in system.atmosphere_params if a.uid == uid]
    if not found:
        raise ValueError(f"{path}: no AtmosphericParameters with uid '{uid}'")
    atm = found[0]

    def data(image):
        return None if image is None else _native(image.data).astype(np.float64)

    direction = data(atm.layers_wind_direction)
    return {
        "speed_m_s": data(atm.layers_wind_speed),
        "direction_deg": None if direction is None else np.mod(direction - sky_rotation_deg, 360.0),
        "weights": data(atm.layers_relative_weight),
        "heights_m": data(atm.layers_height),
        "timestamps_s": np.asarray(atm.time.timestamps, dtype=np.float64)
        if atm.time is not None and atm.time.timestamps else None,
    }
