"""One verdict for the single-layer wind and the layer profile of the same data.

``prex wind`` and ``prex layers`` (and anything else that judges telemetry) call
:func:`analyse_telemetry`, so the same data always get the same classification.  The verdict
(:func:`judge`) combines

- the layer profile (:func:`prex_ctrl.estimation.layers.detect_layers`: joint model fit and
  triage): "multiple" when several strong layers were resolved;
- the single-layer wind fit's own consistency across offsets (:func:`single_layer_checks`):
  under frozen flow one layer's peak keeps its shape and moves at one velocity through the
  origin, so a fit whose peak *changes velocity*, *drifts* (positions off the line through
  the origin) or *deforms* (widths changing between offsets) follows a blend of layers that
  the profile did not resolve, and a peak carrying less than
  :data:`SINGLE_MIN_STRENGTH` of the noise-free variance leaves most turbulence elsewhere.

"single" needs both; only "single" makes the wind "ok" (a blend is never "ok").  Wind fits
that give no velocity keep their reason ("peak too central", ...).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from prex_ctrl.estimation.layers.report import CLASS_MULTIPLE, CLASS_NONE, CLASS_SINGLE, LayerReport
from prex_ctrl.estimation.wind_fit import QUALITY_MULTIPLE_LAYERS, QUALITY_OK, WindEstimate

__all__ = [
    "MAX_VELOCITY_CHANGE",
    "MAX_WIDTH_RATIO",
    "SINGLE_MIN_STRENGTH",
    "Verdict",
    "analyse_slopes",
    "analyse_telemetry",
    "judge",
    "single_layer_checks",
]

#: Largest change of the per-offset velocity of one layer's peak, fraction of its speed
#: (or 3 sigma of the two, when larger).
MAX_VELOCITY_CHANGE = 0.12
#: Largest ratio of the fitted peak widths (per axis) between offsets.
MAX_WIDTH_RATIO = 1.4
#: Largest offset of the peak positions' line from the origin, subapertures (or 3 sigma).
MAX_DRIFT_SUBAPS = 0.3
#: Least strength (peak over the noise-free variance) of a single dominant layer: a lone
#: frozen-flow layer peaks at ~0.85-1.0 of it.
SINGLE_MIN_STRENGTH = 0.6

REASON_VELOCITY = "peak changes velocity across offsets"
REASON_DRIFT = "peak drifts off the line through the origin"
REASON_DEFORM = "peak deforms across offsets"
REASON_WEAK = "peak too weak for a single layer"
REASON_RESOLVED = "several strong layers resolved"
REASON_DISAGREE = "wind differs from the dominant layer"


@dataclass(frozen=True)
class Verdict:
    """The classification of one data set.

    Attributes
    ----------
    classification : str
        "single", "multiple" or "none" (:data:`prex_ctrl.estimation.layers.CLASSIFICATIONS`).
    quality : str
        The wind's verdict: "ok" only with "single".
    reasons : tuple of str
        Why not "single" (empty when single).
    """

    classification: str
    quality: str
    reasons: tuple[str, ...] = ()

    @property
    def phrase(self) -> str:
        """One phrase for people."""
        if self.classification == CLASS_SINGLE:
            return "single dominant layer"
        if self.classification == CLASS_MULTIPLE:
            return "multiple strong layers (" + "; ".join(self.reasons) + ")" if self.reasons \
                else "multiple strong layers"
        return f"no layer found ({self.quality})"


def _usable(estimate: WindEstimate):
    """The offsets whose peak the wind fit used (a velocity, a usable verdict)."""
    return [f for f in estimate.lags if f.lag_frames > 0 and f.quality in (QUALITY_OK, QUALITY_MULTIPLE_LAYERS)
            and np.all(np.isfinite(f.velocity_m_s))]


def single_layer_checks(estimate: WindEstimate, reference_variance: float | None = None) -> list[str]:
    """Reasons why the single-layer wind fit is not one frozen layer's peak (module docstring).

    Parameters
    ----------
    estimate : WindEstimate
        From :func:`prex_ctrl.estimation.wind_fit.estimate_wind`.
    reference_variance : float, optional
        Noise-free slope variance, (m/m)^2, for the strength test; default the estimate's
        zero-lag variance (noise included: a stricter test).

    Returns
    -------
    list of str
        Empty when the fit is consistent with one layer.
    """
    fits = _usable(estimate)
    if not fits:
        return []
    reasons = []
    pitch = estimate.pitch_m
    v = np.array([f.velocity_m_s for f in fits])
    sig = np.array([np.hypot(*f.displacement_err_subaps) * pitch / f.dt_s for f in fits])
    speed = math.hypot(estimate.vx_m_s, estimate.vy_m_s)
    for i in range(len(fits)):
        for j in range(i + 1, len(fits)):
            tol = max(MAX_VELOCITY_CHANGE * speed, 3.0 * math.hypot(sig[i], sig[j]))
            if math.hypot(*(v[i] - v[j])) > tol:
                reasons.append(REASON_VELOCITY)
                break
        if reasons:
            break
    widths = np.array([f.width_subaps for f in fits])
    if len(fits) > 1 and np.all(np.isfinite(widths)) and np.any(widths.max(0) / widths.min(0) > MAX_WIDTH_RATIO):
        reasons.append(REASON_DEFORM)
    if len(fits) >= 3:
        dt = np.array([f.dt_s for f in fits])
        for axis in (0, 1):
            pos = np.array([f.displacement_subaps[axis] for f in fits])
            err = np.maximum(np.array([f.displacement_err_subaps[axis] for f in fits]), 0.03)
            a = np.column_stack([dt, np.ones_like(dt)]) / err[:, None]
            coef, *_ = np.linalg.lstsq(a, pos / err, rcond=None)
            cov = np.linalg.pinv(a.T @ a)
            if abs(coef[1]) > max(MAX_DRIFT_SUBAPS, 3.0 * math.sqrt(max(cov[1, 1], 0.0))):
                reasons.append(REASON_DRIFT)
                break
    reference = reference_variance if reference_variance and reference_variance > 0 else estimate.zero_lag_variance
    peaks = [f.peak_value for f in fits if math.isfinite(f.peak_value)]
    if peaks and math.isfinite(reference) and reference > 0 and max(peaks) / reference < SINGLE_MIN_STRENGTH:
        reasons.append(REASON_WEAK)
    return reasons


def judge(estimate: WindEstimate, report: LayerReport, agreement: float = 0.2) -> Verdict:
    """The verdict of one data set from its wind fit and its layer report (module docstring).

    Parameters
    ----------
    estimate : WindEstimate
        The single-layer wind fit.
    report : LayerReport
        The layer profile of the same data.
    agreement : float
        A "single" profile's layer and the wind must agree within this fraction of the
        layer's speed (or 3 sigma).
    """
    usable = estimate.quality in (QUALITY_OK, QUALITY_MULTIPLE_LAYERS)
    if not usable:
        if report.classification == CLASS_MULTIPLE:
            return Verdict(CLASS_MULTIPLE, estimate.quality, (REASON_RESOLVED,))
        return Verdict(CLASS_NONE, estimate.quality)
    reasons = single_layer_checks(estimate, report.reference_variance)
    if report.classification == CLASS_MULTIPLE:
        reasons = [REASON_RESOLVED] + reasons
    elif report.layers:
        top = report.layers[0]
        diff = math.hypot(estimate.vx_m_s - top["vx_m_s"], estimate.vy_m_s - top["vy_m_s"])
        sigma = math.hypot(estimate.speed_err_m_s, top["speed_err_m_s"])
        if not diff <= max(agreement * top["speed_m_s"], 3.0 * sigma):
            reasons.append(REASON_DISAGREE)
    if reasons:
        return Verdict(CLASS_MULTIPLE, QUALITY_MULTIPLE_LAYERS, tuple(dict.fromkeys(reasons)))
    return Verdict(CLASS_SINGLE, QUALITY_OK)


def apply_verdict(estimate: WindEstimate, report: LayerReport, verdict: Verdict,
                  keep_wind_layers: bool = False) -> tuple[WindEstimate, LayerReport]:
    """The estimate and the report with the verdict's quality and classification (new objects).

    The estimate's ``layers`` become the report's when it has any, unless ``keep_wind_layers``
    (``prex wind`` keeps its own: the first is the wind it reports).
    """
    layers = [dict(layer) for layer in report.layers] if report.layers and not keep_wind_layers \
        else estimate.layers
    est = replace(estimate, quality=verdict.quality, layers=layers)
    rep = replace(report, classification=verdict.classification)
    return est, rep


def analyse_telemetry(record, all_subapertures: bool = False, on_grid: bool = False, max_speed_m_s: float = 25.0,
                      frames: slice | None = None, keep_wind_layers: bool = False,
                      pol_slopes=None):
    """Layers, the wind, the maps and the verdict of one telemetry record.

    Parameters
    ----------
    record : TelemetryRecord
        One telescope's telemetry (:mod:`drivers.files`): POL slopes (given, or rebuilt from
        the residual slopes and DM commands), mask, rate, pitch, pupil.
    all_subapertures : bool
        Track the layers with the partly illuminated subapertures too (default: the fully lit
        ones only).
    on_grid : bool
        Locate the subapertures of the wind fit at their grid positions (the paper's method),
        not at the centroids of their lit parts.
    max_speed_m_s : float
        Fastest wind the offsets and the binning are designed for, m/s.
    frames : slice, optional
        The frames analysed (default all).
    keep_wind_layers : bool
        Keep the wind fit's own ``layers`` in the estimate (default: the report's).
    pol_slopes : ndarray, shape (T, 2, N, N), optional
        The record's POL slopes, m/m, when the caller has rebuilt them already (default:
        :func:`prex_ctrl.estimation.pol.record_pol_slopes`).

    Returns
    -------
    report : LayerReport
        With the verdict's classification.
    estimate : WindEstimate
        The single-layer wind (every valid subaperture), with the verdict's quality.
    maps : ndarray, shape (n_lags, 2N - 1, 2N - 1)
        Covariance maps of the layer analysis, (m/m)^2.
    lags : ndarray of int
        Their offsets, frames (0 first).
    verdict : Verdict
    """
    from prex_ctrl.estimation.pol import record_pol_slopes

    pol = record_pol_slopes(record) if pol_slopes is None else pol_slopes
    if frames is not None:
        pol = pol[frames]
    return analyse_slopes(pol, record.subap_mask, record.frame_rate_hz, record.subap_pitch_m,
                          record.telescope_diameter_m or None, record.central_obstruction_m,
                          all_subapertures=all_subapertures, on_grid=on_grid, max_speed_m_s=max_speed_m_s,
                          keep_wind_layers=keep_wind_layers)


def analyse_slopes(pol_slopes, subap_mask, frame_rate_hz: float, pitch_m: float, diameter_m: float | None,
                   obstruction_m: float | None, *, all_subapertures: bool = False, on_grid: bool = False,
                   max_speed_m_s: float = 25.0, keep_wind_layers: bool = False):
    """:func:`analyse_telemetry` on POL slopes (T, 2, N, N), m/m, of a pupil of ``diameter_m`` (None: unknown)."""
    from prex_ctrl.estimation.covariance import covariance_maps
    from prex_ctrl.estimation.layers.detection import default_layer_lags, detect_layers
    from prex_ctrl.estimation.subapertures import fully_illuminated_mask, wind_fit_inputs
    from prex_ctrl.estimation.wind_fit import choose_binning, estimate_wind

    all_pol = pol = np.asarray(pol_slopes)
    full_mask = mask = np.asarray(subap_mask, dtype=bool)
    if not all_subapertures:
        mask = fully_illuminated_mask(mask, diameter_m, obstruction_m if diameter_m else None)
        pol = np.where(mask, pol, np.nan)
    rate, pitch = frame_rate_hz, pitch_m
    binning = choose_binning(rate, pitch, max_speed_m_s, None)
    lags = default_layer_lags(rate, pitch, pol.shape[0], binning=binning, max_speed_m_s=max_speed_m_s)
    if len(lags) == 0:
        raise ValueError(f"{pol.shape[0]} frames ({pol.shape[0] / rate:.3g} s) are too few for any temporal offset")
    report = detect_layers(pol, mask, rate, pitch, lags, binning=binning, max_speed_m_s=max_speed_m_s)
    lags = np.array([lp.lag_frames for lp in report.lags], dtype=np.int64)
    maps = covariance_maps(pol, mask, lags, binning=binning, dtype=np.float32)
    geometry = wind_fit_inputs(full_mask, diameter_m, obstruction_m, on_grid=on_grid)
    estimate = estimate_wind(all_pol, full_mask, rate, pitch, **geometry)
    verdict = judge(estimate, report)
    estimate, report = apply_verdict(estimate, report, verdict, keep_wind_layers)
    return report, estimate, maps, lags, verdict
