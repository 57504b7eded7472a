"""Read AOT FITS files into a `TelemetryRecord`, and P-REx's estimates back out of them.

`read_aot` maps an `aotpy.AOSystem` read from a file onto a record (`record_from_aosystem`
in memory, `read_aosystem` loads offline); `read_atmospheric_estimate` reads back what
`drivers.files.aot_write.write_atmospheric_estimate` wrote. Slopes and interaction matrices
are converted to m/m here, on reading, with `drivers.slope_units` (the mapping and units
are `drivers.files.aot_mapping`'s).
"""

from __future__ import annotations

import os
import warnings

import numpy as np

from drivers.files.aot_mapping import (
    ESTIMATE_UID,
    R0_WAVELENGTH_M,
    SITE_MONITOR_UID,
    UNNAMED_TELESCOPE,
    aot_subaperture_mask,
    load_aotpy,
    native,
    read_system,
)
from drivers.files.record import TelemetryRecord
from drivers.slope_units import ARCSEC_RAD, slope_unit_factor

__all__ = ["read_aot", "record_from_aosystem", "read_aosystem", "read_atmospheric_estimate"]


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
    data = native(image.data).astype(np.float64)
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
                   if a.uid not in (ESTIMATE_UID, SITE_MONITOR_UID)]
        if not entries:
            # The site monitor alone still gives r0 from its seeing, but no layers.
            entries = [a for a in system.atmosphere_params if a.uid == SITE_MONITOR_UID]
            layers = False
    if not entries:
        return {}
    atm = entries[0]
    wavelength = atm.wavelength if atm.wavelength is not None else R0_WAVELENGTH_M
    out: dict = {}
    r0 = [v for v in atm.r0 if v is not None]
    seeing = [v for v in atm.seeing if v is not None]
    if r0:
        r0_at_wl = float(np.mean(r0))
    elif seeing:  # FWHM = 0.98 lambda / r0
        r0_at_wl = 0.98 * wavelength / (float(np.mean(seeing)) * ARCSEC_RAD)
    else:
        r0_at_wl = None
    if r0_at_wl is not None:
        out["r0_m"] = r0_at_wl * (R0_WAVELENGTH_M / wavelength) ** 1.2  # r0 ~ lambda^(6/5)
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
        read_system(path), source=path, wfs_uid=wfs_uid, loop_uids=loop_uids,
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
    aotpy = load_aotpy()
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
    meas = native(wfs.measurements.data)
    if meas.ndim != 3 or meas.shape[1:] != (2, n_valid):
        raise ValueError(f"{path}: WFS '{wfs.uid}' measurements: expected shape (T, 2, "
                         f"{n_valid}), got {meas.shape}")
    if not np.issubdtype(meas.dtype, np.floating):
        meas = meas.astype(np.float64)
    n_frames, n = meas.shape[0], valid.shape[0]

    detector_scale = None
    if wfs.detector is not None and wfs.detector.pixel_scale is not None:
        detector_scale = wfs.detector.pixel_scale / ARCSEC_RAD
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
            cmd = native(lp.commands.data)
            if cmd.ndim == 1:
                cmd = cmd[:, None]
            if cmd.ndim != 2 or cmd.shape[0] != n_frames:
                raise ValueError(f"{path}: loop '{lp.uid}' commands: expected shape "
                                 f"({n_frames}, A), got {cmd.shape}")
            im = native(lp.interaction_matrix.data)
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
        telescope="" if tel is None or tel.uid == UNNAMED_TELESCOPE else tel.uid,
        telescope_diameter_m=diameter,
        central_obstruction_m=None if tel is None else tel.obstruction_diameter,
        wfs_wavelength_m=wfs.wavelength, pixel_scale_arcsec=scale)
    kwargs.update(_atmosphere_fields(system, atmosphere_uid, sky_rotation_deg, path))
    try:
        return TelemetryRecord(**kwargs)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


# -- P-REx estimates back into AOT ----------------------------------------------------


def read_aosystem(path: str | os.PathLike):
    """`aotpy.AOSystem.read_from_file`, offline, errors as ValueError naming the file."""
    return read_system(path)


def read_atmospheric_estimate(path: str | os.PathLike, *, uid: str = ESTIMATE_UID,
                              sky_rotation_deg: float = 0.0) -> dict[str, np.ndarray | None]:
    """Read back what `write_atmospheric_estimate` wrote.

    Returns
    -------
    dict
        ``speed_m_s``, ``direction_deg`` (CCW from WFS +x), ``weights``, ``heights_m``:
        arrays of shape (t, L) or None; ``timestamps_s``: (t,) or None.
    """
    system = read_system(path)
    found = [a for a in system.atmosphere_params if a.uid == uid]
    if not found:
        raise ValueError(f"{path}: no AtmosphericParameters with uid '{uid}'")
    atm = found[0]

    def data(image):
        return None if image is None else native(image.data).astype(np.float64)

    direction = data(atm.layers_wind_direction)
    return {
        "speed_m_s": data(atm.layers_wind_speed),
        "direction_deg": None if direction is None else np.mod(direction - sky_rotation_deg, 360.0),
        "weights": data(atm.layers_relative_weight),
        "heights_m": data(atm.layers_height),
        "timestamps_s": np.asarray(atm.time.timestamps, dtype=np.float64)
        if atm.time is not None and atm.time.timestamps else None,
    }
