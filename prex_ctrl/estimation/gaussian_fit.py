"""Least-squares fits of 2-D Gaussians: one Levenberg-Marquardt solver compiled with numba.

The model is K >= 1 axis-aligned elliptical Gaussians on a common background,

    z = sum_k A_k exp(-(x - x_k)^2 / 2 sx_k^2 - (y - y_k)^2 / 2 sy_k^2) + c [+ gx x + gy y],

the sloping plane being optional.  Parameters are packed as
(A_1, x_1, y_1, sx_1, sy_1, ..., A_K, x_K, y_K, sx_K, sy_K, c[, gx, gy]).
A step that takes any width out of [w_min, w_max] is refused (a larger
damping is tried instead), so the widths stay positive and, with bounds,
inside them.

- :func:`fit_gaussian_2d`: one Gaussian on a constant, widths > 0 (the
  sub-subaperture peak position of :mod:`prex_ctrl.estimation.wind_fit`); the same
  answer as ``scipy.optimize.curve_fit`` at a small fraction of its cost.
- :func:`fit_gaussians_2d`: K Gaussians, optionally on a plane, widths
  bounded (blended peaks, :mod:`prex_ctrl.estimation.layers.deblend`).
- :func:`lm_fit_gaussians`: the numba kernel itself, for other numba
  kernels (no scaling of the values).
- :func:`solve_small`: the dense linear solver the kernel uses.

Both wrappers fit on values scaled to O(1) (z over max |z|) and scale the
amplitudes, the background and their covariances back.  The covariance is
(J^T J)^-1 SSR / (n - n_par), as ``scipy.optimize.curve_fit`` gives with
``absolute_sigma=False``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "DEFAULT_WIDTH_BOUNDS",
    "POSITIVE_WIDTH",
    "STATUS_CONVERGED",
    "STATUS_NOT_CONVERGED",
    "STATUS_SINGULAR",
    "STATUS_TOO_FEW_POINTS",
    "fit_gaussian_2d",
    "fit_gaussians_2d",
    "lm_fit_gaussians",
    "solve_small",
]

#: Status codes of :func:`lm_fit_gaussians`.
STATUS_CONVERGED = 0
STATUS_NOT_CONVERGED = 1
STATUS_SINGULAR = 2
STATUS_TOO_FEW_POINTS = 3

#: Default width bounds of :func:`fit_gaussians_2d`, subapertures: a turbulent layer's
#: covariance peak is ~0.9-1.0 wide on CIAO-like 9x9 maps (:mod:`prex_ctrl.estimation.layers.deblend`).
DEFAULT_WIDTH_BOUNDS = (0.3, 3.0)

#: Smallest positive float: as a lower width bound, "width > 0".
POSITIVE_WIDTH = float(np.nextafter(0.0, 1.0))


# --------------------------------------------------------------------------- numba kernels


@njit(cache=True)
def solve_small(a, b):
    """Solve a small dense system by Gaussian elimination with partial pivoting.

    Returns (x, ok); ok is False for a singular (or non-finite) matrix.
    """
    n = b.shape[0]
    m = a.copy()
    x = b.copy()
    for k in range(n):
        p = k
        best = abs(m[k, k])
        for i in range(k + 1, n):
            if abs(m[i, k]) > best:
                best = abs(m[i, k])
                p = i
        if not best > 0.0 or not np.isfinite(best):
            return x, False
        if p != k:
            for j in range(n):
                tmp = m[k, j]
                m[k, j] = m[p, j]
                m[p, j] = tmp
            tmp = x[k]
            x[k] = x[p]
            x[p] = tmp
        for i in range(k + 1, n):
            f = m[i, k] / m[k, k]
            if f != 0.0:
                for j in range(k, n):
                    m[i, j] -= f * m[k, j]
                x[i] -= f * x[k]
    for k in range(n - 1, -1, -1):
        s = x[k]
        for j in range(k + 1, n):
            s -= m[k, j] * x[j]
        x[k] = s / m[k, k]
    return x, True


@njit(cache=True)
def _residuals(p, x, y, z, k, plane, r, jac):
    """r = z - model and d model / d p (module docstring's model); returns the SSR."""
    c = p[5 * k]
    ssr = 0.0
    for i in range(z.shape[0]):
        model = c
        for m in range(k):
            b = 5 * m
            amp, sx, sy = p[b], p[b + 3], p[b + 4]
            qx = (x[i] - p[b + 1]) / sx
            qy = (y[i] - p[b + 2]) / sy
            e = math.exp(-0.5 * (qx * qx + qy * qy))
            ae = amp * e
            model += ae
            jac[i, b] = e
            jac[i, b + 1] = ae * qx / sx
            jac[i, b + 2] = ae * qy / sy
            jac[i, b + 3] = ae * qx * qx / sx
            jac[i, b + 4] = ae * qy * qy / sy
        jac[i, 5 * k] = 1.0
        if plane:
            model += p[5 * k + 1] * x[i] + p[5 * k + 2] * y[i]
            jac[i, 5 * k + 1] = x[i]
            jac[i, 5 * k + 2] = y[i]
        r[i] = z[i] - model
        ssr += r[i] * r[i]
    return ssr


@njit(cache=True)
def lm_fit_gaussians(x, y, z, p0, k, plane, max_iter, w_min, w_max):
    """Levenberg-Marquardt fit of k Gaussians + a constant (+ a plane), widths in [w_min, w_max].

    ``p0`` has 5 k + 1 parameters (5 k + 3 with ``plane``), packed as in the
    module docstring; x, y, z are float64 vectors.  Returns (params,
    covariance, status): :data:`STATUS_CONVERGED` (0), not converged (1),
    singular (2), too few points (3).
    """
    n = z.shape[0]
    n_par = p0.shape[0]
    p = p0.copy()
    cov = np.full((n_par, n_par), np.nan)
    if n <= n_par:
        return p, cov, 3
    r = np.empty(n)
    jac = np.empty((n, n_par))
    r_try = np.empty(n)
    jac_try = np.empty((n, n_par))
    ssr = _residuals(p, x, y, z, k, plane, r, jac)
    lam = 1e-3
    status = 1
    for _ in range(max_iter):
        jtj = jac.T @ jac
        grad = jac.T @ r
        improved = False
        while lam < 1e12:
            a = jtj.copy()
            for i in range(n_par):
                a[i, i] += lam * max(jtj[i, i], 1e-12)
            step, ok = solve_small(a, grad)
            if not ok:
                lam *= 10.0
                continue
            trial = p + step
            inside = True
            for m in range(k):
                for q in (3, 4):
                    w = trial[5 * m + q]
                    inside = inside and w_min <= w <= w_max
            if not inside:
                lam *= 10.0
                continue
            ssr_try = _residuals(trial, x, y, z, k, plane, r_try, jac_try)
            if ssr_try < ssr:
                small = ssr - ssr_try <= 1e-12 * ssr + 1e-300
                p = trial
                ssr = ssr_try
                r[:] = r_try
                jac[:, :] = jac_try
                lam = max(lam * 0.1, 1e-12)
                improved = True
                if small:
                    status = 0
                break
            lam *= 10.0
        if not improved:
            status = 0  # no downhill step left: at the minimum (to round-off)
            break
        if status == 0:
            break
    jtj = jac.T @ jac
    scale = ssr / (n - n_par)
    eye = np.eye(n_par)
    for q in range(n_par):
        column, ok = solve_small(jtj, eye[q])
        if not ok:
            return p, cov, 2
        for i in range(n_par):
            cov[i, q] = column[i] * scale
    return p, cov, status


# --------------------------------------------------------------------------- public fits


def _samples(x: ArrayLike, y: ArrayLike, z: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
    x = np.ascontiguousarray(x, dtype=np.float64).ravel()
    y = np.ascontiguousarray(y, dtype=np.float64).ravel()
    z = np.ascontiguousarray(z, dtype=np.float64).ravel()
    if not (x.shape == y.shape == z.shape):
        raise ValueError(f"x, y, z: expected equal shapes, got {x.shape}, {y.shape}, {z.shape}")
    return x, y, z


def _fit_scaled(x, y, z, p0, k, plane, max_iter, w_min, w_max):
    """The kernel on z / max|z|; amplitudes, background and covariance scaled back."""
    scale = float(np.max(np.abs(z))) if z.size else 0.0
    if not scale > 0:
        return np.full(p0.size, np.nan), np.full((p0.size, p0.size), np.nan), False
    amp = np.r_[np.arange(0, 5 * k, 5), np.arange(5 * k, p0.size)]  # amplitudes, c, gx, gy
    p0 = p0.copy()
    p0[amp] /= scale  # fit on O(1) values; rescale after
    params, cov, status = lm_fit_gaussians(
        x, y, z / scale, p0, k, bool(plane), int(max_iter), float(w_min), float(w_max)
    )
    params = params.copy()
    params[amp] *= scale
    cov = cov.copy()
    cov[amp, :] *= scale
    cov[:, amp] *= scale
    return params, cov, status == STATUS_CONVERGED


def fit_gaussian_2d(
    x: ArrayLike, y: ArrayLike, z: ArrayLike, p0: ArrayLike | None = None, max_iter: int = 100
) -> tuple[NDArray[np.float64], NDArray[np.float64], bool]:
    """Least-squares fit of z = A exp(-(x-x0)^2/2sx^2 - (y-y0)^2/2sy^2) + c.

    Parameters
    ----------
    x, y, z : array_like, shape (n,)
        Sample positions (subapertures) and values.
    p0 : array_like, shape (6,), optional
        Start (A, x0, y0, sx, sy, c); default from the data's maximum.
    max_iter : int
        Levenberg-Marquardt iterations.

    Returns
    -------
    params : ndarray, shape (6,)
        (A, x0, y0, sx, sy, c).
    covariance : ndarray, shape (6, 6)
        (J^T J)^-1 * SSR / (n - 6), as ``scipy.optimize.curve_fit`` gives
        with ``absolute_sigma=False``.
    converged : bool
    """
    x, y, z = _samples(x, y, z)
    if p0 is None:
        if not z.size:
            return np.full(6, np.nan), np.full((6, 6), np.nan), False
        k = int(np.argmax(z))
        p0 = np.array([z[k] - z.min(), x[k], y[k], 1.0, 1.0, z.min()])
    p0 = np.array(p0, dtype=np.float64).ravel()
    if p0.size != 6:
        raise ValueError(f"p0: expected 6 parameters (A, x0, y0, sx, sy, c), got {p0.size}")
    return _fit_scaled(x, y, z, p0, 1, False, max_iter, POSITIVE_WIDTH, math.inf)


def fit_gaussians_2d(
    x: ArrayLike,
    y: ArrayLike,
    z: ArrayLike,
    p0: ArrayLike,
    *,
    plane: bool = False,
    max_iter: int = 100,
    width_bounds: tuple[float, float] = DEFAULT_WIDTH_BOUNDS,
) -> tuple[NDArray[np.float64], NDArray[np.float64], bool]:
    """Joint least-squares fit of K Gaussians on a common background (blended peaks).

    z = sum_k A_k exp(-(x - x_k)^2 / 2 sx_k^2 - (y - y_k)^2 / 2 sy_k^2) + c [+ gx x + gy y].

    The plane takes up the sloping wing of a neighbouring layer's peak: the
    slope covariance falls off over several subapertures, much more slowly
    than a Gaussian, so without it a close neighbour pulls the fitted
    position towards itself (by ~0.15 subaperture at 3.8 subapertures apart
    on CIAO-like maps).  K = 1 without the plane is :func:`fit_gaussian_2d`
    inside the width bounds.

    Parameters
    ----------
    x, y, z : array_like, shape (n,)
        Sample positions (subapertures) and values.
    p0 : array_like, shape (5 K + 1,) or (5 K + 3,) with ``plane``
        Start (A_1, x_1, y_1, sx_1, sy_1, ..., A_K, ..., sy_K, c[, gx, gy]).
    plane : bool
        Fit a sloping background.
    max_iter : int
        Levenberg-Marquardt iterations.
    width_bounds : (float, float)
        Allowed sx, sy, subapertures (steps leaving them are refused); the
        default is the range of a layer's peak on CIAO-like maps
        (:mod:`prex_ctrl.estimation.layers.deblend`).

    Returns
    -------
    params : ndarray, shape like ``p0``
    covariance : ndarray, shape (n_par, n_par)
        (J^T J)^-1 SSR / (n - n_par).
    converged : bool
    """
    x, y, z = _samples(x, y, z)
    p0 = np.array(p0, dtype=np.float64).ravel()
    extra = 3 if plane else 1
    if (p0.size - extra) % 5 or p0.size < 5 + extra:
        raise ValueError(f"p0: expected 5 K + {extra} parameters, got {p0.size}")
    k = (p0.size - extra) // 5
    return _fit_scaled(x, y, z, p0, k, plane, max_iter, width_bounds[0], width_bounds[1])
