"""Accuracy of the wind estimate from 2 s of plant telemetry, over speeds, directions and seeds.

Run::

    python benchmarks/estimator_accuracy.py [--seeds 5] [--first-seed 0] [--seconds 2]

For each (speed, direction) the open-loop slopes of one 9x9 UT (equal to its
POL slopes in the noiseless plant) are fed to ``estimate_wind`` three ways:
with all 68 subapertures located at their lit-part centroids
(``position_offsets``, "centroids"), with the 44 fully lit ones ("fully lit")
and with all 68 on the grid ("all valid", biased by the partly lit ones).
Prints per case the speed and direction error (mean +- std over seeds) and
the runs within 2 % in speed and 1 deg in direction (the accuracy bar), then
totals.  Use ``--first-seed`` to check on seeds that no choice was tuned on.
"""

from __future__ import annotations

import argparse

import numpy as np

from hil_sim.plant import HILPlant
from hil_sim.config import load_plant_config
from prex_ctrl.estimation.subapertures import fully_illuminated_mask, illuminated_centroids
from prex_ctrl.estimation.wind_fit import estimate_wind

CASES = [(5, 0), (8, 60), (10, 45), (12, 135), (15, 200), (18, 250), (20, 300), (25, 330)]


def slopes(speed: float, direction: float, seconds: float, seed: int):
    layer = {"altitude_m": 0.0, "cn2_fraction": 1.0, "wind_speed_m_s": speed, "wind_direction_deg": direction}
    cfg = load_plant_config(overrides={
        "simulation.duration_s": seconds, "simulation.seed": seed, "atmosphere.layers": [layer],
        "array.telescopes": [{"name": "U1", "x_m": 0.0, "y_m": 0.0}],
    })
    plant = HILPlant(cfg)
    wfs, sampler = plant.telescopes[0].wfs, plant._samplers[0]
    rate = cfg.ao.frame_rate_hz
    grids = [wfs.to_grid(wfs.slope_operator @ sampler.opd_m(n / rate)) for n in range(int(seconds * rate))]
    return np.array(grids), plant, rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--seconds", type=float, default=2.0)
    args = parser.parse_args()
    names = ("centroids", "fully lit", "all valid")
    results = {name: [] for name in names}
    for speed, direction in CASES:
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            data, plant, rate = slopes(speed, direction, args.seconds, seed)
            offsets, _ = illuminated_centroids(plant.subap_mask, 8.2, 1.116)
            options = {
                "centroids": {"position_offsets": offsets},
                "fully lit": {"analysis_mask": fully_illuminated_mask(plant.subap_mask, 8.2, 1.116)},
                "all valid": {},
            }
            for name in names:
                wind = estimate_wind(data, plant.subap_mask, rate, plant.pupil.pitch_m, **options[name])
                speed_err = 100 * (wind.speed_m_s / speed - 1)
                dir_err = (wind.direction_deg - direction + 180) % 360 - 180
                results[name].append((speed, direction, seed, speed_err, dir_err, wind.quality))
    seeds = f"seeds {args.first_seed}-{args.first_seed + args.seeds - 1}"
    for name, rows in results.items():
        speed_err = np.array([r[3] for r in rows])
        dir_err = np.array([r[4] for r in rows])
        ok = np.isfinite(speed_err)
        within = ok & (np.abs(speed_err) <= 2) & (np.abs(dir_err) <= 1)
        print(f"{name} ({seeds}, {args.seconds:g} s):")
        for speed, direction in CASES:
            case = np.array([(r[0], r[1]) == (speed, direction) for r in rows])
            se, de = speed_err[case], dir_err[case]
            print(f"  {speed:3d} m/s {direction:4d} deg: speed {np.nanmean(se):+6.2f} +- {np.nanstd(se):4.2f} %, "
                  f"direction {np.nanmean(de):+5.2f} +- {np.nanstd(de):4.2f} deg, rms {np.sqrt(np.nanmean(se**2)):4.2f} % / "
                  f"{np.sqrt(np.nanmean(de**2)):4.2f} deg; within {int(within[case].sum())}/{int(case.sum())}")
        print(f"  all: {ok.sum()}/{len(rows)} with a wind; speed bias {np.nanmean(speed_err):+.2f} %, "
              f"|speed err| median {np.nanmedian(np.abs(speed_err)):.2f} % / p90 {np.nanpercentile(np.abs(speed_err), 90):.2f} %, "
              f"|dir err| median {np.nanmedian(np.abs(dir_err)):.2f} / p90 {np.nanpercentile(np.abs(dir_err), 90):.2f} deg; "
              f"within 2 % and 1 deg: {within.sum()}/{len(rows)}")


if __name__ == "__main__":
    main()
