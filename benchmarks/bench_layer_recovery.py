"""Layer recovery and the shared verdict against the truth: the acceptance table of several strong layers.

Run::

    python benchmarks/bench_layer_recovery.py [--seeds 7 8 9 10 11] [--plant-seeds 5] [--skip-plant]
        [--skip-independent] [--only "10 s"]

One 9x9 CIAO-like telescope, 500 Hz.  Frozen flow from the generator of
``benchmarks/independent_frozen_flow.py`` or, with ``--generator tests``, the tests' own
``tests/estimation/frozen_flow.py`` (neither uses anything of the plant) and, unless ``--skip-plant``,
the plant's noiseless open-loop slopes (the layers of ``three_layer`` and of the figure-1
``vlti_gravity`` case, seen by the geometric sensor of the ``ideal`` preset).  Each data set goes through :func:`prex_ctrl.estimation.layers.verdict.analyse_slopes`,
the analysis ``prex wind`` and ``prex layers`` share.  A true layer is recovered when a found
layer is within 10 % in speed and 5 deg in direction of it (each found layer matched once);
the single case is checked at 2 % / 1 deg on the wind.  Prints one row per data set and the
pass counts per case.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from independent_frozen_flow import telemetry  # noqa: E402


def tests_telemetry(layers, seconds, seed):
    """The tests' own generator (tests/estimation/frozen_flow.py: cubic-spline moved 233 m screens)."""
    sys.path.insert(0, str(Path(__file__).parents[1] / "tests" / "estimation"))
    from frozen_flow import generate

    g = generate(layers, seconds, seed=seed)
    return g.slopes, g.mask, g.rate_hz, g.pitch_m


from prex_ctrl.estimation.layers.verdict import analyse_slopes  # noqa: E402

FIG3 = [(0.4, 5.0, 0.0), (0.3, 10.0, 45.0), (0.3, 15.0, 180.0)]
TWO = [(0.6, 8.0, 30.0), (0.4, 16.0, 200.0)]
SINGLE = [(1.0, 10.0, 45.0)]


