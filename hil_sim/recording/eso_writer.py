"""A recorded plant run written as a raw ESO loop-data folder: CIAO, GPAO or NAOMI.

ESO's AO systems record folders of FITS files that ``aotpy.translators`` turn into an AOT
system. This module writes a `drivers.files.record.TelemetryRecord` of the plant in
exactly the layouts those translators read, so the translators - and
`drivers.files.eso` after them - run on it as on a recording from Paranal.

CIAO (`write_ciao_recording`; ``aotpy.translators.CIAOTranslator``)
-------------------------------------------------------------------

==================================  ==========================================================
``CIAO_LOOP_0001.fits``             primary header (keywords below); binary table
                                    ``LoopFrame``: ``Seconds``, ``USeconds``, ``FrameCounter``,
                                    ``Gradients`` (2V: x1, y1, x2, y2, ... in pixels),
                                    ``Intensities`` (V), ``HODM_Positions`` (60),
                                    ``ITTM_Positions`` (2)
``CIAO_PIXELS_0001.fits``           table ``FrameCounter``, ``WindowSizeX/Y``, ``Pixels``
``Acq.DET1.REFSLP_0001.fits``       reference slopes (1, 2V), pixels
``Recn.REC1.CM_0001.fits``          control matrix (A, 2V), commands per pixel
``RecnOptimiser.S2M_0001.fits``     slopes to modes (M, 2V); ``CM = M2V @ S2M``
``RecnOptimiser.M2V_0001.fits``     modes to commands (A, M)
``RecnOptimiser.HO_IM_0001.fits``   HODM interaction matrix (2V, 60), pixels per command
``HOCtr.ACT_POS_REF_MAP_0001.fits`` HODM reference positions (1, 60)
``RecnOptimiser.TT2HO.fits``        tip-tilt to HODM commands (60, 2): not read by aotpy;
                                    CIAO keeps it with its configuration (CDMS), and
                                    the CIAO analysis tools rebuild the tip-tilt mirror's
                                    slopes as ``HO_IM @ TT2HO``
==================================  ==========================================================

Header keywords: those the translator reads (``ESO AOS LOOP RATE``, ``ESO AOS HO/TT LOOP
ST``, ``ESO AOS CM MODES CONTROLLED``, ``ESO AOS TTM REFPOS X/Y``, ``ESO AOS ACQ CENTROID
ALGO``, ``ESO AOS ATM SR/TERR/SEEING/TAU0``, ``ESO TEL ALT/AZ/PRLTIC``, ``RA``, ``DEC``,
``ESO TEL AMBI FWHM/TAU0/THETA0``) and the site monitor's wind, ``ESO TEL AMBI WINDSP``
(m/s) and ``ESO TEL AMBI WINDDIR`` (deg, the direction the wind blows from, North
through East), plus ``TELESCOP`` (``ESO-VLT-U<n>``) and ``DATE-OBS``.

GPAO (`write_gpao_recording`; ``aotpy.translators.GPAOTranslator``)
-------------------------------------------------------------------
GRAVITY+'s AO records one folder per pipeline, ``GPAO_UT<n>_<YYYYMMDDTHHMMSS>-<P>LoopRecorder``
(P = ``HO`` for the 40 x 40 NGS sensor, ``HOIR``/``LOIR`` for the 9 x 9 infrared one,
``LO`` for the 4 x 4), and its pixels in a ``...-<P>PixelRecorder`` folder, written here
inside the loop folder (the translator takes the two paths separately). Vectors span the
whole N x N grid of the pipeline's sensor; the valid maps pick the used entries.

==========================================  ==================================================
``<folder>.fits``                           primary header (``TELESCOP``, ``DATE-OBS``, the
                                            site monitor's ``ESO TEL AMBI *``); table
                                            ``<P>LoopFrame``: ``Seconds``, ``USeconds``,
                                            ``FrameCounter``, ``Gradients`` (2 N^2, pixels,
                                            x, y interleaved), ``Intensities`` (N^2),
                                            ``DM_Positions`` (A), ``TTOL_Positions`` (2),
                                            ``TTOL_OUpdated``, ``AVC_Term`` (A)
``<P>RecnOptimiser.SUBAP_VALID_MAP.fits``   (1, V) row-major grid index of each valid
                                            subaperture, in gradient order
``RTC.ACT_VALID_MAP.fits``                  (1, A) indices of the valid actuators
``<P>Ctr.CFG.DYNAMIC.fits``                 header ``LOOP_FREQ`` (Hz)
``<P>Ctr.A_TERMS.fits``, ``B_TERMS``        the integrator ``g / (z - 1)``: (1, A), (2, A)
``<P>Acq.DET1.REFSLP_WITH_OFFSETS.fits``    reference slopes (1, 2 N^2)
``RTC.ACT_POS_REF_MAP_WITH_OFFSETS.fits``   reference positions (A,)
``<P>Recn.REC1.HOCM.fits``                  control matrix (A, 2 N^2), commands per pixel
``<P>SynthIMComp.IM.fits``                  interaction matrix (2 N^2, A), pixels per command
``CLMatrixOptimiser.S2M/M2V/V2M/M2S.fits``  the modal split of both: (M, 2 N^2), (A, M),
                                            (M, A), (2 N^2, M)
==========================================  ==================================================

The plant's DM stands for GPAO's (its tip-tilt included: GPAO's DM corrects tip-tilt and
offloads it to M2, so the plant is run without its separate tip-tilt mirror); every plant
actuator is valid. Modes: the interaction matrix's singular vectors (IM = U S W^T; M2V = W,
V2M = W^T, M2S = U S, S2M = W^T CM).

NAOMI (`write_naomi_recording`; ``aotpy.translators.NAOMITranslator``)
----------------------------------------------------------------------
The ATs' AO: a 4 x 4 Shack-Hartmann (12 valid) and an ALPAO 241-actuator DM driven in a
14-mode space (aotpy's ``zernike_control_modes``, Zernike 2 to 15).

=========================================  ===================================================
``NAOMI_LOOP_0001.fits``                   primary header (``ESO TEL ALT/AZ/PRLTIC``, ``RA``,
                                           ``DEC``, ``ESO AOS CM MODES CONTROLLED`` = 14,
                                           ``ESO AOS LOOP ST/RATE``, ``ESO TEL AMBI
                                           FWHM/TAU0/THETA0/WINDSP/WINDDIR``, ``TELESCOP``
                                           ``ESO-VLTI-A<n>``); table ``LoopFrame``:
                                           ``Seconds``, ``USeconds``, ``FrameCounter``,
                                           ``Gradients`` (24, pixels), ``Intensities`` (12),
                                           ``ModalCoefficients`` (14), ``Positions`` (241)
``NAOMI_PIXELS_0001.fits``                 stand-in pixel table, as for CIAO
``Acq.DET1.REFSLP_WITH_OFFSETS_0001.fits``  reference slopes (1, 24)
``Acq.DET1.WEIGHT/DARK/FLAT/DEAD/``        detector calibration images of the stand-in
``BACKGROUND_0001.fits``                   window (neutral: 1, 0, 1, 0, 0)
``Ctr.MODAL_OFFSETS_ROTATED_0001.fits``    NCPA modal offsets (14,): zero
``Recn.REC1.CM_0001.fits``                 slopes to modes (14, 24), per pixel
``ModalRecnCalibrat.REF_IM_0001.fits``     the modal interaction matrix (24, 14), pixels
``RTC.M2DM_SCALED_0001.fits``, ``DM2M``    modes to the 241 actuators (241, 14) and back
``Ctr.ACT_POS_REF_MAP_0001.fits``          reference positions (1, 241)
``Ctr.TERM_A_0001.fits``, ``TERM_B``       the integrator per mode: (14, 1), (14, 2)
=========================================  ===================================================

The plant's 14 commands are NAOMI's 14 modal coefficients (configure a 14-command
corrector, e.g. 12 DM actuators and the tip-tilt mirror): the modal IM is then the plant's
IM exactly. The plant's modes are its own mirrors' shapes, not aotpy's Zernike images.
The 241 positions are ``M2DM @ c`` with M2DM the least-squares fit of each plant mode by
an ALPAO-241-like DM (17 x 17 actuators within 8.7 pitches of the centre, 15 pitches across
the pupil, Gaussian influence of coupling 0.3: assumed, not ALPAO's data) and DM2M its
pseudo-inverse.

Not modelled (all three): detector pixels (the plant's geometric WFS forms no images: a few
frames of zero pixels stand in, as the translators need the files), the Strehl ratio and
its error (written 0), the telescope's pointing (zenith). The order of the subapertures in
the CIAO and NAOMI gradient vectors is row-major over the valid subapertures; ESO's own
order is not in the recording, so readers assume the same (GPAO's is, in its valid map).
"""

