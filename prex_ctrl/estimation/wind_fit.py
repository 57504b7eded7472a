"""Wind velocity of the dominant turbulent layer from covariance maps.

Perera et al. (2021), sec. 4: for each temporal offset dt, the strongest peak
of the spatio-temporal covariance map must be at least one subaperture from
the centre (slowly developing dome seeing stays at the centre) and not at the
edge (few subaperture pairs there, so a large statistical error); it is then
located to sub-subaperture precision by a 2-D Gaussian fit.  Under frozen
flow, W(x, t + dt) = W(x - v dt, t), the peak sits at separation
delta = +v dt (:mod:`prex_ctrl.estimation.covariance.batch`), so

    v = delta * pitch / dt,      dt = lag_frames / frame_rate.

Offsets whose velocities agree are combined by a weighted least-squares fit
of the displacement against dt through the origin:

    v = sum_l w_l dt_l D_l / sum_l w_l dt_l^2,   w_l = 1 / sigma_D,l^2,
    sigma_v = (sum_l w_l dt_l^2)^(-1/2)  (times sqrt(chi2 / (n - 1)) when > 1),

with D_l = delta_l * pitch and sigma_D,l from the fit's covariance.  The
Gaussian fit is the Levenberg-Marquardt solver of
:mod:`prex_ctrl.estimation.gaussian_fit` (compiled with numba): the same answer as
``scipy.optimize.curve_fit`` (the tests check it) at a small fraction of its cost.
:func:`fit_gaussian_2d` is re-exported from there.

Choices beyond the paper, each for a failure seen on synthetic frozen flow:

- "Edge" is the rim of the map's *reliable* part (pixels with >= 10 % of the
  centre's pairs), not of the array: over 2 s the outer ring (~1 % of the
  pairs) reaches 0.8-0.9 of the variance by chance.
- The strongest local maximum decides.  Weaker bumps of 0.2-0.6 of the
  variance are the map's statistical structure (large scales are poorly
  averaged over 2 s), so a second layer is only believed when it reappears at
  another offset where the motion predicts it.

Quality verdicts (module constants) say why no velocity is given:
``"no peak"`` (flat or constant slopes), ``"low signal"`` (the peak is below
``min_peak_fraction`` of the zero-lag slope variance), ``"peak too central"``
(a slow layer or dome seeing: the peak is still within
``min_peak_distance_subaps`` of the centre at the longest offset),
``"peak at edge"`` (too fast for the offsets), ``"fit failed"``; and
``"multiple strong layers"`` (a confirmed second moving peak of at least
``multi_layer_ratio`` of the strongest, or offsets that disagree: the
velocity of the strongest is still given, but P-REx's single-layer
assumption fails, paper sec. 4.2).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from prex_ctrl.estimation.covariance import batch_maps, check_lags, lag_grid, separation_offsets
from prex_ctrl.estimation.gaussian_fit import fit_gaussian_2d
from prex_ctrl.estimation.peaks import fit_peak, interior_mask, local_maxima
from prex_ctrl.validation import positive_finite

__all__ = [
    "QUALITIES",
    "QUALITY_AT_EDGE",
    "QUALITY_FIT_FAILED",
    "QUALITY_LOW_SIGNAL",
    "QUALITY_MULTIPLE_LAYERS",
    "QUALITY_NO_PEAK",
    "QUALITY_OK",
    "QUALITY_TOO_CENTRAL",
    "LagFit",
    "WindEstimate",
    "choose_binning",
    "default_binning",
    "default_lags",
    "estimate_wind",
    "fit_gaussian_2d",
    "fit_wind",
]

QUALITY_OK = "ok"
QUALITY_NO_PEAK = "no peak"
QUALITY_TOO_CENTRAL = "peak too central"
QUALITY_AT_EDGE = "peak at edge"
QUALITY_FIT_FAILED = "fit failed"
QUALITY_LOW_SIGNAL = "low signal"
QUALITY_MULTIPLE_LAYERS = "multiple strong layers"
#: Every verdict; only the first and the last come with a velocity.
QUALITIES = (
    QUALITY_OK,
    QUALITY_NO_PEAK,
    QUALITY_TOO_CENTRAL,
    QUALITY_AT_EDGE,
    QUALITY_FIT_FAILED,
    QUALITY_LOW_SIGNAL,
    QUALITY_MULTIPLE_LAYERS,
)
_USABLE = (QUALITY_OK, QUALITY_MULTIPLE_LAYERS)

# The paper's longest offset (sec. 4.1: dt = 0.25 s needs ~1-2 s of data).
_MAX_LAG_S = 0.25
_NAN2 = (math.nan, math.nan)


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class LagFit:
    """The peak analysis of one covariance map (one temporal offset).

    Attributes
    ----------
    lag_frames : int
        Temporal offset, frames.
    dt_s : float
        Temporal offset, s.
    quality : str
        Verdict for this offset (one of :data:`QUALITIES`).
    peak_index : tuple of int or None
        (row, column) of the chosen map pixel.
    displacement_subaps, displacement_err_subaps : tuple of float
        Fitted peak separation (dx, dy) and its 1-sigma error, subapertures.
    velocity_m_s : tuple of float
        (vx, vy) = displacement * pitch / dt, m/s.
    peak_value : float
        Map value at the chosen pixel, (m/m)^2.
    strength : float
        ``peak_value`` over the zero-lag slope variance (~ the layer's share
        of the turbulence for frozen flow); NaN when the variance is unknown.
    width_subaps : tuple of float
        Fitted Gaussian sigma along x and y, subapertures.
    secondary : tuple of tuple
        Other moving peaks of at least ``multi_layer_ratio`` of this one that
        reappear, moved in proportion to dt, at another offset:
        ((dx, dy, strength), ...) at integer positions, strongest first.
    """

    lag_frames: int
    dt_s: float
    quality: str
    peak_index: tuple[int, int] | None = None
    displacement_subaps: tuple[float, float] = _NAN2
    displacement_err_subaps: tuple[float, float] = _NAN2
    velocity_m_s: tuple[float, float] = _NAN2
    peak_value: float = math.nan
    strength: float = math.nan
    width_subaps: tuple[float, float] = _NAN2
    secondary: tuple[tuple[float, float, float], ...] = ()


@dataclass(frozen=True)
class WindEstimate:
    """Wind of the dominant layer (Perera et al. 2021, sec. 4).

    Attributes
    ----------
    speed_m_s, direction_deg : float
        |v| in m/s and its direction, degrees counter-clockwise from +x (WFS
        axes), in [0, 360); NaN unless ``quality`` is "ok" or
        "multiple strong layers".
    vx_m_s, vy_m_s : float
        Velocity components, m/s.
    speed_err_m_s, direction_err_deg : float
        1-sigma errors propagated from the fitted peak positions.
    quality : str
        One of :data:`QUALITIES`.
    layers : list of dict
        ``{"speed_m_s", "direction_deg", "strength"}`` per strong moving
        peak, strongest first; the first is the combined estimate.
    lags : tuple of LagFit
        Per-offset details, in the order of the offsets given.
    zero_lag_variance : float
        Slope variance the strengths refer to, (m/m)^2.
    frame_rate_hz, pitch_m : float
        The scales used.
    """

    speed_m_s: float
    direction_deg: float
    vx_m_s: float
    vy_m_s: float
    speed_err_m_s: float
    direction_err_deg: float
    quality: str
    layers: list[dict] = field(default_factory=list)
    lags: tuple[LagFit, ...] = ()
    zero_lag_variance: float = math.nan
    frame_rate_hz: float = math.nan
    pitch_m: float = math.nan

    @property
    def ok(self) -> bool:
        """True when the single-layer estimate is usable (quality "ok")."""
        return self.quality == QUALITY_OK

    def to_dict(self) -> dict:
        """Plain dict (``prex wind --json`` keys first); NaN stays NaN."""
        out = {
            "speed_m_s": self.speed_m_s,
            "direction_deg": self.direction_deg,
            "vx_m_s": self.vx_m_s,
            "vy_m_s": self.vy_m_s,
            "speed_err_m_s": self.speed_err_m_s,
            "direction_err_deg": self.direction_err_deg,
            "quality": self.quality,
            "layers": [dict(layer) for layer in self.layers],
            "zero_lag_variance": self.zero_lag_variance,
            "frame_rate_hz": self.frame_rate_hz,
            "pitch_m": self.pitch_m,
            "lags": [asdict(lag) for lag in self.lags],
        }
        return out


def _no_wind(quality: str, lags=(), variance=math.nan, frame_rate=math.nan, pitch=math.nan) -> WindEstimate:
    nan = math.nan
    return WindEstimate(nan, nan, nan, nan, nan, nan, quality, [], tuple(lags), variance, frame_rate, pitch)


# --------------------------------------------------------------------------- per-map peak choice


# Verdict codes of _lag_analysis, in the order of QUALITIES' reasons.
_CODE_OK, _CODE_NO_PEAK, _CODE_LOW, _CODE_CENTRAL, _CODE_EDGE, _CODE_FIT = range(6)
_CODE_QUALITY = {
    _CODE_OK: QUALITY_OK,
    _CODE_NO_PEAK: QUALITY_NO_PEAK,
    _CODE_LOW: QUALITY_LOW_SIGNAL,
    _CODE_CENTRAL: QUALITY_TOO_CENTRAL,
    _CODE_EDGE: QUALITY_AT_EDGE,
    _CODE_FIT: QUALITY_FIT_FAILED,
}


@njit(cache=True)
def _lag_analysis(image, offsets, margin, min_distance, half, min_value, multi_ratio):
    """Peak choice, fit and verdict code for one map (see :func:`_analyse_lag`).

    Returns (code, fitted, rows, cols, vals, rivals, fitted row, fitted column,
    params, (err_x, err_y)); rows/cols/vals are the positive local maxima,
    strongest first; rivals are the indices of the candidate second layers.
    """
    size = image.shape[0]
    centre = (size - 1) // 2
    rows, cols, vals = local_maxima(image)
    k = 0
    while k < vals.shape[0] and vals[k] > 0:  # sorted: the positive ones lead
        k += 1
    rows, cols, vals = rows[:k], cols[:k], vals[:k]
    interior = interior_mask(image, margin)
    rivals = np.empty(0, dtype=np.int64)
    params = np.full(6, np.nan)
    err = np.full(2, np.nan)
    if k == 0:
        return _CODE_NO_PEAK, False, rows, cols, vals, rivals, np.nan, np.nan, params, err
    r0, c0 = rows[0], cols[0]
    if vals[0] < min_value:
        return _CODE_LOW, False, rows, cols, vals, rivals, np.nan, np.nan, params, err
    if math.hypot(r0 - centre, c0 - centre) < min_distance:
        return _CODE_CENTRAL, False, rows, cols, vals, rivals, np.nan, np.nan, params, err
    if not interior[r0, c0]:
        return _CODE_EDGE, False, rows, cols, vals, rivals, np.nan, np.nan, params, err
    chosen = np.zeros(k, dtype=np.bool_)
    for m in range(1, k):
        chosen[m] = (
            vals[m] >= multi_ratio * vals[0]
            and interior[rows[m], cols[m]]
            and math.hypot(rows[m] - centre, cols[m] - centre) >= min_distance
        )
    rivals = np.flatnonzero(chosen)
    ok, fy, fx, params, cov = fit_peak(image, offsets, r0, c0, half, 100)
    if not ok:
        return _CODE_FIT, False, rows, cols, vals, rivals, np.nan, np.nan, params, err
    err[0] = math.sqrt(max(cov[1, 1], 0.0))
    err[1] = math.sqrt(max(cov[2, 2], 0.0))
    fr, fc = int(np.round(fy)), int(np.round(fx))
    if math.hypot(fx - centre, fy - centre) < min_distance:
        code = _CODE_CENTRAL
    elif not (0 <= fr < size and 0 <= fc < size and interior[fr, fc]):
        code = _CODE_EDGE
    elif not (np.isfinite(err[0]) and np.isfinite(err[1]) and err[0] > 0 and err[1] > 0):
        code = _CODE_FIT
    else:
        code = _CODE_OK
    return code, True, rows, cols, vals, rivals, fy, fx, params, err


# --------------------------------------------------------------------------- defaults


def default_binning(frame_rate_hz: float, pitch_m: float, max_speed_m_s: float = 25.0) -> int:
    """Frames per block such that a ``max_speed_m_s`` layer moves <= 0.25 subaperture per block.

    Block-averaging smears the map over +-binning frames of offset, i.e.
    +-0.25 subaperture here, symmetrically (the peak does not move), and
    keeps the averaging of white WFS noise (:mod:`prex_ctrl.estimation.covariance.batch`).
    CIAO at 500 Hz: 4.
    """
    return max(1, math.floor(0.25 * pitch_m * frame_rate_hz / max_speed_m_s))


def choose_binning(
    frame_rate_hz: float, pitch_m: float, max_speed_m_s: float, lags_frames: ArrayLike | None
) -> int:
    """Frames per block for the maps: :func:`default_binning`, or with explicit offsets
    the largest block up to it that divides every offset."""
    binning = default_binning(frame_rate_hz, pitch_m, max_speed_m_s)
    if lags_frames is not None:
        common = math.gcd(*(int(l) for l in np.ravel(lags_frames))) if np.size(lags_frames) else 1
        binning = max(b for b in range(1, binning + 1) if common % b == 0)
    return binning


def default_lags(
    frame_rate_hz: float,
    pitch_m: float,
    n_frames: int,
    *,
    binning: int = 1,
    n_lags: int = 4,
    max_speed_m_s: float = 25.0,
    max_lag_s: float = _MAX_LAG_S,
) -> NDArray[np.int64]:
    """Temporal offsets spread geometrically from the fastest to the slowest wind.

    The shortest moves a ``max_speed_m_s`` layer 1.5 subapertures; the longest
    is the paper's dt = 0.25 s (a 5 m/s layer moves ~1.4 subapertures of
    0.9 m), capped at a quarter of the data so that >= 3/4 of the frames pair.
    Offsets are multiples of ``binning``.

    Returns
    -------
    ndarray of int64
        Increasing offsets in frames.
    """
    return lag_grid(frame_rate_hz, pitch_m, n_frames, spacing="geometric", n_lags=n_lags, binning=binning,
                    max_speed_m_s=max_speed_m_s, max_lag_s=max_lag_s)


# --------------------------------------------------------------------------- per-lag analysis


def _analyse_lag(
    image: NDArray[np.float64],
    lag: int,
    frame_rate_hz: float,
    pitch_m: float,
    variance: float | None,
    margin: int,
    min_distance: float,
    half: int,
    min_fraction: float,
    multi_ratio: float,
    offsets: NDArray[np.float64],
) -> tuple[LagFit, tuple]:
    """Peak choice, fit and verdict for one map; also returns its local maxima.

    The strongest local maximum decides: below ``min_fraction`` of the
    variance, "low signal"; within ``min_distance`` of the centre, "peak too
    central"; off the interior (``margin`` pixels inside the rim of the
    reliable map), "peak at edge"; else it is fitted.  Interior moving
    maxima of at least ``multi_ratio`` of it are kept as candidate layers
    (``secondary``); :func:`fit_wind` only believes those that move
    consistently across offsets, since single bumps of 0.2-0.6 of the
    variance are the map's statistical structure over 2 s (large scales are
    poorly averaged).
    """
    known = variance is not None and variance > 0
    min_value = min_fraction * variance if known else -np.inf
    code, fitted, rows, cols, vals, rivals, fy, fx, params, err = _lag_analysis(
        image, offsets, margin, min_distance, half, min_value, multi_ratio
    )
    dt = lag / frame_rate_hz
    centre = (image.shape[0] - 1) // 2
    if code == _CODE_NO_PEAK:
        return LagFit(int(lag), dt, QUALITY_NO_PEAK), (rows, cols, vals)
    scale = 1.0 / variance if known else math.nan
    info = {
        "peak_index": (int(rows[0]), int(cols[0])),
        "peak_value": float(vals[0]),
        "strength": float(vals[0] * scale),
    }
    if fitted:
        dx, dy = float(fx - centre), float(fy - centre)
        info.update(
            displacement_subaps=(dx, dy),
            displacement_err_subaps=(float(err[0]), float(err[1])),
            velocity_m_s=(dx * pitch_m / dt, dy * pitch_m / dt),
            width_subaps=(float(params[3]), float(params[4])),
        )
    secondary = tuple(
        (float(cols[m] - centre), float(rows[m] - centre), float(vals[m] * scale)) for m in rivals
    )
    return LagFit(int(lag), dt, _CODE_QUALITY[code], secondary=secondary, **info), (rows, cols, vals)


def _confirm_layers(fits: list[LagFit], maxima: dict, multi_ratio: float, centre: int) -> list[LagFit]:
    """Keep the candidate layers that reappear, moved by dt, in another offset's map.

    A rival at r = (dx, dy) for offset L is confirmed when another map
    (L' > 0) has a local maximum of at least ``multi_ratio`` of that map's
    strongest within max(1.5, 0.25 |r'|) subapertures of r' = (dx, dy) L' / L that is
    nearer to r' than to the main layer's predicted peak (likewise from the
    main displacement); offsets at which the two predictions are < 0.75
    subaperture apart cannot tell them apart and are skipped.  Confirmed
    rivals turn "ok" into "multiple strong layers".
    """
    # A handful of points per map: plain floats beat numpy's per-call overhead here.
    strong = {}
    for lag, (rows, cols, vals) in maxima.items():
        top = vals[0] if vals.size else 0.0
        strong[lag] = [
            (float(c - centre), float(r - centre))
            for r, c, v in zip(rows.tolist(), cols.tolist(), vals.tolist())
            if top > 0 and v >= multi_ratio * top
        ]
    out = []
    for f in fits:
        if not f.secondary:
            out.append(f)
            continue
        confirmed = []
        mx, my = f.displacement_subaps
        for dx, dy, strength in f.secondary:
            if not (math.isfinite(mx) and math.hypot(dx - mx, dy - my) > 1.5):
                continue  # a shoulder of the main peak
            for lag, points in strong.items():
                if lag == f.lag_frames:
                    continue
                scale = lag / f.lag_frames
                px, py, qx, qy = dx * scale, dy * scale, mx * scale, my * scale
                if math.hypot(px - qx, py - qy) < 0.75:
                    continue  # the two layers are not resolved at this offset
                reach = max(1.5, 0.25 * math.hypot(px, py))
                # a maximum near the predicted rival, and nearer to it than to the main layer
                if any(
                    math.hypot(x - px, y - py) <= reach and math.hypot(x - px, y - py) < math.hypot(x - qx, y - qy)
                    for x, y in points
                ):
                    confirmed.append((dx, dy, strength))
                    break
        quality = QUALITY_MULTIPLE_LAYERS if confirmed and f.quality == QUALITY_OK else f.quality
        out.append(replace(f, secondary=tuple(confirmed), quality=quality))
    return out


def _consistent(fits: list[LagFit], pitch_m: float) -> list[LagFit]:
    """The offsets whose velocities agree with the best-supported one.

    With several layers, different offsets can pick different layers as
    their strongest peak; only one layer's offsets may be combined.  Two
    velocities agree within max(20 %, 3 sigma); the reference is the offset
    that most others agree with (ties: the longest, the most precise).
    """
    v = [f.velocity_m_s for f in fits]  # a handful of offsets: plain floats
    sigma = [math.hypot(*f.displacement_err_subaps) * pitch_m / f.dt_s for f in fits]

    def agree(i: int, j: int) -> bool:
        tol = max(0.2 * math.hypot(*v[i]), 3.0 * math.hypot(sigma[i], sigma[j]))
        return math.hypot(v[i][0] - v[j][0], v[i][1] - v[j][1]) <= tol

    n = len(fits)
    ref = max(range(n), key=lambda i: (sum(agree(i, j) for j in range(n)), fits[i].lag_frames))
    return [f for j, f in enumerate(fits) if agree(ref, j)]


def _combine(fits: list[LagFit], pitch_m: float) -> tuple[float, float, float, float]:
    """Weighted LSQ of displacement (m) against dt through the origin, per axis.

    v = sum w dt D / sum w dt^2, sigma = (sum w dt^2)^-1/2, w = 1 / sigma_D^2,
    sigma inflated by sqrt(chi2 / (n - 1)) when the offsets scatter more than
    their errors say.
    """
    out = []
    for axis in (0, 1):
        dt = [f.dt_s for f in fits]
        disp = [f.displacement_subaps[axis] * pitch_m for f in fits]
        w = [1.0 / (f.displacement_err_subaps[axis] * pitch_m) ** 2 for f in fits]
        sw = sum(wi * ti * ti for wi, ti in zip(w, dt))
        v = sum(wi * ti * di for wi, ti, di in zip(w, dt, disp)) / sw
        sigma = 1.0 / math.sqrt(sw)
        if len(fits) > 1:
            chi2 = sum(wi * (di - v * ti) ** 2 for wi, ti, di in zip(w, dt, disp)) / (len(fits) - 1)
            sigma *= math.sqrt(max(chi2, 1.0))
        out += [v, sigma]
    return out[0], out[2], out[1], out[3]


def fit_wind(
    maps: ArrayLike,
    lags_frames: Sequence[int] | ArrayLike,
    frame_rate_hz: float,
    pitch_m: float,
    *,
    zero_lag_variance: float | None = None,
    counts: ArrayLike | None = None,
    min_pair_fraction: float = 0.1,
    min_peak_distance_subaps: float = 1.0,
    edge_margin_subaps: int = 1,
    fit_half_width: int = 2,
    min_peak_fraction: float = 0.1,
    multi_layer_ratio: float = 0.5,
    separation_offsets: ArrayLike | None = None,
) -> WindEstimate:
    """Wind velocity from covariance maps (Perera et al. 2021, sec. 4).

    Parameters
    ----------
    maps : array_like, shape (n_lags, 2N - 1, 2N - 1)
        Covariance maps, centre = zero separation (:mod:`prex_ctrl.estimation.covariance.batch`).
    lags_frames : sequence of int
        Temporal offset of each map, frames.
    frame_rate_hz : float
        Frame rate, Hz.
    pitch_m : float
        Subaperture pitch on the pupil, m.
    zero_lag_variance : float, optional
        Slope variance, (m/m)^2, for the "low signal" test and the strengths;
        taken from a dt = 0 map when one is given.  0 means constant slopes:
        "no peak".
    counts : array_like, shape like ``maps``, optional
        Contributing pairs per pixel (``return_counts`` of the map builders).
        Pixels with fewer than ``min_pair_fraction`` of the most are left out,
        so the map's "edge" is the rim of its reliable part: with few pairs
        (the outer ring has ~1 % of the centre's) a slow layer's map reaches
        0.8-0.9 of the variance there by chance.  Without counts the edge is
        the rim of the finite part.
    min_pair_fraction : float
        See ``counts``.
    min_peak_distance_subaps : float
        A peak closer to the centre is dome seeing or a too slow layer.
    edge_margin_subaps : int
        Peaks within this many pixels of the rim of the (reliable) map are rejected.
    fit_half_width : int
        The Gaussian is fitted on a (2 h + 1)^2 window around the peak.
    min_peak_fraction : float
        Minimum peak height relative to ``zero_lag_variance``.
    multi_layer_ratio : float
        A second moving peak this strong relative to the first, confirmed at
        another offset, flags "multiple strong layers".
    separation_offsets : array_like, shape (2, 2N - 1, 2N - 1), optional
        True minus grid separation (dx, dy) of each map pixel, subapertures
        (:func:`prex_ctrl.estimation.covariance.separation_offsets`): the peak is then
        located in true separations, which removes the bias of partly lit
        subapertures.  Default: the grid.

    Returns
    -------
    WindEstimate
    """
    images = np.asarray(maps, dtype=np.float64)
    if images.ndim != 3 or images.shape[1] != images.shape[2] or images.shape[1] % 2 != 1:
        raise ValueError(f"maps: expected shape (n_lags, 2N - 1, 2N - 1), got {images.shape}")
    lags = check_lags(lags_frames)
    if lags.size != images.shape[0]:
        raise ValueError(f"lags_frames: expected {images.shape[0]} offsets (one per map), got {lags.size}")
    positive_finite(frame_rate_hz, "frame_rate_hz", "Hz")
    positive_finite(pitch_m, "pitch_m", "m")
    centre = (images.shape[1] - 1) // 2
    if separation_offsets is None:
        offsets = np.zeros((2,) + images.shape[1:])
    else:
        offsets = np.ascontiguousarray(separation_offsets, dtype=np.float64)
        if offsets.shape != (2,) + images.shape[1:] or not np.all(np.isfinite(offsets)):
            raise ValueError(
                f"separation_offsets: expected finite values of shape {(2,) + images.shape[1:]}, got {offsets.shape}"
            )
    if counts is not None:
        pairs = np.asarray(counts, dtype=np.float64)
        if pairs.shape != images.shape:
            raise ValueError(f"counts: expected shape {images.shape} (as maps), got {pairs.shape}")
        most = np.nanmax(pairs, axis=(1, 2), keepdims=True)
        images = np.where(pairs >= min_pair_fraction * most, images, np.nan)
    variance = zero_lag_variance
    if variance is None and np.any(lags == 0):
        variance = float(images[int(np.flatnonzero(lags == 0)[0]), centre, centre])
    scales = {"frame_rate": float(frame_rate_hz), "pitch": float(pitch_m)}
    if variance is not None and not variance > 0:  # constant or all-zero slopes
        fits = [LagFit(int(l), l / frame_rate_hz, QUALITY_NO_PEAK) for l in lags]
        return _no_wind(QUALITY_NO_PEAK, fits, float(variance), **scales)
    fits, maxima = [], {}
    for image, lag in zip(images, lags):
        if lag == 0:
            fits.append(LagFit(0, 0.0, QUALITY_TOO_CENTRAL))
            continue
        fit, maxima[int(lag)] = _analyse_lag(
            image, int(lag), frame_rate_hz, pitch_m, variance, int(edge_margin_subaps),
            float(min_peak_distance_subaps), int(fit_half_width), min_peak_fraction, multi_layer_ratio, offsets,
        )
        fits.append(fit)
    var_out = math.nan if variance is None else float(variance)
    fits = _confirm_layers(fits, maxima, multi_layer_ratio, centre)
    usable = [f for f in fits if f.quality in _USABLE]
    if not usable:
        moving = [f for f in fits if f.lag_frames > 0] or fits
        if all(f.quality == QUALITY_NO_PEAK for f in moving):
            return _no_wind(QUALITY_NO_PEAK, fits, var_out, **scales)
        longest = max(moving, key=lambda f: f.lag_frames)
        return _no_wind(longest.quality, fits, var_out, **scales)
    consistent = _consistent(usable, pitch_m)
    vx, vy, sx, sy = _combine(consistent, pitch_m)
    speed = math.hypot(vx, vy)
    direction = math.degrees(math.atan2(vy, vx)) % 360.0
    speed_err = math.sqrt((vx * sx) ** 2 + (vy * sy) ** 2) / speed if speed > 0 else math.hypot(sx, sy)
    direction_err = (
        math.degrees(math.sqrt((vy * sx) ** 2 + (vx * sy) ** 2) / speed**2) if speed > 0 else 180.0
    )
    # Offsets that disagree (a different layer strongest at different dt) also mean several layers.
    multiple = any(f.quality == QUALITY_MULTIPLE_LAYERS for f in usable) or len(consistent) < len(usable)
    quality = QUALITY_MULTIPLE_LAYERS if multiple else QUALITY_OK
    best = max(consistent, key=lambda f: f.lag_frames)
    layers = [{"speed_m_s": speed, "direction_deg": direction, "strength": best.strength}]
    image = images[[f.lag_frames for f in fits].index(best.lag_frames)]
    for dx, dy, strength in best.secondary:
        ok, fy, fx, _, _ = fit_peak(image, offsets, int(dy) + centre, int(dx) + centre, fit_half_width, 100)
        if ok:  # sub-subaperture position of the other layer too
            dy, dx = fy - centre, fx - centre
        ux, uy = dx * pitch_m / best.dt_s, dy * pitch_m / best.dt_s
        layers.append({
            "speed_m_s": math.hypot(ux, uy),
            "direction_deg": math.degrees(math.atan2(uy, ux)) % 360.0,
            "strength": strength,
        })
    layers[1:] = sorted(layers[1:], key=lambda layer: -layer["strength"] if np.isfinite(layer["strength"]) else 0)
    return WindEstimate(speed, direction, vx, vy, speed_err, direction_err, quality, layers,
                        tuple(fits), var_out, float(frame_rate_hz), float(pitch_m))


#: Longest temporal offset tried for a layer too slow for the default offsets, s.
SLOW_LAYER_MAX_LAG_S = 1.2


def estimate_wind(
    pol_slopes: ArrayLike,
    subap_mask: ArrayLike,
    frame_rate_hz: float,
    pitch_m: float,
    lags_frames: Sequence[int] | ArrayLike | None = None,
    *,
    binning: int | None = None,
    dtype: type = np.float32,
    max_speed_m_s: float = 25.0,
    min_pair_fraction: float = 0.1,
    min_peak_distance_subaps: float = 1.0,
    edge_margin_subaps: int = 1,
    fit_half_width: int = 2,
    min_peak_fraction: float = 0.1,
    multi_layer_ratio: float = 0.5,
    analysis_mask: ArrayLike | None = None,
    position_offsets: ArrayLike | None = None,
) -> WindEstimate:
    """Wind of the dominant layer from a block of POL slopes (Perera et al. 2021, sec. 4).

    Covariance maps (:func:`prex_ctrl.estimation.covariance.covariance_maps`) at
    several offsets, then :func:`fit_wind`.

    Parameters
    ----------
    pol_slopes : array_like, shape (T, 2, N, N)
        POL slopes, m/m; NaN marks missing subapertures.
    subap_mask : array_like of bool, shape (N, N)
        Valid subapertures.
    frame_rate_hz : float
        Frame rate, Hz.
    pitch_m : float
        Subaperture pitch on the pupil, m.
    lags_frames : sequence of int, optional
        Temporal offsets, frames, multiples of ``binning``; default
        :func:`default_lags` (up to 0.25 s); when those leave the peak too
        central, offsets up to a quarter of the data (at most
        :data:`SLOW_LAYER_MAX_LAG_S`) are tried before that verdict.
    binning : int, optional
        Frames averaged per block before the maps (cost / binning, same
        precision: :mod:`prex_ctrl.estimation.covariance.batch`); default
        :func:`default_binning` (4 for CIAO at 500 Hz), or with explicit
        offsets the largest block up to that which divides them all; 1 = the
        exact frame-by-frame estimator.
    dtype : {numpy.float32, numpy.float64}
        Precision of the map products (:func:`covariance_maps`): float32
        moves the peak by ~1e-6 subaperture and halves the cost.
    max_speed_m_s : float
        Fastest wind the default offsets and binning are designed for, m/s.
    min_pair_fraction, min_peak_distance_subaps, edge_margin_subaps : see :func:`fit_wind`
    fit_half_width, min_peak_fraction, multi_layer_ratio : see :func:`fit_wind`
    analysis_mask : array_like of bool, shape (N, N), optional
        Subset of ``subap_mask`` to form the maps from, e.g. the fully
        illuminated subapertures (:func:`prex_ctrl.estimation.subapertures.fully_illuminated_mask`):
        partly lit ones bias the speed by ~+1.5 % (see that module) unless
        ``position_offsets`` are given.
    position_offsets : array_like, shape (2, N, N), optional
        Effective position of each subaperture minus its grid position,
        (dx, dy) in subapertures: the lit-part centroids of
        :func:`prex_ctrl.estimation.subapertures.illuminated_centroids`.  The
        peak is then located in true separations
        (:func:`prex_ctrl.estimation.covariance.separation_offsets`), which removes
        the partial-illumination bias, so all valid subapertures can be used.

    Returns
    -------
    WindEstimate
        Velocity, errors and verdict; NaN velocity unless the verdict is
        "ok" or "multiple strong layers".  Strengths refer to the slope
        variance of the unbinned frames.
    """
    positive_finite(frame_rate_hz, "frame_rate_hz", "Hz")
    positive_finite(pitch_m, "pitch_m", "m")
    if binning is None:
        binning = choose_binning(frame_rate_hz, pitch_m, max_speed_m_s, lags_frames)
    default_offsets = lags_frames is None
    if lags_frames is None:
        n_frames = np.shape(pol_slopes)[0] if np.ndim(pol_slopes) == 4 else 0
        lags_frames = default_lags(frame_rate_hz, pitch_m, n_frames, binning=binning, max_speed_m_s=max_speed_m_s)
        if len(lags_frames) == 0 and n_frames:
            raise ValueError(f"pol_slopes: {n_frames} frames are too few for any temporal offset")
    if analysis_mask is not None:
        analysis_mask = np.asarray(analysis_mask, dtype=bool)
        if analysis_mask.shape != np.shape(subap_mask) or np.any(analysis_mask & ~np.asarray(subap_mask, bool)):
            raise ValueError("analysis_mask: expected a subset of subap_mask with its shape")
        pol_slopes = np.where(analysis_mask, pol_slopes, np.nan)
        subap_mask = analysis_mask
    offsets = None if position_offsets is None else separation_offsets(subap_mask, position_offsets)
    def estimate(lags):
        maps, counts, variance = batch_maps(pol_slopes, subap_mask, lags, binning, "auto", dtype)
        return fit_wind(
            maps, lags, frame_rate_hz, pitch_m, zero_lag_variance=variance, counts=counts,
            min_pair_fraction=min_pair_fraction, min_peak_distance_subaps=min_peak_distance_subaps,
            edge_margin_subaps=edge_margin_subaps, fit_half_width=fit_half_width,
            min_peak_fraction=min_peak_fraction, multi_layer_ratio=multi_layer_ratio,
            separation_offsets=offsets,
        )

    result = estimate(lags_frames)
    if default_offsets and result.quality == QUALITY_TOO_CENTRAL:
        # A slow layer: look again at offsets up to a quarter of the data (at most
        # SLOW_LAYER_MAX_LAG_S), so that it may move a subaperture; if it still
        # does not, the verdict stands.
        n_frames = np.shape(pol_slopes)[0]
        longest = min(SLOW_LAYER_MAX_LAG_S * frame_rate_hz, n_frames / 4)
        step = binning * max(1, int(longest / 6 / binning))
        slow_lags = np.arange(2, 7) * step
        slow_lags = slow_lags[slow_lags <= longest]
        if slow_lags.size and slow_lags.max() > max(lags_frames):
            slow = estimate(slow_lags)
            if slow.quality in _USABLE:
                result = slow
    elif default_offsets and result.quality in _USABLE:
        result = _refine_slow(result, estimate, np.shape(pol_slopes)[0], binning, max(lags_frames))
    return result


#: A layer whose peak moves less than this at the longest default offset is looked at again
#: at offsets that move it further, subapertures (:func:`_refine_slow`).
SLOW_REFINE_BELOW_SUBAPS = 2.0
#: Displacements the second look aims its offsets at, subapertures.
SLOW_REFINE_TARGET_SUBAPS = (1.0, 2.5)


def _refine_slow(result: WindEstimate, estimate, n_frames: int, binning: int, longest_lag: int) -> WindEstimate:
    """A second look at a slow layer, at offsets that move its peak 1-2.5 subapertures.

    The default offsets stop at the paper's dt = 0.25 s, where a 5 m/s layer
    has moved only ~1.4 subapertures of CIAO's 0.9 m, so that only one or two
    offsets clear the 1-subaperture "too central" bar and the velocity rests
    on a short displacement.  On the plant's 5 m/s runs, offsets reaching
    ~2.5 subapertures cut the speed scatter from 2.0 % to 1.3 % rms (15 runs of
    2 s).  The new offsets stay within a quarter of the data, so that >= 3/4
    of the frames pair, and the peak's strength is checked again as usual
    (a decorrelating layer fades below ``min_peak_fraction``); the second
    estimate replaces the first when it is "ok", or usable with the same verdict.  Costs a second set of maps,
    for slow layers only.
    """
    speed_subaps_per_frame = math.hypot(result.vx_m_s, result.vy_m_s) / result.pitch_m / result.frame_rate_hz
    if not speed_subaps_per_frame > 0 or speed_subaps_per_frame * longest_lag >= SLOW_REFINE_BELOW_SUBAPS:
        return result
    cap = (n_frames // 4 // binning) * binning
    low, high = (d / speed_subaps_per_frame for d in SLOW_REFINE_TARGET_SUBAPS)
    lags = np.unique(np.round(np.geomspace(low, high, 4) / binning).astype(np.int64) * binning)
    lags = lags[(lags >= binning) & (lags <= cap)]
    if lags.size < 2 or lags.max() <= longest_lag:
        return result
    second = estimate(lags)
    # Longer offsets may confirm a statistical bump as a second layer: "ok" is not given up for that.
    if second.quality == QUALITY_OK or (second.quality in _USABLE and second.quality == result.quality):
        return second
    return result
