"""``prex hil`` with no arguments: wall time with a fresh stream store, and re-run on it.

Runs the command as a user does (a subprocess, ``python -m prex_ctrl.cli hil``), first with
an empty stream folder (the open-loop stream is computed: once, for both settings) and then
``--repeat`` times again on the same folder (the stream is reused). Before each run a fixed
single-threaded reference workload is timed, so that the figure can be read against how
busy the shared machine was (its slowdown against ``--reference-idle-s``, the reference's
time on the idle machine). Reports the medians, the CPU time of the command (user + sys of
its process tree) and the load averages.

Usage (from the repository root, warm numba cache)::

    PYTHONPATH=. python benchmarks/bench_hil_command.py --repeat 3
    PYTHONPATH=. python benchmarks/bench_hil_command.py -- --links ipc   # arguments after -- go to prex hil
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np


def reference_s() -> float:
    """Wall time of a fixed single-threaded numpy + Python workload, s (about 1 s idle)."""
    t0 = time.perf_counter()
    rng = np.random.default_rng(0)
    a = rng.standard_normal((200, 200))
    acc = 0.0
    for _ in range(400):
        a = np.tanh(a @ a.T * 1e-2)
        acc += float(a[0, 0])
    for i in range(1_500_000):
        acc += i * 1e-9
    return time.perf_counter() - t0


def run_once(stream_dir: str, extra: list[str]) -> dict:
    env = dict(os.environ, PREX_STREAM_DIR=stream_dir)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    load = os.getloadavg()
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "prex_ctrl.cli", "hil", "--json", *extra], env=env,
                          capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise RuntimeError(f"prex hil failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return {"wall_s": wall, "cpu_s": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime),
            "load_1min": load[0], "tables": json.loads(proc.stdout)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=int, default=3, help="re-runs on the computed stream (default 3)")
    parser.add_argument("--reference-idle-s", type=float, default=None,
                        help="the reference workload's time on the idle machine, s (for the slowdown)")
    parser.add_argument("extra", nargs="*", help="arguments after -- are passed to prex hil")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="prex-bench-hil-") as stream_dir:
        ref = [reference_s()]
        cold = run_once(stream_dir, args.extra)
        warm = []
        for _ in range(args.repeat):
            ref.append(reference_s())
            warm.append(run_once(stream_dir, args.extra))
    same = all(w["tables"] == cold["tables"] for w in warm)
    out = {
        "command": "prex hil " + " ".join(args.extra),
        "fresh_stream_wall_s": round(cold["wall_s"], 1), "fresh_stream_cpu_s": round(cold["cpu_s"], 1),
        "reused_stream_wall_s_median": round(statistics.median(w["wall_s"] for w in warm), 1) if warm else None,
        "reused_stream_wall_s": [round(w["wall_s"], 1) for w in warm],
        "reused_stream_cpu_s_median": round(statistics.median(w["cpu_s"] for w in warm), 1) if warm else None,
        "tables_identical_across_runs": same,
        "reference_s": [round(r, 2) for r in ref],
        "load_1min": [round(cold["load_1min"], 2)] + [round(w["load_1min"], 2) for w in warm],
        "cpus": os.cpu_count(),
    }
    if args.reference_idle_s:
        out["slowdown_vs_idle"] = round(statistics.median(ref) / args.reference_idle_s, 2)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