from __future__ import annotations

import datetime
import math
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from astropy.io import fits

from drivers.files.eso import GPAO_SUBAPERTURES
from drivers.files.record import TelemetryRecord, valid_vector
from hil_sim.ao.ao_loop import Reconstructor
from hil_sim.ao.deformable_mirror import Corrector

__all__ = ["CIAO_N_HODM", "DEFAULT_START_UNIX_S", "NAOMI_MODES", "NAOMI_N_DM",
           "alpao241_positions", "gpao_folder_name", "naomi_modes_to_actuators",
           "site_seeing_keywords", "write_ciao_recording", "write_gpao_recording",
           "write_naomi_recording"]

#: Actuators of CIAO's high-order bimorph DM; the tip-tilt mirror adds two.
CIAO_N_HODM = 60
#: NAOMI's controlled modes (Zernike 2 to 15) and its DM's actuators (ALPAO DM241).
NAOMI_MODES = 14
NAOMI_N_DM = 241
#: Default start of a written recording: 2018-06-27 03:00 UTC (a night of the paper's data).
DEFAULT_START_UNIX_S = 1530068400.0

_ARCSEC_RAD = math.pi / 648000.0
_PIXEL_FRAMES = 4  # rows of the stand-in pixel table
_PIXEL_WINDOW = 8  # pixels per side of the stand-in window


def _interleave(vector: np.ndarray) -> np.ndarray:
    """(..., 2V) x-then-y -> ESO's (..., 2V) x1, y1, x2, y2, ..."""
    n_valid = vector.shape[-1] // 2
    out = np.empty_like(vector)
    out[..., 0::2] = vector[..., :n_valid]
    out[..., 1::2] = vector[..., n_valid:]
    return out


def _interleave_rows(matrix: np.ndarray) -> np.ndarray:
    """(2V, A) x rows then y rows -> ESO's interleaved rows."""
    return _interleave(matrix.T).T


