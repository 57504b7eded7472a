"""Spatio-temporal auto-covariance maps of pseudo-open-loop slopes.

Perera et al. (2021), sec. 4: under frozen flow the POL slope pattern crosses
the pupil with the wind, so the covariance of the slopes at subaperture
separation delta and time offset dt,

    T(delta, dt) = < C(x, t) C(x + delta, t + dt) >        (paper, eq. 4)

peaks at delta = +v dt for a layer moving with velocity v, because
W(x, t + dt) = W(x - v dt, t).  This module builds those maps; the wind fit
lives in :mod:`prex_ctrl.estimation.wind_fit`.

Estimator (the same in every form here)
---------------------------------------
For one slope axis c (x or y), frames t, valid subapertures p, q with grid
positions r_p, r_q, and the validity v_t(p) (in ``subap_mask`` and finite):

    mu(p)    = sum_t v_t(p) a_t(p) / sum_t v_t(p)          per-subaperture temporal mean
    g_t(p)   = v_t(p) (a_t(p) - mu(p))                     zero where invalid
    N_L(d)   = sum_pairs sum_{p, q: r_q - r_p = d} g_t(p) g_{t+L}(q)
    C_L(d)   = sum_pairs sum_{p, q: r_q - r_p = d} v_t(p) v_{t+L}(q)
    map_L(d) = (N_L^x(d) + N_L^y(d)) / (C_L^x(d) + C_L^y(d))

"pairs" are the frame pairs (t, t + L) inside the data (batch) or the window
(streaming).  Each separation is normalised by its own number of contributing
(subaperture, frame) pairs, so a subaperture that is NaN in a frame simply
drops out of that frame's products; x and y are averaged with those counts as
weights (equal weights when x and y share their validity, the usual case).
The map is (2N - 1, 2N - 1) with zero separation at the centre [N-1, N-1];
``map[N-1+dy, N-1+dx]`` is the separation (dx, dy) in subapertures, dx along
columns (x), dy along rows (y).  Units: (m/m)^2 for slopes in m/m.

How it is computed
------------------
- Batch, small grids (``method="gemm"``, the default for V <= 160 valid
  subapertures, e.g. CIAO's 9x9): the per-pair sums S_L = G_t^T G_{t+L}
  (V x V) are one BLAS matrix product per lag and axis, then binned by
  separation.  For 9x9 this beats FFTs by ~3x: pocketfft spends ~2 us per
  18x18 transform, i.e. ~4 ms for 1000 frames x 2 axes, while the product is
  ~0.45 ms per lag for 1000 frames at ~40 GFLOP/s (float64; float32 ~2.4x
  faster, ``dtype``).
- Batch, large grids (``method="fft"``, e.g. 40x40): each frame's zero-padded
  (P x P, P >= 2N - 1) FFT, per-lag products conj(G_t) G_{t+L} summed over
  frames, one inverse FFT per lag: O(T P^2 log P + n_lags T P^2) instead of
  O(n_lags T V^2).
- Streaming (:class:`StreamingCovariance`): FFT-domain running sums, because
  the mean is not known until read time.  With h = mask * mu and
  u_t = f_t - h (f_t = v_t a_t, zero-filled), the static-mask part expands as

      sum_pairs corr(u_t, u_{t+L}) = P_L - corr(A_L, h) - corr(h, B_L) + n_L corr(h, h)

  with P_L = sum_pairs corr(f_t, f_{t+L}) (FFT domain), A_L = sum_pairs f_t,
  B_L = sum_pairs f_{t+L} and n_L pairs; everything but h is a running sum,
  so the mean-removed covariance is formed exactly at read time
  (cov = E[ab] - E[a]E[b] per separation).  Frames with dropouts (NaN inside
  the mask, d_t = mask - v_t) add e_t = d_t mu and the exact correction
  corr(e_t, u_{t+L}) + corr(u_t, e_{t+L}) + corr(e_t, e_{t+L}) per affected
  pair; the counts are n_L corr(M, M) - corr(DA_L, M) - corr(M, DB_L) +
  sum corr(d_t, d_{t+L}).  The sliding window keeps its frames, so these
  corrections are exact (formed at read time from the window's dropout
  frames); the exponential window cannot, and applies them at update time
  with the mean of that moment (exact without dropouts).

Temporal binning (batch form): ``binning`` = s > 1 averages blocks of s
consecutive frames (over their valid samples) and builds the maps of the
block series at offsets dt / s.  For complete data that is the frame map
averaged over offsets dt - s + 1 .. dt + s - 1 with triangular weights: the
peak is smeared along the wind by +-s v / f (symmetrically, so it does not
move) while the white WFS noise of every frame is still averaged - unlike
keeping every s-th pair, which costs precision when noise matters.  At
500 Hz a layer moves 2-5 cm per frame against a 0.9 m subaperture, so s ~ 4
changes the peak by < 0.25 subaperture in width and the cost by 1 / s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import numpy as np
import scipy.fft as sfft
from numba import njit
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "METHODS",
    "WINDOWS",
    "StreamingCovariance",
    "batch_maps",
    "check_lags",
    "covariance_maps",
    "map_separations",
    "separation_offsets",
    "zero_lag_variance",
]

#: Window kinds of :class:`StreamingCovariance`.
WINDOWS = ("sliding", "exponential")
#: Batch methods of :func:`covariance_maps`.
METHODS = ("auto", "gemm", "fft")

#: Slopes whose variance is below this fraction of their mean square are constant (round-off).
CONSTANT_RELATIVE_VARIANCE = 1e-10

# Above this many valid subapertures the FFT method beats per-pair GEMMs (V^2 grows as N^4).
_GEMM_MAX_VALID = 160
# Up to this grid size the streaming update transforms a frame by a direct, separable DFT in
# numba: for 9x9 (P = 18) ~2 us against ~10 us for scipy.fft.rfftn, nearly all call overhead.
# Its cost grows as N P^2 per axis, so larger grids keep the FFT.
_DFT_MAX_N = 16


# --------------------------------------------------------------------------- validation


def _check_mask(subap_mask: ArrayLike) -> NDArray[np.bool_]:
    mask = np.asarray(subap_mask)
    if mask.ndim != 2 or mask.shape[0] != mask.shape[1] or mask.shape[0] < 2:
        raise ValueError(f"subap_mask: expected shape (N, N) with N >= 2, got {mask.shape}")
    if mask.dtype != np.bool_:
        if mask.dtype.kind in "iu" and np.all((mask == 0) | (mask == 1)):
            mask = mask.astype(bool)
        else:
            raise TypeError(f"subap_mask: expected a boolean array, got dtype {mask.dtype}")
    if not mask.any():
        raise ValueError("subap_mask: no valid subaperture")
    return mask


def _check_real(name: str, array: ArrayLike) -> NDArray[np.float64]:
    arr = np.asarray(array)
    if arr.dtype.kind not in "fiu":
        raise TypeError(f"{name}: expected real floating-point values, got dtype {arr.dtype}")
    return np.ascontiguousarray(arr, dtype=np.float64)


def _check_slopes(name: str, slopes: ArrayLike, n: int) -> NDArray[np.float64]:
    arr = _check_real(name, slopes)
    if arr.ndim != 4 or arr.shape[1:] != (2, n, n) or arr.shape[0] < 1:
        raise ValueError(f"{name}: expected shape (T, 2, {n}, {n}) with T >= 1, got {arr.shape}")
    return arr


def check_lags(lags_frames: ArrayLike) -> NDArray[np.int64]:
    """Temporal offsets as a 1-D int64 array of frames >= 0; errors name ``lags_frames``."""
    lags = np.asarray(lags_frames)
    if lags.ndim == 0:
        lags = lags.reshape(1)
    if lags.ndim != 1 or lags.size == 0:
        raise ValueError(f"lags_frames: expected a 1-D sequence of frame offsets, got shape {lags.shape}")
    if lags.dtype.kind == "f" and np.all(np.isfinite(lags)) and np.all(lags == np.round(lags)):
        lags = lags.astype(np.int64)
    if lags.dtype.kind not in "iu":
        raise TypeError(f"lags_frames: expected integer frame offsets, got dtype {lags.dtype}")
    lags = lags.astype(np.int64)
    if np.any(lags < 0):
        raise ValueError(f"lags_frames: offsets must be >= 0, got {lags.tolist()}")
    return np.ascontiguousarray(lags)


# --------------------------------------------------------------------------- geometry


class _Geometry:
    """Subaperture grid, the valid-subaperture sequence and the FFT layout."""

    def __init__(self, mask: NDArray[np.bool_]) -> None:
        self.mask = mask
        self.n = mask.shape[0]
        iy, ix = np.nonzero(mask)  # row-major: the interaction matrix's order
        self.iy = iy.astype(np.int64)
        self.ix = ix.astype(np.int64)
        self.v = iy.size
        self.size = 2 * self.n - 1
        # Linear (not circular) correlation of N-point grids needs P >= 2N - 1.
        self.p = sfft.next_fast_len(self.size, real=True)
        self.pr = self.p // 2 + 1
        self.ext = np.arange(-(self.n - 1), self.n) % self.p
        self.mask_hat = self.fft(np.ones(self.v))
        # Subaperture pairs per separation, one frame, one axis: corr(M, M).
        self.pair_counts = np.rint(self.extract(self.mask_hat * np.conj(self.mask_hat)))
        self._bins: NDArray[np.int64] | None = None
        # Twiddle tables of the direct DFT (streaming, small grids): see _grid_dft.
        self.dft = self.n <= _DFT_MAX_N
        m = np.arange(self.n)
        col = 2 * np.pi * m[:, None] * np.arange(self.pr)[None, :] / self.p  # (N, Pr)
        row = 2 * np.pi * np.arange(self.p // 2 + 1)[:, None] * m[None, :] / self.p  # (P/2 + 1, N)
        self.col_tab = np.ascontiguousarray(np.concatenate([np.cos(col), -np.sin(col)], axis=1))
        self.row_tab = np.ascontiguousarray(np.stack([np.cos(row), np.sin(row)], axis=1))
        for array in (self.mask, self.iy, self.ix, self.ext, self.mask_hat, self.pair_counts, self.col_tab,
                      self.row_tab):
            array.setflags(write=False)  # shared through the cache below

    def grid(self, vectors: NDArray[np.float64]) -> NDArray[np.float64]:
        """(..., V) -> zero-padded (..., P, P)."""
        out = np.zeros(vectors.shape[:-1] + (self.p, self.p))
        out[..., self.iy, self.ix] = vectors
        return out

    def fft(self, vectors: NDArray[np.float64]) -> NDArray[np.complex128]:
        """(..., V) -> rfft2 of the zero-padded grid, (..., P, P // 2 + 1)."""
        return sfft.rfftn(self.grid(vectors), axes=(-2, -1))

    def extract(self, spectra: NDArray[np.complex128]) -> NDArray[np.float64]:
        """Cross-correlation spectra conj(A) B -> (..., 2N - 1, 2N - 1), centre = zero separation."""
        full = sfft.irfftn(spectra, s=(self.p, self.p), axes=(-2, -1))
        return full[..., self.ext[:, None], self.ext[None, :]]

    @property
    def bins(self) -> NDArray[np.int64]:
        """Separation bin of every (p, q) pair, flattened (V * V,), for the GEMM method."""
        if self._bins is None:
            dy = self.iy[None, :] - self.iy[:, None] + (self.n - 1)
            dx = self.ix[None, :] - self.ix[:, None] + (self.n - 1)
            self._bins = (dy * self.size + dx).ravel()
            self._bins.setflags(write=False)
        return self._bins


_GEOMETRIES: dict[tuple[tuple[int, int], bytes], _Geometry] = {}


def _geometry(mask: NDArray[np.bool_]) -> _Geometry:
    """The (immutable) geometry of a mask, cached: its separation bins cost ~0.1 ms for 9x9."""
    key = (mask.shape, np.packbits(mask).tobytes())
    geom = _GEOMETRIES.get(key)
    if geom is None:
        if len(_GEOMETRIES) >= 16:
            _GEOMETRIES.pop(next(iter(_GEOMETRIES)))
        geom = _GEOMETRIES[key] = _Geometry(mask.copy())
    return geom


def map_separations(n: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Separations (dx, dy) in subapertures of every map pixel, each (2N - 1, 2N - 1).

    ``map[a, b]`` is the separation dx = b - (N - 1) along x (columns) and
    dy = a - (N - 1) along y (rows).
    """
    d = np.arange(-(n - 1), n)
    dy, dx = np.meshgrid(d, d, indexing="ij")
    return dx, dy


def separation_offsets(subap_mask: ArrayLike, position_offsets: ArrayLike) -> NDArray[np.float64]:
    """Mean true separation minus grid separation of every map pixel, subapertures.

    A map pixel averages the pairs (p, q) with grid separation
    d = r_q - r_p; when subaperture p effectively measures at r_p + o_p (the
    centroid of its lit part, :func:`prex_ctrl.estimation.subapertures.illuminated_centroids`),
    the pixel's true mean separation is d + e(d) with

        e(d) = mean_{(p, q): r_q - r_p = d} (o_q - o_p),

    the mean over the pairs that the map weights equally (no dropouts).

    Parameters
    ----------
    subap_mask : array_like of bool, shape (N, N)
        Subapertures the maps are formed from.
    position_offsets : array_like, shape (2, N, N)
        (dx, dy) of each subaperture's effective position from its grid
        position, subapertures.

    Returns
    -------
    ndarray, shape (2, 2N - 1, 2N - 1)
        e_x, e_y per map pixel (layout of :func:`map_separations`); 0 where no pair.
    """
    geom = _geometry(_check_mask(subap_mask))
    offsets = _check_real("position_offsets", position_offsets)
    if offsets.shape != (2, geom.n, geom.n):
        raise ValueError(f"position_offsets: expected shape (2, {geom.n}, {geom.n}), got {offsets.shape}")
    out = np.zeros((2, geom.size, geom.size))
    counts = geom.pair_counts
    for axis in range(2):
        o = offsets[axis, geom.iy, geom.ix]
        if not np.all(np.isfinite(o)):
            raise ValueError("position_offsets: non-finite offset of a valid subaperture")
        diff = (o[None, :] - o[:, None]).ravel()  # pair (p, q) at row p, column q: o_q - o_p
        total = np.bincount(geom.bins, weights=diff, minlength=geom.size**2).reshape(geom.size, geom.size)
        out[axis] = np.where(counts > 0, total / np.where(counts > 0, counts, 1.0), 0.0)
    return out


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
def _accumulate_dropout_pairs(u_hat, e_hat, d_hat, ia, ib, il, weights, n_lags, want_delta):
    """Dropout corrections summed over frame pairs and axes (FFT domain).

    Delta = conj(E_a) U_b + conj(U_a) E_b + conj(E_a) E_b   (numerator)
    DD    = conj(D_a) D_b                                     (counts)
    """
    _, _, p, pr = d_hat.shape
    delta = np.zeros((n_lags, p, pr), dtype=np.complex128)
    dd = np.zeros((n_lags, p, pr), dtype=np.complex128)
    for m in range(ia.shape[0]):
        a = ia[m]
        b = ib[m]
        li = il[m]
        w = weights[m]
        for c in range(2):
            for i in range(p):
                for j in range(pr):
                    dd[li, i, j] += w * np.conj(d_hat[a, c, i, j]) * d_hat[b, c, i, j]
                    if want_delta:
                        ea = np.conj(e_hat[a, c, i, j])
                        delta[li, i, j] += w * (
                            ea * u_hat[b, c, i, j]
                            + np.conj(u_hat[a, c, i, j]) * e_hat[b, c, i, j]
                            + ea * e_hat[b, c, i, j]
                        )
    return delta, dd


@njit(cache=True)
def _stage_frame(frame, iy, ix, f_out, v_out, grid_buf, ring_f, front_slot):
    """Zero-filled values and validity of one frame, and the FFT input grids.

    grid_buf[0] <- grid of the new frame; grid_buf[1] <- grid of ring_f[front_slot]
    when front_slot >= 0 (a window frame whose spectrum must be recomputed).
    Returns True when a subaperture inside the mask is not finite.
    """
    drop = False
    for c in range(2):
        for k in range(iy.shape[0]):
            a = frame[c, iy[k], ix[k]]
            if np.isfinite(a):
                f_out[c, k] = a
                v_out[c, k] = True
            else:
                f_out[c, k] = 0.0
                v_out[c, k] = False
                drop = True
            grid_buf[0, c, iy[k], ix[k]] = f_out[c, k]
            if front_slot >= 0:
                grid_buf[1, c, iy[k], ix[k]] = ring_f[front_slot, c, k]
    return drop


@njit(cache=True, fastmath=True)
def _grid_dft(values, iy, ix, col_tab, row_tab, rows, acc, out):  # pragma: no cover - numba
    """rfft2 of the zero-padded P x P grid holding ``values`` (2, V) at (iy, ix): out (2, P, Pr).

    Separable, sparse and real where it can be: the half-spectrum along each
    grid row from its valid subapertures only (V Pr products), then the DFT
    along the N data rows with output rows u and P - u formed together (their
    twiddles are conjugate), ~N P Pr real products per part; the zero padding
    costs nothing.  Both axes and the real and imaginary parts share one
    contiguous row of 4 Pr numbers, so the inner loops are long enough to
    vectorise.  Tables: ``col_tab`` (N, 2 Pr) = [cos, -sin](2 pi j w / P);
    ``row_tab`` (P // 2 + 1, 2, N) = [cos, sin](2 pi i u / P).  Scratch:
    ``rows`` (N, 4 Pr), ``acc`` (2, 4 Pr).  Equals
    ``scipy.fft.rfftn(grid, axes=(-2, -1))`` to round-off.
    """
    n, pr2 = col_tab.shape
    pr = pr2 // 2
    width = 2 * pr2
    p = out.shape[1]
    rows[:, :] = 0.0
    for c in range(2):
        off = c * pr2
        for k in range(iy.shape[0]):
            a = values[c, k]
            row = rows[iy[k]]
            twiddle = col_tab[ix[k]]
            for w in range(pr2):
                row[off + w] += a * twiddle[w]
    x = acc[0]
    y = acc[1]
    for u in range(row_tab.shape[0]):
        x[:] = 0.0
        y[:] = 0.0
        for i in range(n):
            cu = row_tab[u, 0, i]
            su = row_tab[u, 1, i]
            row = rows[i]
            for w in range(width):
                x[w] += row[w] * cu
                y[w] += row[w] * su
        # F[u] = X - i Y and F[P - u] = X + i Y, with X = sum_i R_i cos, Y = sum_i R_i sin.
        mirror = 0 < u and 2 * u != p
        for c in range(2):
            off = c * pr2
            for w in range(pr):
                xr = x[off + w]
                xi = x[off + pr + w]
                yr = y[off + w]
                yi = y[off + pr + w]
                out[c, u, w] = complex(xr + yi, xi - yr)
                if mirror:
                    out[c, p - u, w] = complex(xr - yi, xi + yr)


@njit(cache=True)
def _stage_dft(frame, iy, ix, f_out, v_out, ring_f, front_slot, col_tab, row_tab, rows, acc, spectra):
    """As :func:`_stage_frame`, but transforms in place by :func:`_grid_dft`.

    spectra[0] <- spectrum of the new frame; spectra[1] <- that of ring_f[front_slot]
    when front_slot >= 0.  Returns True when a subaperture inside the mask is not finite.
    """
    drop = False
    for c in range(2):
        for k in range(iy.shape[0]):
            a = frame[c, iy[k], ix[k]]
            if np.isfinite(a):
                f_out[c, k] = a
                v_out[c, k] = True
            else:
                f_out[c, k] = 0.0
                v_out[c, k] = False
                drop = True
    _grid_dft(f_out, iy, ix, col_tab, row_tab, rows, acc, spectra[0])
    if front_slot >= 0:
        _grid_dft(ring_f[front_slot], iy, ix, col_tab, row_tab, rows, acc, spectra[1])
    return drop


@njit(cache=True, fastmath=True)
def _store_frame(slot, f, v, drop, v_count, ring_f, ring_v, ring_drop, sums):  # pragma: no cover - numba
    """Put one frame's slopes, validity and drop flag in ring slot ``slot`` and add it to
    the running per-subaperture sums (value, count, square): both windows keep these."""
    for c in range(2):
        for k in range(v_count):
            x = f[c, k]
            ring_f[slot, c, k] = x
            ring_v[slot, c, k] = v[c, k]
            sums[0, c, k] += x
            sums[1, c, k] += 1.0 if v[c, k] else 0.0
            sums[2, c, k] += x * x
    ring_drop[slot] = drop


@njit(cache=True, fastmath=True)
def _sliding_accumulate(n, window, max_lag, lags, f, v, drop, spectra, ring_f, ring_v, ring_drop,
                        f_new, f_front, sums, p_acc):
    """One frame into the sliding-window sums: drop the oldest frame's pairs, add the new ones."""
    r = max_lag + 1
    v_count = f.shape[1]
    _, p, pr = spectra.shape[1:]
    if n >= window:
        o = n - window
        so = o % window
        for c in range(2):
            for k in range(v_count):
                x = ring_f[so, c, k]
                sums[0, c, k] -= x
                sums[1, c, k] -= 1.0 if ring_v[so, c, k] else 0.0
                sums[2, c, k] -= x * x
        a = f_front[o % r]
        for li in range(lags.shape[0]):
            b = f_front[(o + lags[li]) % r]
            out = p_acc[li]
            for c in range(2):
                for i in range(p):
                    for j in range(pr):
                        out[c, i, j] -= np.conj(a[c, i, j]) * b[c, i, j]
    slot = n % window
    _store_frame(slot, f, v, drop, v_count, ring_f, ring_v, ring_drop, sums)
    new = spectra[0]
    f_new[n % r] = new
    start = max(0, n - window + 1)
    for li in range(lags.shape[0]):
        lag = lags[li]
        if n - lag >= start:
            a = f_new[(n - lag) % r]
            out = p_acc[li]
            for c in range(2):
                for i in range(p):
                    for j in range(pr):
                        out[c, i, j] += np.conj(a[c, i, j]) * new[c, i, j]
    # Keep the spectra of the window's first max_lag + 1 frames for their removal.
    if start == 0:
        if n <= max_lag:
            f_front[n % r] = new
    else:
        tf = start + max_lag
        if tf == n:
            f_front[tf % r] = new
        elif n - tf <= max_lag:
            f_front[tf % r] = f_new[tf % r]
        else:
            f_front[tf % r] = spectra[1]


@njit(cache=True, fastmath=True)
def _exponential_accumulate(n, lam, lags, f, v, drop, new, ring_f, ring_v, ring_drop, f_new,
                            sums, p_acc, a_sum, b_sum, da, db, n_pairs):
    """One frame into the exponentially weighted sums (every weight decays by lam per frame)."""
    r = ring_f.shape[0]
    v_count = f.shape[1]
    p, pr = new.shape[1:]
    sums *= lam
    p_acc *= lam
    a_sum *= lam
    b_sum *= lam
    da *= lam
    db *= lam
    n_pairs *= lam
    slot = n % r
    _store_frame(slot, f, v, drop, v_count, ring_f, ring_v, ring_drop, sums)
    f_new[slot] = new
    for li in range(lags.shape[0]):
        lag = lags[li]
        if n - lag < 0:
            continue
        j0 = (n - lag) % r
        a = f_new[j0]
        out = p_acc[li]
        for c in range(2):
            for i in range(p):
                for j in range(pr):
                    out[c, i, j] += np.conj(a[c, i, j]) * new[c, i, j]
            for k in range(v_count):
                a_sum[li, c, k] += ring_f[j0, c, k]
                b_sum[li, c, k] += f[c, k]
                da[li, c, k] += 0.0 if ring_v[j0, c, k] else 1.0
                db[li, c, k] += 0.0 if v[c, k] else 1.0
        n_pairs[li] += 1.0


@njit(cache=True)
def _window_pair_sums(ring_f, ring_v, sums, start, n, window, lags):
    """A_L, B_L, DA_L, DB_L and n_L of the sliding window [start, n - 1] from its frames."""
    n_lags = lags.shape[0]
    v_count = ring_f.shape[2]
    n_win = n - start
    a_sum = np.zeros((n_lags, 2, v_count))
    b_sum = np.zeros((n_lags, 2, v_count))
    da = np.zeros((n_lags, 2, v_count))
    db = np.zeros((n_lags, 2, v_count))
    n_pairs = np.zeros(n_lags)
    for li in range(n_lags):
        lag = lags[li]
        npairs = n_win - lag
        if npairs <= 0:
            continue
        n_pairs[li] = npairs
        # A = S - (last L frames); B = S - (first L frames); likewise for the validity.
        for c in range(2):
            for k in range(v_count):
                a_sum[li, c, k] = sums[0, c, k]
                b_sum[li, c, k] = sums[0, c, k]
                da[li, c, k] = npairs - sums[1, c, k]
                db[li, c, k] = npairs - sums[1, c, k]
        for t in range(n - lag, n):
            s = t % window
            for c in range(2):
                for k in range(v_count):
                    a_sum[li, c, k] -= ring_f[s, c, k]
                    if ring_v[s, c, k]:
                        da[li, c, k] += 1.0
        for t in range(start, start + lag):
            s = t % window
            for c in range(2):
                for k in range(v_count):
                    b_sum[li, c, k] -= ring_f[s, c, k]
                    if ring_v[s, c, k]:
                        db[li, c, k] += 1.0
    return a_sum, b_sum, da, db, n_pairs


@njit(cache=True)
def _window_dropout_pairs(ring_drop, start, n, window, lags):
    """Frame pairs (t, t+L) of the sliding window in which either frame has dropouts."""
    n_drop = 0
    for t in range(start, n):
        if ring_drop[t % window]:
            n_drop += 1
    n_max = 2 * n_drop * lags.shape[0]
    ia = np.empty(n_max, dtype=np.int64)
    ib = np.empty(n_max, dtype=np.int64)
    il = np.empty(n_max, dtype=np.int64)
    m = 0
    for li in range(lags.shape[0]):
        lag = lags[li]
        for t in range(start, n - lag):
            if ring_drop[t % window] or ring_drop[(t + lag) % window]:
                ia[m] = t
                ib[m] = t + lag
                il[m] = li
                m += 1
    return ia[:m], ib[:m], il[:m]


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


def _assemble_numerator(geom: _Geometry, p_acc, a_sum, b_sum, n_pairs, mu, delta_hat) -> NDArray[np.float64]:
    """N_L = sum_axes [P_L - corr(A_L, h) - corr(h, B_L) + n_L corr(h, h)] + dropout corrections."""
    h_hat = geom.fft(mu)  # (2, P, Pr): h = mask * mu
    a_hat = geom.fft(a_sum)  # (n_lags, 2, P, Pr)
    b_hat = geom.fft(b_sum)
    spectra = (
        p_acc
        - np.conj(a_hat) * h_hat[None]
        - np.conj(h_hat)[None] * b_hat
        + n_pairs[:, None, None, None] * (h_hat * np.conj(h_hat))[None]
    ).sum(axis=1)
    if delta_hat is not None:
        spectra = spectra + delta_hat
    return geom.extract(spectra)


def _dropout_terms(geom: _Geometry, f, v, ia, ib, il, weights, n_lags, mu, want_delta):
    """FFT-domain dropout corrections for the frame pairs (ia, ib) of lags il.

    ``f``, ``v``: (n_frames, 2, V) zero-filled values and validity of the frames
    that ``ia``/``ib`` index.
    """
    d = (~v).astype(np.float64)
    d_hat = geom.fft(d)
    if want_delta:
        u_hat = geom.fft(f - mu[None])
        e_hat = geom.fft(d * mu[None])
    else:
        u_hat = e_hat = d_hat[:0]
    return _accumulate_dropout_pairs(u_hat, e_hat, d_hat, ia, ib, il, weights, n_lags, want_delta)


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
        exact estimator that :class:`StreamingCovariance` reproduces.
    method : {"auto", "gemm", "fft"}
        Per-pair matrix products or FFTs (module docstring); the results
        agree to round-off.  "auto" takes "gemm" up to 160 valid subapertures.
    dtype : {numpy.float64, numpy.float32}
        Precision of the per-pair products (GEMM method): float32 is ~2.4x
        faster, with a relative error ~1e-6 of the map, 1e4 below the
        statistical error of 2 s of data; float64 is the exact estimator.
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
    if isinstance(binning, bool) or not isinstance(binning, (int, np.integer)) or binning < 1:
        raise ValueError(f"binning: expected an integer >= 1, got {binning!r}")
    binning = int(binning)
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
    """Contributing pairs per separation, both axes, from the dropout decomposition."""
    n_pairs, da, db = _dropout_sums(valid, frame_drop, lags)
    dd_hat = None
    if frame_drop.any():
        ia, ib, il = _batch_dropout_pairs(frame_drop, lags)
        if ia.size:
            frames, inverse = np.unique(np.concatenate([ia, ib]), return_inverse=True)
            ja, jb = inverse[: ia.size], inverse[ia.size :]
            v = valid[frames]
            _, dd_hat = _dropout_terms(
                geom, np.zeros(v.shape), v, ja, jb, il, np.ones(ia.size), lags.size,
                np.zeros((2, geom.v)), want_delta=False,
            )
    return _assemble_counts(geom, n_pairs, da, db, dd_hat, integer=True)


# --------------------------------------------------------------------------- streaming


class StreamingCovariance:
    """Running spatio-temporal covariance maps, one POL frame at a time.

    The same estimator as :func:`covariance_maps` (module docstring), over a
    window of recent frames, readable at any time with :meth:`maps`.

    Parameters
    ----------
    subap_mask : array_like of bool, shape (N, N)
        Valid subapertures.
    lags_frames : sequence of int
        Temporal offsets dt in frames (>= 0).
    window : {"sliding", "exponential"}
        "sliding": the last ``length_frames`` frames, all weighted equally;
        :meth:`maps` then equals ``covariance_maps(last_frames, mask, lags)``
        to round-off, dropouts included.  "exponential": frame t has weight
        exp(-(n - t) / length_frames) at frame n (a pair takes the weight of its
        later frame), for mean and covariance alike; exact without dropouts,
        and with them up to the drift of the mean since the dropout frame
        (their corrections are applied when the pair forms).
    length_frames : float
        Window length W (sliding, integer > max lag) or forgetting time tau
        (exponential), in frames.

    Notes
    -----
    Per frame: one zero-padded 2-D transform of the new frame (sliding windows
    longer than 2 max lag + 1 also re-transform one window frame, instead of
    keeping W spectra: 210 MB for 40x40 over 2000 frames) - a direct sparse DFT
    in numba up to 16x16 (~2 us for 9x9, where scipy.fft's call overhead alone
    is ~10 us), an FFT above - and, per lag, one product
    conj(F_{n-L}) F_n added (and, sliding, the oldest pair's subtracted).  The
    mean-removed maps are assembled at read time (module docstring), in
    O(n_lags P^2 log P) plus the window's dropout frames.  Sliding sums are
    kept by adding and subtracting; their round-off grows like
    sqrt(frames) * eps, i.e. negligibly over a night.  :meth:`reset` starts over.
    """

    def __init__(
        self,
        subap_mask: ArrayLike,
        lags_frames: Sequence[int] | ArrayLike,
        window: Literal["sliding", "exponential"] = "sliding",
        length_frames: float = 1000,
    ) -> None:
        self._geom = _geometry(_check_mask(subap_mask))
        self._lags = check_lags(lags_frames)
        self._max_lag = int(self._lags.max())
        if window not in WINDOWS:
            raise ValueError(f"window: expected one of {WINDOWS}, got {window!r}")
        self._window = window
        if window == "sliding":
            if not isinstance(length_frames, (int, np.integer)) and not float(length_frames).is_integer():
                raise ValueError(f"length_frames: a sliding window needs an integer length, got {length_frames!r}")
            if int(length_frames) <= self._max_lag:
                raise ValueError(
                    f"length_frames: a sliding window of {int(length_frames)} frames holds no pair "
                    f"at lag {self._max_lag}; it must be > the largest lag"
                )
            self._length: float = int(length_frames)
        else:
            if not (float(length_frames) > 0 and math.isfinite(float(length_frames))):
                raise ValueError(f"length_frames: expected a positive forgetting time, got {length_frames!r}")
            self._length = float(length_frames)
            self._lam = math.exp(-1.0 / self._length)
        self.reset()

    # ------------------------------------------------------------------ properties

    @property
    def subap_mask(self) -> NDArray[np.bool_]:
        """Valid subapertures (N, N) (a copy)."""
        return self._geom.mask.copy()

    @property
    def lags_frames(self) -> NDArray[np.int64]:
        """Temporal offsets, frames."""
        return self._lags.copy()

    @property
    def window(self) -> str:
        """"sliding" or "exponential"."""
        return self._window

    @property
    def length_frames(self) -> float:
        """Window length (sliding) or forgetting time (exponential), frames."""
        return self._length

    @property
    def n_frames(self) -> int:
        """Frames received since construction or :meth:`reset`."""
        return self._n

    @property
    def frames_in_window(self) -> float:
        """Frames in the window (sliding) or the sum of their weights (exponential)."""
        if self._window == "sliding":
            return float(min(self._n, self._length))
        return (1.0 - self._lam**self._n) / (1.0 - self._lam)

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Forget every frame."""
        g = self._geom
        n_lags = self._lags.size
        r = self._max_lag + 1
        depth = int(self._length) if self._window == "sliding" else r
        self._n = 0
        self._ring_f = np.zeros((depth, 2, g.v))
        self._ring_v = np.zeros((depth, 2, g.v), dtype=bool)
        self._ring_drop = np.zeros(depth, dtype=bool)
        self._f_new = np.zeros((r, 2, g.p, g.pr), dtype=np.complex128)
        self._sums = np.zeros((3, 2, g.v))  # sum f, sum v, sum f^2 (weighted)
        self._p_acc = np.zeros((n_lags, 2, g.p, g.pr), dtype=np.complex128)
        self._scratch_f = np.zeros((2, g.v))
        self._scratch_v = np.zeros((2, g.v), dtype=bool)
        self._grid_buf = np.zeros((2, 2, g.p, g.p))
        self._spectra = np.zeros((2, 2, g.p, g.pr), dtype=np.complex128)  # direct-DFT output
        self._dft_rows = np.zeros((g.n, 4 * g.pr))  # _grid_dft's scratch
        self._dft_acc = np.zeros((2, 4 * g.pr))
        if self._window == "sliding":
            self._f_front = np.zeros_like(self._f_new)
        else:
            self._a_sum = np.zeros((n_lags, 2, g.v))
            self._b_sum = np.zeros((n_lags, 2, g.v))
            self._da = np.zeros((n_lags, 2, g.v))
            self._db = np.zeros((n_lags, 2, g.v))
            self._n_pairs = np.zeros(n_lags)
            self._delta_hat = np.zeros((n_lags, g.p, g.pr), dtype=np.complex128)
            self._dd_hat = np.zeros((n_lags, g.p, g.pr), dtype=np.complex128)
            self._any_drop = False
            self._last_drop = -1  # the latest frame with a dropout (-1: none yet)

    def update(self, pol_frame: ArrayLike) -> None:
        """Add one frame of POL slopes.

        Parameters
        ----------
        pol_frame : array_like, shape (2, N, N)
            POL slopes of the next frame, m/m; NaN marks a missing subaperture.
        """
        g = self._geom
        frame = np.asarray(pol_frame)
        if frame.shape != (2, g.n, g.n):
            raise ValueError(f"pol_frame: expected shape (2, {g.n}, {g.n}), got {frame.shape}")
        if frame.dtype != np.float64:
            frame = _check_real("pol_frame", frame)
        n = self._n
        if self._window == "sliding":
            w = int(self._length)
            m = self._max_lag
            # A window longer than 2 m + 1 re-transforms the frame entering its first m + 1.
            front = (n - w + 1 + m) % w if (n >= w and w - 1 - m > m) else -1
            drop, spectra = self._stage(frame, front)
            _sliding_accumulate(n, w, m, self._lags, self._scratch_f, self._scratch_v, drop, spectra,
                                self._ring_f, self._ring_v, self._ring_drop, self._f_new, self._f_front,
                                self._sums, self._p_acc)
        else:
            drop, spectra = self._stage(frame, -1)
            spectra = spectra[0]
            if drop:
                self._last_drop = n
            if self._any_drop:
                self._delta_hat *= self._lam
                self._dd_hat *= self._lam
            _exponential_accumulate(n, self._lam, self._lags, self._scratch_f, self._scratch_v, drop,
                                    spectra, self._ring_f, self._ring_v, self._ring_drop, self._f_new,
                                    self._sums, self._p_acc, self._a_sum, self._b_sum, self._da,
                                    self._db, self._n_pairs)
            self._exponential_dropouts(n)
        self._n = n + 1

    def _stage(self, frame: NDArray[np.float64], front: int) -> tuple[bool, NDArray[np.complex128]]:
        """Stage the new frame (values, validity) and transform it, and ring slot ``front``
        when >= 0: (dropout flag, spectra (1 or 2, 2, P, Pr))."""
        g = self._geom
        if g.dft:
            drop = _stage_dft(frame, g.iy, g.ix, self._scratch_f, self._scratch_v, self._ring_f, front,
                              g.col_tab, g.row_tab, self._dft_rows, self._dft_acc, self._spectra)
            return drop, self._spectra
        drop = _stage_frame(frame, g.iy, g.ix, self._scratch_f, self._scratch_v, self._grid_buf,
                            self._ring_f, front)
        return drop, sfft.rfftn(self._grid_buf[: 1 if front < 0 else 2], axes=(-2, -1))

    def _exponential_dropouts(self, n: int) -> None:
        """Dropout corrections of the pairs completed by frame n, with the current mean."""
        if self._last_drop < n - self._max_lag:  # no frame of these pairs has a dropout
            return
        r = self._ring_f.shape[0]
        lags = self._lags
        partners = n - lags
        ok = partners >= 0
        hit = ok & (self._ring_drop[n % r] | self._ring_drop[np.where(ok, partners, 0) % r])
        if not hit.any():
            return
        self._any_drop = True
        il = np.flatnonzero(hit)
        slots = np.concatenate([[n % r], partners[il] % r])
        f = self._ring_f[slots]
        v = self._ring_v[slots]
        ia = np.arange(1, il.size + 1)
        ib = np.zeros(il.size, dtype=np.int64)
        delta, dd = _dropout_terms(self._geom, f, v, ia, ib, il.astype(np.int64), np.ones(il.size),
                                   lags.size, self._mean(), want_delta=True)
        self._delta_hat += delta
        self._dd_hat += dd

    def _mean(self) -> NDArray[np.float64]:
        total, count = self._sums[0], self._sums[1]
        return np.where(count > 0, total / np.where(count > 0, count, 1.0), 0.0)

    # ------------------------------------------------------------------ read

    def maps(self, return_counts: bool = False):
        """The current covariance maps.

        Returns
        -------
        maps : ndarray, shape (n_lags, 2N - 1, 2N - 1)
            As :func:`covariance_maps` over the window, (m/m)^2; NaN for lags
            with no pair yet.
        counts : ndarray, shape (n_lags, 2N - 1, 2N - 1)
            Only with ``return_counts``: contributing pairs (weights, for the
            exponential window).
        """
        g = self._geom
        mu = self._mean()
        if self._window == "sliding":
            w = int(self._length)
            start = max(0, self._n - w)
            a_sum, b_sum, da, db, n_pairs = _window_pair_sums(
                self._ring_f, self._ring_v, self._sums, start, self._n, w, self._lags
            )
            delta_hat = dd_hat = None
            ia, ib, il = _window_dropout_pairs(self._ring_drop, start, self._n, w, self._lags)
            if ia.size:
                frames, inverse = np.unique(np.concatenate([ia, ib]), return_inverse=True)
                slots = frames % w
                delta_hat, dd_hat = _dropout_terms(
                    g, self._ring_f[slots], self._ring_v[slots], inverse[: ia.size], inverse[ia.size :],
                    il, np.ones(ia.size), self._lags.size, mu, want_delta=True,
                )
            numerator = _assemble_numerator(g, self._p_acc, a_sum, b_sum, n_pairs, mu, delta_hat)
            counts = _assemble_counts(g, n_pairs, da, db, dd_hat, integer=True)
            maps = _ratio(numerator, counts, 0.5)
        else:
            delta_hat = self._delta_hat if self._any_drop else None
            dd_hat = self._dd_hat if self._any_drop else None
            numerator = _assemble_numerator(g, self._p_acc, self._a_sum, self._b_sum, self._n_pairs, mu,
                                            delta_hat)
            counts = _assemble_counts(g, self._n_pairs, self._da, self._db, dd_hat, integer=False)
            # Pair weights decay to ~0: a separation counts once its weight exceeds one part in 1e9.
            floor = 1e-9 * max(float(np.nanmax(counts)), 0.0) if counts.size else 0.0
            maps = _ratio(numerator, counts, max(floor, 1e-300))
        return (maps, counts) if return_counts else maps

    def variance(self) -> float:
        """Zero-lag slope variance over the window, (m/m)^2 (see :func:`zero_lag_variance`)."""
        total, count, square = self._sums
        with np.errstate(invalid="ignore", divide="ignore"):
            per = np.where(count > 0, square - total**2 / np.where(count > 0, count, 1.0), 0.0)
        # E[a^2] - E[a]^2 cancels to ~n eps E[a^2] for constant slopes: the same 1e-10 rule.
        return _variance_or_zero(float(per.sum()), float(square.sum()), float(count.sum()))
