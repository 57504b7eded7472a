"""Turbulent layers in spatio-temporal covariance maps: the detection, step by step.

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

Method (:func:`detect_layers_from_maps`, one function per step)
---------------------------------------------------------------
1. *Maps* at many offsets, longer than the single-wind default (up to
   0.48 s, :func:`default_layer_lags`): the 5 and 10 m/s layers of figure 3
   are |v1 - v2| dt = 7.4 dt m apart, only 2.0 subapertures (0.91 m) at the
   paper's 0.25 s but 3.9 at 0.48 s.  The maps of several telescopes may be
   pooled (pair counts add, :func:`detect_layers`): the same profile over
   more pupil area.
2. *Peaks per offset* (:mod:`prex_ctrl.estimation.layers.peaks`): significant
   local maxima of each map's reliable part.
3. *Tracks* (:mod:`prex_ctrl.estimation.layers.tracks`): peaks associated
   across offsets by a velocity through the origin.
4. *Deblending* (:mod:`prex_ctrl.estimation.layers.deblend`): every layer's
   position fitted with its neighbours' peaks subtracted, the velocity the
   weighted fit through the origin of those positions,

       v = pitch sum_l w_l dt_l r_l / sum_l w_l dt_l^2,   w_l = 1 / sigma_r,l^2,
       sigma_v = pitch (sum_l w_l dt_l^2)^(-1/2) max(1, chi2 / (n - 1))^1/2.

   The errors are formal: maps at neighbouring offsets share their data, so
   the scatter between independent data sets is ~2-3x larger.
5. *Strength*: the mean fitted height over the reference variance.  That
   is the noise-free slope variance, the zero-separation covariance one
   frame apart (white WFS noise does not correlate between frames; the
   turbulence moves ~0.03 subaperture in a 2 ms frame), when the slopes
   are given, else the zero-lag variance.  Relative strengths sum to 1
   over the moving layers and the static one.
6. *Static or slow layer* (:func:`prex_ctrl.estimation.layers.tracks.static_layer`):
   a significant maximum within ``min_distance_subaps`` +
   ``min_travel_subaps`` of the centre at the longest offsets that no moving
   layer explains: within ``min_distance_subaps`` dome seeing (a layer
   slower than one subaperture per longest offset), beyond it a layer too
   slow to track (< 3.8 m/s for CIAO at 0.48 s).  It is reported apart
   (``static_layer``), not as a wind.  The per-subaperture temporal mean
   removal of the maps takes most of a nearly static layer's variance, so
   its strength is underestimated (0.2 m/s, w = 0.4: ~0.2 over 10 s).
5b. *Joint fit* (:mod:`prex_ctrl.estimation.layers.joint_fit`): every map
   at once, N moving theoretical peaks; with two or more layers their
   velocities are refined on maps out to 0.96 s (``refine_lag_s``), where
   the 5 m/s layer has moved 5.3 subapertures instead of 2.6.
7. *Triage* (:mod:`prex_ctrl.estimation.layers.triage`): "single",
   "multiple" or "none".
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from prex_ctrl.estimation.covariance import batch_maps, check_lags, lag_grid
from prex_ctrl.estimation.layers.joint_fit import fit_layers_jointly
from prex_ctrl.estimation.layers.deblend import deblend_layers, nuisance_peaks, peak_template
from prex_ctrl.estimation.layers.peaks import PeakPool, find_peaks
from prex_ctrl.estimation.layers.report import CLASS_NONE, LagPeaks, LayerReport
from prex_ctrl.estimation.layers.tracks import find_tracks, static_layer, weighted_velocity
from prex_ctrl.estimation.layers.triage import relative_strengths, triage
from prex_ctrl.estimation.peaks import interior_mask
from prex_ctrl.estimation.wind_fit import choose_binning
from prex_ctrl.validation import positive_finite

__all__ = ["default_layer_lags", "detect_layers", "detect_layers_from_maps"]

# Longest default offset, s: a 5 m/s layer moves 2.6 subapertures of 0.91 m.
_MAX_LAG_S = 0.48
# Longest offset of the joint fit's refinement, s: the 5 m/s layer moves 5.3 subapertures.
_REFINE_LAG_S = 0.96
# Position error of a track's parabola peaks when no offset was deblended, subapertures.
_PARABOLA_POSITION_ERR = 0.25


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
    return lag_grid(frame_rate_hz, pitch_m, n_frames, spacing="linear", n_lags=n_lags, binning=binning,
                    max_speed_m_s=max_speed_m_s, max_lag_s=max_lag_s)



# --------------------------------------------------------------------------- from maps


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
    joint_fit: bool = True,
    halves=None,
    refine=None,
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
    joint_fit : bool
        Take the layers from the joint model fit of all maps
        (:func:`prex_ctrl.estimation.layers.joint_fit.fit_layers_jointly`, step 5b; needs a
        dt = 0 map), the tracked ones only where it finds none.
    halves : tuple of two (maps, counts) pairs, optional
        The same maps of each half of the record: the joint fit then chooses its number of
        layers by the error on the half it was not fitted to (:func:`detect_layers` makes them).
    refine : tuple (maps, counts, lags_frames), or a function of no arguments returning one, optional
        Maps at longer offsets on which the joint fit refines the velocities of two or more
        layers (:func:`prex_ctrl.estimation.layers.joint_fit.fit_layers_jointly`;
        :func:`detect_layers` makes them).

    Returns
    -------
    LayerReport

    Notes
    -----
    With a dt = 0 map among ``maps`` its shape is the peak template of the
    deblending (step 4); without one the layers are deblended as Gaussians
    on a plane, which leaves ~2x the blending bias.
    """
    images, pairs, lags = _check_maps(maps, counts, lags_frames)
    frame_rate_hz = positive_finite(frame_rate_hz, "frame_rate_hz", "Hz")
    pitch_m = positive_finite(pitch_m, "pitch_m", "m")
    if int(min_lags) < 2:
        raise ValueError(f"min_lags: a track needs at least 2 offsets, got {min_lags!r}")
    variance, reference = _variances(images, lags, zero_lag_variance, reference_variance)
    scales = {"frame_rate_hz": frame_rate_hz, "pitch_m": pitch_m}
    moving_lags = np.flatnonzero(lags > 0)
    if not (reference > 0 and math.isfinite(reference)) or moving_lags.size == 0:
        empty = tuple(LagPeaks(int(l), l / frame_rate_hz) for l in lags)
        return LayerReport([], CLASS_NONE, lags=empty, zero_lag_variance=float(variance),
                           reference_variance=float(reference), **scales)
    dts = lags / frame_rate_hz

    # Step 2: peaks per offset on the reliable part of each map.
    raw_images = images
    images, rel = _reliable(images, pairs, min_pair_fraction)
    pool = find_peaks(images, rel, moving_lags, dts, reference, min_peak_fraction, n_sigma)

    # Step 3: tracks through the origin.
    tracks = find_tracks(pool.x, pool.y, pool.dt, pool.lag, pool.height, pool.radius >= min_distance_subaps,
                         match_radius_subaps, int(min_lags), min_travel_subaps, max(1.5, min_distance_subaps))
    assigned = np.full(pool.x.size, -1, dtype=np.int64)
    for k, (_, _, members) in enumerate(tracks):
        assigned[members] = k

    # Step 4: deblended positions; the static or slow layer (step 6) is fitted as a nuisance.
    velocities = [(ux, uy) for ux, uy, _ in tracks]
    slow_radius = min_distance_subaps + min_travel_subaps
    static = static_layer(pool.per_lag, moving_lags, dts, velocities, reference, min_distance_subaps,
                          slow_radius, match_radius_subaps, pitch_m)
    extra = nuisance_peaks(pool, assigned, lags.size, min_distance_subaps, static, moving_lags, dts)
    fits = deblend_layers(images, [interior_mask(img, 1) for img in images], dts, velocities, extra,
                          peak_template(images, lags, reference), match_radius_subaps, min_distance_subaps,
                          resolve_subaps, group_radius_subaps, int(fit_half_width))

    # Step 5: velocities, errors and strengths, strongest first.
    layers, order = _measure_layers(tracks, fits, pool, dts, reference, pitch_m)
    # Step 5b: the joint model fit of every map at once replaces the tracked layers.
    if joint_fit and np.any(lags == 0):
        joint = fit_layers_jointly(raw_images, pairs, lags, frame_rate_hz, pitch_m, reference,
                                   min_pair_fraction=min_pair_fraction, halves=halves, refine=refine)
        # Slower layers stay the static layer's (step 6), as without the joint fit; one moving
        # layer keeps its deblended track, whose speed is unbiased (the model's shape is not
        # the data's exactly: +2-4 % on the plant's single 10 m/s layer over 2 s).
        moving = [l for l in joint.layers if l["travel_subaps"] >= min_distance_subaps + min_travel_subaps]
        if len(moving) >= 2:
            layers, order = _joint_layers(replace(joint, layers=moving), layers, order, images, dts, pitch_m)
    # Step 6 again, with the deblended winds.
    static = static_layer(pool.per_lag, moving_lags, dts,
                          [(l["vx_m_s"] / pitch_m, l["vy_m_s"] / pitch_m) for l in layers], reference,
                          min_distance_subaps, slow_radius, match_radius_subaps, pitch_m)

    # Step 7: relative strengths and triage.
    total = relative_strengths(layers, static)
    classification, share, ratio, error = triage(layers, static, total, dominant_share, second_ratio,
                                                 min_dominant_strength)
    lag_records = _lag_records(lags, dts, pool, assigned, order, static, fits, len(tracks), reference)
    if static is not None:
        static.pop("_lag")
    return LayerReport(
        layers, classification, static, share, ratio, error, lag_records,
        float(variance), float(reference), **scales,
    )


