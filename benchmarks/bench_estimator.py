"""Timing of the P-REx estimator core on one core: POL slopes, covariance maps, wind fit.

Usage::

    python benchmarks/bench_estimator.py [--repeats 200] [--accuracy SEEDS]

Pins BLAS to one thread (before numpy loads), warms up the numba kernels,
then prints the median (and the 10-90 % range) of many runs.  The reference
point is the paper's 280 ms median for a wind estimate from 2 s of 500 Hz
CIAO data (Perera et al. 2021, sec. 4.1).  Timings on a shared machine vary;
compare medians.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import math
import time

import numpy as np
import scipy.fft as sfft
from timing import timed

from prex_ctrl.estimation.covariance import covariance_maps
from prex_ctrl.estimation.pol import PolSlopeReconstructor, pol_slopes_batch
from prex_ctrl.estimation.subapertures import illuminated_centroids
from prex_ctrl.estimation.wind_fit import default_binning, default_lags, estimate_wind, fit_wind


def pupil_mask(n: int, obstruction: float = 0.14) -> np.ndarray:
    c = (n - 1) / 2
    yy, xx = np.mgrid[:n, :n]
    r = np.hypot(yy - c, xx - c) / (n / 2)
    return (r <= 1.0) & (r >= obstruction)


def frozen_flow(n: int, pitch: float, rate: float, n_frames: int, speed: float, direction: float,
                seed: int = 0) -> np.ndarray:
    """One von Karman layer moved by v t (Fourier shift); subaperture-mean gradients."""
    rng = np.random.default_rng(seed)
    m = sfft.next_fast_len(4 * n + 32)
    k = sfft.fftfreq(m, pitch)
    ky, kx = np.meshgrid(k, k, indexing="ij")
    psd = (kx**2 + ky**2 + 1 / 25.0**2) ** (-11 / 6)
    psd[0, 0] = 0
    w_hat = sfft.fft2(rng.standard_normal((m, m))) * np.sqrt(psd)
    box = np.sinc(kx * pitch) * np.sinc(ky * pitch)
    vx, vy = speed * math.cos(math.radians(direction)), speed * math.sin(math.radians(direction))
    out = np.empty((n_frames, 2, n, n))
    for start in range(0, n_frames, 100):
        t = (np.arange(start, min(start + 100, n_frames)) / rate)[:, None, None]
        shifted = w_hat * np.exp(-2j * np.pi * (kx * vx + ky * vy) * t)
        for c, kc in enumerate((kx, ky)):
            out[start : start + 100, c] = sfft.ifft2(shifted * 2j * np.pi * kc * box).real[:, :n, :n]
    out *= 1e-6 / out.std()
    out[:, :, ~pupil_mask(n)] = np.nan
    return out




def per_frame(update, frames: np.ndarray, warm: int) -> tuple[float, float, float]:
    """Median etc. of one streaming update, seconds (after ``warm`` frames)."""
    for f in frames[:warm]:
        update(f)
    samples = []
    for f in frames[warm:]:
        t0 = time.perf_counter()
        update(f)
        samples.append(time.perf_counter() - t0)
    q = np.percentile(samples, [50, 10, 90])
    return float(q[0]), float(q[1]), float(q[2])


def row(name: str, q: tuple[float, float, float], unit: str = "ms", per: int | None = None) -> None:
    scale = {"ms": 1e3, "us": 1e6}[unit]
    med, lo, hi = (x * scale for x in q)
    extra = f"   ({med / per:7.2f} {unit}/lag)" if per else ""
    print(f"  {name:58s} {med:9.3f} {unit}  [{lo:8.3f} .. {hi:8.3f}]{extra}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200, help="runs per batch measurement")
    parser.add_argument("--accuracy", type=int, default=0, metavar="SEEDS",
                        help="also estimate the wind from SEEDS synthetic 2 s runs per speed")
    args = parser.parse_args()
    reps = args.repeats
    if args.accuracy:
        accuracy(args.accuracy)

    print("CIAO 9x9 (68 valid), 500 Hz, 2 s = 1000 frames, 10 m/s at 45 deg")
    n, pitch, rate = 9, 8.2 / 9, 500.0
    mask = pupil_mask(n)
    pol = frozen_flow(n, pitch, rate, 1000, 10.0, 45.0)
    binning = default_binning(rate, pitch)
    lags = default_lags(rate, pitch, 1000, binning=binning)
    lags1 = default_lags(rate, pitch, 1000)
    est = estimate_wind(pol, mask, rate, pitch)
    print(f"  default lags {lags.tolist()} frames, binning {binning}: "
          f"{est.speed_m_s:.2f} +- {est.speed_err_m_s:.2f} m/s at {est.direction_deg:.1f} "
          f"+- {est.direction_err_deg:.1f} deg ({est.quality})")
    print(f"  {'':58s} {'median':>12s}  [10 % .. 90 %]")
    row(f"estimate_wind, default (binning {binning}, {lags.size} lags)", timed(lambda: estimate_wind(pol, mask, rate, pitch), reps))
    offsets, _ = illuminated_centroids(mask, n * pitch, 0.14 * n * pitch)
    row("estimate_wind, default, at lit centroids (position_offsets)",
        timed(lambda: estimate_wind(pol, mask, rate, pitch, position_offsets=offsets), reps))
    row(f"estimate_wind, binning 1 ({lags1.size} lags)", timed(lambda: estimate_wind(pol, mask, rate, pitch, lags1, binning=1), reps))
    row(f"covariance_maps, binning {binning}, gemm", timed(lambda: covariance_maps(pol, mask, lags, binning=binning), reps), per=lags.size)
    row("covariance_maps, binning 1, gemm", timed(lambda: covariance_maps(pol, mask, lags1), reps), per=lags1.size)
    row("covariance_maps, binning 1, fft", timed(lambda: covariance_maps(pol, mask, lags1, method="fft"), max(reps // 4, 5)), per=lags1.size)
    maps, counts = covariance_maps(pol, mask, lags, binning=binning, return_counts=True)
    row("fit_wind on those maps", timed(lambda: fit_wind(maps, lags, rate, pitch, zero_lag_variance=est.zero_lag_variance, counts=counts), reps))
    rng = np.random.default_rng(1)
    im = rng.standard_normal((2 * int(mask.sum()), 62))
    cmds = rng.standard_normal((1000, 62))
    row("pol_slopes_batch, 1000 frames, A = 62", timed(lambda: pol_slopes_batch(pol, cmds, im, mask, 2), reps))

    print("\nStreaming, per frame (median of ~2000 frames after a full window)")
    rec = PolSlopeReconstructor(im, mask, 2)
    frames = np.concatenate([pol, pol, pol])
    it = iter(range(10**9))
    row("9x9 PolSlopeReconstructor.update", per_frame(lambda f: rec.update(f, cmds[next(it) % 1000]), frames, 500), "us")

    print("\nGRAVITY+ 40x40, 1 kHz")
    n40, pitch40, rate40 = 40, 8.2 / 40, 1000.0
    mask40 = pupil_mask(n40)
    pol40 = frozen_flow(n40, pitch40, rate40, 3000, 10.0, 45.0, seed=2)
    lags40 = default_lags(rate40, pitch40, 2000)
    print(f"  {int(mask40.sum())} valid subapertures; lags {lags40.tolist()} frames")
    row(f"40x40 estimate_wind, 2000 frames (fft, binning {default_binning(rate40, pitch40)})",
        timed(lambda: estimate_wind(pol40[:2000], mask40, rate40, pitch40), 5))


def accuracy(seeds: int) -> None:
    """Bias and scatter of the default estimate on synthetic frozen flow, CIAO-like."""
    n, pitch, rate = 9, 8.2 / 9, 500.0
    mask = pupil_mask(n)
    print(f"Accuracy: default estimate_wind, 2 s at 500 Hz, {seeds} seeds per case "
          "(noise = white slope noise rms / turbulent slope rms)")
    for speed, direction in ((5.0, 30.0), (10.0, 45.0), (15.0, 200.0), (20.0, 120.0), (25.0, 290.0)):
        for noise in (0.0, 1.0):
            out = []
            for seed in range(seeds):
                pol = frozen_flow(n, pitch, rate, 1000, speed, direction, seed=1000 + seed)
                pol = pol + noise * 1e-6 * np.random.default_rng(seed).standard_normal(pol.shape)
                e = estimate_wind(pol, mask, rate, pitch)
                out.append((e.speed_m_s, (e.direction_deg - direction + 180) % 360 - 180,
                            e.speed_err_m_s, e.direction_err_deg, e.quality == "ok"))
            a = np.array(out, dtype=float)
            print(f"  {speed:4.0f} m/s {direction:5.0f} deg noise {noise:3.1f}: speed {np.nanmean(a[:, 0]) - speed:+.2f} "
                  f"+- {np.nanstd(a[:, 0]):.2f} m/s (reported {np.nanmedian(a[:, 2]):.2f}); direction "
                  f"{np.nanmean(a[:, 1]):+.2f} +- {np.nanstd(a[:, 1]):.2f} deg (reported {np.nanmedian(a[:, 3]):.2f}); "
                  f"ok {int(a[:, 4].sum())}/{seeds}")
    print()


if __name__ == "__main__":
    main()
