"""Is the joint layer fit biased on noise-free data?  Fit it to the exact expected maps.

Run::

    python benchmarks/bench_layer_model_bias.py [--seconds 10] [--profile fig3|two]

No screens, no noise: the exact expected covariance maps of the true layers
(``tests/estimation/expected_maps.py``: the theory of the slope covariance, the block smear and
the record-long per-subaperture mean removal of the map estimator), at the offsets and pair
counts :func:`prex_ctrl.estimation.layers.detect_layers` uses on one 9x9 CIAO-like telescope.
A biased fit of these maps would be the model's fault; an unbiased one leaves the errors on
data to the maps' sampling error.

Prints, per model of the maps (the pure sum of moved peaks; with the block smear; with the
mean removal too), the velocities :func:`fit_layers_jointly` returns against the truth.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

from prex_ctrl.estimation.covariance import batch_maps
from prex_ctrl.estimation.layers.detection import default_layer_lags
from prex_ctrl.estimation.layers.joint_fit import fit_layers_jointly
from prex_ctrl.estimation.subapertures import fully_illuminated_mask
from prex_ctrl.estimation.wind_fit import choose_binning

sys.path.insert(0, str(Path(__file__).parents[1] / "tests" / "estimation"))
from expected_maps import expected_maps  # noqa: E402

PROFILES = {
    "fig3": [(0.4, 5.0, 0.0), (0.3, 10.0, 45.0), (0.3, 15.0, 180.0)],
    "two": [(0.6, 8.0, 30.0), (0.4, 16.0, 200.0)],
}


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
    # detect_layers' refinement maps: twice the offsets, to 0.96 s.
    longer = np.r_[0, default_layer_lags(rate, pitch, n_frames, binning=binning, n_lags=24, max_speed_m_s=25.0,
                                         max_lag_s=0.96)]
    noise = np.random.default_rng(0).normal(size=(n_frames, 2, n_sub, n_sub))
    counts = batch_maps(noise, mask, lags, binning, "auto", np.float64)[1]
    longer_counts = batch_maps(noise, mask, longer, binning, "auto", np.float64)[1]
    truth = PROFILES[args.profile]
    layers = [(w, v * math.cos(math.radians(a)) / pitch, v * math.sin(math.radians(a)) / pitch) for w, v, a in truth]
    print(f"{args.profile}, {args.seconds:g} s, 9x9 ({mask.sum()} fully lit), binning {binning}, "
          f"lags {lags.tolist()}, true L0 {args.outer_scale:g} m")
    for label, smear, removal, refined in (
        ("sum of moved peaks", False, False, False), ("+ block smear", True, False, False),
        ("+ mean removal (the estimator's expectation)", True, True, False),
        ("the same, refined at offsets to 0.96 s", True, True, True),
    ):
        maps = expected_maps(layers, lags, n_frames, binning, rate, pitch, args.outer_scale, smear=smear,
                             mean_removal=removal)
        refine = None
        if refined:
            refine = (expected_maps(layers, longer, n_frames, binning, rate, pitch, args.outer_scale), longer_counts,
                      longer)
        for fixed in (None, args.outer_scale):
            t0 = time.perf_counter()
            fit = fit_layers_jointly(maps, counts, lags, rate, pitch, 1.0, outer_scale_m=fixed, refine=refine)
            found = ", ".join(f"{l['speed_m_s']:.2f}@{l['direction_deg']:.1f}({l['strength']:.2f})"
                              for l in sorted(fit.layers, key=lambda l: l["speed_m_s"]))
            print(f"  {label:46s} L0 {'fitted' if fixed is None else 'true  '} {fit.outer_scale_m:5.1f} m: "
                  f"{found}  explained {fit.explained:.4f}  [{time.perf_counter() - t0:.0f} s]")


if __name__ == "__main__":
    main()