def _check_maps(maps, counts, lags_frames):
    """Maps (float64 copy), pair counts and lags, checked against each other."""
    images = np.array(maps, dtype=np.float64)
    if images.ndim != 3 or images.shape[1] != images.shape[2] or images.shape[1] % 2 != 1:
        raise ValueError(f"maps: expected shape (n_lags, 2N - 1, 2N - 1), got {images.shape}")
    pairs = np.asarray(counts, dtype=np.float64)
    if pairs.shape != images.shape:
        raise ValueError(f"counts: expected shape {images.shape} (as maps), got {pairs.shape}")
    lags = check_lags(lags_frames)
    if lags.size != images.shape[0]:
        raise ValueError(f"lags_frames: expected {images.shape[0]} offsets (one per map), got {lags.size}")
    return images, pairs, lags


def _variances(images, lags, zero_lag_variance, reference_variance) -> tuple[float, float]:
    """(zero-lag variance, reference variance), (m/m)^2: given, or the centre of the dt = 0 map."""
    centre = (images.shape[1] - 1) // 2
    variance = zero_lag_variance
    if variance is None and np.any(lags == 0):
        variance = float(images[int(np.flatnonzero(lags == 0)[0]), centre, centre])
    if variance is None:
        raise ValueError("zero_lag_variance: required when no map has a zero offset")
    reference = variance if reference_variance is None else reference_variance
    return variance, reference


