"""Peaks of a covariance map: local maxima, the reliable interior, sub-pixel peak positions.

A frozen-flow layer shows in the spatio-temporal covariance map at offset dt
as a peak at separation v dt / pitch (Perera et al. 2021, sec. 4;
:mod:`prex_ctrl.estimation.covariance`).  The wind fit
(:mod:`prex_ctrl.estimation.wind_fit`) and the layer detection
(:mod:`prex_ctrl.estimation.layers`) both find such peaks with the tools
here: the local maxima of a map, the pixels far enough from its NaN rim to
trust, a 2-D Gaussian fit in a window around a maximum (re-centred when the
fit lands on another pixel) and the 3-point parabola of a sampled maximum.
Maps are float64 (2N - 1, 2N - 1) arrays with NaN where no subaperture pair
contributes; positions are in map pixels (subapertures of separation).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from prex_ctrl.estimation.gaussian_fit import POSITIVE_WIDTH, lm_fit_gaussians

__all__ = [
    "fit_peak",
    "fit_peak_window",
    "interior_mask",
    "local_maxima",
    "parabola_offset",
]


@njit(cache=True)
def local_maxima(image):
    """Pixels >= all finite 8-neighbours and > at least one; sorted by value, descending.

    ``image`` is a float64 map (NaN pixels are skipped and ignored as
    neighbours).  Returns (rows, cols, values): int64, int64, float64 arrays.
    """
    rows, cols = image.shape
    ri = np.empty(rows * cols, dtype=np.int64)
    ci = np.empty(rows * cols, dtype=np.int64)
    vals = np.empty(rows * cols)
    m = 0
    for i in range(rows):
        for j in range(cols):
            v = image[i, j]
            if not np.isfinite(v):
                continue
            is_max = True
            above_one = False
            for di in range(-1, 2):
                for dj in range(-1, 2):
                    if di == 0 and dj == 0:
                        continue
                    a = i + di
                    b = j + dj
                    if a < 0 or a >= rows or b < 0 or b >= cols:
                        continue
                    w = image[a, b]
                    if not np.isfinite(w):
                        continue
                    if w > v:
                        is_max = False
                    elif w < v:
                        above_one = True
            if is_max and above_one:
                ri[m] = i
                ci[m] = j
                vals[m] = v
                m += 1
    order = np.argsort(-vals[:m])
    return ri[:m][order], ci[:m][order], vals[:m][order]


@njit(cache=True)
def interior_mask(image, margin):
    """Pixels whose (2 margin + 1)^2 neighbourhood is finite and inside the map.

    ``image`` is a float64 map, ``margin`` an int; returns a bool array of its shape.
    """
    rows, cols = image.shape
    out = np.zeros((rows, cols), dtype=np.bool_)
    for i in range(margin, rows - margin):
        for j in range(margin, cols - margin):
            ok = True
            for a in range(i - margin, i + margin + 1):
                for b in range(j - margin, j + margin + 1):
                    if not np.isfinite(image[a, b]):
                        ok = False
            out[i, j] = ok
    return out


@njit(cache=True)
def fit_peak_window(image, offsets, row, col, half, max_iter):
    """One 2-D Gaussian on a constant, fitted on the finite pixels of the window around (row, col).

    The model is

        z(x, y) = A exp(-(x - x0)^2 / (2 sx^2) - (y - y0)^2 / (2 sy^2)) + c

    (:func:`prex_ctrl.estimation.gaussian_fit.lm_fit_gaussians`, widths > 0).

    Parameters
    ----------
    image : ndarray of float64, shape (size, size)
        Covariance map, (m/m)^2; NaN pixels are left out.
    offsets : ndarray of float64, shape (2, size, size)
        True minus grid separation of every pixel, subapertures
        (:func:`prex_ctrl.estimation.covariance.separation_offsets`; zeros
        for the grid): pixel (i, j) sits at
        (j - col + offsets[0, i, j], i - row + offsets[1, i, j]).
    row, col : int
        Window centre, map pixels.
    half : int
        The window is (2 half + 1)^2 pixels, clipped to the map.
    max_iter : int
        Levenberg-Marquardt iterations.

    Returns
    -------
    params : ndarray, shape (6,)
        (A, x0, y0, sx, sy, c), positions relative to (col, row) in
        subapertures, A and c in the map's units (values are scaled to O(1)
        for the fit and back).
    cov : ndarray, shape (6, 6)
        Their covariance.
    ok : bool
        Converged, A > 0, the centre within the window, all finite.
    """
    size = image.shape[0]
    r0, r1 = max(0, row - half), min(size, row + half + 1)
    c0, c1 = max(0, col - half), min(size, col + half + 1)
    m = (r1 - r0) * (c1 - c0)
    x = np.empty(m)
    y = np.empty(m)
    z = np.empty(m)
    n = 0
    for i in range(r0, r1):
        for j in range(c0, c1):
            v = image[i, j]
            if np.isfinite(v):
                x[n] = j - col + offsets[0, i, j]
                y[n] = i - row + offsets[1, i, j]
                z[n] = v
                n += 1
    params = np.full(6, np.nan)
    cov = np.full((6, 6), np.nan)
    if n <= 6 or not np.isfinite(image[row, col]):
        return params, cov, False
    scale = 0.0
    low = np.inf
    for k in range(n):
        scale = max(scale, abs(z[k]))
        low = min(low, z[k])
    if not scale > 0:
        return params, cov, False
    p0 = np.array([(image[row, col] - low) / scale, 0.0, 0.0, 1.0, 1.0, low / scale])
    # one Gaussian on a constant, widths > 0
    params, cov, status = lm_fit_gaussians(
        x[:n], y[:n], z[:n] / scale, p0, 1, False, max_iter, POSITIVE_WIDTH, np.inf
    )
    ok = status == 0 and params[0] > 0 and abs(params[1]) <= half + 0.5 and abs(params[2]) <= half + 0.5
    for k in range(6):
        ok = ok and np.isfinite(params[k])
    params[0] *= scale
    params[5] *= scale
    for k in range(6):
        cov[0, k] *= scale
        cov[k, 0] *= scale
        cov[5, k] *= scale
        cov[k, 5] *= scale
    return params, cov, ok


@njit(cache=True)
def fit_peak(image, offsets, row, col, half, max_iter):
    """:func:`fit_peak_window` around (row, col), re-centred (twice at most) when the fit lands off the pixel.

    Arguments as :func:`fit_peak_window`.  Returns (ok, fitted row, fitted
    column, params, cov): the fitted position in map pixels (the window
    centre plus the fitted offset), ``params`` and ``cov`` of the last
    accepted window.
    """
    size = image.shape[0]
    params, cov, ok = fit_peak_window(image, offsets, row, col, half, max_iter)
    for _ in range(2):
        if not ok:
            break
        new_row = row + int(np.round(params[2]))
        new_col = col + int(np.round(params[1]))
        if (new_row == row and new_col == col) or not (0 <= new_row < size and 0 <= new_col < size):
            break
        if not np.isfinite(image[new_row, new_col]):
            break
        p2, c2, ok2 = fit_peak_window(image, offsets, new_row, new_col, half, max_iter)
        if not ok2:
            break
        row, col, params, cov = new_row, new_col, p2, c2
    return ok, row + params[2], col + params[1], params, cov



def parabola_offset(lo: float, mid: float, hi: float) -> float:
    """Sub-pixel offset of a sampled maximum from a 3-point parabola, in [-0.5, 0.5].

    For samples f(-1) = ``lo``, f(0) = ``mid``, f(+1) = ``hi`` the vertex of
    the parabola through them is at

        x = (lo - hi) / (2 (lo - 2 mid + hi)),

    clipped to half a pixel; 0 when the samples do not curve downwards.
    """
    curv = lo - 2.0 * mid + hi
    if not (math.isfinite(curv) and curv < 0):
        return 0.0
    return max(-0.5, min(0.5, 0.5 * (lo - hi) / curv))
