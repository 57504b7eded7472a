"""Telemetry file, version 1, as ``.npz`` (docs/conventions.md, "Telemetry file, version 1").

One telescope per file. Keys (SI units; every array is a plain, pickle-free numpy array):

============================  ==============  =============================================
key                           shape           meaning
============================  ==============  =============================================
``format_version``            ()              1
``frame_rate``                ()              AO frame rate, Hz
``subap_pitch``               ()              subaperture size on the pupil, m
``subap_mask``                (N, N) bool     valid subapertures
``pol_slopes``                (T, 2, N, N)    POL slopes, m/m, NaN outside the mask
``residual_slopes``           (T, 2, N, N)    residual slopes, m/m  } given together, or
``dm_commands``               (T, A)          all actuator commands } instead of /
``interaction_matrix``        (2V, A)         slopes per command    } besides
``loop_delay_frames``         () int          loop delay k, frames  } ``pol_slopes``
``frame_counter``             (T,) int64      optional
``timestamp``                 (T,)            optional, s
``true_piston``               (T,)            optional, simulator truth, m
``telescope``                 () str          optional
``ft_opd``, ``ft_time``       (K,)            optional, fringe-tracker OPD (m) and time (s)
``telescope_diameter``        ()              optional, m
``central_obstruction``       ()              optional, m
``wfs_wavelength``            ()              optional, m
``wfs_pixel_scale_arcsec``    ()              optional, WFS detector pixel scale, arcsec/pix
``r0``                        ()              optional, Fried parameter at 500 nm, m
``L0``                        ()              optional, outer scale, m
``layer_altitude``            (L,)            optional, m
``layer_weight``              (L,)            optional, fractional Cn2
``layer_wind_speed``          (L,)            optional, m/s
``layer_wind_direction``      (L,)            optional, deg CCW from WFS +x
============================  ==============  =============================================

Unknown keys are errors: the format is versioned, so a new key means a new version.
"""

from __future__ import annotations

import os
import zipfile

import numpy as np

from drivers.files.record import TelemetryRecord

__all__ = ["FORMAT_VERSION", "write_npz", "read_npz"]

FORMAT_VERSION = 1

# (npz key, TelemetryRecord attribute); the first three are always required.
_REQUIRED = (("frame_rate", "frame_rate_hz"), ("subap_pitch", "subap_pitch_m"),
             ("subap_mask", "subap_mask"))
_LOOP = (("residual_slopes", "residual_slopes"), ("dm_commands", "dm_commands"),
         ("interaction_matrix", "interaction_matrix"), ("loop_delay_frames", "loop_delay_frames"))
_OPTIONAL = (("pol_slopes", "pol_slopes"), ("frame_counter", "frame_counter"),
             ("timestamp", "timestamp_s"), ("true_piston", "true_piston_m"),
             ("ft_opd", "ft_opd_m"), ("ft_time", "ft_time_s"),
             ("telescope_diameter", "telescope_diameter_m"),
             ("central_obstruction", "central_obstruction_m"),
             ("wfs_wavelength", "wfs_wavelength_m"),
             ("wfs_pixel_scale_arcsec", "pixel_scale_arcsec"),
             ("r0", "r0_m"), ("L0", "L0_m"),
             ("layer_altitude", "layer_altitudes_m"), ("layer_weight", "layer_weights"),
             ("layer_wind_speed", "layer_wind_speeds_m_s"),
             ("layer_wind_direction", "layer_wind_directions_deg"))
_SCALARS = {"frame_rate", "subap_pitch", "loop_delay_frames", "telescope_diameter",
            "central_obstruction", "wfs_wavelength", "wfs_pixel_scale_arcsec", "r0", "L0"}
#: Every key a version-1 telemetry NPZ may hold (any other is an error on reading).
KNOWN_KEYS = {"format_version", "telescope"} | {k for k, _ in _REQUIRED + _LOOP + _OPTIONAL}