def angle_diff(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def matched(found: list[dict], truth, speed_tol=0.10, dir_tol=5.0) -> int:
    """True layers recovered within the tolerances, each found layer used once."""
    used, hits = set(), 0
    for _, v, a in truth:
        for k, layer in enumerate(found):
            if k in used:
                continue
            if abs(layer["speed_m_s"] - v) <= speed_tol * v and angle_diff(layer["direction_deg"], a) <= dir_tol:
                used.add(k)
                hits += 1
                break
    return hits


def describe(found: list[dict]) -> str:
    return ", ".join(f"{l['speed_m_s']:.2f}@{l['direction_deg']:.1f}({l['strength']:.2f})" for l in found) or "-"


def run_case(name, truth, pol, mask, rate, pitch, diameter, obstruction, check):
    t0 = time.perf_counter()
    report, wind, _, _, verdict = analyse_slopes(pol, mask, rate, pitch, diameter, obstruction)
    wall = time.perf_counter() - t0
    ok = check(report, wind, verdict)
    print(f"  {name:42s} {verdict.classification:9s} wind {wind.quality:23s} "
          f"{wind.speed_m_s:6.2f}@{wind.direction_deg:6.1f}  layers {describe(report.layers)}  "
          f"[{'pass' if ok else 'FAIL'}, {wall:.1f} s]")
    return ok


def recovered(truth):
    return lambda report, wind, verdict: matched(report.layers, truth) == len(truth) and wind.quality != "ok"


def never_ok(report, wind, verdict):
    return wind.quality != "ok" and verdict.classification != "single"


def single_ok(report, wind, verdict):
    return (verdict.classification == "single" and wind.quality == "ok"
            and abs(wind.speed_m_s - 10.0) <= 0.2 and angle_diff(wind.direction_deg, 45.0) <= 1.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[7, 8, 9, 10])
    parser.add_argument("--skip-plant", action="store_true")
    parser.add_argument("--skip-independent", action="store_true")
    parser.add_argument("--generator", choices=("benchmarks", "tests"), default="benchmarks",
                        help="benchmarks/independent_frozen_flow.py (bilinear, 117 m screens) or "
                             "tests/estimation/frozen_flow.py (cubic spline, 233 m screens)")
    parser.add_argument("--only", default="", help="run only the cases whose label contains this text")
    parser.add_argument("--plant-seeds", type=int, default=2, help="seeds of the plant cases (the first of --seeds)")
    args = parser.parse_args()
    tally: dict[str, list[bool]] = {}
    cases = [
        ("figure 3, 10 s: 3 layers within 10 %/5 deg", FIG3, 10.0, recovered(FIG3)),
        ("two layers 60/40, 5 s: within 10 %/5 deg", TWO, 5.0, recovered(TWO)),
        ("figure 3, 2 s: never ok", FIG3, 2.0, never_ok),
        ("two layers 60/40, 2 s: never ok", TWO, 2.0, never_ok),
        ("single 10 m/s @ 45, 2 s: 2 %/1 deg, single", SINGLE, 2.0, single_ok),
    ]
    make = telemetry if args.generator == "benchmarks" else tests_telemetry
    source = "benchmarks/independent_frozen_flow.py" if args.generator == "benchmarks" else "tests/estimation/frozen_flow.py"
    if not args.skip_independent:
        print(f"independent generator ({source}), 9x9, 500 Hz")
    for label, truth, seconds, check in [] if args.skip_independent else cases:
        if args.only not in label:
            continue
        for seed in args.seeds:
            pol, mask, rate, pitch = make(truth, seconds=seconds, seed=seed)
            ok = run_case(f"{label.split(':')[0]}, seed {seed}", truth, pol, mask, rate, pitch, 8.2, 1.1, check)
            tally.setdefault(label, []).append(ok)
    if not args.skip_plant:
        from hil_sim.config import load_plant_config
        from hil_sim.plant import HILPlant

        print("plant (noiseless open-loop WFS slopes of U1)")
        for preset, truth, seconds, check, label in (
            ("three_layer", FIG3, 10.0, recovered(FIG3), "plant three_layer, 10 s: 3 layers"),
            ("three_layer", FIG3, 6.0, recovered(FIG3), "plant three_layer, 6 s: 3 layers"),
            ("three_layer", FIG3, 2.0, never_ok, "plant three_layer, 2 s: never ok"),
            ("vlti_gravity", SINGLE, 2.0, single_ok, "plant figure 1, 2 s: single, 2 %/1 deg"),
        ):
            if args.only not in label:
                continue
            # The preset's layers seen by the geometric, noiseless sensor of the ``ideal`` preset
            # (the presets' own sensors may be diffractive, without a slope operator).
            layers = [dataclasses.asdict(layer) for layer in load_plant_config(preset).atmosphere.layers]
            for seed in args.seeds[: args.plant_seeds]:
                plant = HILPlant(load_plant_config("ideal", overrides={"simulation.duration_s": seconds,
                                                                        "simulation.seed": seed,
                                                                        "atmosphere.layers": layers}))
                rate = plant.config.ao.frame_rate_hz
                wfs = plant.telescopes[0].wfs
                sampler = plant._samplers[0]
                pol = wfs.to_grid(np.array([wfs.slope_operator @ sampler.opd_m(k / rate)
                                            for k in range(round(seconds * rate))]))
                ok = run_case(f"{label.split(':')[0]}, seed {seed}", truth, pol, plant.subap_mask, rate,
                              plant.pupil.pitch_m, plant.pupil.diameter_m, plant.pupil.obstruction_m, check)
                tally.setdefault(label, []).append(ok)
    print("\npasses per case")
    for label, oks in tally.items():
        print(f"  {label:55s} {sum(oks)}/{len(oks)}")


if __name__ == "__main__":
    main()
