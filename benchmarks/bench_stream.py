"""The plant in two parts: computing the open-loop stream, and stepping the closed part on it.

For one preset and length: the stream computed into a fresh folder with 1 and with the
default number of worker processes (wall time), then 15 000 ticks of the whole plant
(``HILPlant``) and of the closed part on the stream (``StreamPlant``), wall and CPU time
(on a shared machine the CPU time is the figure an idle machine's wall time approaches).

Usage (from the repository root, warm numba cache)::

    PYTHONPATH=. python benchmarks/bench_stream.py --preset vlti_gravity --seconds 15
"""

from __future__ import annotations

import os

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def _step(plant, n_ticks: int) -> dict:
    setpoints = np.zeros(len(plant.names))
    t0, c0 = time.perf_counter(), time.process_time()
    for tick in range(n_ticks):
        plant.step(setpoints if tick % 2 == 0 else None)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"wall_s": round(wall, 2), "cpu_s": round(cpu, 2), "cpu_us_per_tick": round(cpu / n_ticks * 1e6, 1)}


def main(argv: list[str] | None = None) -> int:
    from hil_sim.config import load_plant_config
    from hil_sim.plant import HILPlant
    from hil_sim.stream.closed_plant import StreamPlant
    from hil_sim.stream.compute import ensure_stream

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="vlti_gravity")
    parser.add_argument("--seconds", type=float, default=15.0)
    args = parser.parse_args(argv)
    config = load_plant_config(args.preset, overrides={"simulation.duration_s": args.seconds})
    out: dict = {"preset": args.preset, "seconds": args.seconds, "cpus": os.cpu_count(),
                 "load_before": os.getloadavg()}
    with tempfile.TemporaryDirectory(prefix="prex-bench-stream-") as root:
        for jobs in (1, None):
            t0 = time.perf_counter()
            stream = ensure_stream(config, root=f"{root}/{jobs}", jobs=jobs)
            out[f"stream_wall_s_jobs_{jobs or 'default'}"] = round(time.perf_counter() - t0, 2)
        out["stream_bytes"] = stream.layout.nbytes()
        n_ticks = stream.layout.n_ticks
        out["whole_plant"] = _step(HILPlant(config), n_ticks)
        out["closed_part_on_stream"] = _step(StreamPlant(config, stream), n_ticks)
    out["load_after"] = os.getloadavg()
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
