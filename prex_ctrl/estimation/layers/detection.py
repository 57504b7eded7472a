"""Turbulent layers in spatio-temporal covariance maps: detection, tracking and triage.

Perera et al. (2021), sec. 4: under frozen flow, W(x, t + dt) = W(x - v dt, t),
every layer k of velocity v_k puts a peak of the POL-slope covariance map at
separation

    r_k(dt) = v_k dt / pitch        (subapertures; :mod:`prex_ctrl.estimation.covariance.batch`),

and, the slopes of an on-axis source being the same whatever the altitude,
every peak has the shape of the zero-offset map T_0 scaled by the layer's
share w_k of the slope variance:

    T_dt(d) = sum_k w_k T_0(d - r_k(dt))        (in expectation).

At dt = 0 all peaks sit at the centre and they separate as dt grows.  The
paper's figure 3 shows three layers (0/5/10 km, 5/10/15 m/s, 0/45/180 deg,
0.4/0.3/0.3); its sec. 4.2 sorts 576 CIAO datasets into "a clear single
dominant layer" (usable by P-REx) and "multiple strong turbulent layers"
(24 %), and discards "very slow turbulent layers" too.

Method
------
1. *Maps* at many offsets, longer than the single-wind default (up to
   0.48 s): the 5 and 10 m/s layers of figure 3 are |v1 - v2| dt = 7.4 dt m
   apart, only 2.0 subapertures (0.91 m) at the paper's 0.25 s but 3.9 at
   0.48 s.  The maps of several telescopes may be pooled (pair counts add):
   the same profile over more pupil area.
2. *Peaks per offset*: local maxima of the reliable part of the map (pixels
   with >= ``min_pair_fraction`` of the most pairs), not on its rim, above
   both ``min_peak_fraction`` of the variance and ``n_sigma`` times the
   noise floor sigma(d) = sigma_0 (C_max / C(d))^1/2, sigma_0 the robust
   (MAD) scatter of the count-weighted map (C(d) / C_max)^1/2 T(d) away from
   the peaks and the centre: a separation's statistical error falls as the
   square root of its pair count C(d).  Positions from a 3-point parabola.
3. *Tracks*: each peak at any offset is a velocity hypothesis u = r / dt
   that predicts where the layer must be at every other offset.  The
   peaks within ``match_radius_subaps`` of the predictions are associated,
   u refitted through the origin, u = sum dt r / sum dt^2, and the
   association repeated until stable.  The best-supported track (most
   offsets, then the largest summed height) is a layer if seen at
   >= ``min_lags`` offsets *and* travelling >= ``min_travel_subaps`` between
   them: a bump of the map's statistical structure that stays put is
   matched at neighbouring offsets too, but it does not travel.  Its peaks
   leave the pool; repeat.  Peaks within ``min_distance_subaps`` of the
   centre never join a track (paper sec. 4: dome seeing stays there).
4. *Deblending*: at every offset where a layer is resolved (predicted
   >= ``resolve_subaps``, ~2 sigma of the ~1-subaperture-wide peaks, from
   every other layer, >= ``min_distance_subaps`` from the centre, inside
   the reliable map), the heights of all peaks on the map (layers and
   unexplained strong peaks) are fitted linearly with shifted copies of
   T_0 plus a constant, the other peaks are subtracted, and the layer's
   position is fitted with a single Gaussian,
   :func:`prex_ctrl.estimation.wind_fit.fit_gaussian_2d` (the paper's sub-subaperture
   method), three rounds.  Subtracting whole template peaks matters: the
   slope covariance falls off over several subapertures, and the wing of
   a neighbour 3-4 subapertures away otherwise pulls a Gaussian fit
   towards it by 0.1-0.2 subaperture (a 5 % bias of the 5 m/s layer of
   figure 3).  Without a zero-offset map the layers within
   ``group_radius_subaps`` are fitted jointly as Gaussians on a sloping
   plane (:func:`prex_ctrl.estimation.gaussian_fit.fit_gaussians_2d`).  The velocity
   is the weighted least-squares fit through the origin of the fitted
   positions, per axis,

       v = pitch sum_l w_l dt_l r_l / sum_l w_l dt_l^2,   w_l = 1 / sigma_r,l^2,
       sigma_v = pitch (sum_l w_l dt_l^2)^(-1/2) max(1, chi2 / (n - 1))^1/2;

   the deblended velocities predict the peaks of a second pass.  The
   errors are formal: maps at neighbouring offsets share their data, so
   the scatter between independent data sets is ~2-3x larger.
5. *Strength*: the mean fitted height over the reference variance.  That
   is the noise-free slope variance, the zero-separation covariance one
   frame apart (white WFS noise does not correlate between frames; the
   turbulence moves ~0.03 subaperture in a 2 ms frame), when the slopes
   are given, else the zero-lag variance.  Relative strengths sum to 1
   over the moving layers and the static one.
6. *Static or slow layer*: a significant maximum within
   ``min_distance_subaps`` + ``min_travel_subaps`` of the centre at the
   longest offsets that no moving layer explains: within
   ``min_distance_subaps`` dome seeing (a layer slower than one
   subaperture per longest offset), beyond it a layer too slow to track
   (< 3.8 m/s for CIAO at 0.48 s).  It is reported apart
   (``static_layer``), not as a wind.  The per-subaperture temporal mean
   removal of the maps takes most of a nearly static layer's variance, so
   its strength is underestimated (0.2 m/s, w = 0.4: ~0.2 over 10 s).

Triage ("single" / "multiple")
------------------------------
The paper (sec. 4.2) calls a profile usable when one layer dominates and
flags "multiple strong turbulent layers" when a second peak of comparable
strength crosses the map (figure 3: 0.4/0.3/0.3; figure 7: a 17 and a
4.3 m/s layer, both plainly visible).  "single" needs all of

- the strongest layer's strength >= ``min_dominant_strength`` = 0.6 of the
  variance: a lone frozen-flow layer peaks at ~0.9-1.0 of it (mean removal
  and finite data take the rest), so a strongest layer carrying less
  leaves most of the turbulence in layers that were not resolved - the
  single-layer assumption fails even when no rival was detected (with 2 s
  of one UT, figure 3's profile often shows one or two layers only);
- its share of everything found (moving and static) >= ``dominant_share``
  = 0.6: several weaker layers that together carry as much as the
  dominant one break the assumption too;
- the second strongest (or the static layer) < ``second_ratio`` = 0.5 of
  the strongest: the bar :func:`prex_ctrl.estimation.wind_fit.fit_wind` uses
  (``multi_layer_ratio``) for a "strong" second layer, so the verdicts
  agree; for two layers it is a share of 2/3.

Figure 3's profile (strongest 0.4, share 0.4, ratio 0.75) fails all three.
"none" means no moving layer was found.  For information the report gives
the fractional rms error of the piston rate of a single-velocity P-REx
(eq. 2) with the strongest layer's wind, for independent layers of
tip/tilt shares w_k (a static layer at v = 0):

    eps^2 = sum_{k>=2} w_k |v_k - v_1|^2 / sum_k w_k |v_k|^2.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import map_coordinates, spline_filter

from prex_ctrl.estimation.covariance import batch_maps, check_lags
from prex_ctrl.estimation.gaussian_fit import (
    DEFAULT_WIDTH_BOUNDS,
    fit_gaussian_2d,
    fit_gaussians_2d,
)
from prex_ctrl.estimation.wind_fit import (
    QUALITY_MULTIPLE_LAYERS,
    QUALITY_OK,
    WindEstimate,
    choose_binning,
    interior_mask,
    local_maxima,
)

__all__ = [
    "CLASSIFICATIONS",
    "CLASS_MULTIPLE",
    "CLASS_NONE",
    "CLASS_SINGLE",
    "LagPeaks",
    "LayerReport",
    "classify_wind",
    "default_layer_lags",
    "detect_layers",
    "detect_layers_from_maps",
    "fit_gaussians_2d",
]

CLASS_SINGLE = "single"
CLASS_MULTIPLE = "multiple"
CLASS_NONE = "none"
#: Verdicts of :class:`LayerReport`: one dominant moving layer, several strong ones, none found.
CLASSIFICATIONS = (CLASS_SINGLE, CLASS_MULTIPLE, CLASS_NONE)

# Longest default offset, s: a 5 m/s layer moves 2.6 subapertures of 0.91 m.
_MAX_LAG_S = 0.48
# Gaussian widths outside this range (subapertures) are not a layer's peak (~0.9-1.0 on 9x9).
_WIDTH_MIN, _WIDTH_MAX = DEFAULT_WIDTH_BOUNDS
# Floor of a fitted position error, subapertures: the fit's own error ignores that map
# residuals are correlated, and one lucky offset must not carry a whole track.
_POSITION_ERR_FLOOR = 0.03


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class LagPeaks:
    """The significant peaks of one covariance map (for plots and diagnostics).

    Attributes
    ----------
    lag_frames : int
        Temporal offset, frames.
    dt_s : float
        Temporal offset, s.
    x_subaps, y_subaps : tuple of float
        Peak separations (dx, dy), subapertures (3-point parabola), strongest first.
    strength : tuple of float
        Map value at each peak over the reference variance.
    layer : tuple of int
        Index into :attr:`LayerReport.layers` of the layer whose track each
        peak joined, -1 for none, -2 for the static layer.
    noise_floor : float
        sigma_0 of the module docstring, over the reference variance: the
        noise of a separation with the most pairs.
    fitted : tuple of tuple
        Deblended positions used for the velocities, ((layer, dx, dy,
        strength), ...), subapertures; includes offsets where a layer is
        resolved by the fit but was no local maximum of its own.
    """

    lag_frames: int
    dt_s: float
    x_subaps: tuple[float, ...] = ()
    y_subaps: tuple[float, ...] = ()
    strength: tuple[float, ...] = ()
    layer: tuple[int, ...] = ()
    noise_floor: float = math.nan
    fitted: tuple[tuple[int, float, float, float], ...] = ()

    def to_dict(self) -> dict:
        """Plain dict of lists."""
        return {
            "lag_frames": self.lag_frames,
            "dt_s": self.dt_s,
            "x_subaps": list(self.x_subaps),
            "y_subaps": list(self.y_subaps),
            "strength": list(self.strength),
            "layer": list(self.layer),
            "noise_floor": self.noise_floor,
            "fitted": [list(f) for f in self.fitted],
        }


@dataclass(frozen=True)
class LayerReport:
    """Turbulent layers found in covariance maps (Perera et al. 2021, sec. 4).

    Attributes
    ----------
    layers : list of dict
        Moving layers, strongest first, each ``{"speed_m_s", "direction_deg",
        "vx_m_s", "vy_m_s", "strength", "relative_strength", "n_lags_seen",
        "speed_err_m_s", "direction_err_deg"}``: m/s, degrees
        counter-clockwise from +x (WFS axes) in [0, 360); ``strength`` is
        the mean fitted peak height over the reference variance (~ the
        layer's share of the slope variance), ``relative_strength`` sums to
        1 over the layers and ``static_layer``; ``n_lags_seen`` counts the
        offsets in its velocity fit; the errors are formal 1-sigma
        (module docstring, step 4).
    classification : str
        One of :data:`CLASSIFICATIONS` (module docstring, triage).
    static_layer : dict or None
        ``{"strength", "relative_strength", "x_subaps", "y_subaps",
        "dome_seeing", "max_speed_m_s"}`` of a peak that stays near the
        centre at the longest offsets (step 6): ``dome_seeing`` when within
        ``min_distance_subaps``, else a layer too slow to track;
        ``max_speed_m_s`` is the fastest wind that stays that close.  None
        when there is none.
    dominant_share : float
        Strongest layer's relative strength (NaN without layers).
    second_ratio : float
        The second strongest (moving or static) over the strongest (0 alone).
    single_layer_error : float
        Fractional rms error of the piston rate with the strongest layer's
        wind only (module docstring); 0 with one layer.
    lags : tuple of LagPeaks
        Per-offset peaks, in the order of the offsets given.
    zero_lag_variance : float
        Slope variance (noise included), (m/m)^2.
    reference_variance : float
        The variance the strengths refer to, (m/m)^2 (module docstring, 5).
    frame_rate_hz, pitch_m : float
        The scales used.
    """

    layers: list[dict]
    classification: str
    static_layer: dict | None = None
    dominant_share: float = math.nan
    second_ratio: float = math.nan
    single_layer_error: float = math.nan
    lags: tuple[LagPeaks, ...] = ()
    zero_lag_variance: float = math.nan
    reference_variance: float = math.nan
    frame_rate_hz: float = math.nan
    pitch_m: float = math.nan

    @property
    def single(self) -> bool:
        """True when one moving layer dominates (P-REx's assumption holds)."""
        return self.classification == CLASS_SINGLE

    @property
    def multiple(self) -> bool:
        """True when several strong moving layers were found."""
        return self.classification == CLASS_MULTIPLE

    def to_dict(self) -> dict:
        """Plain, JSON-ready dict; NaN stays NaN."""
        return {
            "classification": self.classification,
            "layers": [dict(layer) for layer in self.layers],
            "static_layer": None if self.static_layer is None else dict(self.static_layer),
            "dominant_share": self.dominant_share,
            "second_ratio": self.second_ratio,
            "single_layer_error": self.single_layer_error,
            "zero_lag_variance": self.zero_lag_variance,
            "reference_variance": self.reference_variance,
            "frame_rate_hz": self.frame_rate_hz,
            "pitch_m": self.pitch_m,
            "lags": [lag.to_dict() for lag in self.lags],
        }


# --------------------------------------------------------------------------- defaults


def default_layer_lags(
    frame_rate_hz: float,
    pitch_m: float,
    n_frames: int,
    *,
    binning: int = 1,
    n_lags: int = 12,
    max_speed_m_s: float = 25.0,
    max_lag_s: float = _MAX_LAG_S,
) -> NDArray[np.int64]:
    """Evenly spaced offsets for layer detection, longer than the single-wind default.

    From the offset at which a ``max_speed_m_s`` layer moves 1.5
    subapertures to ``max_lag_s`` (0.48 s: a 5 m/s layer moves 2.6
    subapertures, 3.9 away from a 10 m/s one at 45 deg), capped at a quarter
    of the data; even spacing gives every layer several offsets where it is
    resolved.  Offsets are multiples of ``binning``.

    Returns
    -------
    ndarray of int64
        Increasing offsets in frames.
    """
    longest = min(max_lag_s * frame_rate_hz, n_frames / 4.0)
    shortest = min(1.5 * pitch_m / max_speed_m_s * frame_rate_hz, longest)
    lags = np.linspace(max(shortest, 1.0), max(longest, 1.0), n_lags)
    lags = np.unique(np.maximum(np.round(lags / binning), 1).astype(np.int64) * binning)
    return lags[lags < (n_frames // binning) * binning]


# --------------------------------------------------------------------------- per-offset peaks


def _parabola(lo: float, mid: float, hi: float) -> float:
    """Sub-pixel offset of a sampled maximum from a 3-point parabola, in [-0.5, 0.5]."""
    curv = lo - 2.0 * mid + hi
    if not (math.isfinite(curv) and curv < 0):
        return 0.0
    return max(-0.5, min(0.5, 0.5 * (lo - hi) / curv))


def _lag_peaks(image, counts_rel, variance, min_fraction, n_sigma, fit_floor):
    """Significant interior maxima of one (reliable-only) map and its noise floor.

    Returns (x, y, value, noise sigma_0, noise map); x, y relative to the centre.
    """
    size = image.shape[0]
    centre = (size - 1) // 2
    rows, cols, vals = local_maxima(image)
    keep = vals > 0
    rows, cols, vals = rows[keep], cols[keep], vals[keep]
    finite = np.isfinite(image)
    # Noise floor: count-normalised map away from the candidate peaks and the centre.
    yy, xx = np.mgrid[:size, :size]
    away = finite & (np.hypot(yy - centre, xx - centre) > 1.5)
    for r, c in zip(rows[vals >= fit_floor], cols[vals >= fit_floor]):
        away &= np.hypot(yy - r, xx - c) > 2.0
    normalised = image[away] * np.sqrt(counts_rel[away])
    sigma0 = 1.4826 * float(np.median(np.abs(normalised - np.median(normalised)))) if normalised.size > 8 else 0.0
    with np.errstate(divide="ignore"):
        noise = sigma0 / np.sqrt(np.where(finite, counts_rel, np.nan))
    interior = interior_mask(image, 1)
    xs, ys, hs = [], [], []
    for r, c, v in zip(rows.tolist(), cols.tolist(), vals.tolist()):
        if v < min_fraction * variance or v < n_sigma * noise[r, c] or not interior[r, c]:
            continue
        xs.append(c - centre + _parabola(image[r, c - 1], v, image[r, c + 1]))
        ys.append(r - centre + _parabola(image[r - 1, c], v, image[r + 1, c]))
        hs.append(v)
    return np.array(xs), np.array(ys), np.array(hs), sigma0, noise


# --------------------------------------------------------------------------- tracking


def _through_origin(dt: NDArray, x: NDArray, y: NDArray) -> tuple[float, float]:
    """Unweighted least squares r = u dt per axis: u = sum dt r / sum dt^2."""
    s = float(np.dot(dt, dt))
    return float(np.dot(dt, x)) / s, float(np.dot(dt, y)) / s


def _associate(ux, uy, px, py, pdt, plag, pool, tol):
    """Per offset, the pooled peak nearest to the prediction u dt within ``tol`` (an array per peak)."""
    dist = np.hypot(px - ux * pdt, py - uy * pdt)
    ok = pool & (dist <= tol)
    members = []
    for lag in np.unique(plag[ok]):
        idx = np.flatnonzero(ok & (plag == lag))
        members.append(int(idx[np.argmin(dist[idx])]))
    return np.array(sorted(members), dtype=np.int64)


def _find_tracks(px, py, pdt, plag, ph, movable, tol, min_lags, min_travel, min_seed):
    """Greedy search for tracks r = u dt through the origin (module docstring, step 3).

    Returns a list of (ux, uy, member indices), subapertures per second, best first.
    """
    pool = movable.copy()
    tracks = []
    while np.count_nonzero(pool) >= min_lags:
        best, best_score = None, None
        seeds = np.flatnonzero(pool & (np.hypot(px, py) >= min_seed))
        for s in seeds:
            ux, uy = px[s] / pdt[s], py[s] / pdt[s]
            # The seed's own position error grows with dt' / dt at the other offsets.
            members = _associate(ux, uy, px, py, pdt, plag, pool, tol * np.maximum(1.0, pdt / pdt[s]))
            for _ in range(5):
                if members.size == 0:
                    break
                ux, uy = _through_origin(pdt[members], px[members], py[members])
                again = _associate(ux, uy, px, py, pdt, plag, pool, tol)
                if np.array_equal(again, members):
                    break
                members = again
            if members.size < min_lags:
                continue
            travel = math.hypot(ux, uy) * float(pdt[members].max() - pdt[members].min())
            if travel < min_travel:
                continue
            score = (members.size, float(ph[members].sum()))
            if best_score is None or score > best_score:
                best, best_score = (ux, uy, members), score
        if best is None:
            break
        tracks.append(best)
        pool[best[2]] = False
    return tracks


# --------------------------------------------------------------------------- deblending


def _fit_group(image, centres, half, plane):
    """Joint Gaussian fit of the peaks predicted at ``centres`` [(x, y), ...] (map pixels).

    The window is the union of the (2 half + 1)^2 boxes around the rounded
    centres, finite pixels only; K > 1 peaks sit on a plane (the wings of
    their neighbours), a lone one on a constant.  Returns (positions (K, 2)
    in map pixels, their errors (K, 2), amplitudes (K,), heights (K,):
    amplitude plus the background under the peak), or None when the fit
    fails or the window is too small.
    """
    size = image.shape[0]
    take = np.zeros(image.shape, dtype=bool)
    for cx, cy in centres:
        r, c = round(float(cy)), round(float(cx))
        take[max(0, r - half) : r + half + 1, max(0, c - half) : c + half + 1] = True
    take &= np.isfinite(image)
    rows, cols = np.nonzero(take)
    z = image[rows, cols]
    k = len(centres)
    plane = plane and k > 1
    if z.size <= 5 * k + 3 + 2 * plane:
        return None
    # Centred coordinates: the constant and the plane do not trade off.
    xm, ym = float(cols.mean()), float(rows.mean())
    x, y = cols - xm, rows - ym
    low = float(z.min())
    p0 = []
    for cx, cy in centres:
        r = min(max(round(float(cy)), 0), size - 1)
        c = min(max(round(float(cx)), 0), size - 1)
        peak = image[r, c] if np.isfinite(image[r, c]) else float(z.max())
        p0 += [max(peak - low, 1e-3 * abs(peak) + 1e-30), cx - xm, cy - ym, 1.0, 1.0]
    p0.append(low)
    if k == 1:  # a lone peak: the project's single-Gaussian fit
        params, cov, ok = fit_gaussian_2d(x, y, z, p0)
    else:
        params, cov, ok = fit_gaussians_2d(x, y, z, p0 + [0.0, 0.0] if plane else p0, plane=plane)
    if not (ok and np.all(np.isfinite(params))):
        return None
    p = params[: 5 * k].reshape(k, 5)
    if np.any(p[:, 3:5] < _WIDTH_MIN) or np.any(p[:, 3:5] > _WIDTH_MAX):
        return None
    background = params[5 * k] + (params[5 * k + 1] * p[:, 1] + params[5 * k + 2] * p[:, 2] if plane else 0.0)
    errors = np.sqrt(np.maximum(np.stack([np.diag(cov)[1 : 5 * k : 5], np.diag(cov)[2 : 5 * k : 5]], 1), 0.0))
    positions = p[:, 1:3] + (xm, ym)
    return positions, errors, p[:, 0], p[:, 0] + background


def _deblend(images, interiors, lag_dt, velocities, extra, tol, min_distance, resolve, group_radius, half,
             plane=True):
    """Fitted positions of every layer at every offset where it is resolved (step 4).

    Parameters are per-offset images (NaN outside the reliable map), their
    interior masks, dt, the layers' velocities (subapertures / s), and per
    offset the unexplained strong peaks [(x, y), ...] to fit as nuisances.

    Returns a list per layer of (lag index, x, y, sigma_x, sigma_y, height)
    tuples, positions relative to the centre, subapertures.
    """
    n_layers = len(velocities)
    out: list[list[tuple]] = [[] for _ in range(n_layers)]
    if n_layers == 0:
        return out
    u = np.array(velocities, dtype=float).reshape(n_layers, 2)
    for li, (image, interior, dt) in enumerate(zip(images, interiors, lag_dt)):
        size = image.shape[0]
        centre = (size - 1) // 2
        pred = u * dt
        gap = np.hypot(pred[:, None, 0] - pred[None, :, 0], pred[:, None, 1] - pred[None, :, 1])
        np.fill_diagonal(gap, np.inf)
        usable = np.hypot(pred[:, 0], pred[:, 1]) >= min_distance
        for k in range(n_layers):
            r, c = round(float(pred[k, 1])) + centre, round(float(pred[k, 0])) + centre
            usable[k] &= 0 <= r < size and 0 <= c < size and bool(interior[r, c]) and gap[k].min() >= resolve
        # Groups: layers (usable or not: an unusable neighbour still blends) within group_radius.
        near = gap <= group_radius
        done = np.zeros(n_layers, dtype=bool)
        for k in np.flatnonzero(usable):
            if done[k]:
                continue
            group, frontier = {int(k)}, [int(k)]
            while frontier:
                j = frontier.pop()
                for m in np.flatnonzero(near[j]):
                    if int(m) not in group:
                        group.add(int(m))
                        frontier.append(int(m))
            members = sorted(group)
            done[members] = True
            if any(not usable[m] for m in members):
                # A blend with a layer that cannot be fitted (too close to another or the
                # centre, or off the map) biases every position in the group: drop them.
                continue
            centres = [(pred[m, 0] + centre, pred[m, 1] + centre) for m in members]
            for ex, ey in extra[li]:
                near_group = min(math.hypot(ex - pred[m, 0], ey - pred[m, 1]) for m in members) <= group_radius
                if near_group and np.hypot(pred[:, 0] - ex, pred[:, 1] - ey).min() >= resolve:
                    centres.append((ex + centre, ey + centre))
            fit = _fit_group(image, centres, half, plane)
            if fit is None:
                continue
            positions, errors, amplitudes, heights = fit
            for j, m in enumerate(members):
                fx, fy = positions[j, 0] - centre, positions[j, 1] - centre
                if amplitudes[j] <= 0 or math.hypot(fx - pred[m, 0], fy - pred[m, 1]) > tol:
                    continue
                sx = max(float(errors[j, 0]), _POSITION_ERR_FLOOR)
                sy = max(float(errors[j, 1]), _POSITION_ERR_FLOOR)
                out[m].append((li, fx, fy, sx, sy, float(heights[j])))
    return out


def _shifted(template, x, y, rows, cols):
    """template(d - r) at the map pixels (rows, cols) for a peak at r = (x, y) (map pixels).

    Cubic-spline interpolation (the template is prefiltered once, outside);
    zero beyond the template's reliable part.
    """
    centre = (template.shape[0] - 1) // 2
    coords = np.vstack([rows - (y - centre), cols - (x - centre)])
    return map_coordinates(template, coords, order=3, mode="constant", cval=0.0, prefilter=False)


def _deblend_template(images, interiors, lag_dt, velocities, extra, template, tol, min_distance, resolve,
                      half, n_iter=3):
    """Fitted positions with the neighbours' peaks subtracted (step 4, template form).

    For frozen flow the map at offset dt is, in expectation,
    T_dt(d) = sum_k a_k T_0(d - r_k) / T_0(0): every layer's peak has the
    shape of the zero-offset map, wings included.  At each offset, from the
    current positions r_k: the heights a_k and a constant by linear least
    squares on the union of the peaks' windows, then each layer's position
    by a single Gaussian fit (:func:`prex_ctrl.estimation.wind_fit.fit_gaussian_2d`)
    on the map minus the other peaks; ``n_iter`` times.  The slowly falling
    wing of a neighbour 3-4 subapertures away otherwise pulls a Gaussian fit
    towards it by ~0.1-0.2 subaperture.

    ``template`` is the spline-prefiltered zero-offset map normalised to 1 at
    its centre (0 outside its reliable part).  Returns what :func:`_deblend` returns.
    """
    n_layers = len(velocities)
    out: list[list[tuple]] = [[] for _ in range(n_layers)]
    if n_layers == 0:
        return out
    u = np.array(velocities, dtype=float).reshape(n_layers, 2)
    for li, (image, interior, dt) in enumerate(zip(images, interiors, lag_dt)):
        size = image.shape[0]
        centre = (size - 1) // 2
        finite = np.isfinite(image)
        pred = u * dt
        gap = np.hypot(pred[:, None, 0] - pred[None, :, 0], pred[:, None, 1] - pred[None, :, 1])
        np.fill_diagonal(gap, np.inf)
        pixel = np.rint(pred[:, ::-1]).astype(int) + centre  # (row, col)
        inside = np.all((pixel >= 0) & (pixel < size), axis=1)
        on_map = inside.copy()
        on_map[inside] = finite[pixel[inside, 0], pixel[inside, 1]]
        usable = inside & (np.hypot(pred[:, 0], pred[:, 1]) >= min_distance) & (gap.min(axis=1) >= resolve)
        usable[inside] &= interior[pixel[inside, 0], pixel[inside, 1]]
        if not usable.any():
            continue
        # Components: every layer on the map (fitted or not: its peak is there) and the
        # unexplained strong peaks; positions in map pixels.
        comp = [(pred[k, 0] + centre, pred[k, 1] + centre) for k in range(n_layers) if on_map[k]]
        layer_of = [k for k in range(n_layers) if on_map[k]]
        # A stray peak near a layer's prediction is that layer's, not another component.
        comp += [(ex + centre, ey + centre) for ex, ey in extra[li]
                 if np.hypot(pred[:, 0] - ex, pred[:, 1] - ey).min() >= resolve]
        comp = np.array(comp, dtype=float)
        take = np.zeros(image.shape, dtype=bool)
        for cx, cy in comp:
            r, c = round(float(cy)), round(float(cx))
            take[max(0, r - half) : r + half + 1, max(0, c - half) : c + half + 1] = True
        take &= finite
        rows, cols = np.nonzero(take)
        z = image[rows, cols]
        grid_r, grid_c = np.nonzero(finite)
        result = {}
        for _ in range(n_iter):
            basis = np.column_stack([_shifted(template, cx, cy, rows, cols) for cx, cy in comp] + [np.ones(z.size)])
            amps = np.linalg.lstsq(basis, z, rcond=None)[0]
            full = [_shifted(template, cx, cy, grid_r, grid_c) * a for (cx, cy), a in zip(comp, amps[:-1])]
            moved = False
            for j, k in enumerate(layer_of):
                if not usable[k]:
                    continue
                cleaned = image.copy()
                cleaned[grid_r, grid_c] -= sum(f for m, f in enumerate(full) if m != j)
                r0, c0 = round(float(comp[j, 1])), round(float(comp[j, 0]))
                wr, wc = np.mgrid[max(0, r0 - half) : r0 + half + 1, max(0, c0 - half) : c0 + half + 1]
                ok_px = finite[wr, wc]
                if np.count_nonzero(ok_px) <= 8:
                    continue
                wz = cleaned[wr, wc][ok_px]
                params, cov, ok = fit_gaussian_2d((wc[ok_px] - c0).astype(float), (wr[ok_px] - r0).astype(float), wz)
                if not (ok and np.all(np.isfinite(params)) and params[0] > 0
                        and _WIDTH_MIN <= params[3] <= _WIDTH_MAX and _WIDTH_MIN <= params[4] <= _WIDTH_MAX):
                    result.pop(k, None)
                    continue
                fx, fy = c0 + params[1], r0 + params[2]
                if math.hypot(fx - centre - pred[k, 0], fy - centre - pred[k, 1]) > tol:
                    result.pop(k, None)
                    continue
                moved |= math.hypot(fx - comp[j, 0], fy - comp[j, 1]) > 1e-3
                comp[j] = fx, fy
                sx = max(math.sqrt(max(cov[1, 1], 0.0)), _POSITION_ERR_FLOOR)
                sy = max(math.sqrt(max(cov[2, 2], 0.0)), _POSITION_ERR_FLOOR)
                result[k] = (li, fx - centre, fy - centre, sx, sy, float(amps[j]))
            if not moved:
                break
        for k, row in result.items():
            out[k].append(row)
    return out


def _weighted_velocity(dt, pos, err) -> tuple[float, float]:
    """Weighted LSQ through the origin for one axis: (u, sigma_u), chi2-inflated."""
    w = 1.0 / err**2
    sw = float(np.sum(w * dt * dt))
    u = float(np.sum(w * dt * pos)) / sw
    sigma = 1.0 / math.sqrt(sw)
    if dt.size > 1:
        chi2 = float(np.sum(w * (pos - u * dt) ** 2)) / (dt.size - 1)
        sigma *= math.sqrt(max(chi2, 1.0))
    return u, sigma


# --------------------------------------------------------------------------- public API


def detect_layers_from_maps(
    maps: ArrayLike,
    counts: ArrayLike,
    lags_frames: Sequence[int] | ArrayLike,
    frame_rate_hz: float,
    pitch_m: float,
    *,
    zero_lag_variance: float | None = None,
    reference_variance: float | None = None,
    min_pair_fraction: float = 0.1,
    min_peak_fraction: float = 0.1,
    n_sigma: float = 5.0,
    min_distance_subaps: float = 1.0,
    match_radius_subaps: float = 0.6,
    min_lags: int = 3,
    min_travel_subaps: float = 1.0,
    resolve_subaps: float = 2.0,
    group_radius_subaps: float = 4.0,
    fit_half_width: int = 2,
    dominant_share: float = 0.6,
    second_ratio: float = 0.5,
    min_dominant_strength: float = 0.6,
) -> LayerReport:
    """Layers, their winds and strengths from covariance maps (module docstring).

    Parameters
    ----------
    maps : array_like, shape (n_lags, 2N - 1, 2N - 1)
        Covariance maps, (m/m)^2, centre = zero separation
        (:func:`prex_ctrl.estimation.covariance.covariance_maps`).
    counts : array_like, shape like ``maps``
        Contributing pairs per pixel (``return_counts``); pooled maps of
        several telescopes: the summed counts.
    lags_frames : sequence of int
        Temporal offset of each map, frames; a 0 offset gives the variance.
    frame_rate_hz : float
        Frame rate, Hz.
    pitch_m : float
        Subaperture pitch on the pupil, m.
    zero_lag_variance : float, optional
        Slope variance, (m/m)^2; default: the centre of the dt = 0 map.
    reference_variance : float, optional
        Variance the strengths refer to (e.g. noise removed); default
        ``zero_lag_variance``.
    min_pair_fraction : float
        Pixels with fewer pairs than this fraction of the most are left out.
    min_peak_fraction : float
        A peak below this fraction of the reference variance is not a layer.
    n_sigma : float
        A peak must also exceed this many times the local noise floor.
    min_distance_subaps : float
        Closer to the centre a peak is dome seeing or a too slow layer
        (paper sec. 4), never part of a moving track.
    match_radius_subaps : float
        A peak belongs to a track when within this distance of its prediction.
    min_lags : int
        Offsets at which a track must be seen to be a layer.
    min_travel_subaps : float
        Distance a track must move between its first and last offset.
    resolve_subaps : float
        Layers predicted closer than this at an offset are not fitted there.
    group_radius_subaps : float
        Layers predicted within this distance are fitted jointly.
    fit_half_width : int
        Each peak contributes a (2 h + 1)^2 window to its fit.
    dominant_share, second_ratio, min_dominant_strength : float
        Triage thresholds (module docstring).

    Returns
    -------
    LayerReport

    Notes
    -----
    With a dt = 0 map among ``maps`` its shape is the peak template of the
    deblending (step 4); without one the layers are deblended as Gaussians
    on a plane, which leaves ~2x the blending bias.
    """
    images = np.array(maps, dtype=np.float64)
    if images.ndim != 3 or images.shape[1] != images.shape[2] or images.shape[1] % 2 != 1:
        raise ValueError(f"maps: expected shape (n_lags, 2N - 1, 2N - 1), got {images.shape}")
    pairs = np.asarray(counts, dtype=np.float64)
    if pairs.shape != images.shape:
        raise ValueError(f"counts: expected shape {images.shape} (as maps), got {pairs.shape}")
    lags = check_lags(lags_frames)
    if lags.size != images.shape[0]:
        raise ValueError(f"lags_frames: expected {images.shape[0]} offsets (one per map), got {lags.size}")
    for name, value in (("frame_rate_hz", frame_rate_hz), ("pitch_m", pitch_m)):
        if not (value > 0 and math.isfinite(value)):
            raise ValueError(f"{name}: expected a positive number, got {value!r}")
    if int(min_lags) < 2:
        raise ValueError(f"min_lags: a track needs at least 2 offsets, got {min_lags!r}")
    centre = (images.shape[1] - 1) // 2
    variance = zero_lag_variance
    if variance is None and np.any(lags == 0):
        variance = float(images[int(np.flatnonzero(lags == 0)[0]), centre, centre])
    if variance is None:
        raise ValueError("zero_lag_variance: required when no map has a zero offset")
    reference = variance if reference_variance is None else reference_variance
    scales = {"frame_rate_hz": float(frame_rate_hz), "pitch_m": float(pitch_m)}
    moving_lags = np.flatnonzero(lags > 0)
    if not (reference > 0 and math.isfinite(reference)) or moving_lags.size == 0:
        empty = tuple(LagPeaks(int(l), l / frame_rate_hz) for l in lags)
        return LayerReport([], CLASS_NONE, lags=empty, zero_lag_variance=float(variance),
                           reference_variance=float(reference), **scales)

    # Step 2: peaks per offset on the reliable part of each map.
    most = np.nanmax(pairs, axis=(1, 2), keepdims=True)
    rel = np.where(most > 0, pairs / np.where(most > 0, most, 1.0), 0.0)
    images = np.where(rel >= min_pair_fraction, images, np.nan)
    dts = lags / float(frame_rate_hz)
    interiors = [interior_mask(img, 1) for img in images]
    per_lag = {}
    for li in moving_lags:
        per_lag[int(li)] = _lag_peaks(images[li], rel[li], reference, min_peak_fraction, n_sigma,
                                      min_peak_fraction * reference)
    index = [(li, j) for li in per_lag for j in range(per_lag[li][0].size)]
    px = np.array([per_lag[li][0][j] for li, j in index])
    py = np.array([per_lag[li][1][j] for li, j in index])
    ph = np.array([per_lag[li][2][j] for li, j in index]) / reference
    plag = np.array([li for li, _ in index], dtype=np.int64)
    pdt = dts[plag] if plag.size else np.zeros(0)
    radius = np.hypot(px, py)

    # Step 3: tracks through the origin.
    tracks = _find_tracks(px, py, pdt, plag, ph, radius >= min_distance_subaps, match_radius_subaps,
                          int(min_lags), min_travel_subaps, max(1.5, min_distance_subaps))

    # Step 4: deblended positions, twice (the first refines the predictions of the second).
    velocities = [(ux, uy) for ux, uy, _ in tracks]
    assigned = np.full(px.size, -1, dtype=np.int64)
    for k, (_, _, members) in enumerate(tracks):
        assigned[members] = k
    strong = (assigned < 0) & (radius >= min_distance_subaps)
    extra = {li: [] for li in range(lags.size)}
    for i in np.flatnonzero(strong):
        extra[int(plag[i])].append((float(px[i]), float(py[i])))
    # A static or slow layer's peak (step 6) is on every map, near r_s dt / dt_s: fit it too.
    slow_radius = min_distance_subaps + min_travel_subaps
    static = _static_layer(per_lag, moving_lags, dts, velocities, reference, min_distance_subaps, slow_radius,
                           match_radius_subaps, pitch_m)
    if static is not None:
        for li in moving_lags:
            scale = dts[li] / dts[static["_lag"]]
            extra[int(li)].append((static["x_subaps"] * scale, static["y_subaps"] * scale))
    template = None
    zero = np.flatnonzero(lags == 0)
    if zero.size and images[zero[0], centre, centre] > 0:
        shape = np.nan_to_num(images[zero[0]], nan=0.0)
        # WFS noise sits on the centre pixel only: the noise-free variance goes there.
        shape[centre, centre] = min(shape[centre, centre], reference)
        template = spline_filter(shape / shape[centre, centre], order=3)
    fits: list[list[tuple]] = [[] for _ in tracks]
    for _ in range(2):
        if template is not None:
            fits = _deblend_template(images, interiors, dts, velocities, extra, template, match_radius_subaps,
                                     min_distance_subaps, resolve_subaps, int(fit_half_width))
        else:
            fits = _deblend(images, interiors, dts, velocities, extra, match_radius_subaps,
                            min_distance_subaps, resolve_subaps, group_radius_subaps, int(fit_half_width))
        new = []
        for k, rows in enumerate(fits):
            if len(rows) >= 2:
                arr = np.array(rows)
                t = dts[arr[:, 0].astype(int)]
                new.append((_weighted_velocity(t, arr[:, 1], arr[:, 3])[0],
                            _weighted_velocity(t, arr[:, 2], arr[:, 4])[0]))
            else:
                new.append(velocities[k])
        velocities = new

    # Layers: velocity, errors, strength.
    layers = []
    for k, (ux, uy, members) in enumerate(tracks):
        rows = fits[k]
        if len(rows) >= 2:
            arr = np.array(rows)
            t = dts[arr[:, 0].astype(int)]
            ux, sx = _weighted_velocity(t, arr[:, 1], arr[:, 3])
            uy, sy = _weighted_velocity(t, arr[:, 2], arr[:, 4])
            heights = arr[:, 5] / reference
            n_seen = len(rows)
        else:  # not resolved anywhere: the track's parabola positions, unweighted
            t = pdt[members]
            err = np.full(members.size, 0.25)
            ux, sx = _weighted_velocity(t, px[members], err)
            uy, sy = _weighted_velocity(t, py[members], err)
            heights = ph[members]
            n_seen = int(members.size)
        vx, vy, ex, ey = ux * pitch_m, uy * pitch_m, sx * pitch_m, sy * pitch_m
        speed = math.hypot(vx, vy)
        layers.append({
            "speed_m_s": speed,
            "direction_deg": math.degrees(math.atan2(vy, vx)) % 360.0,
            "vx_m_s": vx,
            "vy_m_s": vy,
            "strength": float(np.mean(heights)),
            "relative_strength": math.nan,
            "n_lags_seen": int(n_seen),
            "speed_err_m_s": math.sqrt((vx * ex) ** 2 + (vy * ey) ** 2) / speed,
            "direction_err_deg": math.degrees(math.sqrt((vy * ex) ** 2 + (vx * ey) ** 2) / speed**2),
            "_track": k,
        })
    layers.sort(key=lambda layer: -layer["strength"])
    order = {layer.pop("_track"): rank for rank, layer in enumerate(layers)}
    # Step 6 again, with the deblended winds.
    static = _static_layer(per_lag, moving_lags, dts, [(l["vx_m_s"] / pitch_m, l["vy_m_s"] / pitch_m)
                           for l in layers], reference, min_distance_subaps, slow_radius,
                           match_radius_subaps, pitch_m)

    # Relative strengths over everything found: a static or slow layer's tip/tilt is in
    # what P-REx multiplies by the wind too, so it counts against the dominant one.
    total = sum(layer["strength"] for layer in layers) + (static["strength"] if static else 0.0)
    for layer in layers:
        layer["relative_strength"] = layer["strength"] / total if total > 0 else math.nan
    if static is not None:
        static["relative_strength"] = static["strength"] / total if total > 0 else math.nan

    # Triage.
    if not layers:
        classification, share, ratio, error = CLASS_NONE, math.nan, math.nan, math.nan
    else:
        s = [layer["strength"] for layer in layers]
        share = s[0] / total if total > 0 else math.nan
        rival = max(s[1] if len(s) > 1 else 0.0, static["strength"] if static else 0.0)
        ratio = rival / s[0]
        single = s[0] >= min_dominant_strength and share >= dominant_share and ratio < second_ratio
        classification = CLASS_SINGLE if single else CLASS_MULTIPLE
        # A static layer moves at ~0 but its tip/tilt is in what P-REx multiplies by v_1 too.
        winds = [(l["strength"], l["vx_m_s"], l["vy_m_s"]) for l in layers]
        if static is not None:
            winds.append((static["strength"], 0.0, 0.0))
        v1x, v1y = winds[0][1], winds[0][2]
        num = sum(w * ((vx - v1x) ** 2 + (vy - v1y) ** 2) for w, vx, vy in winds[1:])
        den = sum(w * (vx * vx + vy * vy) for w, vx, vy in winds)
        error = math.sqrt(num / den) if den > 0 else math.nan

    # Per-offset records for plots.
    lag_records = []
    for li, lag in enumerate(lags):
        if li not in per_lag:
            lag_records.append(LagPeaks(int(lag), float(dts[li])))
            continue
        sel = np.flatnonzero(plag == li)
        tags = []
        for i in sel:
            if assigned[i] >= 0:
                tags.append(order[int(assigned[i])])
            elif static is not None and li == static["_lag"] and (px[i], py[i]) == (static["x_subaps"], static["y_subaps"]):
                tags.append(-2)
            else:
                tags.append(-1)
        fitted = tuple(
            (order[k], float(r[1]), float(r[2]), float(r[5] / reference))
            for k in range(len(tracks)) for r in fits[k] if r[0] == li
        )
        lag_records.append(LagPeaks(
            int(lag), float(dts[li]), tuple(px[sel].tolist()), tuple(py[sel].tolist()),
            tuple(ph[sel].tolist()), tuple(tags), float(per_lag[li][3] / reference), tuple(sorted(fitted)),
        ))
    if static is not None:
        static.pop("_lag")
    return LayerReport(
        layers, classification, static, share, ratio, error, tuple(lag_records),
        float(variance), float(reference), **scales,
    )


def _static_layer(per_lag, moving_lags, dts, velocities, reference, min_distance, slow_radius, tol, pitch_m):
    """A peak near the centre at the longest offsets that no moving layer explains (step 6), or None.

    Seen within ``slow_radius`` of the centre at the longest offset and at
    >= 2 of the 3 longest (when there are that many); a moving layer
    predicted within ``tol`` of it explains it.  Within ``min_distance`` it
    is dome seeing (or a layer too slow to move a subaperture); out to
    ``slow_radius`` a layer too slow to be tracked (step 3 needs it to
    reach ``min_distance`` and then travel ``min_travel_subaps``).
    """
    longest = sorted(moving_lags.tolist(), key=lambda li: dts[li])[-3:]
    found = []
    for li in longest:
        xs, ys, hs = per_lag[li][:3]
        hits = [
            i for i in np.flatnonzero(np.hypot(xs, ys) < slow_radius)
            if not any(math.hypot(xs[i] - ux * dts[li], ys[i] - uy * dts[li]) <= tol for ux, uy in velocities)
        ]
        if hits:
            i = max(hits, key=lambda i: hs[i])
            found.append((li, float(xs[i]), float(ys[i]), float(hs[i] / reference)))
    if not found or found[-1][0] != longest[-1] or len(found) < min(2, len(longest)):
        return None
    li, x, y, _ = found[-1]
    radius = math.hypot(x, y)
    return {
        "strength": float(np.mean([f[3] for f in found])),
        "x_subaps": x,
        "y_subaps": y,
        "dome_seeing": radius < min_distance,
        # The fastest wind that stays this close at the longest offset.
        "max_speed_m_s": (min_distance if radius < min_distance else slow_radius) * pitch_m / float(dts[li]),
        "_lag": li,
    }


def _as_telescopes(pol_slopes) -> list[NDArray[np.float64]]:
    """(T, 2, N, N), (n_tel, T, 2, N, N) or a sequence of (T_i, 2, N, N) -> list of arrays."""
    if isinstance(pol_slopes, np.ndarray) and pol_slopes.ndim == 4:
        return [pol_slopes]
    if isinstance(pol_slopes, np.ndarray) and pol_slopes.ndim == 5:
        return list(pol_slopes)
    if isinstance(pol_slopes, (list, tuple)):
        if len(pol_slopes) == 0:
            raise ValueError("pol_slopes: an empty sequence")
        arrays = [np.asarray(p) for p in pol_slopes]
        if all(a.ndim == 4 for a in arrays):
            return arrays
    arr = np.asarray(pol_slopes)
    if arr.ndim == 4:
        return [arr]
    if arr.ndim == 5:
        return list(arr)
    raise ValueError(f"pol_slopes: expected (T, 2, N, N), (n_tel, T, 2, N, N) or a list of (T, 2, N, N), "
                     f"got shape {arr.shape}")


@njit(cache=True)
def _one_frame_sums(pol, iy, ix):
    """(sum, pairs) of g_t g_{t+1} at zero separation, g = slope - its temporal mean, finite samples."""
    t_count = pol.shape[0]
    total = 0.0
    pairs = 0.0
    for c in range(2):
        for k in range(iy.shape[0]):
            i, j = iy[k], ix[k]
            s = 0.0
            n = 0.0
            for t in range(t_count):
                a = pol[t, c, i, j]
                if np.isfinite(a):
                    s += a
                    n += 1.0
            if n == 0:
                continue
            mu = s / n
            for t in range(t_count - 1):
                a = pol[t, c, i, j]
                b = pol[t + 1, c, i, j]
                if np.isfinite(a) and np.isfinite(b):
                    total += (a - mu) * (b - mu)
                    pairs += 1.0
    return total, pairs


def _one_frame_covariance(slopes: NDArray, mask: NDArray[np.bool_]) -> tuple[float, float]:
    """(sum, pairs) of the zero-separation covariance at a one-frame offset, mean removed."""
    iy, ix = np.nonzero(mask)
    return _one_frame_sums(np.ascontiguousarray(slopes, dtype=np.float64), iy.astype(np.int64), ix.astype(np.int64))


def detect_layers(
    pol_slopes: ArrayLike | Sequence[ArrayLike],
    subap_mask: ArrayLike,
    frame_rate_hz: float,
    pitch_m: float,
    lags_frames: Sequence[int] | ArrayLike | None = None,
    *,
    binning: int | None = None,
    dtype: type = np.float32,
    max_speed_m_s: float = 25.0,
    max_lag_s: float = _MAX_LAG_S,
    n_lags: int = 12,
    remove_noise: bool = True,
    **options,
) -> LayerReport:
    """Turbulent layers of a block of POL slopes (Perera et al. 2021, sec. 4; module docstring).

    Parameters
    ----------
    pol_slopes : array_like
        POL slopes, m/m, NaN marks missing subapertures: (T, 2, N, N) for one
        telescope, or (n_tel, T, 2, N, N) / a list of (T_i, 2, N, N) for
        telescopes that see the same profile, whose maps are pooled (pair
        counts add).
    subap_mask : array_like of bool, shape (N, N)
        Valid subapertures.
    frame_rate_hz : float
        Frame rate, Hz.
    pitch_m : float
        Subaperture pitch on the pupil, m.
    lags_frames : sequence of int, optional
        Temporal offsets > 0, frames, multiples of ``binning``; default
        :func:`default_layer_lags` (12 offsets up to 0.48 s).
    binning : int, optional
        Frames averaged per block before the maps; default
        :func:`prex_ctrl.estimation.wind_fit.default_binning` (4 for CIAO at 500 Hz),
        or with explicit offsets the largest block up to that which divides them.
    dtype : {numpy.float32, numpy.float64}
        Precision of the map products.
    max_speed_m_s, max_lag_s, n_lags : float, float, int
        Design of the default offsets and binning.
    remove_noise : bool
        Strengths relative to the noise-free slope variance (the one-frame
        covariance at zero separation); False: the zero-lag variance.
    **options
        Passed to :func:`detect_layers_from_maps`.

    Returns
    -------
    LayerReport
    """
    if not (frame_rate_hz > 0 and math.isfinite(frame_rate_hz)):
        raise ValueError(f"frame_rate_hz: expected a positive number, got {frame_rate_hz!r}")
    if not (pitch_m > 0 and math.isfinite(pitch_m)):
        raise ValueError(f"pitch_m: expected a positive number, got {pitch_m!r}")
    telescopes = _as_telescopes(pol_slopes)
    mask = np.asarray(subap_mask, dtype=bool)
    n_frames = min(t.shape[0] for t in telescopes)
    if binning is None:
        binning = choose_binning(frame_rate_hz, pitch_m, max_speed_m_s, lags_frames)
    if lags_frames is None:
        lags_frames = default_layer_lags(frame_rate_hz, pitch_m, n_frames, binning=binning, n_lags=n_lags,
                                         max_speed_m_s=max_speed_m_s, max_lag_s=max_lag_s)
        if len(lags_frames) == 0:
            raise ValueError(f"pol_slopes: {n_frames} frames are too few for any temporal offset")
    lags = check_lags(lags_frames)
    if not np.any(lags == 0):  # the zero offset gives the peak template (step 4)
        lags = np.concatenate([[0], lags])
    total_maps = total_counts = None
    square = samples = one_sum = one_pairs = 0.0
    for slopes in telescopes:
        maps, counts, variance = batch_maps(slopes, mask, lags, binning, "auto", dtype)
        weighted = np.where(counts > 0, np.nan_to_num(maps) * counts, 0.0)
        total_maps = weighted if total_maps is None else total_maps + weighted
        total_counts = counts if total_counts is None else total_counts + counts
        n_valid = float(np.count_nonzero(np.isfinite(np.asarray(slopes)[:, :, mask])))
        square += variance * n_valid
        samples += n_valid
        if remove_noise:
            s, p = _one_frame_covariance(slopes, mask)
            one_sum, one_pairs = one_sum + s, one_pairs + p
    with np.errstate(invalid="ignore", divide="ignore"):
        pooled = np.where(total_counts > 0.5, total_maps / total_counts, np.nan)
    variance = square / samples if samples > 0 else math.nan
    reference = variance
    if remove_noise and one_pairs > 0:
        # Only ever remove noise (the one-frame covariance cannot exceed the variance);
        # nothing correlated from one frame to the next (white noise) is no layer at all.
        reference = min(variance, max(one_sum / one_pairs, 0.0))
    return detect_layers_from_maps(
        pooled, total_counts, lags, frame_rate_hz, pitch_m,
        zero_lag_variance=variance, reference_variance=reference, **options,
    )


def classify_wind(estimate: WindEstimate, report: LayerReport, agreement: float = 0.2) -> WindEstimate:
    """The wind verdict with the layer triage: quality and ``layers`` from ``report``.

    - "multiple" turns a usable verdict ("ok") into "multiple strong
      layers" (P-REx's single-layer assumption fails, paper sec. 4.2);
    - "single" turns "multiple strong layers" back into "ok" when the
      estimate's velocity is the dominant layer's (within ``agreement``
      of its speed or 3 sigma): the tracked, deblended layers decide
      whether a rival peak of the single-wind fit was a layer;
    - unusable verdicts (no velocity) stay as they are.

    ``layers`` becomes the report's (a superset of the ``prex wind --json``
    keys) whenever it found any.  The velocity itself is not changed.

    Parameters
    ----------
    estimate : WindEstimate
        From :func:`prex_ctrl.estimation.wind_fit.estimate_wind` / ``fit_wind``.
    report : LayerReport
        From :func:`detect_layers` on the same data.
    agreement : float
        Relative speed difference within which the two velocities agree.

    Returns
    -------
    WindEstimate
        A new estimate (the inputs are frozen).
    """
    quality = estimate.quality
    if quality in (QUALITY_OK, QUALITY_MULTIPLE_LAYERS) and report.layers:
        if report.classification == CLASS_MULTIPLE:
            quality = QUALITY_MULTIPLE_LAYERS
        elif report.classification == CLASS_SINGLE and quality == QUALITY_MULTIPLE_LAYERS:
            top = report.layers[0]
            diff = math.hypot(estimate.vx_m_s - top["vx_m_s"], estimate.vy_m_s - top["vy_m_s"])
            sigma = math.hypot(estimate.speed_err_m_s, top["speed_err_m_s"])
            if diff <= max(agreement * top["speed_m_s"], 3.0 * sigma):
                quality = QUALITY_OK
    layers = [dict(layer) for layer in report.layers] if report.layers else estimate.layers
    return replace(estimate, quality=quality, layers=layers)