def _reliable(images, pairs, min_pair_fraction):
    """(maps with NaN where fewer than ``min_pair_fraction`` of the most pairs, relative counts)."""
    most = np.nanmax(pairs, axis=(1, 2), keepdims=True)
    rel = np.where(most > 0, pairs / np.where(most > 0, most, 1.0), 0.0)
    return np.where(rel >= min_pair_fraction, images, np.nan), rel


def _measure_layers(tracks, fits, pool: PeakPool, dts, reference, pitch_m) -> tuple[list[dict], dict]:
    """Step 5: the layer records (module docstring), strongest first, and track index -> rank.

    A layer deblended at >= 2 offsets takes the weighted fit of those
    positions; otherwise its track's parabola positions, equally weighted.
    """
    layers = []
    for k, (ux, uy, members) in enumerate(tracks):
        rows = fits[k]
        if len(rows) >= 2:
            arr = np.array(rows)
            t = dts[arr[:, 0].astype(int)]
            ux, sx = weighted_velocity(t, arr[:, 1], arr[:, 3])
            uy, sy = weighted_velocity(t, arr[:, 2], arr[:, 4])
            heights = arr[:, 5] / reference
            n_seen = len(rows)
        else:
            t = pool.dt[members]
            err = np.full(members.size, _PARABOLA_POSITION_ERR)
            ux, sx = weighted_velocity(t, pool.x[members], err)
            uy, sy = weighted_velocity(t, pool.y[members], err)
            heights = pool.height[members]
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
    return layers, order


def _joint_layers(joint, tracked, order, images, dts, pitch_m) -> tuple[list[dict], dict]:
    """Step 5b: the joint fit's layers as layer records, and the tracks re-ranked to them.

    A track takes the rank of the joint layer nearest in velocity (within 20 % of its speed),
    else -1 (its per-offset peaks are then shown as unexplained).  ``n_lags_seen`` is the
    matched track's (offsets where its peak was fitted on its own), else the number of offsets
    at which the layer's peak is on the reliable map.
    """
    centre = (images.shape[1] - 1) // 2
    layers = []
    for layer in joint.layers:
        ux, uy = layer["vx_m_s"] / pitch_m, layer["vy_m_s"] / pitch_m
        seen = 0
        for image, dt in zip(images, dts):
            r, c = round(uy * dt) + centre, round(ux * dt) + centre
            seen += bool(dt > 0 and 0 <= r < image.shape[0] and 0 <= c < image.shape[1] and np.isfinite(image[r, c]))
        layers.append({**layer, "n_lags_seen": int(seen)})
    rank = {}
    for track, k in order.items():
        t = tracked[k]
        gaps = [math.hypot(t["vx_m_s"] - l["vx_m_s"], t["vy_m_s"] - l["vy_m_s"]) for l in layers]
        best = int(np.argmin(gaps))
        rank[track] = best if gaps[best] <= 0.2 * max(t["speed_m_s"], 1e-9) else -1
        if rank[track] >= 0:  # its peak was fitted on its own there
            layers[best]["n_lags_seen"] = t["n_lags_seen"]
    return layers, rank


