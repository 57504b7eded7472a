"""Write AOT FITS files from a `TelemetryRecord`, and P-REx's estimates into AOT files.

`write_aot` maps a record onto an `aotpy.AOSystem` (`build_aosystem` in memory) and writes it;
`write_atmospheric_estimate` appends P-REx's layer estimates to an existing AOT file
(`atmospheric_estimate` and `add_atmospheric_estimate` to an in-memory system, which
`write_aosystem` writes atomically). The mapping and units are `drivers.files.aot_mapping`'s.
"""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np

from drivers.files.aot_mapping import (
    ATMOSPHERE_UID,
    ESTIMATE_UID,
    R0_WAVELENGTH_M,
    UNNAMED_TELESCOPE,
    aot_subaperture_mask,
    load_aotpy,
    read_system,
)
from drivers.files.record import TelemetryRecord
from drivers.slope_units import ARCSEC_RAD

__all__ = ["write_aot", "verify_aot", "build_aosystem", "atmospheric_estimate", "add_atmospheric_estimate",
           "write_aosystem", "write_atmospheric_estimate"]


def _time_object(record: TelemetryRecord):
    aotpy = load_aotpy()
    if record.frame_counter is None and record.timestamp_s is None:
        return None  # AOT_TIME rows need at least one of the two lists
    return aotpy.Time(
        "Loop time",
        timestamps=[] if record.timestamp_s is None else record.timestamp_s.astype(float).tolist(),
        frame_numbers=[] if record.frame_counter is None else record.frame_counter.tolist())


def _layers_image(name: str, values: np.ndarray):
    # AOT layer quantities are (t, l); a recording has one time row.
    return load_aotpy().Image(name, np.asarray(values, dtype=np.float64).reshape(1, -1))


def _atmosphere_object(record: TelemetryRecord, sky_rotation_deg: float):
    aotpy = load_aotpy()
    layer_arrays = [record.layer_altitudes_m, record.layer_weights, record.layer_wind_speeds_m_s,
                    record.layer_wind_directions_deg]
    if record.r0_m is None and record.L0_m is None and all(a is None for a in layer_arrays):
        return None
    n_layers = next((len(a) for a in layer_arrays if a is not None), 1)
    atm = aotpy.AtmosphericParameters(ATMOSPHERE_UID, wavelength=R0_WAVELENGTH_M)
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
    aotpy = load_aotpy()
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
        record.telescope or UNNAMED_TELESCOPE,
        enclosing_diameter=diameter, inscribed_diameter=diameter,
        obstruction_diameter=record.central_obstruction_m)
    source = aotpy.NaturalGuideStar("NGS")
    detector = None
    if record.pixel_scale_arcsec is not None:
        detector = aotpy.Detector("WFS detector", pixel_scale=record.pixel_scale_arcsec * ARCSEC_RAD,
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
    aotpy = load_aotpy()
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


# -- P-REx estimates into AOT --------------------------------------------------------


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
    aotpy = load_aotpy()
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
    system = read_system(path_in)
    add_atmospheric_estimate(system, estimate)
    write_aosystem(system, path_out)