def write_npz(record: TelemetryRecord, path: str | os.PathLike, *, overwrite: bool = False) -> None:
    """Write a record as a version-1 telemetry ``.npz`` file.

    Parameters
    ----------
    record : TelemetryRecord
        The recording to write.
    path : str or path-like
        Destination; written exactly there (numpy's automatic ``.npz`` suffix is not added).
    overwrite : bool
        Replace an existing file; otherwise an existing ``path`` raises FileExistsError.
    """
    arrays: dict[str, np.ndarray] = {"format_version": np.array(FORMAT_VERSION, dtype=np.int64)}
    for key, attr in _REQUIRED + _OPTIONAL:
        value = getattr(record, attr)
        if value is not None:
            arrays[key] = np.asarray(value)
    if record.has_loop_data:
        for key, attr in _LOOP:
            arrays[key] = np.asarray(getattr(record, attr))
    if record.telescope:
        arrays["telescope"] = np.array(record.telescope)  # 0-d unicode: loads without pickle
    # Open the file ourselves so numpy does not append ".npz" to the name.
    with open(path, "wb" if overwrite else "xb") as f:
        np.savez(f, **arrays)


def read_npz(path: str | os.PathLike) -> TelemetryRecord:
    """Read a version-1 telemetry ``.npz`` file.

    Parameters
    ----------
    path : str or path-like
        File to read. Never unpickled.

    Returns
    -------
    TelemetryRecord

    Raises
    ------
    ValueError
        If the file is not an npz archive, is not version 1, lacks a required key, has an
        unknown key, or its arrays fail `TelemetryRecord`'s checks; the message names the
        file and the key.
    """
    try:
        archive = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: not an npz telemetry file ({exc})") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: not an npz telemetry file (a single .npy array)")
    with archive:
        try:
            data = {key: archive[key] for key in archive.files}
        except ValueError as exc:  # an object array inside: would need pickle
            raise ValueError(f"{path}: not a version-1 telemetry file ({exc})") from None
    if "format_version" not in data:
        raise ValueError(f"{path}: missing required key 'format_version' "
                         f"(not a prex-ctrl telemetry file?)")
    version = data["format_version"]
    if version.shape != () or not np.issubdtype(version.dtype, np.integer) \
            or int(version) != FORMAT_VERSION:
        raise ValueError(f"{path}: key 'format_version' is {version!r}, "
                         f"this reader supports {FORMAT_VERSION}")
    unknown = sorted(set(data) - KNOWN_KEYS)
    if unknown:
        raise ValueError(f"{path}: unknown key(s) {unknown} for format version {FORMAT_VERSION}")

    kwargs: dict[str, object] = {}
    for key, attr in _REQUIRED:
        if key not in data:
            raise ValueError(f"{path}: missing required key '{key}'")
    loop_keys = [key for key, _ in _LOOP if key in data]
    if loop_keys and len(loop_keys) < len(_LOOP):
        missing = [key for key, _ in _LOOP if key not in data]
        raise ValueError(f"{path}: missing required key(s) {missing} (given with {loop_keys})")
    if not loop_keys and "pol_slopes" not in data:
        raise ValueError(f"{path}: missing required key 'pol_slopes' "
                         f"(or residual_slopes + dm_commands + interaction_matrix + "
                         f"loop_delay_frames)")
    for key, attr in _REQUIRED + _LOOP + _OPTIONAL:
        if key not in data:
            continue
        value = data[key]
        if key in _SCALARS:
            if value.shape != ():
                raise ValueError(f"{path}: key '{key}' expected a scalar, got shape {value.shape}")
            if key == "loop_delay_frames":
                if not np.issubdtype(value.dtype, np.integer):
                    raise ValueError(f"{path}: key '{key}' expected an integer, got dtype "
                                     f"{value.dtype}")
                value = int(value)
            else:
                try:
                    value = float(value)
                except (TypeError, ValueError):
                    raise ValueError(f"{path}: key '{key}' expected a number, got "
                                     f"{value!r}") from None
        kwargs[attr] = value
    if "telescope" in data:
        telescope = data["telescope"]
        if telescope.shape != () or telescope.dtype.kind != "U":
            raise ValueError(f"{path}: key 'telescope' expected a string, got {telescope!r}")
        kwargs["telescope"] = str(telescope)
    try:
        return TelemetryRecord(**kwargs)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
