"""The fringe-measuring tracker against a Monte Carlo of the same fringe signal: phase noise and jumps.

For each photon count N per exposure: the locked phase noise over the photon-noise limit
sigma_phi = sqrt(2) / (V sqrt(N)), and the fraction of exposures on a wrong fringe and unlocked,
of the model (:class:`hil_sim.interferometer.fringe_signal.FringeSignalTracker`) and of the
independent ABCD Monte Carlo written in ``tests/hil_sim/test_fringe_signal.py``. V = 0.8, no
read noise, 300 baselines x 300 exposures at a constant 0.4 um OPD; model seed 11, Monte Carlo
seed 12.

Run from the repository root::

    python benchmarks/fringe_tracker_statistics.py
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "hil_sim"))
from test_fringe_signal import LAMBDA0, independent_abcd_tracker, run, tracker, wrap  # noqa: E402


def main() -> None:
    x, v0, n_b, n_exp = 0.4e-6, 0.8, 300, 300
    print("photons  sigma_phi/analytic  off-fringe model  off-fringe MC  unlocked model  unlocked MC")
    for photons in (40.0, 60.0, 80.0, 100.0, 400.0, 1000.0, 4000.0):
        ft = tracker(n_baselines=n_b, photons=photons, visibility=v0, seed=11)
        opd, phase, locked = run(ft, lambda k: np.full(n_b, x), n_exp)
        ref, ref_locked = independent_abcd_tracker(x, photons, v0, n_b, n_exp, 10.0, 1.5, 3.0, seed=12)
        off = ((np.abs(opd - x) > LAMBDA0 / 2) & locked)[20:]
        off_ref = ((np.abs(ref - x) > LAMBDA0 / 2) & ref_locked)[20:]
        err = wrap(phase[20:] - 2 * math.pi * x / LAMBDA0)[locked[20:]]
        ratio = np.sqrt(np.mean(err ** 2)) / (math.sqrt(2) / (v0 * math.sqrt(photons)))
        print(f"{photons:7.0f}  {ratio:18.3f}  {off.mean():16.4f}  {off_ref.mean():13.4f}  "
              f"{1 - locked[20:].mean():14.4f}  {1 - ref_locked[20:].mean():11.4f}")


if __name__ == "__main__":
    main()
