"""Raw ESO AO recordings (loop-data folders) through aotpy's translators.

ESO's AO systems record a folder of FITS files per data set; ``aotpy.translators``
turn each into an AOT `aotpy.AOSystem`. This module recognises such a folder, runs the
translator, completes the system with what the recording does not carry (below), and
builds the `drivers.telemetry_record.TelemetryRecord` with `drivers.telemetry_aot`'s
mapping. The site monitor's wind, which the translator keeps as the AtmosphericParameters
``ESO ASM (Astronomical Site Monitor)`` (header ``ESO TEL AMBI WINDSP`` in m/s and
``ESO TEL AMBI WINDDIR`` in degrees, the direction the wind blows *from*, North through
East), comes out beside the record: the paper compared it with P-REx (Perera et al.
2021, figure 10).

Supported: CIAO (GRAVITY's AO on the UTs; the paper's instrument). Recognised but not
yet read: NAOMI (modal control: its slopes are rebuilt from modal coefficients) and
GPAO (GRAVITY+); they raise a ValueError saying so.

CIAO: what the recording lacks, from the instrument (`CIAO`)
-------------------------------------------------------------
- the pupil: UT, 8.2 m with a 1.116 m central obstruction (aotpy names the telescope
  ``ESO VLT AT<n>``; the record is named ``U<n>`` after the header's ``TELESCOP``);
- the subaperture map: 68 valid on 9 x 9, the annulus of centres 0.5 to 4.5 pitches
  from the middle, gradients taken in row-major order over it;
- the gradient unit: pixels of 0.5 arcsec (DESIGN.md), also that of ``HO_IM``;
- the loop delay: 2 frames;
- the tip-tilt mirror's interaction matrix, which the loop data do not hold: it is
  ``HO_IM @ TT2HO`` when the folder has CIAO's ``RecnOptimiser.TT2HO.fits`` (kept with
  CIAO's configuration; the tip-tilt commands as HODM commands), else the tip-tilt loop
  is left out of the POL slopes, with a warning.

These are set on the translated system too, so that writing it as AOT (with P-REx's
estimates, `drivers.telemetry_aot.write_aosystem`) gives a file that reads back alone.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from drivers.telemetry_aot import aot_subaperture_mask, record_from_aosystem
from drivers.telemetry_record import TelemetryRecord

__all__ = ["CIAO", "EsoInstrument", "EsoRecording", "SITE_MONITOR_UID", "detect_eso_recording",
           "read_eso_recording", "site_wind_of"]

#: UID aotpy's ESO translators give the site monitor's AtmosphericParameters.
SITE_MONITOR_UID = "ESO ASM (Astronomical Site Monitor)"

_ARCSEC_RAD = math.pi / 648000.0
_GPAO_FOLDER = re.compile(r".*\d{8}T\d{6}-(?P<pipeline>.*)LoopRecorder")


@dataclass(frozen=True)
class EsoInstrument:
    """What an ESO recording does not carry about its instrument.

    Attributes
    ----------
    name : str
        ``"CIAO"``.
    marker : str
        File whose presence marks a loop-data folder of this instrument.
    subapertures : int
        N of the N x N Shack-Hartmann grid.
    n_valid : int
        Valid subapertures.
    diameter_m, obstruction_m : float
        Pupil diameter and central obstruction, m.
    pixel_scale_arcsec : float
        WFS pixel scale, arcsec per pixel (the unit of the gradients).
    loop_delay_frames : int
        k of S_pol[n] = S_res[n] + IM V[n - k], frames.
    wavelength_m : float
        WFS sensing wavelength, m.
    """

    name: str
    marker: str
    subapertures: int
    n_valid: int
    diameter_m: float
    obstruction_m: float
    pixel_scale_arcsec: float
    loop_delay_frames: int
    wavelength_m: float

    def subap_mask(self) -> np.ndarray:
        """The valid subapertures: centres 0.5 to N/2 pitches from the middle of the grid."""
        half = (self.subapertures - 1) / 2.0
        i, j = np.mgrid[: self.subapertures, : self.subapertures] - half
        r = np.hypot(i, j)
        mask = (r >= 0.5) & (r <= self.subapertures / 2.0)
        if int(mask.sum()) != self.n_valid:  # a wrong profile is a bug, not bad data
            raise AssertionError(f"{self.name}: annulus has {int(mask.sum())} subapertures, "
                                 f"expected {self.n_valid}")
        return mask


#: GRAVITY's CIAO on the UTs (Perera et al. 2021, table 1; DESIGN.md).
CIAO = EsoInstrument("CIAO", "CIAO_LOOP_0001.fits", 9, 68, 8.2, 1.116, 0.5, 2, 1.95e-6)

_MARKERS = {"CIAO": "CIAO_LOOP_0001.fits", "NAOMI": "NAOMI_LOOP_0001.fits"}


@dataclass(eq=False)
class EsoRecording:
    """A translated ESO recording.

    Attributes
    ----------
    path : Path
        The folder.
    instrument : str
        ``"CIAO"``.
    record : TelemetryRecord
        The telemetry, SI units.
    system : aotpy.AOSystem
        aotpy's translation, completed as in the module docstring.
    site_wind_speed_m_s : float or None
        Site monitor's wind speed, m/s (``ESO TEL AMBI WINDSP``).
    site_wind_from_deg : float or None
        Direction it blows from, deg North through East (``ESO TEL AMBI WINDDIR``).
    """

    path: Path
    instrument: str
    record: TelemetryRecord
    system: Any
    site_wind_speed_m_s: float | None = None
    site_wind_from_deg: float | None = None


def detect_eso_recording(path: str | os.PathLike) -> str | None:
    """The instrument whose loop-data folder ``path`` is, or None.

    Parameters
    ----------
    path : str or path-like
        Any path.

    Returns
    -------
    str or None
        ``"CIAO"``, ``"NAOMI"`` or ``"GPAO"`` (a ``...YYYYMMDDTHHMMSS-<pipeline>LoopRecorder``
        folder with its ``<folder>.fits``); None for anything else.
    """
    path = Path(path)
    if not path.is_dir():
        return None
    for name, marker in _MARKERS.items():
        if (path / marker).is_file():
            return name
    if _GPAO_FOLDER.fullmatch(str(path)) and (path / f"{path.name}.fits").is_file():
        return "GPAO"
    return None


def site_wind_of(system) -> tuple[float | None, float | None]:
    """The site monitor's wind in an AOT system (from an ESO translation), if any.

    Parameters
    ----------
    system : aotpy.AOSystem
        Translated, or read from an AOT file written from a translation.

    Returns
    -------
    (float or None, float or None)
        Speed, m/s, and the direction it blows from, deg North through East.
    """
    for atm in system.atmosphere_params:
        if atm.uid != SITE_MONITOR_UID:
            continue

        def first(image):
            if image is None:
                return None
            value = float(np.asarray(image.data, dtype=np.float64).reshape(-1)[0])
            return value if math.isfinite(value) else None

        return first(atm.layers_wind_speed), first(atm.layers_wind_direction)
    return None, None


def _telescope_number(header, path: Path, given: int | None) -> int:
    if given is not None:
        if given not in (1, 2, 3, 4):
            raise ValueError(f"telescope_number: expected 1..4, got {given}")
        return given
    name = str(header.get("TELESCOP", ""))
    match = re.fullmatch(r"ESO-VLT-U(\d)", name.strip())
    if match is None:
        raise ValueError(f"{path}: TELESCOP '{name}' names no single UT (expected "
                         f"'ESO-VLT-U<n>'): pass telescope_number=")
    return int(match.group(1))


def _translate(translator, path: Path, *args):
    """Run an aotpy translator; its failures become ValueErrors naming the folder."""
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            system = translator.translate(str(path), *args)
    except FileNotFoundError as exc:
        raise ValueError(f"{path}: incomplete ESO recording: {Path(exc.filename or '').name or exc} "
                         f"is missing") from None
    except KeyError as exc:
        raise ValueError(f"{path}: ESO recording lacks {exc} (a FITS keyword, column or "
                         f"extension the translator needs)") from None
    except Exception as exc:  # astropy and numpy errors on malformed files
        raise ValueError(f"{path}: unreadable ESO recording ({type(exc).__name__}: {exc})") \
            from None
    for item in caught:
        warnings.warn(f"{path}: {item.message}", stacklevel=3)
    return system


def _complete_ciao(system, path: Path, instrument: EsoInstrument, pixel_scale_arcsec: float,
                   loop_delay_frames: int) -> list[str]:
    """Set what a CIAO recording lacks (module docstring); returns the loops to use."""
    import aotpy
    from astropy.io import fits

    tel = system.main_telescope
    tel.enclosing_diameter = tel.inscribed_diameter = instrument.diameter_m
    tel.obstruction_diameter = instrument.obstruction_m
    wfs = system.wavefront_sensors[0]
    wfs.subaperture_mask = aotpy.Image("WFS SUBAPERTURE MASK", aot_subaperture_mask(instrument.subap_mask()))
    wfs.measurements.unit = "pix"
    wfs.wavelength = instrument.wavelength_m
    wfs.detector.pixel_scale = pixel_scale_arcsec * _ARCSEC_RAD
    ho, tt = (next(lp for lp in system.loops if lp.uid == uid) for uid in ("HO Loop", "TT Loop"))
    for loop in (ho, tt):
        loop.delay = float(loop_delay_frames)
    ho.interaction_matrix.unit = "pix"
    tt2ho_path = path / "RecnOptimiser.TT2HO.fits"
    if not tt2ho_path.is_file():
        warnings.warn(f"{path}: no RecnOptimiser.TT2HO.fits: the tip-tilt mirror's commands are "
                      f"left out of the POL slopes", stacklevel=3)
        return [ho.uid]
    tt2ho = np.asarray(fits.getdata(tt2ho_path), dtype=np.float64)
    ho_im = np.asarray(ho.interaction_matrix.data, dtype=np.float64)  # (V, 2, 60)
    if tt2ho.shape != (ho_im.shape[2], 2):
        raise ValueError(f"{tt2ho_path}: expected shape ({ho_im.shape[2]}, 2) (HODM actuators x "
                         f"tip-tilt), got {tt2ho.shape}")
    tt.interaction_matrix = aotpy.Image("HO_IM @ TT2HO", ho_im @ tt2ho, unit="pix")
    return [ho.uid, tt.uid]


def read_eso_recording(path: str | os.PathLike, *, telescope_number: int | None = None,
                       pixel_scale_arcsec: float | None = None,
                       loop_delay_frames: int | None = None) -> EsoRecording:
    """Translate an ESO loop-data folder with aotpy and build its telemetry record.

    Parameters
    ----------
    path : str or path-like
        The folder (see `detect_eso_recording`).
    telescope_number : int, optional
        UT number 1..4; default from the header's ``TELESCOP`` (``ESO-VLT-U<n>``).
    pixel_scale_arcsec : float, optional
        Overrides the instrument's WFS pixel scale, arcsec per pixel.
    loop_delay_frames : int, optional
        Overrides the instrument's loop delay, frames.

    Returns
    -------
    EsoRecording

    Raises
    ------
    ValueError
        Naming the folder: not an ESO recording, an instrument not supported yet, a missing
        file or keyword, or data that do not fit the instrument.
    """
    path = Path(path)
    instrument = detect_eso_recording(path)
    if instrument is None:
        raise ValueError(f"{path}: not an ESO loop-data folder (no CIAO_LOOP_0001.fits, "
                         f"NAOMI_LOOP_0001.fits or GPAO <folder>.fits)")
    if instrument != "CIAO":
        raise ValueError(f"{path}: {instrument} recordings are recognised but not read yet "
                         f"(only CIAO is)")
    from astropy.io import fits
    from aotpy.translators import CIAOTranslator

    try:
        header = fits.getheader(path / CIAO.marker)
    except Exception as exc:
        raise ValueError(f"{path / CIAO.marker}: unreadable FITS ({type(exc).__name__}: {exc})") \
            from None
    number = _telescope_number(header, path, telescope_number)
    system = _translate(CIAOTranslator, path, number)
    wfs = system.wavefront_sensors[0]
    if wfs.measurements.data.shape[1:] != (2, CIAO.n_valid):
        raise ValueError(f"{path}: Gradients: expected 2 x {CIAO.n_valid} values per frame, got "
                         f"{wfs.measurements.data.shape[1:]}")
    scale = CIAO.pixel_scale_arcsec if pixel_scale_arcsec is None else pixel_scale_arcsec
    delay = CIAO.loop_delay_frames if loop_delay_frames is None else loop_delay_frames
    loops = _complete_ciao(system, path, CIAO, scale, delay)
    record = record_from_aosystem(system, source=path, loop_uids=loops,
                                  atmosphere_uid="AO System")
    # The AO system's own seeing gives r0; its entry has no layers, so none are implied.
    record = replace(record, telescope=f"U{number}")
    speed, origin = site_wind_of(system)
    return EsoRecording(path, "CIAO", record, system, speed, origin)
