"""The state-space woofer against the integrator: residuals and per-line rejection, in process.

Run::

    python benchmarks/bench_state_space_woofer.py [--seconds 8] [--seed 20210601] [--cases bright,faint,novib]
                                                  [--links ipc]

Cases (one open-loop run each, then the closed loops on the same seed):

- ``bright``: ``vlti_vibrations`` (1 kHz FT, ~8 nm), FT only: integrator vs state space, and
  state space with the accelerometers (``accelerometers.enabled``);
- ``faint``: ``vlti_vibrations`` with the ``fringe_tracker_faint`` FT (100 Hz, 2 ms, ~150 nm),
  FT only: integrator vs state space (with and without the accelerometers), and P-REx + state
  space vs state space alone;
- ``novib``: ``ideal`` (no vibrations), FT only: integrator vs state space.

The integrator's gain is tuned on the open-loop run (:func:`prex_ctrl.hil.in_process.tune_from_open_loop`,
GM >= 2, PM >= 45 deg), the state-space woofer's turbulence gain too
(:func:`prex_ctrl.hil.in_process.tune_state_space_from_open_loop`), whose predicted residual is
printed against the measured one. Per-line rejection: the residual's power within +-1 Hz of each line against the
open loop's, Welch PSD (1 s segments) of every baseline that holds the line's telescope, averaged
over them, in dB; lines at or above the FT's Nyquist frequency are marked, and so are those above
the FT loop's bandwidth (the tuned integrator's rejection bandwidth, where its ``|S| = 1``).

``--links ipc``: every closed loop runs over the real-time links instead
(:func:`prex_ctrl.hil.over_links.run_over_links`, lock-stepped, ipc; the accelerometers'
samples then travel as PRXA messages to the controller node), tuned on the same in-process
open loop; ``links.stall_timeout_s`` is set to 30 s so that a loaded machine's pauses are not
taken for a stalled stream.
"""
from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import time
from functools import partial

import numpy as np
from scipy import signal

from hil_sim.config import load_plant_config
from prex_ctrl.hil.in_process import ClosedLoopResult, run_closed_loop
from prex_ctrl.hil.over_links import run_over_links

FAINT = {"fringe_tracker.rate_hz": 100.0, "fringe_tracker.latency_s": 0.002,
         "fringe_tracker.photons_per_exposure": 30.0, "fringe_tracker.visibility": 0.6}


def total_rms_nm(r: ClosedLoopResult) -> float:
    return float(np.sqrt(np.mean(r.rms_m ** 2)) * 1e9)


def line_power(r: ClosedLoopResult, f0: float, baselines: list[int], rate: float) -> float:
    """Mean over ``baselines`` of the residual's power within +-1 Hz of ``f0`` after settling, m^2."""
    sel = r.tick_time_s >= r.settle_s
    x = r.residual_opd_m[sel][:, baselines]
    x = x - x.mean(axis=0)
    f, p = signal.welch(x, fs=rate, nperseg=int(rate), axis=0)
    band = np.abs(f - f0) <= 1.0
    return float(np.mean(np.sum(p[band], axis=0) * (f[1] - f[0])))


def per_line(cfg, open_r: ClosedLoopResult, runs: dict[str, ClosedLoopResult]) -> list[dict]:
    names = [t.name for t in cfg.array.telescopes]
    pairs = [(i, j) for i in range(len(names)) for j in range(i + 1, len(names))]
    rate = cfg.simulation.clock_rate_hz
    nyq = 0.5 * cfg.fringe_tracker.rate_hz
    out = []
    for line in cfg.vibrations.lines:
        tel = names.index(line.telescope)
        bls = [b for b, (i, j) in enumerate(pairs) if tel in (i, j)]
        p0 = line_power(open_r, line.frequency_hz, bls, rate)
        row = {"telescope": line.telescope, "frequency_hz": line.frequency_hz,
               "below_ft_nyquist": bool(line.frequency_hz < nyq)}
        bw = runs["integrator"].tuning.loop.rejection_bandwidth_hz
        row["above_ft_bandwidth"] = bool(line.frequency_hz > bw)
        for name, r in runs.items():
            row[f"{name}_db"] = 10.0 * np.log10(line_power(r, line.frequency_hz, bls, rate) / p0)
        out.append(row)
    return out


