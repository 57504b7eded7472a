"""Subaperture-grid geometry of the covariance maps: masks, lags, separations and the layout cache.

A covariance map (:mod:`prex_ctrl.estimation.covariance.batch`) is indexed by
the grid separation d = r_q - r_p of two subapertures: it is (2N - 1, 2N - 1)
with zero separation at the centre [N-1, N-1]; ``map[N-1+dy, N-1+dx]`` is the
separation (dx, dy) in subapertures, dx along columns (x), dy along rows (y).
This module holds what depends on the subaperture mask only (the valid
subapertures in row-major order - the interaction matrix's order, see
``docs/conventions.md`` - the zero-padded FFT layout, the separation bin of
every subaperture pair), cached per mask because the maps of a night share
one mask, and the checks of the arguments every map function takes.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import scipy.fft as sfft
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "check_lags",
    "lag_grid",
    "map_separations",
    "separation_offsets",
]

# Geometries kept in the cache: a run uses one or two masks (full pupil, fully lit subapertures).
_CACHE_SIZE = 16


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
    """Subaperture grid, the valid-subaperture sequence and the FFT layout of one mask."""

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
        for array in (self.mask, self.iy, self.ix, self.ext, self.mask_hat, self.pair_counts):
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
    """The (immutable) geometry of a mask, cached: every map of a run reuses its separation bins."""
    key = (mask.shape, np.packbits(mask).tobytes())
    geom = _GEOMETRIES.get(key)
    if geom is None:
        if len(_GEOMETRIES) >= _CACHE_SIZE:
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


def lag_grid(
    frame_rate_hz: float,
    pitch_m: float,
    n_frames: int,
    *,
    spacing: Literal["geometric", "linear"],
    n_lags: int,
    binning: int,
    max_speed_m_s: float,
    max_lag_s: float,
) -> NDArray[np.int64]:
    """Temporal offsets from the fastest wind's to ``max_lag_s``, in frames.

    The shortest offset moves a ``max_speed_m_s`` layer 1.5 subapertures,
    tau_min = 1.5 pitch / v_max; the longest is ``max_lag_s``, capped at a quarter
    of the ``n_frames`` so that >= 3/4 of the frames pair. ``n_lags`` offsets
    are spread between them (``"geometric"``: np.geomspace, ``"linear"``:
    np.linspace), rounded to multiples of ``binning`` (duplicates merged) and
    kept below the last whole bin.

    Returns
    -------
    ndarray of int64
        Increasing offsets in frames.
    """
    longest = min(max_lag_s * frame_rate_hz, n_frames / 4.0)
    shortest = min(1.5 * pitch_m / max_speed_m_s * frame_rate_hz, longest)
    spread = np.geomspace if spacing == "geometric" else np.linspace
    lags = spread(max(shortest, 1.0), max(longest, 1.0), n_lags)
    lags = np.unique(np.maximum(np.round(lags / binning), 1).astype(np.int64) * binning)
    return lags[lags < (n_frames // binning) * binning]
