"""The mapping between a `TelemetryRecord` and the Adaptive Optics Telemetry (AOT) standard.

AOT files are read by `drivers.files.aot_read` and written by `drivers.files.aot_write`,
both through ``aotpy``; this module holds what the two share: the mapping below, the
entries' UIDs, the lazy ``aotpy`` import, the subaperture-mask convention and the offline
file loader.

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

Units, converted by the reader on reading (the names are `drivers.slope_units`'s): slopes
inside a record are OPD gradients in m/m. A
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

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["ESTIMATE_UID", "ATMOSPHERE_UID", "SITE_MONITOR_UID", "UNNAMED_TELESCOPE", "R0_WAVELENGTH_M",
           "load_aotpy", "aot_subaperture_mask", "read_system", "native"]

ESTIMATE_UID = "P-REx estimate"
"""UID of the `aotpy.AtmosphericParameters` entry that holds P-REx's estimates."""

#: UID of the atmosphere entry a record's own layers are written to.
ATMOSPHERE_UID = "Atmosphere"
#: aotpy's ESO translators' site-monitor entry (= `drivers.files.eso.SITE_MONITOR_UID`; not
#: imported, since that module imports the reader). Its layer wind blows *from* North through
#: East, not towards the record's frame, so it never supplies layers by default.
SITE_MONITOR_UID = "ESO ASM (Astronomical Site Monitor)"
#: Telescope UID of a record without a telescope name.
UNNAMED_TELESCOPE = "Unnamed telescope"
#: Wavelength of a record's r0, m.
R0_WAVELENGTH_M = 500e-9


def load_aotpy():
    """The ``aotpy`` module, imported on first use: it pulls in astropy, which the NPZ path does not need."""
    import aotpy as module
    return module


def aot_subaperture_mask(subap_mask: np.ndarray) -> np.ndarray:
    """AOT's ``subaperture_mask`` of a boolean map: -1 invalid, else the row-major index."""
    mask = np.full(subap_mask.shape, -1, dtype=np.int32)
    mask[subap_mask] = np.arange(int(subap_mask.sum()), dtype=np.int32)  # row-major
    return mask


def read_system(path: str | os.PathLike):
    """`aotpy.AOSystem.read_from_file`, offline, with errors as ValueError."""
    aotpy = load_aotpy()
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


def native(data) -> np.ndarray:
    """Copy to a native-byte-order array (FITS is big-endian; numba wants native)."""
    arr = np.asarray(data)
    return arr.astype(arr.dtype.newbyteorder("="), copy=True)
