"""The exact expected covariance maps of frozen-flow layers, for the estimator of the maps.

No screens, no noise: from the theory of :mod:`prex_ctrl.estimation.layers.slope_covariance`
(computed here on a wide grid, +-80 subapertures, for the record-long mean removal), for exactly the estimator
of :mod:`prex_ctrl.estimation.covariance.batch` on complete data: blocks of ``binning`` frames,
the per-subaperture temporal mean of the record removed.  For a layer of velocity u
(subapertures / s) and block time Delta, with C(tau)(d) = K(d - u tau Delta) the block series'
covariance, the map at an offset of L blocks of a B-block record is, per pair of subapertures,

    E[map_L](d) = C_b(L)(d) - sum_tau W_L(tau) C(tau)(d),
    W_L(tau) = (n1_L(tau) + n2_L(tau)) / (B (B - L)) - (B - |tau|) / B^2,

n1_L(tau) = #{(t, s): t + L - s = tau}, n2_L(tau) = #{(t, s): s - t = tau} over t < B - L and
s < B (one subaperture's mean against the other's sample, both ways, and the two means), C_b
the block average (a triangular smear over +-binning frames).  Every pair of subapertures at
separation d has the same expectation, so the mask enters only the pair counts.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import map_coordinates, spline_filter

_WIDE = 80  # subapertures kept each side of the theory's grid
_PER_SUBAP = 4  # grid samples per subaperture


def wide_shape(pitch_m: float, outer_scale_m: float):
    """The x/y-mean slope covariance of one von Karman layer, K(0) = 1, on +-80 subapertures.

    K(d) = F^-1[Phi(f) (|H_x(f)|^2 + |H_y(f)|^2) / 2](d pitch) / K(0), Phi ~ (|f|^2 + L0^-2)^(-11/6),
    |H_x|^2 = (2 sin(pi f_x p) / p)^2 sinc^2(f_y p): the mean gradient over a square subaperture
    of side p (computed here on its own grid, 2048^2 samples of p / 4).  Returns a function of
    (dx, dy) in subapertures (0 beyond the kept extent).
    """
    n, h = 2048, pitch_m / _PER_SUBAP
    f = np.fft.fftfreq(n, h)
    fx, fy = f[None, :], f[:, None]
    psd = (fx**2 + fy**2 + outer_scale_m**-2.0) ** (-11.0 / 6.0)
    psd[0, 0] = 0.0
    hx = (2 * np.sin(np.pi * fx * pitch_m) / pitch_m * np.sinc(fy * pitch_m)) ** 2
    hy = (2 * np.sin(np.pi * fy * pitch_m) / pitch_m * np.sinc(fx * pitch_m)) ** 2
    cov = np.fft.fftshift(np.real(np.fft.ifft2(psd * (hx + hy) / 2)))
    m = _WIDE * _PER_SUBAP
    c = n // 2
    grid = spline_filter(cov[c - m : c + m + 1, c - m : c + m + 1] / cov[c, c], order=3)

    def shape(dx, dy):
        x = np.asarray(dx, float) * _PER_SUBAP + m
        y = np.asarray(dy, float) * _PER_SUBAP + m
        out = map_coordinates(grid, np.vstack([y.ravel(), x.ravel()]), order=3, mode="constant", cval=0.0,
                              prefilter=False)
        return out.reshape(np.shape(x))

    return shape


def mean_removal_weights(n_blocks: int, lag: int) -> tuple[np.ndarray, np.ndarray]:
    """(tau, W_L(tau)) of the module docstring, tau in blocks."""
    b, n = n_blocks, n_blocks - lag
    ones_t, ones_s = np.ones(n), np.ones(b)
    # t + L - s = tau: tau from L - (B - 1) to L + n - 1; s - t = tau: from -(n - 1) to B - 1.
    n1 = np.convolve(ones_t, ones_s)  # index i <-> t - s = i - (B - 1)
    tau1 = np.arange(n1.size) - (b - 1) + lag
    n2 = n1[::-1]
    tau2 = np.arange(n2.size) - (n - 1)
    tau = np.arange(-(b - 1), b)
    w = np.zeros(tau.size)
    np.add.at(w, tau1 + b - 1, n1 / (b * n))
    np.add.at(w, tau2 + b - 1, n2 / (b * n))
    w -= (b - np.abs(tau)) / b**2
    return tau, w


def expected_maps(layers, lags_frames, n_frames, binning, rate_hz, pitch_m, outer_scale_m, *, smear=True,
                  mean_removal=True, size=17):
    """Expected maps (n_lags, size, size) of ``layers`` [(a, ux, uy subapertures / s), ...],
    ``a`` the x/y-mean slope variance of each; ``smear`` / ``mean_removal`` False leave those parts out."""
    shape = wide_shape(pitch_m, outer_scale_m)
    centre = (size - 1) // 2
    g = np.arange(size) - centre
    gx, gy = np.meshgrid(g, g)
    n_blocks = n_frames // binning
    block = binning / rate_hz
    out = np.zeros((len(lags_frames), size, size))
    for li, lag in enumerate(lags_frames):
        lb = int(lag) // binning
        for a, ux, uy in layers:
            if smear and binning > 1:
                m = np.arange(-(binning - 1), binning)
                wm = (binning - np.abs(m)) / binning**2
                for mm, ww in zip(m, wm):
                    dt = lb * block + mm / rate_hz
                    out[li] += a * ww * shape(gx - ux * dt, gy - uy * dt)
            else:
                out[li] += a * shape(gx - ux * lb * block, gy - uy * lb * block)
            if mean_removal:
                tau, w = mean_removal_weights(n_blocks, lb)
                keep = np.abs(w) > 0
                tau, w = tau[keep], w[keep]
                dx = gx[None] - ux * tau[:, None, None] * block
                dy = gy[None] - uy * tau[:, None, None] * block
                out[li] -= a * np.tensordot(w, shape(dx, dy), axes=1)
    return out
