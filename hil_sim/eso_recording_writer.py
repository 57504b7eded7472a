"""A recorded plant run written as a raw ESO CIAO loop-data folder.

ESO's CIAO (GRAVITY's Coude infrared AO on the UTs) records a loop-data folder of
FITS files that ``aotpy.translators.CIAOTranslator`` turns into an AOT system. This
module writes a `drivers.telemetry_record.TelemetryRecord` of the plant in exactly that
layout, so the translator - and `drivers.eso_recording` after it - run on it as on a
recording from Paranal:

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

Not modelled: detector pixels (the plant's geometric WFS forms no images: a few frames of
zero pixels stand in, as the translator needs the file), the Strehl ratio and its error
(written 0), the telescope's pointing (zenith). The order of the subapertures in the
gradient vector is row-major over the 68-subaperture annulus; ESO's own order is not
documented in the recording, so readers assume the same.
"""

from __future__ import annotations

import datetime
import math
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from astropy.io import fits

from drivers.telemetry_record import TelemetryRecord, valid_vector
from hil_sim.ao_loop import Reconstructor

__all__ = ["CIAO_N_HODM", "DEFAULT_START_UNIX_S", "write_ciao_recording", "site_seeing_keywords"]

#: Actuators of CIAO's high-order bimorph DM; the tip-tilt mirror adds two.
CIAO_N_HODM = 60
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


def _image(path: Path, data: np.ndarray, overwrite: bool) -> None:
    fits.PrimaryHDU(np.ascontiguousarray(data)).writeto(path, overwrite=overwrite)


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
        (`hil_sim.ao_loop.Reconstructor`).
    regularisation : float
        Used only when ``control_matrix`` is not given.
    telescope_number : int, optional
        UT number 1..4; default from the digits of ``record.telescope``, else 1.
    site_wind_speed_m_s, site_wind_direction_deg : float, optional
        The site monitor's wind: speed, m/s, and the direction it blows *from*, deg North
        through East. Default: the lowest layer's wind, its direction turned by 180 deg
        and by ``sky_rotation_deg``.
    sky_rotation_deg : float
        WFS +x axis to North-through-East, deg (as in `drivers.telemetry_aot`).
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
    if not record.has_loop_data:
        raise ValueError("record: a CIAO recording needs residual slopes, DM commands and "
                         "the interaction matrix (closed loop)")
    if record.subap_mask.shape != (9, 9) or record.n_valid != 68:
        raise ValueError(f"record: CIAO has 68 valid subapertures on 9 x 9, got "
                         f"{record.n_valid} on {record.subap_mask.shape}")
    n_act = CIAO_N_HODM + 2
    if record.n_actuators != n_act:
        raise ValueError(f"record: CIAO has {n_act} commands (60 HODM + 2 tip-tilt), got "
                         f"{record.n_actuators}")
    if record.pixel_scale_arcsec is None:
        raise ValueError("record: pixel_scale_arcsec is needed to write gradients in pixels")
    if record.timestamp_s is None or record.frame_counter is None:
        raise ValueError("record: frame_counter and timestamp_s are needed for the LoopFrame")
    scale = record.pixel_scale_arcsec * _ARCSEC_RAD  # rad (= m/m) per pixel
    n_valid = record.n_valid

    im = record.interaction_matrix
    if control_matrix is None:
        control_matrix = Reconstructor(sp.csc_matrix(im), regularisation)(np.eye(2 * n_valid))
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

    speed, towards = _ground_wind(record)
    if site_wind_speed_m_s is None:
        site_wind_speed_m_s = speed
    if site_wind_direction_deg is None:
        site_wind_direction_deg = (towards + sky_rotation_deg + 180.0) % 360.0
    if not (math.isfinite(site_wind_speed_m_s) and site_wind_speed_m_s >= 0):
        raise ValueError(f"site_wind_speed_m_s: expected a non-negative number, got "
                         f"{site_wind_speed_m_s!r}")
    number = _telescope_number(record, telescope_number)

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    stamps = start_unix_s + (record.timestamp_s - record.timestamp_s[0])
    seconds = np.floor(stamps)
    gradients = _interleave(valid_vector(record.residual_slopes, record.subap_mask)) / scale
    start = datetime.datetime.fromtimestamp(start_unix_s, datetime.UTC)

    header = fits.Header()
    header["TELESCOP"] = (f"ESO-VLT-U{number}", "ESO telescope designation")
    header["INSTRUME"] = ("GRAVITY", "instrument CIAO feeds")
    header["DATE-OBS"] = (start.replace(tzinfo=None).isoformat(timespec="milliseconds"),
                          "first frame, UTC")
    header["RA"] = (0.0, "[deg] (simulated: zenith)")
    header["DEC"] = (-24.6272, "[deg] Paranal's latitude (zenith)")
    header["HIERARCH ESO TEL ALT"] = (90.0, "[deg] altitude")
    header["HIERARCH ESO TEL AZ"] = (0.0, "[deg] azimuth, ESO convention")
    header["HIERARCH ESO TEL PRLTIC"] = (0.0, "[deg] parallactic angle")
    for key, value in site_seeing_keywords(record).items():
        header[f"HIERARCH {key}"] = value
    header["HIERARCH ESO TEL AMBI WINDSP"] = (float(site_wind_speed_m_s), "[m/s] site wind speed")
    header["HIERARCH ESO TEL AMBI WINDDIR"] = (float(site_wind_direction_deg) % 360.0,
                                      "[deg] wind from, N=0 E=90")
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

    columns = fits.ColDefs([
        fits.Column("Seconds", "J", array=seconds.astype(np.int32)),
        fits.Column("USeconds", "J", array=np.round((stamps - seconds) * 1e6).astype(np.int32)),
        fits.Column("FrameCounter", "K", array=record.frame_counter),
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

    n_pix = _PIXEL_WINDOW * _PIXEL_WINDOW
    pixels = fits.BinTableHDU.from_columns(fits.ColDefs([
        fits.Column("FrameCounter", "K", array=record.frame_counter[:_PIXEL_FRAMES]),
        fits.Column("WindowSizeX", "J", array=np.full(_PIXEL_FRAMES, _PIXEL_WINDOW, np.int32)),
        fits.Column("WindowSizeY", "J", array=np.full(_PIXEL_FRAMES, _PIXEL_WINDOW, np.int32)),
        fits.Column("Pixels", f"{n_pix}I", array=np.zeros((_PIXEL_FRAMES, n_pix), np.int16)),
    ]), name="PixelFrame")
    fits.HDUList([fits.PrimaryHDU(), pixels]).writeto(directory / "CIAO_PIXELS_0001.fits",
                                                      overwrite=overwrite)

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
