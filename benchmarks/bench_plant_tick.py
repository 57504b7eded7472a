"""CPU cost of one real-time plant tick, by phase: the closed part's step and the publishing.

The real-time plant (:class:`hil_sim.nodes.plant_node.PlantNode` on a stream) has one
millisecond per tick at 1 kHz for three things: stepping the closed part (delay lines,
fringe tracker: :meth:`hil_sim.stream.closed_plant.StreamPlant.step`), publishing the
tick's AO frames and FT measurements (:meth:`hil_sim.nodes.rtc_emulator.EmulatedRTC.publish_step`)
and serving the delay-line node. The less of the millisecond they take, the sooner the plant
catches up after the scheduler held it back: this is what sets the tail of its tick
lateness (``bench_realtime_hil.py``). The figures are the calling thread's CPU time
(``time.thread_time``: the same on a loaded machine as on an idle one, to the cache's
effects), per tick, median over ``--repeat`` blocks of ``--ticks`` ticks. A subscriber in a
thread of the same process drains the telemetry (ZeroMQ's I/O threads and the drain are not
counted: the figure is the plant thread's).

Usage (from the repository root, warm numba cache; the stream is computed once, then reused)::

    PYTHONPATH=. python benchmarks/bench_plant_tick.py --case 9x9
    PYTHONPATH=. python benchmarks/bench_plant_tick.py --case 40x40 --ticks 2000
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zmq

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_realtime_hil import CASES, case_config  # noqa: E402

from drivers.zmq_security import LinkSecurity  # noqa: E402
from hil_sim.nodes.rtc_emulator import EmulatedRTC  # noqa: E402
from hil_sim.stream.closed_plant import StreamPlant  # noqa: E402
from hil_sim.stream.compute import ensure_stream  # noqa: E402
from hil_sim.stream.store import StreamStore  # noqa: E402


def _drain(context: zmq.Context, endpoint: str, stop: threading.Event, ready: threading.Event) -> None:
    sub = context.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.RCVHWM, 0)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.connect(endpoint)
    ready.set()
    while not stop.is_set():
        if sub.poll(10):
            while sub.poll(0):
                sub.recv_multipart()
    sub.close()


def measure(case: str, ticks: int, repeat: int, stream_seconds: float) -> dict:
    """Per-tick CPU of the closed part's step and of the publishing, us (medians over blocks)."""
    config = case_config(case, stream_seconds)
    stream = ensure_stream(config)
    plant = StreamPlant(config, StreamStore.open(str(stream.path)), repeat=True)
    context = zmq.Context()
    with tempfile.TemporaryDirectory(prefix="prex-bench-tick-") as tmp:
        rtc = EmulatedRTC.from_plant(
            plant, telemetry_endpoint=f"ipc://{tmp}/telemetry", static_endpoint=f"ipc://{tmp}/static",
            fringe_endpoint=f"ipc://{tmp}/ft", context=context, security=LinkSecurity.plain_local(),
            dtype=np.float64)
        stop, ready = threading.Event(), threading.Event()
        drain = threading.Thread(target=_drain, args=(context, rtc.endpoints[0], stop, ready), daemon=True)
        drain.start()
        ready.wait(5.0)
        rtc.wait_for_subscribers(5.0)
        setpoints = np.zeros(len(plant.delay_lines))
        for _ in range(min(ticks, 1000)):  # warm-up: kernels, caches, the encoders' first frames
            rtc.publish_step(plant.step(setpoints))
        step_us, publish_us = [], []
        for _ in range(repeat):
            t0 = time.thread_time()
            steps = [plant.step(setpoints) for _ in range(ticks)]
            t1 = time.thread_time()
            for step in steps:
                rtc.publish_step(step)
            t2 = time.thread_time()
            step_us.append(1e6 * (t1 - t0) / ticks)
            publish_us.append(1e6 * (t2 - t1) / ticks)
        stop.set()
        drain.join(5.0)
        rtc.close()
    context.term()
    return {"case": case, "telescopes": len(plant.names), "subapertures": config.wfs.subapertures,
            "clock_hz": config.simulation.clock_rate_hz, "ticks_per_block": ticks, "blocks": repeat,
            "step_us_median": round(statistics.median(step_us), 1),
            "publish_us_median": round(statistics.median(publish_us), 1),
            "step_us": [round(v, 1) for v in step_us], "publish_us": [round(v, 1) for v in publish_us]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--case", choices=sorted(CASES), action="append", help="9x9 and/or 40x40 (default both)")
    parser.add_argument("--ticks", type=int, default=5000, help="ticks per block (default 5000)")
    parser.add_argument("--repeat", type=int, default=5, help="blocks (default 5)")
    parser.add_argument("--stream-seconds", type=float, default=11.0,
                        help="length of the stream the plant replays, s (default 11)")
    args = parser.parse_args(argv)
    if args.ticks < 1 or args.repeat < 1:
        parser.error("--ticks and --repeat must be at least 1")
    for case in args.case or ["9x9", "40x40"]:
        print(json.dumps(measure(case, args.ticks, args.repeat, args.stream_seconds)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
