"""``prex hil`` with no arguments: wall time with a fresh stream store, and re-run on it.

Runs the command as a user does (a subprocess, ``python -m prex_ctrl.cli hil``), first with
an empty stream folder (the open-loop stream is computed: once, for both settings) and then
``--repeat`` times again on the same folder (the stream is reused). Before each run a fixed
single-threaded reference workload is timed, so that the figure can be read against how
busy the shared machine was: its wall over its CPU time is the slowdown, and the command's
wall divided by it the estimate for an idle machine (an estimate: the command uses two
cores, the reference one). Reports the medians, the CPU time of the command (user + sys of
its process tree) and the load averages.

Usage (from the repository root, warm numba cache)::

    PYTHONPATH=. python benchmarks/bench_hil_command.py --repeat 3
    PYTHONPATH=. python benchmarks/bench_hil_command.py -- --links ipc   # arguments after -- go to prex hil
"""

from __future__ import annotations

import os

# The reference workload on one BLAS thread (its CPU time is then its idle wall time); the
# command itself runs with the user's environment (these are removed from it again).
_PINNED = [name for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS") if name not in os.environ]
for _name in _PINNED:
    os.environ[_name] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def reference_s() -> tuple[float, float]:
    """Wall and CPU time of a fixed numpy + Python workload, s (~1.5 s of CPU idle).

    On an idle core wall = CPU; their ratio is how much slower the shared machine ran it.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    rng = np.random.default_rng(0)
    a = rng.standard_normal((200, 200))
    acc = 0.0
    for _ in range(1200):
        a = np.tanh(a @ a.T * 1e-2)
        acc += float(a[0, 0])
    for i in range(4_000_000):
        acc += i * 1e-9
    return time.perf_counter() - t0, time.process_time() - c0


def run_once(stream_dir: str, extra: list[str]) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in _PINNED}
    env["PREX_STREAM_DIR"] = stream_dir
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
        "reference_wall_s": [round(r[0], 2) for r in ref], "reference_cpu_s": [round(r[1], 2) for r in ref],
        "slowdown": [round(r[0] / r[1], 2) for r in ref],
        "load_1min": [round(cold["load_1min"], 2)] + [round(w["load_1min"], 2) for w in warm],
        "cpus": os.cpu_count(),
    }
    if warm:
        # Each run against the slowdown measured just before it.
        out["reused_stream_idle_estimate_s"] = round(statistics.median(
            w["wall_s"] / (r[0] / r[1]) for w, r in zip(warm, ref[1:])), 1)
    out["fresh_stream_idle_estimate_s"] = round(cold["wall_s"] / (ref[0][0] / ref[0][1]), 1)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
