"""Raw ESO AO recordings (loop-data folders) through aotpy's translators.

ESO's AO systems record a folder of FITS files per data set; ``aotpy.translators``
turn each into an AOT `aotpy.AOSystem`. This module recognises such a folder, runs the
translator, completes the system with what the recording does not carry (below), and
builds the `drivers.files.record.TelemetryRecord` with `drivers.files.aot_read`'s
mapping. The site monitor's wind, which the translator keeps as the AtmosphericParameters
``ESO ASM (Astronomical Site Monitor)`` (header ``ESO TEL AMBI WINDSP`` in m/s and
``ESO TEL AMBI WINDDIR`` in degrees, the direction the wind blows *from*, North through
East), comes out beside the record: the paper compared it with P-REx (Perera et al.
2021, figure 10).

Supported: CIAO (GRAVITY's AO on the UTs; the paper's instrument), GPAO (GRAVITY+'s AO
on the UTs, its NGS pipelines) and NAOMI (the ATs' AO, modal control).

CIAO: what the recording lacks, from the instrument (`CIAO`)
-------------------------------------------------------------
- the pupil: UT, 8.2 m with a 1.116 m central obstruction (aotpy names the telescope
  ``ESO VLT AT<n>``; the record is named ``U<n>`` after the header's ``TELESCOP``);
- the subaperture map: 68 valid on 9 x 9, the annulus of centres 0.5 to 4.5 pitches
  from the middle, gradients taken in row-major order over it;
- the gradient unit: pixels of 0.5 arcsec (docs/conventions.md), also that of ``HO_IM``;
- the loop delay: 2 frames;
- the tip-tilt mirror's interaction matrix, which the loop data do not hold: it is
  ``HO_IM @ TT2HO`` when the folder has CIAO's ``RecnOptimiser.TT2HO.fits`` (kept with
  CIAO's configuration; the tip-tilt commands as HODM commands), else the tip-tilt loop
  is left out of the POL slopes, with a warning.

GPAO: a ``...YYYYMMDDTHHMMSS-<P>LoopRecorder`` folder and its ``...-<P>PixelRecorder``
--------------------------------------------------------------------------------------
The pipeline P (``HO`` 40 x 40, ``HOIR``/``LOIR`` 9 x 9, ``LO`` 4 x 4, `GPAO_SUBAPERTURES`)
names the grid; the recording's valid map places each gradient on it (in its own order).
What it lacks: the central obstruction (1.116 m), the loop delay (assumed
`GPAO_LOOP_DELAY_FRAMES`), the gradient unit (pixels of the pipeline's scale and the
sensing wavelength, both from aotpy's ``GPAOTranslator``: ``HO`` 0.42 arcsec at 850 nm)
and, in aotpy's translation, the site monitor: taken from the loop file's primary header
(``ESO TEL AMBI WINDSP/WINDDIR/FWHM/TAU0/THETA0``) when it has them. The record is the
DM loop's (``<P> loop``); a non-zero M2 tip-tilt offload is left out of the POL slopes,
with a warning.

NAOMI: modal control (`NAOMI`)
------------------------------
The record holds the modal loop: residual slopes, the 14 ``ModalCoefficients`` as the
commands and the modal interaction matrix ``ModalRecnCalibrat.REF_IM`` as the IM, so
``S_pol[n] = S_res[n] + REF_IM c[n - k]``. What the recording lacks: the AT's central
obstruction (0.138 m, assumed), the subaperture map (12 valid on 4 x 4, the CIAO rule,
row-major), the pixel scale (assumed 0.5 arcsec/pix) and the loop delay (2 frames,
assumed). The translated loop gets the zonal IM ``REF_IM @ DM2M`` for its 241 DM positions,
so that it is complete as AOT. The record is named ``AT<n>`` after ``TELESCOP``
(``ESO-VLTI-A<n>``).

r0 comes from CIAO's own ``ESO AOS ATM SEEING``, and from the site monitor's seeing for
GPAO and NAOMI. The completions are set on the translated system too, so that writing it
as AOT (with P-REx's estimates, `drivers.files.aot_write.write_aosystem`) gives a file that
reads back alone.
"""

from __future__ import annotations