def _lag_records(lags, dts, pool: PeakPool, assigned, order, static, fits, n_tracks, reference) -> tuple[LagPeaks, ...]:
    """Per-offset records for plots: each peak tagged with its layer's rank, -2 static, -1 none."""
    records = []
    for li, lag in enumerate(lags):
        if li not in pool.per_lag:
            records.append(LagPeaks(int(lag), float(dts[li])))
            continue
        sel = np.flatnonzero(pool.lag == li)
        tags = []
        for i in sel:
            if assigned[i] >= 0:
                tags.append(order[int(assigned[i])])
            elif (static is not None and li == static["_lag"]
                  and (pool.x[i], pool.y[i]) == (static["x_subaps"], static["y_subaps"])):
                tags.append(-2)
            else:
                tags.append(-1)
        fitted = tuple(
            (order[k], float(r[1]), float(r[2]), float(r[5] / reference))
            for k in range(n_tracks) for r in fits[k] if r[0] == li and order[k] >= 0
        )
        records.append(LagPeaks(
            int(lag), float(dts[li]), tuple(pool.x[sel].tolist()), tuple(pool.y[sel].tolist()),
            tuple(pool.height[sel].tolist()), tuple(tags), float(pool.per_lag[li][3] / reference),
            tuple(sorted(fitted)),
        ))
    return tuple(records)


# --------------------------------------------------------------------------- from slopes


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
    refine_lag_s: float | None = _REFINE_LAG_S,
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
    refine_lag_s : float or None
        Longest offset, s, of the maps (twice ``n_lags`` of them, capped at a quarter of the
        data) on which the joint fit refines the velocities of two or more layers, built
        only then; None, or no longer than ``lags_frames``: no refinement.  A slow layer's
        velocity error goes as its peak's travel: 0.96 s halves a 5 m/s layer's.
    **options
        Passed to :func:`detect_layers_from_maps`.

    Returns
    -------
    LayerReport
    """
    positive_finite(frame_rate_hz, "frame_rate_hz", "Hz")
    positive_finite(pitch_m, "pitch_m", "m")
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
    # Each half must hold two longest offsets, so that its maps have pairs at every offset.
    split = all(t.shape[0] // 2 >= 2 * int(lags.max()) for t in telescopes)
    half_sums = [[0.0, 0.0], [0.0, 0.0]]
    for slopes in telescopes:
        maps, counts, variance = batch_maps(slopes, mask, lags, binning, "auto", dtype)
        if split:
            middle = slopes.shape[0] // 2
            for h, part in enumerate((slopes[:middle], slopes[middle:])):
                m_h, c_h, _ = batch_maps(part, mask, lags, binning, "auto", dtype)
                half_sums[h][0] = half_sums[h][0] + np.where(c_h > 0, np.nan_to_num(m_h) * c_h, 0.0)
                half_sums[h][1] = half_sums[h][1] + c_h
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
    halves = None
    if split:
        with np.errstate(invalid="ignore", divide="ignore"):
            halves = tuple((np.where(c > 0.5, m / c, np.nan), c) for m, c in half_sums)
    refine = None
    if refine_lag_s is not None:
        longer = default_layer_lags(frame_rate_hz, pitch_m, n_frames, binning=binning, n_lags=2 * n_lags,
                                    max_speed_m_s=max_speed_m_s, max_lag_s=refine_lag_s)
        if longer.size and longer.max() > lags.max():
            refine = lambda: _pooled_maps(telescopes, mask, np.concatenate([[0], longer]), binning, dtype)  # noqa: E731
    return detect_layers_from_maps(
        pooled, total_counts, lags, frame_rate_hz, pitch_m,
        zero_lag_variance=variance, reference_variance=reference, halves=halves, refine=refine, **options,
    )


def _pooled_maps(telescopes, mask, lags, binning, dtype) -> tuple[NDArray, NDArray, NDArray]:
    """(maps pooled over the telescopes by their pair counts, the summed counts, ``lags``)."""
    total_maps = total_counts = 0.0
    for slopes in telescopes:
        maps, counts, _ = batch_maps(slopes, mask, lags, binning, "auto", dtype)
        total_maps = total_maps + np.where(counts > 0, np.nan_to_num(maps) * counts, 0.0)
        total_counts = total_counts + counts
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total_counts > 0.5, total_maps / total_counts, np.nan), total_counts, lags

