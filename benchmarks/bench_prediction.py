"""Per-frame cost of the piston predictor and the wind Kalman filter, on one core.

Run::

    python benchmarks/bench_prediction.py [--frames 20000]

Prints medians and 99th percentiles of single calls timed with perf_counter_ns.
"""

from __future__ import annotations

import argparse

import numpy as np
from timing import per_call

from prex_ctrl.estimation.piston import PistonPredictor
from prex_ctrl.estimation.wind_kalman import WindKalman


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20000)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    predictor = PistonPredictor(4, 1 / 500)
    tt = rng.normal(0, 3e-7, (args.frames, 4, 2))
    wind = np.tile([7.07, 7.07], (4, 1))
    predictor.update(tt[0], wind)  # compiled
    p50, p99 = per_call(lambda i: predictor.update(tt[i], wind), args.frames)
    print(f"PistonPredictor.update, 4 telescopes   median {p50:7.2f} us   p99 {p99:7.2f} us")
    kalman = WindKalman()
    meas = rng.normal([7.07, 7.07], 0.3, (2000, 2))
    # Filter time must increase, so no warm-up pass over the same indices.
    p50, p99 = per_call(lambda i: kalman.update(meas[i, 0], meas[i, 1], 0.3, 0.5 * (i + 1)), 2000, warm=0)
    print(f"WindKalman.update                      median {p50:7.2f} us   p99 {p99:7.2f} us")


if __name__ == "__main__":
    main()