import copy
import math
import os
import re
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from drivers.files.aot_mapping import SITE_MONITOR_UID, aot_subaperture_mask
from drivers.files.aot_read import record_from_aosystem
from drivers.slope_units import ARCSEC_RAD
from drivers.files.record import TelemetryRecord

__all__ = [
    "CIAO",
    "GPAO_LOOP_DELAY_FRAMES",
    "GPAO_SUBAPERTURES",
    "NAOMI",
    "SITE_MONITOR_UID",
    "EsoInstrument",
    "EsoRecording",
    "detect_eso_recording",
    "read_eso_recording",
    "site_wind_of",
]

#: UID aotpy's ESO translators give the site monitor's AtmosphericParameters.


_GPAO_FOLDER = re.compile(r".*\d{8}T\d{6}-(?P<pipeline>.*)LoopRecorder")


@dataclass(frozen=True)
class EsoInstrument:
    """What an ESO recording does not carry about its instrument.

    Attributes
    ----------
    name : str
        ``"CIAO"``, ``"NAOMI"`` or ``"GPAO"``.
    marker : str
        File whose presence marks a loop-data folder of this instrument ("" for GPAO,
        whose folder is told by its name).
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
        """The valid subapertures: centres 0.5 to N/2 pitches from the middle of the grid
        (CIAO and NAOMI; GPAO's come from its valid map)."""
        half = (self.subapertures - 1) / 2.0
        i, j = np.mgrid[: self.subapertures, : self.subapertures] - half
        r = np.hypot(i, j)
        mask = (r >= 0.5) & (r <= self.subapertures / 2.0)
        if int(mask.sum()) != self.n_valid:  # a wrong profile is a bug, not bad data
            raise AssertionError(f"{self.name}: annulus has {int(mask.sum())} subapertures, "
                                 f"expected {self.n_valid}")
        return mask


#: GRAVITY's CIAO on the UTs (Perera et al. 2021, table 1; docs/conventions.md).
CIAO = EsoInstrument("CIAO", "CIAO_LOOP_0001.fits", 9, 68, 8.2, 1.116, 0.5, 2, 1.95e-6)

#: NAOMI on the ATs (Woillez et al. 2019, A&A 629, A41): 4 x 4 SH, 12 valid; the 1.82 m
#: pupil is aotpy's; obstruction, pixel scale, delay and wavelength are assumed.
NAOMI = EsoInstrument("NAOMI", "NAOMI_LOOP_0001.fits", 4, 12, 1.82, 0.138, 0.5, 2, 0.7e-6)

#: Subapertures across of GPAO's NGS pipelines (aotpy's GPAOTranslator notes).
GPAO_SUBAPERTURES = {"HO": 40, "HOIR": 9, "LOIR": 9, "LO": 4}
#: GPAO's loop delay, frames (not recorded; assumed as for CIAO).
GPAO_LOOP_DELAY_FRAMES = 2

_MARKERS = {"CIAO": CIAO.marker, "NAOMI": NAOMI.marker}
_UT_TELESCOP = r"ESO-VLT-U(\d)"
_AT_TELESCOP = r"ESO-VLTI-A(\d)"
#: Files the translators open (besides the loop file); checked first so that a missing one
#: is named (GPAO's pattern look-ups would fail with an IndexError).
_NAOMI_FILES = ["NAOMI_PIXELS_0001.fits", "Acq.DET1.REFSLP_WITH_OFFSETS_0001.fits",
                "Ctr.MODAL_OFFSETS_ROTATED_0001.fits", "Recn.REC1.CM_0001.fits",
                "ModalRecnCalibrat.REF_IM_0001.fits", "RTC.M2DM_SCALED_0001.fits",
                "RTC.DM2M_SCALED_0001.fits", "Ctr.TERM_A_0001.fits", "Ctr.TERM_B_0001.fits"] + \
    [f"Acq.DET1.{name}_0001.fits" for name in ("WEIGHT", "DARK", "FLAT", "DEAD", "BACKGROUND")]
_GPAO_FILES = ["RTC.ACT_VALID_MAP.fits", "{p}RecnOptimiser.SUBAP_VALID_MAP.fits",
               "{p}Ctr.CFG.DYNAMIC.fits", "{p}Ctr.A_TERMS.fits", "{p}Ctr.B_TERMS.fits",
               "{p}Acq.DET1.REFSLP_WITH_OFFSETS.fits", "RTC.ACT_POS_REF_MAP_WITH_OFFSETS.fits",
               "{p}Recn.REC1.HOCM.fits", "{p}SynthIMComp.IM.fits", "CLMatrixOptimiser.S2M.fits",
               "CLMatrixOptimiser.M2V.fits", "CLMatrixOptimiser.V2M.fits",
               "CLMatrixOptimiser.M2S.fits"]


@dataclass(eq=False)
class EsoRecording:
    """A translated ESO recording.

    Attributes
    ----------
    path : Path
        The folder.
    instrument : str
        ``"CIAO"``, ``"GPAO"`` or ``"NAOMI"``.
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


def _telescope_number(header, path: Path, given: int | None, pattern: str) -> int:
    if given is not None:
        if given not in (1, 2, 3, 4):
            raise ValueError(f"telescope_number: expected 1..4, got {given}")
        return given
    name = str(header.get("TELESCOP", ""))
    match = re.fullmatch(pattern, name.strip())
    if match is None:
        expected = pattern.replace("(\\d)", "<n>")
        raise ValueError(f"{path}: TELESCOP '{name}' names no single telescope (expected "
                         f"'{expected}'): pass telescope_number=")
    return int(match.group(1))


def _primary_header(file: Path):
    from astropy.io import fits

    if not file.is_file():
        raise ValueError(f"{file.parent}: incomplete ESO recording: {file.name} is missing")
    try:
        return fits.getheader(file)
    except Exception as exc:
        raise ValueError(f"{file}: unreadable FITS ({type(exc).__name__}: {exc})") from None


def _require_files(path: Path, names: list[str]) -> None:
    missing = [name for name in names if not (path / name).is_file()]
    if missing:
        raise ValueError(f"{path}: incomplete ESO recording: {', '.join(missing)} "
                         f"{'is' if len(missing) == 1 else 'are'} missing")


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


def _complete_pupil(system, instrument: EsoInstrument, pixel_scale_arcsec: float,
                    aot_mask: np.ndarray | None = None) -> None:
    """Set the pupil, subaperture map, slope unit and WFS optics the recording lacks."""
    import aotpy

    tel = system.main_telescope
    tel.enclosing_diameter = tel.inscribed_diameter = instrument.diameter_m
    tel.obstruction_diameter = instrument.obstruction_m
    wfs = system.wavefront_sensors[0]
    if aot_mask is None:
        aot_mask = aot_subaperture_mask(instrument.subap_mask())
    wfs.subaperture_mask = aotpy.Image("WFS SUBAPERTURE MASK", aot_mask)
    wfs.measurements.unit = "pix"
    wfs.wavelength = instrument.wavelength_m
    if wfs.detector is None:
        wfs.detector = aotpy.Detector("WFS detector")
    wfs.detector.pixel_scale = pixel_scale_arcsec * ARCSEC_RAD


def _complete_ciao(system, path: Path, instrument: EsoInstrument, pixel_scale_arcsec: float,
                   loop_delay_frames: int) -> list[str]:
    """Set what a CIAO recording lacks (module docstring); returns the loops to use."""
    import aotpy
    from astropy.io import fits

    _complete_pupil(system, instrument, pixel_scale_arcsec)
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


def _site_monitor(header) -> Any | None:
    """The site monitor's entry from a primary header, as aotpy's CIAO and NAOMI translators
    build it; None when the header has no ``ESO TEL AMBI WINDSP``/``WINDDIR`` (GPAO's
    translator reads no header)."""
    import aotpy

    if "ESO TEL AMBI WINDSP" not in header or "ESO TEL AMBI WINDDIR" not in header:
        return None

    def optional(key):
        return [float(header[key])] if key in header else []

    return aotpy.AtmosphericParameters(
        SITE_MONITOR_UID, wavelength=500e-9, seeing=optional("ESO TEL AMBI FWHM"),
        tau0=optional("ESO TEL AMBI TAU0"), theta0=optional("ESO TEL AMBI THETA0"),
        layers_wind_direction=aotpy.Image("ESO TEL AMBI WINDDIR",
                                          np.array([[float(header["ESO TEL AMBI WINDDIR"])]])),
        layers_wind_speed=aotpy.Image("ESO TEL AMBI WINDSP",
                                      np.array([[float(header["ESO TEL AMBI WINDSP"])]])))


def _record_of(system, path: Path, loops: list, telescope: str) -> TelemetryRecord:
    """The record of ``loops`` (stand-ins allowed) with r0 from the site monitor's seeing only.

    A view of the system is used: the site monitor's layer wind blows *from* North through
    East, not towards the WFS axes, so it must not become the record's layer wind.
    """
    import aotpy

    view = copy.copy(system)
    view.loops = loops
    view.atmosphere_params = []
    site = next((a for a in system.atmosphere_params if a.uid == SITE_MONITOR_UID), None)
    if site is not None and site.seeing:
        view.atmosphere_params = [aotpy.AtmosphericParameters(
            "site seeing", wavelength=site.wavelength, seeing=list(site.seeing))]
    record = record_from_aosystem(view, source=path, loop_uids=[lp.uid for lp in loops])
    return replace(record, telescope=telescope)


def _read_ciao(path: Path, number: int | None, scale: float | None,
               delay: int | None) -> EsoRecording:
    from aotpy.translators import CIAOTranslator

    header = _primary_header(path / CIAO.marker)
    number = _telescope_number(header, path, number, _UT_TELESCOP)
    system = _translate(CIAOTranslator, path, number)
    wfs = system.wavefront_sensors[0]
    if wfs.measurements.data.shape[1:] != (2, CIAO.n_valid):
        raise ValueError(f"{path}: Gradients: expected 2 x {CIAO.n_valid} values per frame, got "
                         f"{wfs.measurements.data.shape[1:]}")
    scale = CIAO.pixel_scale_arcsec if scale is None else scale
    delay = CIAO.loop_delay_frames if delay is None else delay
    loops = _complete_ciao(system, path, CIAO, scale, delay)
    record = record_from_aosystem(system, source=path, loop_uids=loops,
                                  atmosphere_uid="AO System")
    # The AO system's own seeing gives r0; its entry has no layers, so none are implied.
    record = replace(record, telescope=f"U{number}")
    speed, origin = site_wind_of(system)
    return EsoRecording(path, "CIAO", record, system, speed, origin)


def _read_naomi(path: Path, number: int | None, scale: float | None,
                delay: int | None) -> EsoRecording:
    """NAOMI's modal loop: S_pol = S_res + REF_IM c[n - k], c the modal coefficients."""
    import aotpy
    from aotpy.translators import NAOMITranslator

    _require_files(path, _NAOMI_FILES)
    header = _primary_header(path / NAOMI.marker)
    number = _telescope_number(header, path, number, _AT_TELESCOP)
    system = _translate(NAOMITranslator, path, number)
    wfs, loop = system.wavefront_sensors[0], system.loops[0]
    if wfs.measurements.data.shape[1:] != (2, NAOMI.n_valid):
        raise ValueError(f"{path}: Gradients: expected 2 x {NAOMI.n_valid} values per frame, got "
                         f"{wfs.measurements.data.shape[1:]}")
    m2s = np.asarray(loop.modes_to_measurements.data, dtype=np.float64)  # (V, 2, M)
    coefficients = loop.modal_coefficients.data
    if m2s.shape[:2] != (NAOMI.n_valid, 2) or coefficients.shape[1:] != m2s.shape[2:]:
        raise ValueError(f"{path}: ModalRecnCalibrat.REF_IM {m2s.shape} does not fit "
                         f"{coefficients.shape[1]} ModalCoefficients on {NAOMI.n_valid} "
                         f"subapertures")
    scale = NAOMI.pixel_scale_arcsec if scale is None else scale
    delay = NAOMI.loop_delay_frames if delay is None else delay
    _complete_pupil(system, NAOMI, scale)
    loop.delay = float(delay)
    loop.modes_to_measurements.unit = "pix"
    # The zonal IM the modal calibration implies (DM2M makes positions coefficients), so
    # that the completed system written as AOT reads back alone, from the positions.
    dm2m = np.asarray(loop.commands_to_modes.data, dtype=np.float64)  # (M, 241)
    if dm2m.shape != (m2s.shape[2], loop.commands.data.shape[1]):
        raise ValueError(f"{path}: RTC.DM2M_SCALED: expected shape ({m2s.shape[2]}, "
                         f"{loop.commands.data.shape[1]}), got {dm2m.shape}")
    loop.interaction_matrix = aotpy.Image("REF_IM @ DM2M", m2s @ dm2m, unit="pix")
    # aotpy keeps images read from whole files as references to them, named after their HDU
    # ('PRIMARY'): copy them in under their files' names, so the AOT file is self-contained
    # (AOT also wants unique image names).
    det = wfs.detector
    for owner, attr, name in ((det, "weight_map", "Acq.DET1.WEIGHT"), (det, "dark", "Acq.DET1.DARK"),
                              (det, "flat_field", "Acq.DET1.FLAT"),
                              (det, "bad_pixel_map", "Acq.DET1.DEAD"),
                              (det, "sky_background", "Acq.DET1.BACKGROUND"),
                              (wfs.non_common_path_aberration, "coefficients",
                               "Ctr.MODAL_OFFSETS_ROTATED"),
                              (loop, "modes_to_commands", "RTC.M2DM_SCALED"),
                              (loop, "commands_to_modes", "RTC.DM2M_SCALED")):
        image = getattr(owner, attr, None)
        if image is not None:
            setattr(owner, attr, aotpy.Image(name, np.array(image.data), unit=image.unit,
                                             metadata=list(image.metadata)))
    modal = aotpy.ControlLoop(
        f"{loop.uid} (modal)", input_sensor=wfs, commanded_corrector=loop.commanded_corrector,
        commands=loop.modal_coefficients,
        interaction_matrix=aotpy.Image("ModalRecnCalibrat.REF_IM", m2s, unit="pix"),
        time=loop.time, framerate=loop.framerate, delay=loop.delay, closed=loop.closed)
    record = _record_of(system, path, [modal], f"AT{number}")
    speed, origin = site_wind_of(system)
    return EsoRecording(path, "NAOMI", record, system, speed, origin)


def _gpao_pixel_folder(path: Path, given: str | os.PathLike | None) -> Path:
    if given is not None:
        return Path(given)
    name = re.sub(r"LoopRecorder$", "PixelRecorder", path.name)
    for candidate in (path / name, path.parent / name):
        if candidate.is_dir():
            return candidate
    raise ValueError(f"{path}: GPAO pixel recorder {name} is missing (looked inside the folder "
                     f"and beside it): pass pixel_folder=")


def _read_gpao(path: Path, number: int | None, scale: float | None, delay: int | None,
               pixel_folder: str | os.PathLike | None) -> EsoRecording:
    """GPAO's NGS loop: S_pol = S_res + IM V[n - k] over the valid subapertures and actuators."""
    import aotpy
    from aotpy.translators import GPAOTranslator
    from astropy.io import fits

    pipeline = _GPAO_FOLDER.fullmatch(str(path)).group("pipeline")
    if pipeline not in GPAO_SUBAPERTURES:
        raise ValueError(f"{path}: GPAO pipeline '{pipeline}' is not read (expected one of "
                         f"{sorted(GPAO_SUBAPERTURES)}; LGS is not supported)")
    n = GPAO_SUBAPERTURES[pipeline]
    _require_files(path, [f.format(p=pipeline) for f in _GPAO_FILES])
    pixels = _gpao_pixel_folder(path, pixel_folder)
    _require_files(pixels, [f"{pixels.name}.fits"])
    loop_file = path / f"{path.name}.fits"
    header = _primary_header(loop_file)
    number = _telescope_number(header, path, number, _UT_TELESCOP)
    # Checked before translating: aotpy would fail on them with bare index errors.
    try:
        with fits.open(loop_file) as hdus:  # the vectors span the whole N x N grid
            width = hdus[f"{pipeline}LoopFrame"].columns["Gradients"].format.repeat
    except KeyError as exc:
        raise ValueError(f"{loop_file}: no {exc} (the {pipeline}LoopFrame table and its "
                         f"Gradients column)") from None
    if width != 2 * n * n:
        raise ValueError(f"{loop_file}: Gradients: expected 2 x {n} x {n} values per frame "
                         f"({pipeline} pipeline), got {width}")
    cells = np.asarray(fits.getdata(path / f"{pipeline}RecnOptimiser.SUBAP_VALID_MAP.fits")[0],
                       dtype=np.int64)
    if cells.size == 0 or cells.min() < 0 or cells.max() >= n * n or \
            np.unique(cells).size != cells.size:
        raise ValueError(f"{path}: {pipeline}RecnOptimiser.SUBAP_VALID_MAP: expected distinct "
                         f"indices into the {n} x {n} grid")
    system = _translate(GPAOTranslator, path, str(pixels), number)
    loop = next(lp for lp in system.loops if lp.uid == f"{pipeline} loop")
    mask = np.full(n * n, -1, dtype=np.int32)
    mask[cells] = np.arange(cells.size, dtype=np.int32)  # the valid map's order is the gradients'
    pixscale = GPAOTranslator._get_pixscale_from_pipeline(pipeline)
    profile = EsoInstrument("GPAO", "", n, int(cells.size), 8.2, 1.116,
                            pixscale if scale is None else scale,
                            GPAO_LOOP_DELAY_FRAMES if delay is None else delay,
                            GPAOTranslator._get_wavelength_from_pipeline(pipeline) * 1e-6)
    _complete_pupil(system, profile, profile.pixel_scale_arcsec, mask.reshape(n, n))
    loop.delay = float(profile.loop_delay_frames)
    loop.interaction_matrix.unit = "pix"
    offload = [lp for lp in system.loops if isinstance(lp, aotpy.OffloadLoop)
               and lp.commands is not None and np.any(lp.commands.data != 0)]
    if offload:
        warnings.warn(f"{path}: the M2 tip-tilt offload ({offload[0].uid}) is left out of the "
                      f"POL slopes", stacklevel=3)
    site = _site_monitor(header)
    if site is not None:
        system.atmosphere_params.append(site)
    record = _record_of(system, path, [loop], f"U{number}")
    speed, origin = site_wind_of(system)
    return EsoRecording(path, "GPAO", record, system, speed, origin)


def read_eso_recording(path: str | os.PathLike, *, telescope_number: int | None = None,
                       pixel_scale_arcsec: float | None = None,
                       loop_delay_frames: int | None = None,
                       pixel_folder: str | os.PathLike | None = None) -> EsoRecording:
    """Translate an ESO loop-data folder with aotpy and build its telemetry record.

    Parameters
    ----------
    path : str or path-like
        The folder (see `detect_eso_recording`).
    telescope_number : int, optional
        UT (CIAO, GPAO) or AT (NAOMI) number 1..4; default from the header's ``TELESCOP``
        (``ESO-VLT-U<n>``; ``ESO-VLTI-A<n>`` for NAOMI).
    pixel_scale_arcsec : float, optional
        Overrides the instrument's WFS pixel scale, arcsec per pixel.
    loop_delay_frames : int, optional
        Overrides the instrument's loop delay, frames.
    pixel_folder : str or path-like, optional
        GPAO only: the pixel recorder; default ``...PixelRecorder`` inside the loop folder,
        else beside it.

    Returns
    -------
    EsoRecording

    Raises
    ------
    ValueError
        Naming the folder: not an ESO recording, a missing file or keyword, or data that do
        not fit the instrument.
    """
    path = Path(path)
    instrument = detect_eso_recording(path)
    if instrument is None:
        raise ValueError(f"{path}: not an ESO loop-data folder (no CIAO_LOOP_0001.fits, "
                         f"NAOMI_LOOP_0001.fits or GPAO <folder>.fits)")
    if instrument == "CIAO":
        return _read_ciao(path, telescope_number, pixel_scale_arcsec, loop_delay_frames)
    if instrument == "NAOMI":
        return _read_naomi(path, telescope_number, pixel_scale_arcsec, loop_delay_frames)
    return _read_gpao(path, telescope_number, pixel_scale_arcsec, loop_delay_frames,
                      pixel_folder)