def site_seeing_keywords(record: TelemetryRecord) -> dict[str, tuple[float, str]]:
    """The site monitor's seeing, coherence time and isoplanatic angle of the record's atmosphere.

    FWHM = 0.98 lambda / r0 at 500 nm; tau0 = 0.314 r0 / v_bar and theta0 = 0.314 r0 / h_bar,
    with v_bar = (sum w v^(5/3))^(3/5) and h_bar = (sum w h^(5/3))^(3/5) (Roddier 1981,
    Prog. Opt. 19, 281; Fried 1982, JOSA 72, 52).

    Returns
    -------
    dict
        ``{keyword: (value, comment)}`` for ``ESO TEL AMBI FWHM`` (arcsec), ``TAU0`` (s),
        ``THETA0`` (arcsec; 0 when every layer is at the ground: not measured).
    """
    if record.r0_m is None:
        raise ValueError("record: r0_m is needed for the site monitor's seeing keywords")
    r0 = record.r0_m
    fwhm = 0.98 * 500e-9 / r0 / _ARCSEC_RAD
    weights = record.layer_weights if record.layer_weights is not None else np.ones(1)
    weights = weights / weights.sum()
    tau0 = theta0 = 0.0
    if record.layer_wind_speeds_m_s is not None:
        v_bar = float(np.sum(weights * record.layer_wind_speeds_m_s ** (5 / 3)) ** 0.6)
        tau0 = 0.314 * r0 / v_bar if v_bar > 0 else 0.0
    if record.layer_altitudes_m is not None:
        h_bar = float(np.sum(weights * record.layer_altitudes_m ** (5 / 3)) ** 0.6)
        theta0 = 0.314 * r0 / h_bar / _ARCSEC_RAD if h_bar > 0 else 0.0
    return {
        "ESO TEL AMBI FWHM": (fwhm, "[arcsec] at 500 nm"),
        "ESO TEL AMBI TAU0": (tau0, "[s] coherence time"),
        "ESO TEL AMBI THETA0": (theta0, "[arcsec] 0: not measured"),
    }


def _ground_wind(record: TelemetryRecord) -> tuple[float, float]:
    """(speed m/s, towards deg CCW from WFS +x) of the lowest layer."""
    if record.layer_wind_speeds_m_s is None or record.layer_wind_directions_deg is None:
        raise ValueError("record: no layer winds; pass site_wind_speed_m_s and "
                         "site_wind_direction_deg")
    lowest = 0 if record.layer_altitudes_m is None else int(np.argmin(record.layer_altitudes_m))
    return (float(record.layer_wind_speeds_m_s[lowest]),
            float(record.layer_wind_directions_deg[lowest]))


def _telescope_number(record: TelemetryRecord, number: int | None) -> int:
    if number is None:
        digits = "".join(ch for ch in record.telescope if ch.isdigit())
        number = int(digits) if digits else 1
    if number not in (1, 2, 3, 4):
        raise ValueError(f"telescope_number: expected 1..4 (UT1..UT4), got {number}")
    return number


def _image(path: Path, data: np.ndarray, overwrite: bool, header: fits.Header | None = None) -> None:
    fits.PrimaryHDU(np.ascontiguousarray(data), header=header).writeto(path, overwrite=overwrite)


def _check_loop_record(record: TelemetryRecord, instrument: str) -> None:
    """What every ESO loop recording needs from the record."""
    if not record.has_loop_data:
        raise ValueError(f"record: a {instrument} recording needs residual slopes, DM commands "
                         f"and the interaction matrix (closed loop)")
    if record.pixel_scale_arcsec is None:
        raise ValueError("record: pixel_scale_arcsec is needed to write gradients in pixels")
    if record.timestamp_s is None or record.frame_counter is None:
        raise ValueError("record: frame_counter and timestamp_s are needed for the LoopFrame")


def _site_wind(record: TelemetryRecord, speed_m_s: float | None, from_deg: float | None,
               sky_rotation_deg: float) -> tuple[float, float]:
    """The site monitor's (speed m/s, direction from deg N through E); default the ground layer."""
    if speed_m_s is None or from_deg is None:
        speed, towards = _ground_wind(record)
        speed_m_s = speed if speed_m_s is None else speed_m_s
        from_deg = (towards + sky_rotation_deg + 180.0) % 360.0 if from_deg is None else from_deg
    if not (math.isfinite(speed_m_s) and speed_m_s >= 0):
        raise ValueError(f"site_wind_speed_m_s: expected a non-negative number, got {speed_m_s!r}")
    if not math.isfinite(from_deg):
        raise ValueError(f"site_wind_direction_deg: expected a finite angle, got {from_deg!r}")
    return float(speed_m_s), float(from_deg) % 360.0


def _site_header(record: TelemetryRecord, telescop: str, instrument: str, start_unix_s: float,
                 wind: tuple[float, float]) -> fits.Header:
    """Primary-header keywords shared by the ESO recordings: telescope, pointing, site monitor."""
    start = datetime.datetime.fromtimestamp(start_unix_s, datetime.UTC)
    header = fits.Header()
    header["TELESCOP"] = (telescop, "ESO telescope designation")
    header["INSTRUME"] = (instrument, "instrument the AO feeds")
    header["DATE-OBS"] = (start.replace(tzinfo=None).isoformat(timespec="milliseconds"),
                          "first frame, UTC")
    header["RA"] = (0.0, "[deg] (simulated: zenith)")
    header["DEC"] = (-24.6272, "[deg] Paranal's latitude (zenith)")
    header["HIERARCH ESO TEL ALT"] = (90.0, "[deg] altitude")
    header["HIERARCH ESO TEL AZ"] = (0.0, "[deg] azimuth, ESO convention")
    header["HIERARCH ESO TEL PRLTIC"] = (0.0, "[deg] parallactic angle")
    for key, value in site_seeing_keywords(record).items():
        header[f"HIERARCH {key}"] = value
    header["HIERARCH ESO TEL AMBI WINDSP"] = (wind[0], "[m/s] site wind speed")
    header["HIERARCH ESO TEL AMBI WINDDIR"] = (wind[1], "[deg] wind from, N=0 E=90")
    return header