def run_case(name: str, preset: str, overrides: dict, seconds: float, seed: int, links: str = "none") -> dict:
    ov = {"simulation.duration_s": seconds, "simulation.seed": seed, **overrides}
    if links != "none":
        ov["links.stall_timeout_s"] = 30.0
    run = run_closed_loop if links == "none" else partial(run_over_links, transport=links)
    cfg = load_plant_config(preset, ov)
    cfg_ss = load_plant_config(preset, {**ov, "controller.woofer_model": "state_space"})
    t0 = time.perf_counter()
    open_r = run_closed_loop(cfg, "open", seconds)
    integ = run(cfg, "woofer", seconds, open_result=open_r)
    ss = run(cfg_ss, "woofer", seconds, open_result=open_r)
    gain = ss.woofer_gain
    runs = {"integrator": integ, "state_space": ss}
    if name in ("bright", "faint"):
        cfg_acc = load_plant_config(preset, {**ov, "controller.woofer_model": "state_space",
                                             "accelerometers.enabled": True})
        runs["state_space+acc"] = run(cfg_acc, "woofer", seconds, open_result=open_r)
    if name == "faint":
        runs["prex+state_space"] = run(
            cfg_ss, "prex+woofer", seconds, open_result=open_r, controller_options={"woofer_gain_alone": gain})
    result = {"case": name, "preset": preset, "overrides": overrides, "seconds": seconds, "seed": seed, "links": links,
              "settle_s": integ.settle_s, "integrator_gain": integ.woofer_gain,
              "integrator_rejection_bandwidth_hz": integ.tuning.loop.rejection_bandwidth_hz,
              "rms_nm": {k: total_rms_nm(r) for k, r in runs.items()},
              "state_space_gain": {k: r.woofer_gain for k, r in runs.items() if k != "integrator"},
              "predicted_rms_nm": {k: float(np.sqrt(np.mean(r.tuning.predicted_rms_m ** 2)) * 1e9)
                                   for k, r in runs.items() if r.tuning is not None},
              "open_rms_nm": total_rms_nm(open_r), "wall_s": time.perf_counter() - t0}
    result["state_space_over_integrator"] = result["rms_nm"]["state_space"] / result["rms_nm"]["integrator"]
    if "prex+state_space" in runs:
        result["prex_ss_over_ss"] = result["rms_nm"]["prex+state_space"] / result["rms_nm"]["state_space"]
    if cfg.vibrations.lines:
        result["lines"] = per_line(cfg, open_r, runs)
    return result


def print_case(res: dict) -> None:
    where = "" if res["links"] == "none" else f", over the links ({res['links']})"
    print(f"\n== {res['case']} ({res['preset']}{where}, {res['seconds']:g} s, stats after {res['settle_s']:g} s, "
          f"seed {res['seed']}; integrator gain {res['integrator_gain']:.3g}; {res['wall_s']:.0f} s wall)")
    print("residual OPD rms (mean over baselines), nm: open %.0f; " % res["open_rms_nm"]
          + "; ".join(f"{k} {v:.1f}" for k, v in res["rms_nm"].items()))
    print("tuner's predicted residual, nm: " + "; ".join(
        f"{k} {v:.1f} (measured {res['rms_nm'][k]:.1f}, ratio {v / res['rms_nm'][k]:.2f})"
        for k, v in res["predicted_rms_nm"].items()))
    print("state-space turbulence gains: " + "; ".join(f"{k} {v:.3g}" for k, v in res["state_space_gain"].items()))
    print(f"state space / integrator: {res['state_space_over_integrator']:.3f}; FT (integrator) rejection "
          f"bandwidth {res['integrator_rejection_bandwidth_hz']:.1f} Hz")
    if "prex_ss_over_ss" in res:
        print(f"P-REx + state space / state space: {res['prex_ss_over_ss']:.3f}")
    if "lines" in res:
        keys = [k for k in res["lines"][0] if k.endswith("_db")]
        acc = "state_space+acc_db" in res["lines"][0]
        print(f"{'tel':<4}{'f Hz':>7}{'<Nyq':>6}{'>BW':>5}" + "".join(f"{k:>22}" for k in keys)
              + f"{'ss - int dB':>13}" + (f"{'acc - ss dB':>13}" if acc else ""))
        for row in res["lines"]:
            print(f"{row['telescope']:<4}{row['frequency_hz']:>7.1f}{'yes' if row['below_ft_nyquist'] else 'no':>6}"
                  f"{'yes' if row['above_ft_bandwidth'] else 'no':>5}"
                  + "".join(f"{row[k]:>22.1f}" for k in keys)
                  + f"{row['state_space_db'] - row['integrator_db']:>13.1f}"
                  + (f"{row['state_space+acc_db'] - row['state_space_db']:>13.1f}" if acc else ""))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--seed", type=int, default=20210601)
    ap.add_argument("--cases", default="bright,faint,novib")
    ap.add_argument("--json", default=None, help="also write the results to this file")
    ap.add_argument("--links", choices=("none", "ipc"), default="none",
                    help="run the closed loops over the real-time links (ipc), default in process")
    args = ap.parse_args()
    cases = {"bright": ("vlti_vibrations", {}), "faint": ("vlti_vibrations", FAINT), "novib": ("ideal", {})}
    results = []
    for name in args.cases.split(","):
        preset, ov = cases[name]
        res = run_case(name, preset, ov, args.seconds, args.seed, args.links)
        print_case(res)
        results.append(res)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=1)


if __name__ == "__main__":
    main()
