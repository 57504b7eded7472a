"""Plant speed: simulated seconds per wall-clock second, on one core.

Cases:

* ``vlti_gravity``: 4 UTs, 9x9 SH at 500 Hz, 1 kHz clock; target >= 5x real time.
* ``gravity_plus_1ut``: one UT, 40x40 SH at 1 kHz; target >= 1x real time.

Run::

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/bench_plant.py [--seconds S] [--repeats R]

Prints the median over the repeats of the speed factor (simulated / wall
time), excluding the one-off start-up (screens, interaction matrices), which
is reported separately.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from hil_sim.plant import HILPlant  # noqa: E402
from hil_sim.config import load_plant_config  # noqa: E402

CASES = {
    "vlti_gravity": ("vlti_gravity", {}),
    "gravity_plus_1ut": (
        "gravity_plus",
        {"array.telescopes": [{"name": "U1", "x_m": 0.0, "y_m": 0.0}]},
    ),
}


def run_case(name: str, seconds: float, repeats: int) -> dict:
    preset, overrides = CASES[name]
    cfg = load_plant_config(preset, overrides={**overrides, "simulation.duration_s": seconds + 0.5})
    t0 = time.perf_counter()
    plant = HILPlant(cfg)
    startup = time.perf_counter() - t0
    n_ticks = int(seconds * cfg.simulation.clock_rate_hz)
    plant.evolve_until(0.2)  # numba compilation and caches out of the timing
    factors = []
    for _ in range(repeats):
        plant.reset()
        t0 = time.perf_counter()
        for _ in range(n_ticks):
            plant.step()
        factors.append(seconds / (time.perf_counter() - t0))
    return {"case": name, "startup_s": startup, "speed_x_real_time": statistics.median(factors)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--case", choices=sorted(CASES), action="append")
    args = parser.parse_args()
    print(f"{'case':<20} {'start-up (s)':>12} {'x real time (median)':>22}")
    for name in args.case or list(CASES):
        result = run_case(name, args.seconds, args.repeats)
        print(f"{result['case']:<20} {result['startup_s']:>12.2f} {result['speed_x_real_time']:>22.2f}")


if __name__ == "__main__":
    main()
