"""Spatio-temporal auto-covariance maps of pseudo-open-loop slopes, from a block of frames.

Perera et al. (2021), sec. 4: under frozen flow the POL slope pattern crosses
the pupil with the wind, so the covariance of the slopes at subaperture
separation delta and time offset dt,

    T(delta, dt) = < C(x, t) C(x + delta, t + dt) >        (paper, eq. 4)

peaks at delta = +v dt for a layer moving with velocity v, because
W(x, t + dt) = W(x - v dt, t).  This module builds those maps; the wind fit
lives in :mod:`prex_ctrl.estimation.wind_fit`, the layer detection in
:mod:`prex_ctrl.estimation.layers`, the map layout in
:mod:`prex_ctrl.estimation.covariance.geometry`.

Estimator
---------
For one slope axis c (x or y), frames t, valid subapertures p, q with grid
positions r_p, r_q, and the validity v_t(p) (in ``subap_mask`` and finite):

    mu(p)    = sum_t v_t(p) a_t(p) / sum_t v_t(p)          per-subaperture temporal mean
    g_t(p)   = v_t(p) (a_t(p) - mu(p))                     zero where invalid
    N_L(d)   = sum_pairs sum_{p, q: r_q - r_p = d} g_t(p) g_{t+L}(q)
    C_L(d)   = sum_pairs sum_{p, q: r_q - r_p = d} v_t(p) v_{t+L}(q)
    map_L(d) = (N_L^x(d) + N_L^y(d)) / (C_L^x(d) + C_L^y(d))

"pairs" are the frame pairs (t, t + L) inside the data.  Each separation is
normalised by its own number of contributing (subaperture, frame) pairs, so
a subaperture that is NaN in a frame simply drops out of that frame's
products; x and y are averaged with those counts as weights (equal weights
when x and y share their validity, the usual case).  The map is
(2N - 1, 2N - 1) with zero separation at the centre [N-1, N-1];
``map[N-1+dy, N-1+dx]`` is the separation (dx, dy) in subapertures, dx along
columns (x), dy along rows (y).  Units: (m/m)^2 for slopes in m/m.

How it is computed
------------------
- Small grids (``method="gemm"``, the default up to 160 valid subapertures,
  e.g. CIAO's 9x9): the per-pair sums S_L = G_t^T G_{t+L} (V x V) are one
  BLAS matrix product per lag and axis, then binned by separation; on a
  small grid the products beat the many tiny FFTs, whose cost is mostly
  per-call overhead (measurements: ``benchmarks/bench_estimator.py``).
- Large grids (``method="fft"``, e.g. 40x40): each frame's zero-padded
  (P x P, P >= 2N - 1) FFT, per-lag products conj(G_t) G_{t+L} summed over
  frames, one inverse FFT per lag: O(T P^2 log P + n_lags T P^2) instead of
  O(n_lags T V^2).
- The pair counts come from the mask alone when no subaperture drops out
  (n_L corr(M, M)); with dropouts (d_t = mask - v_t) they are

      C_L = n_L corr(M, M) - corr(DA_L, M) - corr(M, DB_L) + sum_pairs corr(d_t, d_{t+L}),

  DA_L = sum_pairs d_t and DB_L = sum_pairs d_{t+L}, the last term over the
  frame pairs in which both frames have dropouts only.

Temporal binning: ``binning`` = s > 1 averages blocks of s consecutive
frames (over their valid samples) and builds the maps of the block series at
offsets dt / s.  For complete data that is the frame map averaged over
offsets dt - s + 1 .. dt + s - 1 with triangular weights: the peak is smeared
along the wind by +-s v / f (symmetrically, so it does not move) while the
white WFS noise of every frame is still averaged - unlike keeping every s-th
pair, which costs precision when noise matters.  At 500 Hz a layer moves
2-5 cm per frame against a 0.9 m subaperture, so s ~ 4 changes the peak by
< 0.25 subaperture in width and the cost by 1 / s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from prex_ctrl.estimation.covariance.geometry import _check_mask, _check_slopes, _geometry, _Geometry, check_lags
from prex_ctrl.validation import integer_at_least

__all__ = [
    "CONSTANT_RELATIVE_VARIANCE",
    "METHODS",
    "batch_maps",
    "covariance_maps",
    "zero_lag_variance",
]

#: Batch methods of :func:`covariance_maps`.
METHODS = ("auto", "gemm", "fft")

#: Slopes whose variance is below this fraction of their mean square are constant (round-off).
CONSTANT_RELATIVE_VARIANCE = 1e-10

# Above this many valid subapertures the FFT method beats per-pair GEMMs (V^2 grows as N^4).
_GEMM_MAX_VALID = 160


# --------------------------------------------------------------------------- numba kernels


@njit(cache=True)
def _prepare(pol, iy, ix, binning):
    """Block means, validity and mean-removed zero-filled slopes, (2, B, V).

    Blocks of ``binning`` consecutive frames (the last partial block is
    dropped) are averaged over their valid samples; a subaperture with none
    is invalid in that block.  Also returns, over every frame, the sums that
    give the zero-lag variance: sum_p (sum a^2 - (sum a)^2 / n), the number
    of valid samples and sum a^2.
    """
    t_count = pol.shape[0]
    n = pol.shape[2]
    v_count = iy.shape[0]
    n_blocks = t_count // binning
    cells = 2 * n * n
    flat = pol.reshape(t_count, cells)
    index = np.empty((2, v_count), dtype=np.int64)
    for c in range(2):
        for k in range(v_count):
            index[c, k] = (c * n + iy[k]) * n + ix[k]
    g = np.empty((2, n_blocks, v_count))
    valid = np.empty((n_blocks, 2, v_count), dtype=np.bool_)
    frame_drop = np.zeros(n_blocks, dtype=np.bool_)
    # Sums over the whole (contiguous) frame, branch-free so that they vectorise;
    # the valid subapertures are gathered once per block.
    total = np.zeros(cells)
    count = np.zeros(cells)
    raw = np.zeros(cells)
    block_sum = np.zeros(cells)
    block_count = np.zeros(cells)
    for t in range(t_count):
        row = flat[t]
        for e in range(cells):
            a = row[e]
            ok = np.isfinite(a)
            x = a if ok else 0.0
            w = 1.0 if ok else 0.0
            block_sum[e] += x
            block_count[e] += w
            raw[e] += x * x
        if (t + 1) % binning == 0 and t < n_blocks * binning:
            b = t // binning
            for c in range(2):
                for k in range(v_count):
                    e = index[c, k]
                    if block_count[e] > 0:
                        g[c, b, k] = block_sum[e] / block_count[e]
                        valid[b, c, k] = True
                    else:
                        g[c, b, k] = 0.0
                        valid[b, c, k] = False
                        frame_drop[b] = True
            for e in range(cells):
                total[e] += block_sum[e]
                count[e] += block_count[e]
                block_sum[e] = 0.0
                block_count[e] = 0.0
    for e in range(cells):  # the frames after the last full block
        total[e] += block_sum[e]
        count[e] += block_count[e]
    mu = np.zeros((2, v_count))
    n_valid = np.zeros((2, v_count))
    for c in range(2):
        for b in range(n_blocks):
            for k in range(v_count):
                if valid[b, c, k]:
                    mu[c, k] += g[c, b, k]
                    n_valid[c, k] += 1.0
    for c in range(2):
        for k in range(v_count):
            mu[c, k] = mu[c, k] / n_valid[c, k] if n_valid[c, k] > 0 else 0.0
    for c in range(2):
        for b in range(n_blocks):
            for k in range(v_count):
                g[c, b, k] = g[c, b, k] - mu[c, k] if valid[b, c, k] else 0.0
    square = 0.0
    samples = 0.0
    squares = 0.0
    for c in range(2):
        for k in range(v_count):
            e = index[c, k]
            if count[e] > 0:
                square += raw[e] - total[e] * total[e] / count[e]
                samples += count[e]
                squares += raw[e]
    return g, valid, frame_drop, mu, square, samples, squares


@njit(cache=True)
def _dropout_sums(valid, frame_drop, lags):
    """Pair counts n_L and the dropout sums DA_L = sum_pairs d_t, DB_L = sum_pairs d_{t+L}."""
    t_count, _, v_count = valid.shape
    n_lags = lags.shape[0]
    n_pairs = np.zeros(n_lags)
    da = np.zeros((n_lags, 2, v_count))
    db = np.zeros((n_lags, 2, v_count))
    for li in range(n_lags):
        n_pairs[li] = t_count - lags[li]
    for t in range(t_count):
        if not frame_drop[t]:
            continue
        for li in range(n_lags):
            lag = lags[li]
            if t + lag < t_count:  # t starts a pair
                for c in range(2):
                    for k in range(v_count):
                        if not valid[t, c, k]:
                            da[li, c, k] += 1.0
            if t - lag >= 0:  # t ends a pair
                for c in range(2):
                    for k in range(v_count):
                        if not valid[t, c, k]:
                            db[li, c, k] += 1.0
    return n_pairs, da, db


@njit(cache=True)
def _batch_dropout_pairs(frame_drop, lags):
    """Frame pairs (t, t+L) of the batch in which both frames have dropouts."""
    t_count = frame_drop.shape[0]
    n_max = 0
    for t in range(t_count):
        if frame_drop[t]:
            n_max += 1
    n_max *= lags.shape[0]
    ia = np.empty(n_max, dtype=np.int64)
    ib = np.empty(n_max, dtype=np.int64)
    il = np.empty(n_max, dtype=np.int64)
    m = 0
    for t in range(t_count):
        if not frame_drop[t]:
            continue
        for li in range(lags.shape[0]):
            u = t + lags[li]
            if u < t_count and frame_drop[u]:
                ia[m] = t
                ib[m] = u
                il[m] = li
                m += 1
    return ia[:m], ib[:m], il[:m]


@njit(cache=True, fastmath=True)
def _fft_lag_products(spectra, row_of_frame, lags, t_count):
    """sum over pairs and both axes of conj(G_t) G_{t+L}: (n_lags, P, Pr)."""
    _, _, p, pr = spectra.shape
    n_lags = lags.shape[0]
    acc = np.zeros((n_lags, p, pr), dtype=np.complex128)
    for li in range(n_lags):
        lag = lags[li]
        out = acc[li]
        for t in range(t_count - lag):
            a = spectra[row_of_frame[t]]
            b = spectra[row_of_frame[t + lag]]
            for c in range(2):
                for i in range(p):
                    for j in range(pr):
                        out[i, j] += np.conj(a[c, i, j]) * b[c, i, j]
    return acc


@njit(cache=True, fastmath=True)
def _dropout_pair_products(d_hat, ia, ib, il, n_lags):
    """sum over the frame pairs (ia, ib) of lag il and both axes of conj(D_a) D_b: (n_lags, P, Pr)."""
    _, _, p, pr = d_hat.shape
    dd = np.zeros((n_lags, p, pr), dtype=np.complex128)
    for m in range(ia.shape[0]):
        a = ia[m]
        b = ib[m]
        li = il[m]
        for c in range(2):
            for i in range(p):
                for j in range(pr):
                    dd[li, i, j] += np.conj(d_hat[a, c, i, j]) * d_hat[b, c, i, j]
    return dd


# --------------------------------------------------------------------------- assembly


def _assemble_counts(geom: _Geometry, n_pairs, da, db, dd_hat, integer: bool) -> NDArray[np.float64]:
    """C_L = sum_axes [n_L corr(M, M) - corr(DA_L, M) - corr(M, DB_L)] + sum corr(d_t, d_{t+L})."""
    if dd_hat is None and not (np.any(da) or np.any(db)):  # no dropouts: n_L pairs of every frame pair
        return (2.0 * n_pairs)[:, None, None] * geom.pair_counts[None]
    m_hat = geom.mask_hat
    spectra = (2.0 * n_pairs)[:, None, None] * (m_hat * np.conj(m_hat))[None]
    if np.any(da) or np.any(db):
        da_hat = geom.fft(da).sum(axis=1)  # linear: sum the axes first
        db_hat = geom.fft(db).sum(axis=1)
        spectra = spectra - np.conj(da_hat) * m_hat - np.conj(m_hat) * db_hat
    if dd_hat is not None:
        spectra = spectra + dd_hat
    counts = geom.extract(spectra)
    if integer:
        counts = np.rint(counts)  # integers up to FFT round-off
    return counts


def _ratio(numerator: NDArray[np.float64], counts: NDArray[np.float64], floor: float) -> NDArray[np.float64]:
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > floor, numerator / np.where(counts > floor, counts, 1.0), np.nan)



# --------------------------------------------------------------------------- batch


def covariance_maps(
    pol_slopes: ArrayLike,
    subap_mask: ArrayLike,
    lags_frames: Sequence[int] | ArrayLike,
    *,
    binning: int = 1,
    method: Literal["auto", "gemm", "fft"] = "auto",
    dtype: type = np.float64,
    return_counts: bool = False,
) -> NDArray[np.float64] | tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Spatio-temporal auto-covariance maps of x and y POL slopes (batch).

    Perera et al. (2021), sec. 4, eq. 4; the estimator is in the module
    docstring: per-subaperture temporal mean removed, every separation
    normalised by its number of contributing pairs, x and y averaged.

    Parameters
    ----------
    pol_slopes : array_like, shape (T, 2, N, N)
        POL slopes, m/m; ``[:, 0]`` x, ``[:, 1]`` y; NaN (or any non-finite
        value) marks a subaperture missing in that frame.
    subap_mask : array_like of bool, shape (N, N)
        Valid subapertures; values outside it are ignored.
    lags_frames : sequence of int
        Temporal offsets dt in frames, 0 <= dt, multiples of ``binning``,
        with at least one pair of (binned) frames.
    binning : int
        Average blocks of this many frames first (module docstring); 1 = the
        exact estimator of every frame pair.
    method : {"auto", "gemm", "fft"}
        Per-pair matrix products or FFTs (module docstring); the results
        agree to round-off.  "auto" takes "gemm" up to 160 valid subapertures.
    dtype : {numpy.float64, numpy.float32}
        Precision of the per-pair products (GEMM method): float32 is
        faster (``benchmarks/bench_estimator.py``), with a relative error
        ~1e-6 of the map, 1e4 below the statistical error of 2 s of data;
        float64 is the exact estimator.
    return_counts : bool
        Also return the number of contributing (subaperture, frame) pairs.

    Returns
    -------
    maps : ndarray, shape (n_lags, 2N - 1, 2N - 1)
        Covariance, (m/m)^2; ``maps[l, N-1+dy, N-1+dx]`` at separation
        (dx, dy) subapertures and offset ``lags_frames[l]``; NaN where no
        pair contributes.  A layer of velocity v peaks at (dx, dy) = v dt / pitch.
        Slopes constant to round-off (variance < 1e-10 of their mean square)
        give exactly 0, not round-off noise.
    counts : ndarray, shape (n_lags, 2N - 1, 2N - 1)
        Only with ``return_counts``: pairs summed over both axes (of blocks,
        when binned).
    """
    maps, counts, _ = batch_maps(pol_slopes, subap_mask, lags_frames, binning, method, dtype)
    return (maps, counts) if return_counts else maps