def _time_columns(record: TelemetryRecord, start_unix_s: float) -> list[fits.Column]:
    """``Seconds``, ``USeconds`` (UTC, microsecond clock) and ``FrameCounter``."""
    stamps = start_unix_s + (record.timestamp_s - record.timestamp_s[0])
    seconds = np.floor(stamps)
    return [fits.Column("Seconds", "J", array=seconds.astype(np.int32)),
            fits.Column("USeconds", "J", array=np.round((stamps - seconds) * 1e6).astype(np.int32)),
            fits.Column("FrameCounter", "K", array=record.frame_counter)]


def _pixel_table(record: TelemetryRecord, name: str) -> fits.BinTableHDU:
    """A few frames of a zero stand-in pixel window (the plant forms no images)."""
    n_pix = _PIXEL_WINDOW * _PIXEL_WINDOW
    return fits.BinTableHDU.from_columns(fits.ColDefs([
        fits.Column("FrameCounter", "K", array=record.frame_counter[:_PIXEL_FRAMES]),
        fits.Column("WindowSizeX", "J", array=np.full(_PIXEL_FRAMES, _PIXEL_WINDOW, np.int32)),
        fits.Column("WindowSizeY", "J", array=np.full(_PIXEL_FRAMES, _PIXEL_WINDOW, np.int32)),
        fits.Column("Pixels", f"{n_pix}I", array=np.zeros((_PIXEL_FRAMES, n_pix), np.int16)),
    ]), name=name)


def _tikhonov_cm(im: np.ndarray, regularisation: float) -> np.ndarray:
    """The plant's reconstructor for ``regularisation`` as a dense matrix (A, 2V)."""
    return Reconstructor(sp.csc_matrix(im), regularisation)(np.eye(im.shape[0]))


