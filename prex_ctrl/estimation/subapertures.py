"""Which subapertures of a Shack-Hartmann grid lie wholly inside the pupil.

A partially illuminated subaperture measures the mean gradient over its lit
part only, a region that does not translate with the turbulence as a full
subaperture does. In frozen flow this breaks the identity
S_b(t + dt) = S_(b - v dt)(t) on which the covariance-map wind estimate rests,
and biases the peak outwards: on the plant, +1.7 % in speed with CIAO's 68
subapertures (24 of them partly lit), none with the 44 fully lit ones. The wind
estimate therefore uses the fully lit subapertures by default.

The bias has a simple first-order cause: a partly lit subaperture's slope is
the mean gradient over its lit part, i.e. (for a smooth wavefront) the
gradient at that part's centroid, which lies inside the pupil rather than at
the square's centre. :func:`illuminated_centroids` gives those centroids, and
:func:`prex_ctrl.estimation.covariance.separation_offsets` turns them into the true
mean separation of each covariance-map pixel, so that the peak can be located
in true separations and the partly lit subapertures (more pairs, less
scatter) used without the bias.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import binary_erosion

from prex_ctrl.validation import integer_at_least

__all__ = ["fully_illuminated_mask", "illuminated_centroids"]


def fully_illuminated_mask(
    subap_mask: ArrayLike, diameter_m: float | None = None, obstruction_m: float | None = None
) -> NDArray[np.bool_]:
    """Valid subapertures entirely inside the annular pupil.

    Parameters
    ----------
    subap_mask : array_like of bool, shape (N, N)
        Valid subapertures of an N x N grid tiling the pupil (pitch D / N).
    diameter_m, obstruction_m : float, optional
        Pupil outer diameter D and central obstruction d, m. Without them the
        geometry is unknown and the subapertures with all 8 neighbours valid
        are kept (the outer ring and the ring round the obstruction dropped).

    Returns
    -------
    ndarray of bool, shape (N, N)
        A subset of ``subap_mask``: a square is kept when its farthest corner is
        within D / 2 of the centre and its nearest point is beyond d / 2.
    """
    mask = np.asarray(subap_mask, dtype=bool)
    if mask.ndim != 2 or mask.shape[0] != mask.shape[1]:
        raise ValueError(f"subap_mask: expected a square (N, N) array, got shape {mask.shape}")
    if diameter_m is None:
        return binary_erosion(mask, structure=np.ones((3, 3)), border_value=0)
    if not diameter_m > 0 or obstruction_m is None or not 0 <= obstruction_m < diameter_m:
        raise ValueError(
            f"diameter_m, obstruction_m: expected 0 <= obstruction < diameter, got {diameter_m}, {obstruction_m}"
        )
    n = mask.shape[0]
    pitch = diameter_m / n
    edges = np.arange(n + 1) * pitch - diameter_m / 2
    lo, hi = edges[:-1], edges[1:]
    # Per axis: the farthest and the nearest coordinate of each square from the centre.
    far = np.maximum(np.abs(lo), np.abs(hi))
    near = np.where((lo < 0) & (hi > 0), 0.0, np.minimum(np.abs(lo), np.abs(hi)))
    far_r = np.hypot(far[:, None], far[None, :])
    near_r = np.hypot(near[:, None], near[None, :])
    return mask & (far_r <= diameter_m / 2 + 1e-12) & (near_r >= obstruction_m / 2 - 1e-12)


def _check_pupil(subap_mask: ArrayLike, diameter_m: float, obstruction_m: float) -> NDArray[np.bool_]:
    mask = np.asarray(subap_mask, dtype=bool)
    if mask.ndim != 2 or mask.shape[0] != mask.shape[1]:
        raise ValueError(f"subap_mask: expected a square (N, N) array, got shape {mask.shape}")
    if not (np.isfinite(diameter_m) and diameter_m > 0 and 0 <= obstruction_m < diameter_m):
        raise ValueError(
            f"diameter_m, obstruction_m: expected 0 <= obstruction < diameter, got {diameter_m}, {obstruction_m}"
        )
    return mask


def illuminated_centroids(
    subap_mask: ArrayLike, diameter_m: float, obstruction_m: float, supersampling: int = 64
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Centroid and area of the lit part of every subaperture of an annular pupil.

    The slope a Shack-Hartmann subaperture measures is the mean wavefront
    gradient over its lit part (geometric optics), to first order the
    gradient at that part's centroid; for a fully lit square that is its
    centre, for a partly lit one a point shifted towards the inside of the
    pupil.

    Parameters
    ----------
    subap_mask : array_like of bool, shape (N, N)
        Valid subapertures of an N x N grid tiling the pupil (pitch D / N).
    diameter_m, obstruction_m : float
        Pupil outer diameter D and central obstruction d, m.
    supersampling : int
        Sample points per subaperture side (midpoint rule); the centroid
        error is ~1 / supersampling^2 of a subaperture for a smooth boundary.

    Returns
    -------
    offsets : ndarray, shape (2, N, N)
        Centroid minus square centre, (dx, dy) in subapertures (x along
        columns, y along rows); 0 outside ``subap_mask`` and where nothing is lit.
    fraction : ndarray, shape (N, N)
        Lit fraction of each square, in [0, 1].
    """
    mask = _check_pupil(subap_mask, diameter_m, obstruction_m)
    integer_at_least(supersampling, "supersampling", 1)
    n, s = mask.shape[0], int(supersampling)
    # Sample positions inside one square, in subapertures from its centre; the grid's centre
    # is the pupil's centre, at (N - 1) / 2 in subaperture indices.
    local = (np.arange(s) + 0.5) / s - 0.5
    centres = np.arange(n) - (n - 1) / 2
    coord = (centres[:, None] + local[None, :]) * (diameter_m / n)  # (N, s), m
    r = np.hypot(coord[:, None, :, None], coord[None, :, None, :])  # (row, col, sy, sx)
    lit = (r <= diameter_m / 2) & (r >= obstruction_m / 2)
    area = lit.sum(axis=(2, 3)).astype(np.float64)
    fraction = area / s**2
    with np.errstate(invalid="ignore", divide="ignore"):
        dx = np.where(area > 0, (lit * local[None, None, None, :]).sum(axis=(2, 3)) / area, 0.0)
        dy = np.where(area > 0, (lit * local[None, None, :, None]).sum(axis=(2, 3)) / area, 0.0)
    offsets = np.where(mask, np.stack([dx, dy]), 0.0)
    return offsets, fraction


def wind_fit_inputs(subap_mask: ArrayLike, diameter_m: float | None, obstruction_m: float | None,
                    *, on_grid: bool = False) -> dict:
    """Keyword arguments of :func:`prex_ctrl.estimation.wind_fit.estimate_wind` for a pupil.

    Every valid subaperture is used, located at the centroid of its lit part
    (:func:`illuminated_centroids`), which removes the speed bias of the partly lit edge
    subapertures (+1.3 % for CIAO's 68 on the grid) without discarding their data.

    Parameters
    ----------
    subap_mask : array_like of bool, shape (N, N)
        Valid subapertures.
    diameter_m, obstruction_m : float or None
        Pupil outer diameter and central obstruction, m; None when unknown (then the
        subapertures stay on the grid).
    on_grid : bool
        Keep the subapertures at their grid positions (the paper's method).

    Returns
    -------
    dict
        ``{"position_offsets": (2, N, N) array}``, or ``{}`` on the grid.
    """
    if on_grid or diameter_m is None:
        return {}
    offsets, _ = illuminated_centroids(subap_mask, diameter_m, 0.0 if obstruction_m is None else obstruction_m)
    return {"position_offsets": offsets}
