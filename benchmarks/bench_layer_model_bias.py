"""Is the joint layer fit biased on noise-free data?  Fit it to the exact expected maps.

Run::

    python benchmarks/bench_layer_model_bias.py [--seconds 10] [--profile fig3|two]

No screens, no noise: the expected covariance maps of the true layers, built from the theory
of :mod:`prex_ctrl.estimation.layers.slope_covariance` (on a wide grid, +-80 subapertures),
for exactly the estimator of :mod:`prex_ctrl.estimation.covariance.batch` on complete data:
blocks of ``binning`` frames, the per-subaperture temporal mean of the record removed.  For a
layer of velocity u (subapertures / s) and block time Delta, with C(tau)(d) = K(d - u tau Delta)
the block series' covariance, the map at an offset of L blocks of a B-block record is, per pair,

    E[map_L](d) = C_b(L)(d) - sum_tau W_L(tau) C(tau)(d),
    W_L(tau) = (n1_L(tau) + n2_L(tau)) / (B (B - L)) - (B - |tau|) / B^2,

n1_L(tau) = #{(t, s): t + L - s = tau}, n2_L(tau) = #{(t, s): s - t = tau} over the record's
t < B - L and s < B (the mean of p's slope against q's sample, q's mean against p's sample,
and the two means), C_b the block average (a triangular smear of +-binning frames).  The map
is the same function of d for every pair of subapertures, so the mask only enters the counts.

Prints, per model of the maps (the pure sum of moved peaks; with the block smear; with the
mean removal too), the velocities :func:`fit_layers_jointly` returns against the truth.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from scipy.ndimage import map_coordinates

from prex_ctrl.estimation.covariance import batch_maps
from prex_ctrl.estimation.layers import slope_covariance as sc
from prex_ctrl.estimation.layers.detection import default_layer_lags
from prex_ctrl.estimation.layers.joint_fit import fit_layers_jointly
from prex_ctrl.estimation.subapertures import fully_illuminated_mask
from prex_ctrl.estimation.wind_fit import choose_binning

PROFILES = {
    "fig3": [(0.4, 5.0, 0.0), (0.3, 10.0, 45.0), (0.3, 15.0, 180.0)],
    "two": [(0.6, 8.0, 30.0), (0.4, 16.0, 200.0)],
}
_WIDE = 80  # subapertures each side of the wide theory grid


def wide_shape(pitch_m: float, outer_scale_m: float):
    """K of eq. (2) of joint_fit on +-_WIDE subapertures: a function of (dx, dy) in subapertures."""
    saved = sc._HALF_EXTENT
    sc._HALF_EXTENT = _WIDE
    try:
        grid = sc._grids.__wrapped__(float(pitch_m), float(outer_scale_m))["mean"]
    finally:
        sc._HALF_EXTENT = saved
    m = _WIDE * sc._OVERSAMPLE

    def shape(dx, dy):
        x = np.asarray(dx, float) * sc._OVERSAMPLE + m
        y = np.asarray(dy, float) * sc._OVERSAMPLE + m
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
    """Expected maps (n_lags, size, size) of ``layers`` [(a, ux, uy subapertures / s), ...]."""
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--profile", choices=sorted(PROFILES), default="fig3")
    parser.add_argument("--outer-scale", type=float, default=25.0, help="true L0 of the maps, m")
    args = parser.parse_args()
    rate, n_sub, diameter, obstruction = 500.0, 9, 8.2, 1.1
    pitch = diameter / n_sub
    c = (np.arange(n_sub) + 0.5) * pitch - diameter / 2
    r = np.hypot(c[:, None], c[None, :])
    mask = fully_illuminated_mask((r <= diameter / 2 - pitch / 2 + 1e-9) & (r >= obstruction), diameter, obstruction)
    n_frames = int(round(args.seconds * rate))
    binning = choose_binning(rate, pitch, 25.0, None)
    lags = np.r_[0, default_layer_lags(rate, pitch, n_frames, binning=binning, max_speed_m_s=25.0)]
    counts = batch_maps(np.random.default_rng(0).normal(size=(n_frames, 2, n_sub, n_sub)), mask, lags, binning,
                        "auto", np.float64)[1]
    truth = PROFILES[args.profile]
    layers = [(w, v * math.cos(math.radians(a)) / pitch, v * math.sin(math.radians(a)) / pitch) for w, v, a in truth]
    print(f"{args.profile}, {args.seconds:g} s, 9x9 ({mask.sum()} fully lit), binning {binning}, "
          f"lags {lags.tolist()}, true L0 {args.outer_scale:g} m")
    for label, smear, removal in (("sum of moved peaks", False, False), ("+ block smear", True, False),
                                  ("+ mean removal (the estimator's expectation)", True, True)):
        maps = expected_maps(layers, lags, n_frames, binning, rate, pitch, args.outer_scale, smear=smear,
                             mean_removal=removal)
        for fixed in (None, args.outer_scale):
            t0 = time.perf_counter()
            fit = fit_layers_jointly(maps, counts, lags, rate, pitch, 1.0, outer_scale_m=fixed)
            found = ", ".join(f"{l['speed_m_s']:.2f}@{l['direction_deg']:.1f}({l['strength']:.2f})"
                              for l in sorted(fit.layers, key=lambda l: l["speed_m_s"]))
            print(f"  {label:46s} L0 {'fitted' if fixed is None else 'true  '} {fit.outer_scale_m:5.1f} m: "
                  f"{found}  explained {fit.explained:.4f}  [{time.perf_counter() - t0:.0f} s]")


if __name__ == "__main__":
    main()