def batch_maps(pol_slopes, subap_mask, lags_frames, binning, method="auto", dtype=np.float64):
    """(maps, counts, zero-lag variance of the unbinned frames) after validation.

    The building block the wind fit and the layer detection share; see
    :func:`covariance_maps` for the arguments.
    """
    geom, pol, lags, binning = _check_batch(pol_slopes, subap_mask, lags_frames, binning)
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    dtype = _check_dtype(dtype)
    g, valid, frame_drop, _, square, n_valid, raw = _prepare(pol, geom.iy, geom.ix, binning)
    variance = _variance_or_zero(square, raw, n_valid)
    block_lags = lags // binning
    counts = _batch_counts(geom, valid, frame_drop, block_lags)
    if not variance > 0:  # constant (or no) data: every covariance is round-off
        return np.where(counts > 0.5, 0.0, np.nan), counts, variance
    maps = _ratio(_batch_numerator(geom, g, block_lags, method, dtype), counts, 0.5)
    return maps, counts, variance


def _check_dtype(dtype) -> type:
    kind = np.dtype(dtype)
    if kind not in (np.float32, np.float64):
        raise ValueError(f"dtype: expected float32 or float64, got {kind}")
    return kind.type


def _check_batch(pol_slopes, subap_mask, lags_frames, binning):
    """Validated geometry, slopes (float64), lags (int64) and binning."""
    geom = _geometry(_check_mask(subap_mask))
    pol = _check_slopes("pol_slopes", pol_slopes, geom.n)
    binning = integer_at_least(binning, "binning", 1)
    if pol.shape[0] < binning:
        raise ValueError(f"pol_slopes: {pol.shape[0]} frames are fewer than one block of {binning}")
    lags = check_lags(lags_frames)
    if np.any(lags % binning):
        raise ValueError(f"lags_frames: offsets must be multiples of binning = {binning}, got {lags.tolist()}")
    usable = (pol.shape[0] // binning) * binning
    if np.any(lags >= usable):
        raise ValueError(
            f"lags_frames: offset {int(lags.max())} frames >= the number of frames {usable}: no frame pair"
        )
    return geom, pol, lags, binning


def zero_lag_variance(pol_slopes: ArrayLike, subap_mask: ArrayLike) -> float:
    """Mean slope variance over valid samples, (m/m)^2: the centre of the dt = 0 map.

    The reference for a covariance peak's strength: for frozen flow a layer
    holding a fraction w of the turbulence peaks at ~w times this value.
    Slopes that are constant to round-off (variance < 1e-10 of the mean
    square) give exactly 0.
    """
    geom = _geometry(_check_mask(subap_mask))
    pol = _check_slopes("pol_slopes", pol_slopes, geom.n)
    _, _, _, _, square, n_valid, raw = _prepare(pol, geom.iy, geom.ix, 1)
    return _variance_or_zero(square, raw, n_valid)


def _variance_or_zero(square: float, raw: float, n_valid: float) -> float:
    """sum (a - mu)^2 / n, or 0 when below round-off of the mean square sum a^2 / n."""
    if not n_valid > 0:
        return math.nan
    if not square > CONSTANT_RELATIVE_VARIANCE * raw:
        return 0.0
    return square / n_valid


def _batch_numerator(geom: _Geometry, g, lags, method: str, dtype=np.float64) -> NDArray[np.float64]:
    """sum_pairs sum_{p,q} g_t(p) g_{t+L}(q) per separation, both axes: (n_lags, 2N-1, 2N-1).

    ``dtype`` float32 runs the products in single precision (GEMM method);
    the binning into separations stays in double.
    """
    t_count = g.shape[1]
    if method == "auto":
        method = "gemm" if geom.v <= _GEMM_MAX_VALID else "fft"
    out = np.empty((lags.size, geom.size, geom.size))
    if method == "gemm":
        g = g.astype(dtype, copy=False)
        for li, lag in enumerate(lags):
            # S[p, q] = sum_t g_t(p) g_{t+L}(q), both axes in one batched BLAS call.
            pair_sums = np.matmul(g[:, : t_count - lag].transpose(0, 2, 1), g[:, lag:])
            binned = np.bincount(
                geom.bins, weights=(pair_sums[0] + pair_sums[1]).ravel(), minlength=geom.size**2
            )
            out[li] = binned.reshape(geom.size, geom.size)
        return out
    spectra = geom.fft(np.ascontiguousarray(g.transpose(1, 0, 2)))  # (T, 2, P, Pr)
    acc = _fft_lag_products(spectra, np.arange(t_count), lags, t_count)
    return geom.extract(acc)


def _batch_counts(geom: _Geometry, valid, frame_drop, lags) -> NDArray[np.float64]:
    """Contributing pairs per separation, both axes, from the dropout decomposition (module docstring)."""
    n_pairs, da, db = _dropout_sums(valid, frame_drop, lags)
    dd_hat = None
    if frame_drop.any():
        ia, ib, il = _batch_dropout_pairs(frame_drop, lags)
        if ia.size:
            frames, inverse = np.unique(np.concatenate([ia, ib]), return_inverse=True)
            ja, jb = inverse[: ia.size], inverse[ia.size :]
            d_hat = geom.fft((~valid[frames]).astype(np.float64))
            dd_hat = _dropout_pair_products(d_hat, ja, jb, il, lags.size)
    return _assemble_counts(geom, n_pairs, da, db, dd_hat, integer=True)