def write_ciao_recording(
    record: TelemetryRecord,
    directory: str | Path,
    *,
    control_matrix: np.ndarray | None = None,
    regularisation: float = 1e-3,
    telescope_number: int | None = None,
    site_wind_speed_m_s: float | None = None,
    site_wind_direction_deg: float | None = None,
    sky_rotation_deg: float = 0.0,
    start_unix_s: float = DEFAULT_START_UNIX_S,
    overwrite: bool = False,
) -> Path:
    """Write a plant recording as an ESO CIAO loop-data folder (module docstring).

    Parameters
    ----------
    record : TelemetryRecord
        A closed-loop CIAO-like recording: 68 valid subapertures on 9 x 9, 62 commands
        (60 HODM actuators, then the tip-tilt mirror's two), ``pixel_scale_arcsec`` set.
    directory : str or Path
        The folder to create (its parents too).
    control_matrix : ndarray, shape (62, 2V), optional
        The loop's reconstructor, commands per unit slope (m/m), columns in the record's
        x-then-y order; default the plant's Tikhonov reconstructor for ``regularisation``
        (`hil_sim.ao.ao_loop.Reconstructor`).
    regularisation : float
        Used only when ``control_matrix`` is not given.
    telescope_number : int, optional
        UT number 1..4; default from the digits of ``record.telescope``, else 1.
    site_wind_speed_m_s, site_wind_direction_deg : float, optional
        The site monitor's wind: speed, m/s, and the direction it blows *from*, deg North
        through East. Default: the lowest layer's wind, its direction turned by 180 deg
        and by ``sky_rotation_deg``.
    sky_rotation_deg : float
        WFS +x axis to North-through-East, deg (as in `drivers.files.aot_mapping`).
    start_unix_s : float
        UTC time of the first frame, s since 1970.
    overwrite : bool
        Replace existing files.

    Returns
    -------
    Path
        The folder.

    Raises
    ------
    ValueError
        When the record is not CIAO-like, naming what differs.
    """
    _check_loop_record(record, "CIAO")
    if record.subap_mask.shape != (9, 9) or record.n_valid != 68:
        raise ValueError(f"record: CIAO has 68 valid subapertures on 9 x 9, got "
                         f"{record.n_valid} on {record.subap_mask.shape}")
    n_act = CIAO_N_HODM + 2
    if record.n_actuators != n_act:
        raise ValueError(f"record: CIAO has {n_act} commands (60 HODM + 2 tip-tilt), got "
                         f"{record.n_actuators}")
    scale = record.pixel_scale_arcsec * _ARCSEC_RAD  # rad (= m/m) per pixel
    n_valid = record.n_valid

    im = record.interaction_matrix
    if control_matrix is None:
        control_matrix = _tikhonov_cm(im, regularisation)
    control_matrix = np.asarray(control_matrix, dtype=np.float64)
    if control_matrix.shape != (n_act, 2 * n_valid):
        raise ValueError(f"control_matrix: expected shape ({n_act}, {2 * n_valid}), got "
                         f"{control_matrix.shape}")
    cm_pix = _interleave(control_matrix) * scale  # commands per pixel
    # Modal split CM = M2V S2M from the SVD: the modes are the CM's singular vectors.
    u, s, vt = np.linalg.svd(cm_pix, full_matrices=False)
    kept = s > s[0] * 1e-12
    m2v, s2m = u[:, kept], s[kept, None] * vt[kept]
    ho_im, tt_im = im[:, :CIAO_N_HODM], im[:, CIAO_N_HODM:]
    tt2ho = np.linalg.lstsq(ho_im, tt_im, rcond=None)[0]  # (60, 2), unit-free

    wind = _site_wind(record, site_wind_speed_m_s, site_wind_direction_deg, sky_rotation_deg)
    number = _telescope_number(record, telescope_number)

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    gradients = _interleave(valid_vector(record.residual_slopes, record.subap_mask)) / scale

    header = _site_header(record, f"ESO-VLT-U{number}", "GRAVITY", start_unix_s, wind)
    header["HIERARCH ESO AOS LOOP RATE"] = (record.frame_rate_hz, "[Hz] loop frame rate")
    header["HIERARCH ESO AOS HO LOOP ST"] = (True, "HO loop closed")
    header["HIERARCH ESO AOS TT LOOP ST"] = (True, "TT loop closed")
    header["HIERARCH ESO AOS CM MODES CONTROLLED"] = (int(kept.sum()), "modes in S2M")
    header["HIERARCH ESO AOS TTM REFPOS X"] = (0.0, "tip-tilt mirror reference")
    header["HIERARCH ESO AOS TTM REFPOS Y"] = (0.0, "tip-tilt mirror reference")
    header["HIERARCH ESO AOS ACQ CENTROID ALGO"] = ("COG", "centroiding algorithm")
    header["HIERARCH ESO AOS ATM SR"] = (0.0, "not estimated")
    header["HIERARCH ESO AOS ATM TERR"] = (0.0, "not estimated")
    header["HIERARCH ESO AOS ATM SEEING"] = (header["ESO TEL AMBI FWHM"], "[arcsec]")
    header["HIERARCH ESO AOS ATM TAU0"] = (header["ESO TEL AMBI TAU0"], "[s]")

    columns = fits.ColDefs(_time_columns(record, start_unix_s) + [
        fits.Column("Gradients", f"{2 * n_valid}E", array=gradients.astype(np.float32)),
        fits.Column("Intensities", f"{n_valid}E",
                    array=np.ones((record.n_frames, n_valid), dtype=np.float32)),
        fits.Column("HODM_Positions", f"{CIAO_N_HODM}E",
                    array=record.dm_commands[:, :CIAO_N_HODM].astype(np.float32)),
        fits.Column("ITTM_Positions", "2E",
                    array=record.dm_commands[:, CIAO_N_HODM:].astype(np.float32)),
    ])
    loop = fits.BinTableHDU.from_columns(columns, name="LoopFrame")
    fits.HDUList([fits.PrimaryHDU(header=header), loop]).writeto(
        directory / "CIAO_LOOP_0001.fits", overwrite=overwrite)
    fits.HDUList([fits.PrimaryHDU(), _pixel_table(record, "PixelFrame")]).writeto(
        directory / "CIAO_PIXELS_0001.fits", overwrite=overwrite)

    _image(directory / "Acq.DET1.REFSLP_0001.fits", np.zeros((1, 2 * n_valid), np.float32),
           overwrite)
    _image(directory / "Recn.REC1.CM_0001.fits", cm_pix.astype(np.float32), overwrite)
    _image(directory / "RecnOptimiser.S2M_0001.fits", s2m.astype(np.float32), overwrite)
    _image(directory / "RecnOptimiser.M2V_0001.fits", m2v.astype(np.float32), overwrite)
    _image(directory / "RecnOptimiser.HO_IM_0001.fits",
           (_interleave_rows(ho_im) / scale).astype(np.float32), overwrite)
    _image(directory / "HOCtr.ACT_POS_REF_MAP_0001.fits",
           np.zeros((1, CIAO_N_HODM), np.float32), overwrite)
    _image(directory / "RecnOptimiser.TT2HO.fits", tt2ho.astype(np.float32), overwrite)
    return directory


# -- GPAO -------------------------------------------------------------------------------


def gpao_folder_name(telescope_number: int, start_unix_s: float, pipeline: str,
                     kind: str = "Loop") -> str:
    """GPAO's recorder folder name, ``GPAO_UT<n>_<YYYYMMDDTHHMMSS>-<pipeline><kind>Recorder``.

    Parameters
    ----------
    telescope_number : int
        UT number 1..4.
    start_unix_s : float
        UTC time of the first frame, s since 1970.
    pipeline : str
        ``"HO"``, ``"HOIR"``, ``"LOIR"`` or ``"LO"``.
    kind : {"Loop", "Pixel"}
        The recorder.
    """
    stamp = datetime.datetime.fromtimestamp(start_unix_s, datetime.UTC).strftime("%Y%m%dT%H%M%S")
    return f"GPAO_UT{telescope_number}_{stamp}-{pipeline}{kind}Recorder"


def _full_grid(vectors: np.ndarray, mask: np.ndarray, axis: int) -> np.ndarray:
    """(..., 2V) x-then-y along ``axis`` -> ESO's interleaved (..., 2 N^2) over the whole grid.

    Invalid subapertures hold 0 (the RTC computes no gradient there).
    """
    moved = np.moveaxis(vectors, axis, -1)
    n_valid = int(mask.sum())
    cells = np.flatnonzero(mask.ravel())  # row-major grid index of each valid subaperture
    out = np.zeros((*moved.shape[:-1], 2 * mask.size), dtype=moved.dtype)
    out[..., 2 * cells] = moved[..., :n_valid]
    out[..., 2 * cells + 1] = moved[..., n_valid:]
    return np.moveaxis(out, -1, axis)


