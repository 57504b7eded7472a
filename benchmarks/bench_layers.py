"""Timing of the layer detection (prex_ctrl.estimation.layers.detection) on one core.

Usage::

    python benchmarks/bench_layers.py [--repeats 50]

Pins BLAS to one thread (before numpy loads), builds the paper's three-layer
profile (figure 3) and the single ground layer on the HIL plant (noiseless
open-loop WFS slopes of the four UTs, CIAO 9x9 at 500 Hz), warms up the
numba kernels, then prints the median (and the 10-90 % range) of
``detect_layers`` for 2 s and 10 s of one UT and of the four UTs pooled,
and the split between building the maps and analysing them.  The paper's
reference is 280 ms for a single-wind estimate from 2 s (Perera et al.
2021, sec. 4.1).  Timings on a shared machine vary; compare medians.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
from functools import partial

import numpy as np
from timing import timed

from hil_sim.plant import HILPlant
from hil_sim.config import load_plant_config
from prex_ctrl.estimation.covariance import covariance_maps
from prex_ctrl.estimation.layers import (
    default_layer_lags,
    detect_layers,
    detect_layers_from_maps,
)
from prex_ctrl.estimation.wind_fit import default_binning


def open_loop_slopes(preset: str, seconds: float, seed: int = 1) -> tuple[list[np.ndarray], HILPlant]:
    """Noiseless WFS slopes (T, 2, N, N) of every UT (equal to the POL slopes of the noiseless plant)."""
    plant = HILPlant(load_plant_config(preset, overrides={"simulation.duration_s": seconds, "simulation.seed": seed}))
    rate = plant.config.ao.frame_rate_hz
    wfs = plant.telescopes[0].wfs
    n_frames = round(seconds * rate)
    out = []
    for sampler in plant._samplers:
        out.append(wfs.to_grid(np.array([wfs.slope_operator @ sampler.opd_m(k / rate) for k in range(n_frames)])))
    return out, plant




def row(name: str, q: tuple[float, float, float]) -> None:
    med, lo, hi = (x * 1e3 for x in q)
    print(f"  {name:58s} {med:9.2f} ms  [{lo:8.2f} .. {hi:8.2f}]")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=50, help="runs per measurement")
    args = parser.parse_args()
    print("CIAO 9x9 (68 valid), 500 Hz; detect_layers defaults (binning 4, 0 + 12 lags up to 0.48 s)")
    print(f"  {'':58s} {'median':>12s}  [10 % .. 90 %]")
    for preset in ("three_layer", "vlti_gravity"):
        slopes, plant = open_loop_slopes(preset, 10.0)
        mask, rate, pitch = plant.subap_mask, plant.config.ao.frame_rate_hz, plant.pupil.pitch_m
        for seconds in (2.0, 10.0):
            n = int(seconds * rate)
            for tels in (1, 4):
                data = [s[:n] for s in slopes[:tels]]
                report = detect_layers(data, mask, rate, pitch)
                found = ", ".join(f"{l['speed_m_s']:.1f} m/s {l['direction_deg']:.0f} deg" for l in report.layers)
                row(f"{preset}, {seconds:.0f} s, {tels} UT: {report.classification} ({len(report.layers)})",
                    timed(lambda d=data, m=mask, r=rate, p=pitch: detect_layers(d, m, r, p), args.repeats))
                if tels == 1 and seconds == 2.0:
                    print(f"  {'':4s}found: {found or '-'}")
        # The split, 10 s of one UT: maps (BLAS) vs the analysis.
        binning = default_binning(rate, pitch)
        lags = np.r_[0, default_layer_lags(rate, pitch, 5000, binning=binning)]
        maps, counts = covariance_maps(slopes[0], mask, lags, binning=binning, dtype=np.float32, return_counts=True)
        build = partial(covariance_maps, slopes[0], mask, lags, binning=binning, dtype=np.float32,
                        return_counts=True)
        row(f"{preset}, 10 s, 1 UT: covariance_maps only", timed(build, args.repeats))
        analyse = partial(detect_layers_from_maps, maps, counts, lags, rate, pitch)
        row(f"{preset}, 10 s, 1 UT: detect_layers_from_maps only", timed(analyse, args.repeats))


if __name__ == "__main__":
    main()
