"""Link benchmarks: AO frame published -> delay-line command received, and 1 kHz throughput.

The plant (or a replay of its frames) runs in a spawned process with real-time pacing; the
production :class:`ControllerNode` (``record=False``) runs in this one; they meet only on
ZeroMQ (loopback TCP with CURVE keys made for the run, or ipc), as in ``prex hil --links``.

Run::

    python benchmarks/bench_links.py latency    [--seconds 30] [--telescopes 2 4] [--transport tcp]
    python benchmarks/bench_links.py throughput [--seconds 60] [--source plant|replay] [--transport ipc]
    python benchmarks/bench_links.py floor      [--seconds 10] [--telescopes 2 4] [--transport tcp]
    python benchmarks/bench_links.py ... [--wait-load 1.2] [--json out.json] [--frames per_frame.npz]
    python benchmarks/bench_links.py latency ... [--fit-runner process|inline] [--busy-poll]
    python benchmarks/bench_links.py floor ... [--busy-poll]

1. ``latency``: config rates (AO 500 Hz), 2 UTs (the woofer needs two) and 4 UTs. Per AO frame
   set: wall-clock publish (``PlantRun.publish_ns``) -> receipt of the answer at the emulated
   delay-line node, first and last line; p50/p90/p99/max and frames without an answer.
2. ``throughput``: 4 UTs at 1 kHz (AO and plant clock 1 kHz): frames published, frame sets
   completed and acted on by the controller, answers missing, the controller's ledgers
   (received = used + dropped, per telescope), the plant's ticks behind schedule, and the RSS
   of both processes sampled every second (``/proc/<pid>/status`` VmRSS), growth from 5 s.
   ``--source replay`` records 2 s of the plant's AO and FT output first and cycles it with
   incrementing counters, so the links are measured at 1 kHz even when the plant cannot keep
   1 kHz real time on the machine.
3. ``floor``: the same sockets and security between two processes that do nothing but echo
   (one AO-sized message per telescope out, one 29-byte message per delay line back), paced
   at the AO rate: the wake-ups and the transport, the floor under any figure of 1.

``publish_ns`` is taken once all telescopes' frames of a set were handed to ZeroMQ (as in
``PlantRun``), so "publish to first message" can be negative with several telescopes.

How arrival is measured
-----------------------
``PlantNode`` stamps each command right after the node's transport returned it
(``time.time_ns``, before decoding) and books it by sequence to the frame it answers
(``PlantRun.setpoint_arrival_ns``; :class:`hil_sim.nodes.plant_node.SetpointArrivals`). This script
keeps an independent check: it wraps the node's transport hook to stamp the same moment, books
the k-th track command of a line to the k-th frame set the controller acted on, and checks that
booking with the command's own ``timestamp_ns`` (it must fall inside the controller's handling
of that set); the "hil_node mark" rows are the node's own figures and must agree.
The plant receives only while it idles between ticks (and not at all while it is
behind its schedule): a command computed while the plant was not idling, or that came out after
that idle period ended, is counted as "held by the plant" and for it the figure is the plant's,
not the link's (``*_not_held`` rows leave those out). ``*_controller_idle`` rows keep only the
frames published after the controller had finished the previous set (no queueing behind its
own work, e.g. the once-a-second wind fit). In the replay source the node runs in its own
thread, so no stamp waits for the publisher.

Nothing is asserted: the script prints what it measured, with the load average next to it.
This is the command line; the measurements are `links_latency` (latency, throughput) and
`links_floor` (floor), on the harness `links_harness` and the plant side `links_plant_side`.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from links_floor import run_floor
from links_harness import bench_config
from links_latency import run_links



def format_table(results: list[dict[str, Any]]) -> str:
    """A small table of medians and tails, one row per run and measure."""
    head = (f"{'run':<34} {'measure':<24} {'p50 us':>8} {'p90 us':>8} {'p99 us':>9} {'max us':>9} {'n':>7}")
    rows = [head, "-" * len(head)]
    for r in results:
        s = r["setup"]
        tag = f"{s['telescopes']} UT {s['frame_rate_hz']:.0f} Hz {s['transport']} {s['source']}"
        if s.get("busy_poll"):
            tag += " busy"
        for key in ("first_line", "last_line", "first_line_not_held", "first_line_controller_idle",
                    "last_line_controller_idle", "publish_to_controller",
                    "controller_compute", "send_to_node_last"):
            q = r["latency_us"][key]
            if q["n"]:
                rows.append(f"{tag:<34} {key:<24} {q['p50']:8.0f} {q['p90']:8.0f} {q['p99']:9.0f} "
                            f"{q['max']:9.0f} {q['n']:7d}")
        for key, q in r["latency_us"]["parts"].items():
            if q["n"]:
                rows.append(f"{tag:<34} {'controller: ' + key:<24} {q['p50']:8.0f} {q['p90']:8.0f} "
                            f"{q['p99']:9.0f} {q['max']:9.0f} {q['n']:7d}")
        for key in ("publish_to_first_message", "first_message_to_set"):
            q = r["latency_us"][key]
            if q["n"]:
                rows.append(f"{tag:<34} {key + ' (idle)':<24} {q['p50']:8.0f} {q['p90']:8.0f} "
                            f"{q['p99']:9.0f} {q['max']:9.0f} {q['n']:7d}")
        if r["hil_node_marks_us"]:
            q = r["hil_node_marks_us"]["first"]
            if q["n"]:
                rows.append(f"{tag:<34} {'hil_node mark, first':<24} {q['p50']:8.0f} {q['p90']:8.0f} "
                            f"{q['p99']:9.0f} {q['max']:9.0f} {q['n']:7d}")
        f, p, m = r["frames"], r["plant"], r["memory"]
        rows.append(f"{tag:<34} frames: published {f['published']}, sets completed {f['sets_completed']}, "
                    f"acted on {f['acted_on']}, without answer {f['without_answer']}, booked wrong "
                    f"{f['booked_wrong']}, held by the plant {f['held_by_plant']}, handled > 2 ms "
                    f"{f['handled_over_2ms']}; ledgers exact: {r['ledgers']['exact']}")
        rows.append(f"{tag:<34} plant: {p['achieved_rate_x_realtime']:.3f} x real time, ticks behind by > half a "
                    f"tick {p['ticks_behind_half_period']}/{p['ticks']} (> 1 ms: {p['ticks_behind_1ms']}, "
                    f"lateness p50 {p['lateness_us'].get('p50', float('nan')):.0f} us); wind fits "
                    f"{r['wind_fits']['n']} in {r['wind_fits']['runner']!r} (median "
                    f"{r['wind_fits']['median_ms'] or float('nan'):.1f} ms, frame path waited at most "
                    f"{r['wind_fits']['wait_max_ms'] or 0.0:.1f} ms, fallbacks {r['wind_fits']['fallbacks']})")
        if m:
            rows.append(f"{tag:<34} RSS growth {m['from_s']:.0f}-{m['to_s']:.0f} s: controller "
                        f"{m['controller_mb']:+.2f} MB (now {m['controller_rss_mb'][-1]:.0f} MB), plant "
                        f"{m['plant_mb']:+.2f} MB (now {m['plant_rss_mb'][-1]:.0f} MB)")
        la = r["load_average"]
        rows.append(f"{tag:<34} load average before {la['before'][0]:.2f}, after {la['after'][0]:.2f}")
    return "\n".join(rows)


def _wait_for_quiet(load: float, timeout_s: float) -> None:
    """Wait until the 1-minute load average is below ``load`` (a shared machine), at most ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while os.getloadavg()[0] >= load and time.monotonic() < deadline:
        time.sleep(5.0)
    if os.getloadavg()[0] >= load:
        print(f"load average still {os.getloadavg()[0]:.2f} >= {load} after {timeout_s:.0f} s: running anyway",
              flush=True)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bench", choices=("latency", "throughput", "floor"))
    parser.add_argument("--seconds", type=float, default=None, help="default 30 (latency), 60 (throughput)")
    parser.add_argument("--telescopes", type=int, nargs="+", default=None,
                        help="latency: telescope counts (default 2 4); throughput: one count (default 4)")
    parser.add_argument("--transport", choices=("tcp", "ipc"), default=None,
                        help="default tcp (latency), ipc (throughput)")
    parser.add_argument("--source", choices=("plant", "replay"), default="plant")
    parser.add_argument("--rate", type=float, default=None, help="AO frame rate, Hz (throughput default 1000)")
    parser.add_argument("--clock", type=float, default=None, help="plant clock, Hz (throughput default = rate)")
    parser.add_argument("--fit-runner", choices=("process", "inline"), default=None,
                        help="controller.wind_fit_runner (default: the config's, process)")
    parser.add_argument("--busy-poll", action="store_true",
                        help="links.busy_poll: the controller spins on its sockets (a core to spare)")
    parser.add_argument("--record", type=float, default=2.0, help="replay: plant output recorded, s")
    parser.add_argument("--json", type=Path, default=None, help="write every figure there")
    parser.add_argument("--wait-load", type=float, default=None,
                        help="before each run wait (up to 10 min) until the 1-min load average is below this")
    parser.add_argument("--frames", type=Path, default=None, help="write the per-frame figures there (NPZ)")
    args = parser.parse_args(argv)
    if args.bench == "floor":
        seconds = 10.0 if args.seconds is None else args.seconds
        floors = []
        for n in args.telescopes or [2, 4]:
            if args.wait_load is not None:
                _wait_for_quiet(args.wait_load, timeout_s=600.0)
            f = run_floor(bench_config(n, seconds), seconds, args.transport or "tcp", busy_poll=args.busy_poll)
            q, la = f["round_trip_us"], f["load_average"]
            busy = " (busy-polling)" if args.busy_poll else ""
            print(f"{n} UT {f['setup']['frame_rate_hz']:.0f} Hz {f['setup']['transport']} echo{busy}: round trip "
                  f"p50 {q['p50']:.0f} us, p90 {q['p90']:.0f}, p99 {q['p99']:.0f}, max {q['max']:.0f} "
                  f"({q['n']} rounds, {f['lost_rounds']} lost); load {la['before'][0]:.2f} -> {la['after'][0]:.2f}",
                  flush=True)
            floors.append(f)
        if args.json is not None:
            args.json.write_text(json.dumps(floors, indent=1))
        return
    if args.bench == "latency":
        seconds = 30.0 if args.seconds is None else args.seconds
        counts = args.telescopes or [2, 4]
        transport = args.transport or "tcp"
        rate, clock = args.rate, args.clock
    else:
        seconds = 60.0 if args.seconds is None else args.seconds
        counts = args.telescopes or [4]
        transport = args.transport or "ipc"
        rate = 1000.0 if args.rate is None else args.rate
        clock = rate if args.clock is None else args.clock
    if not seconds > 0:
        raise SystemExit(f"--seconds {seconds}: must be > 0")
    results = []
    for n in counts:
        if args.wait_load is not None:
            _wait_for_quiet(args.wait_load, timeout_s=600.0)
        # The replay steps the plant only for the recording.
        extra: dict[str, Any] = {} if args.fit_runner is None else {"controller.wind_fit_runner": args.fit_runner}
        if args.busy_poll:
            extra["links.busy_poll"] = True
        config = bench_config(n, args.record if args.source == "replay" else seconds, rate, clock, extra)
        results.append(run_links(config, seconds, transport=transport, source=args.source, record_s=args.record))
        print(format_table(results[-1:]), flush=True)
    if args.frames is not None:
        np.savez(args.frames, **{f"run{i}_{k}": v for i, r in enumerate(results) for k, v in r["per_frame"].items()})
        print(f"per-frame figures written to {args.frames}")
    if args.json is not None:
        figures = [{k: v for k, v in r.items() if k != "per_frame"} for r in results]
        args.json.write_text(json.dumps(figures, indent=1, default=str))
        print(f"figures written to {args.json}")


if __name__ == "__main__":
    main()