def write_gpao_recording(
    record: TelemetryRecord,
    directory: str | Path,
    *,
    pipeline: str = "HO",
    control_matrix: np.ndarray | None = None,
    regularisation: float = 1e-3,
    loop_gain: float = 0.4,
    telescope_number: int | None = None,
    site_wind_speed_m_s: float | None = None,
    site_wind_direction_deg: float | None = None,
    sky_rotation_deg: float = 0.0,
    start_unix_s: float = DEFAULT_START_UNIX_S,
    overwrite: bool = False,
) -> Path:
    """Write a plant recording as a GPAO (GRAVITY+) loop-recorder folder (module docstring).

    Parameters
    ----------
    record : TelemetryRecord
        A closed-loop recording on the pipeline's N x N grid (``HO``: 40, ``HOIR``/``LOIR``:
        9, ``LO``: 4), all its commands the DM's, ``pixel_scale_arcsec`` equal to the
        pipeline's (aotpy's ``GPAOTranslator``: ``HO`` 0.42, ``LO`` 0.21, ``HOIR``/``LOIR``
        0.51 arcsec/pix), which readers assume since the recording does not hold it.
    directory : str or Path
        Where the folder is created (with its parents).
    pipeline : str
        The NGS pipeline recorded.
    control_matrix : ndarray, shape (A, 2V), optional
        The loop's reconstructor, commands per unit slope (m/m), x-then-y columns; default
        the plant's Tikhonov reconstructor for ``regularisation``.
    regularisation : float
        Used only when ``control_matrix`` is not given.
    loop_gain : float
        The integrator's gain, written as the time filter.
    telescope_number : int, optional
        UT number 1..4; default from the digits of ``record.telescope``, else 1.
    site_wind_speed_m_s, site_wind_direction_deg, sky_rotation_deg, start_unix_s, overwrite
        As in `write_ciao_recording`.

    Returns
    -------
    Path
        The loop-recorder folder (`gpao_folder_name`); the pixel recorder is inside it.

    Raises
    ------
    ValueError
        When the record does not fit the pipeline, naming what differs.
    """
    from aotpy.translators import GPAOTranslator

    if pipeline not in GPAO_SUBAPERTURES:
        raise ValueError(f"pipeline: expected one of {sorted(GPAO_SUBAPERTURES)}, got {pipeline!r}")
    _check_loop_record(record, "GPAO")
    n = GPAO_SUBAPERTURES[pipeline]
    if record.subap_mask.shape != (n, n):
        raise ValueError(f"record: GPAO's {pipeline} pipeline has a {n} x {n} Shack-Hartmann, got "
                         f"{record.subap_mask.shape}")
    pixscale = GPAOTranslator._get_pixscale_from_pipeline(pipeline)
    if not math.isclose(record.pixel_scale_arcsec, pixscale, rel_tol=1e-9):
        raise ValueError(f"record: pixel_scale_arcsec {record.pixel_scale_arcsec} differs from "
                         f"GPAO {pipeline}'s {pixscale} arcsec/pix, which readers assume "
                         f"(set wfs.pixel_scale_arcsec)")
    scale = pixscale * _ARCSEC_RAD
    n_valid, n_act = record.n_valid, record.n_actuators
    im = np.asarray(record.interaction_matrix, dtype=np.float64)
    # IM = U S W^T: the modes are the DM's singular modes as the WFS sees them.
    u, s, wt = np.linalg.svd(im, full_matrices=False)
    if control_matrix is None:
        lam = regularisation * s[0] ** 2  # Tikhonov as hil_sim.ao.ao_loop.Reconstructor
        control_matrix = (wt.T * (s / (s**2 + lam))) @ u.T
    control_matrix = np.asarray(control_matrix, dtype=np.float64)
    if control_matrix.shape != (n_act, 2 * n_valid):
        raise ValueError(f"control_matrix: expected shape ({n_act}, {2 * n_valid}), got "
                         f"{control_matrix.shape}")
    m2v, v2m = wt.T, wt
    s2m = wt @ control_matrix  # CM = M2V S2M when CM lies in the modes' span
    m2s = u * s

    wind = _site_wind(record, site_wind_speed_m_s, site_wind_direction_deg, sky_rotation_deg)
    number = _telescope_number(record, telescope_number)
    folder = Path(directory) / gpao_folder_name(number, start_unix_s, pipeline)
    pixel_folder = folder / gpao_folder_name(number, start_unix_s, pipeline, "Pixel")
    pixel_folder.mkdir(parents=True, exist_ok=True)
    mask = record.subap_mask
    p = pipeline

    def f32(a):
        return np.ascontiguousarray(a, dtype=np.float32)

    gradients = _full_grid(valid_vector(record.residual_slopes, mask), mask, -1) / scale
    intensities = np.zeros((record.n_frames, mask.size), np.float32)
    intensities[:, mask.ravel()] = 1.0
    header = _site_header(record, f"ESO-VLT-U{number}", "GRAVITY", start_unix_s, wind)
    columns = fits.ColDefs(_time_columns(record, start_unix_s) + [
        fits.Column("Gradients", f"{2 * mask.size}E", array=f32(gradients)),
        fits.Column("Intensities", f"{mask.size}E", array=intensities),
        fits.Column("DM_Positions", f"{n_act}E", array=f32(record.dm_commands)),
        # No M2 offload in the plant: the DM holds all of the tip-tilt.
        fits.Column("TTOL_Positions", "2E", array=np.zeros((record.n_frames, 2), np.float32)),
        fits.Column("TTOL_OUpdated", "J", array=np.zeros(record.n_frames, np.int32)),
        fits.Column("AVC_Term", f"{n_act}E", array=np.zeros((record.n_frames, n_act), np.float32)),
    ])
    fits.HDUList([fits.PrimaryHDU(header=header),
                  fits.BinTableHDU.from_columns(columns, name=f"{p}LoopFrame")]).writeto(
        folder / f"{folder.name}.fits", overwrite=overwrite)
    fits.HDUList([fits.PrimaryHDU(), _pixel_table(record, f"{p}PixelFrame")]).writeto(
        pixel_folder / f"{pixel_folder.name}.fits", overwrite=overwrite)

    _image(folder / f"{p}RecnOptimiser.SUBAP_VALID_MAP.fits",
           np.flatnonzero(mask.ravel()).astype(np.int32)[None], overwrite)
    _image(folder / "RTC.ACT_VALID_MAP.fits", np.arange(n_act, dtype=np.int32)[None], overwrite)
    dynamic = fits.Header()
    dynamic["HIERARCH LOOP_FREQ"] = (record.frame_rate_hz, "[Hz] loop frame rate")
    _image(folder / f"{p}Ctr.CFG.DYNAMIC.fits", np.zeros(0, np.float32), overwrite, dynamic)
    # Integrator g / (z - 1) per actuator; the translator transposes these to (A, terms).
    _image(folder / f"{p}Ctr.A_TERMS.fits", np.full((1, n_act), loop_gain, np.float32), overwrite)
    _image(folder / f"{p}Ctr.B_TERMS.fits",
           np.array([[-1.0], [1.0]], np.float32) * np.ones((1, n_act), np.float32), overwrite)
    _image(folder / f"{p}Acq.DET1.REFSLP_WITH_OFFSETS.fits",
           np.zeros((1, 2 * mask.size), np.float32), overwrite)
    _image(folder / "RTC.ACT_POS_REF_MAP_WITH_OFFSETS.fits", np.zeros(n_act, np.float32),
           overwrite)
    _image(folder / f"{p}Recn.REC1.HOCM.fits", f32(_full_grid(control_matrix * scale, mask, -1)),
           overwrite)
    _image(folder / f"{p}SynthIMComp.IM.fits", f32(_full_grid(im / scale, mask, 0)), overwrite)
    _image(folder / "CLMatrixOptimiser.S2M.fits", f32(_full_grid(s2m * scale, mask, -1)), overwrite)
    _image(folder / "CLMatrixOptimiser.M2V.fits", f32(m2v), overwrite)
    _image(folder / "CLMatrixOptimiser.V2M.fits", f32(v2m), overwrite)
    _image(folder / "CLMatrixOptimiser.M2S.fits", f32(_full_grid(m2s / scale, mask, 0)), overwrite)
    return folder


