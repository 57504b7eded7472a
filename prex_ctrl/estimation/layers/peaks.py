"""Significant peaks of each covariance map, the candidates of the layer tracks (detection step 2).

On the reliable part of a map (pixels with >= ``min_pair_fraction`` of the
most pairs), a local maximum not on its rim is a candidate layer when it is
above both ``min_peak_fraction`` of the reference variance and ``n_sigma``
times the noise floor

    sigma(d) = sigma_0 (C_max / C(d))^1/2,

sigma_0 the robust (MAD) scatter of the count-weighted map
(C(d) / C_max)^1/2 T(d) away from the peaks and the centre: a separation's
statistical error falls as the square root of its pair count C(d).
Positions are refined by a 3-point parabola per axis
(:func:`prex_ctrl.estimation.peaks.parabola_offset`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from prex_ctrl.estimation.peaks import interior_mask, local_maxima, parabola_offset

__all__ = ["PeakPool", "find_peaks", "lag_peaks"]

# MAD to standard deviation for Gaussian noise.
_MAD_TO_SIGMA = 1.4826


def lag_peaks(image, counts_rel, variance, min_fraction, n_sigma, fit_floor):
    """Significant interior maxima of one (reliable-only) map and its noise floor.

    Parameters
    ----------
    image : ndarray, shape (2N - 1, 2N - 1)
        Covariance map, (m/m)^2, NaN outside its reliable part.
    counts_rel : ndarray, shape like ``image``
        Pair counts over the most pairs, C(d) / C_max.
    variance : float
        Reference variance, (m/m)^2.
    min_fraction, n_sigma : float
        Thresholds (module docstring).
    fit_floor : float
        Maxima at least this high, (m/m)^2, are kept out of the noise estimate.

    Returns
    -------
    x, y, value : ndarray
        Peak positions relative to the centre, subapertures, and map values, (m/m)^2.
    sigma0 : float
        Noise of a separation with the most pairs, (m/m)^2.
    noise : ndarray, shape like ``image``
        Noise floor sigma(d), (m/m)^2.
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
    sigma0 = (_MAD_TO_SIGMA * float(np.median(np.abs(normalised - np.median(normalised))))
              if normalised.size > 8 else 0.0)
    with np.errstate(divide="ignore"):
        noise = sigma0 / np.sqrt(np.where(finite, counts_rel, np.nan))
    interior = interior_mask(image, 1)
    xs, ys, hs = [], [], []
    for r, c, v in zip(rows.tolist(), cols.tolist(), vals.tolist()):
        if v < min_fraction * variance or v < n_sigma * noise[r, c] or not interior[r, c]:
            continue
        xs.append(c - centre + parabola_offset(image[r, c - 1], v, image[r, c + 1]))
        ys.append(r - centre + parabola_offset(image[r - 1, c], v, image[r + 1, c]))
        hs.append(v)
    return np.array(xs), np.array(ys), np.array(hs), sigma0, noise


@dataclass(frozen=True)
class PeakPool:
    """The peaks of every moving offset, flattened: one entry per peak.

    Attributes
    ----------
    per_lag : dict
        Map index -> the :func:`lag_peaks` tuple of that map.
    x, y : ndarray
        Positions relative to the centre, subapertures.
    height : ndarray
        Map values over the reference variance.
    lag : ndarray of int64
        Map index of each peak.
    dt : ndarray
        Temporal offset of each peak, s.
    """

    per_lag: dict
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    height: NDArray[np.float64]
    lag: NDArray[np.int64]
    dt: NDArray[np.float64]

    @property
    def radius(self) -> NDArray[np.float64]:
        """Distance of each peak from the centre, subapertures."""
        return np.hypot(self.x, self.y)


def find_peaks(images, rel, moving_lags, dts, reference, min_peak_fraction, n_sigma) -> PeakPool:
    """Step 2: the significant peaks of the maps at the offsets ``moving_lags`` (indices), pooled.

    ``images`` are the reliable-only maps, ``rel`` their relative pair
    counts, ``dts`` the offsets of all maps in s, ``reference`` the
    variance, (m/m)^2, the strengths refer to.
    """
    per_lag = {}
    for li in moving_lags:
        per_lag[int(li)] = lag_peaks(images[li], rel[li], reference, min_peak_fraction, n_sigma,
                                     min_peak_fraction * reference)
    index = [(li, j) for li in per_lag for j in range(per_lag[li][0].size)]
    px = np.array([per_lag[li][0][j] for li, j in index])
    py = np.array([per_lag[li][1][j] for li, j in index])
    ph = np.array([per_lag[li][2][j] for li, j in index]) / reference
    plag = np.array([li for li, _ in index], dtype=np.int64)
    pdt = dts[plag] if plag.size else np.zeros(0)
    return PeakPool(per_lag, px, py, ph, plag, pdt)