# -- NAOMI ------------------------------------------------------------------------------


def alpao241_positions(diameter_m: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Actuators of an ALPAO-241-like DM across a pupil: (x m, y m, pitch m), centred.

    17 x 17 actuators within 8.7 pitches of the centre (241 of them), 15 pitches across
    the pupil (assumed geometry, module docstring).
    """
    pitch = diameter_m / 15.0
    i, j = np.mgrid[:17, :17] - 8
    inside = np.hypot(i, j) <= 8.7
    return j[inside] * pitch, i[inside] * pitch, pitch


def naomi_modes_to_actuators(corrector: Corrector, coupling: float = 0.3) -> np.ndarray:
    """M2DM: each plant command's mirror shape fitted by the ALPAO-241-like DM, (241, A).

    Least squares over the lit pupil, sum (F_alpao x - F_plant)^2 with a 1e-6 relative
    Tikhonov term (the outer actuators are barely seen).
    """
    x, y = (c.ravel() for c in corrector.pupil.corner_coordinates())
    lit = corrector.pupil.corner_area_weights() > 0
    ax, ay, pitch = alpao241_positions(corrector.pupil.diameter_m)
    alpha = -math.log(coupling) / pitch**2
    influence = np.exp(-alpha * ((x[lit, None] - ax) ** 2 + (y[lit, None] - ay) ** 2))
    shapes = corrector.influence[lit].toarray()
    normal = influence.T @ influence
    normal += 1e-6 * np.trace(normal) / normal.shape[0] * np.eye(normal.shape[0])
    return np.linalg.solve(normal, influence.T @ shapes)


def write_naomi_recording(
    record: TelemetryRecord,
    directory: str | Path,
    *,
    corrector: Corrector,
    control_matrix: np.ndarray | None = None,
    regularisation: float = 1e-3,
    loop_gain: float = 0.4,
    telescope_number: int | None = None,
    site_wind_speed_m_s: float | None = None,
    site_wind_direction_deg: float | None = None,
    sky_rotation_deg: float = 0.0,
    start_unix_s: float = DEFAULT_START_UNIX_S,
    overwrite: bool = False,
) -> Path:
    """Write a plant recording as an ESO NAOMI loop-data folder (module docstring).

    Parameters
    ----------
    record : TelemetryRecord
        A closed-loop NAOMI-like recording: 12 valid subapertures on 4 x 4, 14 commands
        (NAOMI's modal coefficients), ``pixel_scale_arcsec`` set.
    directory : str or Path
        The folder to create (its parents too).
    corrector : hil_sim.ao.deformable_mirror.Corrector
        The plant's mirrors that made the record: their shapes give the 241 DM positions.
    control_matrix : ndarray, shape (14, 2V), optional
        The loop's reconstructor (modes per unit slope, x-then-y columns); default the
        plant's Tikhonov reconstructor for ``regularisation``.
    regularisation : float
        Used only when ``control_matrix`` is not given.
    loop_gain : float
        The integrator's gain, written as the time filter.
    telescope_number : int, optional
        AT number 1..4; default from the digits of ``record.telescope``, else 1.
    site_wind_speed_m_s, site_wind_direction_deg, sky_rotation_deg, start_unix_s, overwrite
        As in `write_ciao_recording`.

    Returns
    -------
    Path
        The folder.

    Raises
    ------
    ValueError
        When the record is not NAOMI-like, naming what differs.
    """
    _check_loop_record(record, "NAOMI")
    if record.subap_mask.shape != (4, 4) or record.n_valid != 12:
        raise ValueError(f"record: NAOMI has 12 valid subapertures on 4 x 4, got "
                         f"{record.n_valid} on {record.subap_mask.shape}")
    if record.n_actuators != NAOMI_MODES:
        raise ValueError(f"record: NAOMI controls {NAOMI_MODES} modes, got "
                         f"{record.n_actuators} commands")
    if corrector.n_commands != NAOMI_MODES:
        raise ValueError(f"corrector: {corrector.n_commands} commands, the record has "
                         f"{NAOMI_MODES}")
    scale = record.pixel_scale_arcsec * _ARCSEC_RAD
    n_valid = record.n_valid
    im = np.asarray(record.interaction_matrix, dtype=np.float64)
    if control_matrix is None:
        control_matrix = _tikhonov_cm(im, regularisation)
    control_matrix = np.asarray(control_matrix, dtype=np.float64)
    if control_matrix.shape != (NAOMI_MODES, 2 * n_valid):
        raise ValueError(f"control_matrix: expected shape ({NAOMI_MODES}, {2 * n_valid}), got "
                         f"{control_matrix.shape}")
    m2dm = naomi_modes_to_actuators(corrector)
    dm2m = np.linalg.pinv(m2dm)

    wind = _site_wind(record, site_wind_speed_m_s, site_wind_direction_deg, sky_rotation_deg)
    number = _telescope_number(record, telescope_number)
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)

    header = _site_header(record, f"ESO-VLTI-A{number}", "NAOMI", start_unix_s, wind)
    header["HIERARCH ESO AOS LOOP RATE"] = (record.frame_rate_hz, "[Hz] loop frame rate")
    header["HIERARCH ESO AOS LOOP ST"] = (True, "loop closed")
    header["HIERARCH ESO AOS CM MODES CONTROLLED"] = (NAOMI_MODES, "modes controlled")
    gradients = _interleave(valid_vector(record.residual_slopes, record.subap_mask)) / scale
    coefficients = np.asarray(record.dm_commands, dtype=np.float64)
    columns = fits.ColDefs(_time_columns(record, start_unix_s) + [
        fits.Column("Gradients", f"{2 * n_valid}E", array=gradients.astype(np.float32)),
        fits.Column("Intensities", f"{n_valid}E",
                    array=np.ones((record.n_frames, n_valid), dtype=np.float32)),
        fits.Column("ModalCoefficients", f"{NAOMI_MODES}E", array=coefficients.astype(np.float32)),
        fits.Column("Positions", f"{NAOMI_N_DM}E",
                    array=(coefficients @ m2dm.T).astype(np.float32)),
    ])
    fits.HDUList([fits.PrimaryHDU(header=header),
                  fits.BinTableHDU.from_columns(columns, name="LoopFrame")]).writeto(
        directory / "NAOMI_LOOP_0001.fits", overwrite=overwrite)
    fits.HDUList([fits.PrimaryHDU(), _pixel_table(record, "PixelFrame")]).writeto(
        directory / "NAOMI_PIXELS_0001.fits", overwrite=overwrite)

    window = (_PIXEL_WINDOW, _PIXEL_WINDOW)
    for name, value in (("WEIGHT", 1.0), ("DARK", 0.0), ("FLAT", 1.0), ("DEAD", 0.0),
                        ("BACKGROUND", 0.0)):
        _image(directory / f"Acq.DET1.{name}_0001.fits", np.full(window, value, np.float32),
               overwrite)
    _image(directory / "Acq.DET1.REFSLP_WITH_OFFSETS_0001.fits",
           np.zeros((1, 2 * n_valid), np.float32), overwrite)
    _image(directory / "Ctr.MODAL_OFFSETS_ROTATED_0001.fits", np.zeros(NAOMI_MODES, np.float32),
           overwrite)
    _image(directory / "Recn.REC1.CM_0001.fits",
           (_interleave(control_matrix) * scale).astype(np.float32), overwrite)
    _image(directory / "ModalRecnCalibrat.REF_IM_0001.fits",
           (_interleave_rows(im) / scale).astype(np.float32), overwrite)
    _image(directory / "RTC.M2DM_SCALED_0001.fits", m2dm.astype(np.float32), overwrite)
    _image(directory / "RTC.DM2M_SCALED_0001.fits", dm2m.astype(np.float32), overwrite)
    _image(directory / "Ctr.ACT_POS_REF_MAP_0001.fits", np.zeros((1, NAOMI_N_DM), np.float32),
           overwrite)
    _image(directory / "Ctr.TERM_A_0001.fits", np.full((NAOMI_MODES, 1), loop_gain, np.float32),
           overwrite)
    _image(directory / "Ctr.TERM_B_0001.fits",
           np.tile(np.array([[-1.0, 1.0]], np.float32), (NAOMI_MODES, 1)), overwrite)
    return directory
