"""How fast ``prex run`` reacts to a stall, to good frames again, to a lost helper: medians.

The peers of the hostile-peer suite (``tests/hostile``: an RTC, delay-line nodes in a
process of their own and a display, written from docs/protocol.md) around one ``prex run``
subprocess on ipc, 100 Hz AO, ``links.stall_timeout_s = 0.3``. Every figure is measured on
the messages' own ``timestamp_ns`` (the controller's commands and statuses), from the last
track command before a stall, or from the first good frame after it:

- hold: the first hold command of each line after the last track command;
- frozen: the first status saying ``frozen``;
- resumed: the first track command after good frames come again;
- ok again: the first ``ok`` status after that;
- worker: SIGKILL of the wind-fit worker to the first ``degraded`` status;
- line silent: SIGKILL of the delay-line node to the first ``safe`` status.

Run (from the repository root)::

    python benchmarks/bench_hostile_latencies.py [--stalls N] [--stall-s S]
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.hostile import wire  # noqa: E402
from tests.hostile.conftest import LINES, STALL_TIMEOUT_S, Session  # noqa: E402


def _first(items, after_ns, predicate):
    return next((t for t, x in items if t > after_ns and predicate(x)), None)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--stalls", type=int, default=7)
    parser.add_argument("--stall-s", type=float, default=1.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="prex-hostile-bench-") as tmp:
        s = Session(Path(tmp))
        try:
            s.wait_status(lambda st: st["verdict"].startswith("waiting"), timeout_s=600)
            s.frames.start()
            s.wait_status(lambda st: st["verdict"] == "ok", timeout_s=120)
            time.sleep(3.0)
            figures: dict[str, list[float]] = {"hold": [], "frozen": [], "resumed": [], "ok again": []}
            for _ in range(args.stalls):
                s.frames.pause()
                time.sleep(args.stall_s)
                resumed = s.frames.start()
                time.sleep(1.5)
                cmds = [(c.timestamp_ns, c) for c in s.lines.commands]
                statuses = [(st["timestamp_ns"], st) for st in s.display.statuses]
                last_track = max(t for t, c in cmds if c.command == wire.TRACK and t < resumed)
                holds = [_first(cmds, last_track, lambda c, line=line: c.line == line and c.command == wire.HOLD)
                         for line in LINES]
                figures["hold"].append((max(holds) - last_track) * 1e-9)
                figures["frozen"].append((_first(statuses, last_track, lambda st: st["verdict"].startswith("frozen"))
                                          - last_track) * 1e-9)
                figures["resumed"].append((_first(cmds, resumed, lambda c: c.command == wire.TRACK) - resumed) * 1e-9)
                figures["ok again"].append((_first(statuses, resumed, lambda st: st["verdict"] == "ok") - resumed)
                                           * 1e-9)
            pid = s.display.latest()["counters"]["wind fits"]["worker pid"]
            killed = time.time_ns()
            os.kill(pid, signal.SIGKILL)
            degraded = s.wait_status(lambda st: st["verdict"].startswith("degraded"))
            worker_s = (degraded["timestamp_ns"] - killed) * 1e-9
            s.lines.kill()
            killed = time.time_ns()
            safe = s.wait_status(lambda st: st["verdict"].startswith("safe"))
            silent_s = (safe["timestamp_ns"] - killed) * 1e-9
        finally:
            s.close()
    print(f"prex run, 100 Hz AO, links.stall_timeout_s = {STALL_TIMEOUT_S} s, {args.stalls} stalls of {args.stall_s} s")
    for name, values in figures.items():
        v = np.array(values)
        print(f"  {name:<9} median {np.median(v) * 1e3:7.1f} ms   max {v.max() * 1e3:7.1f} ms")
    print(f"  worker killed -> 'degraded' status: {worker_s * 1e3:.0f} ms")
    print(f"  delay-line node killed -> 'safe' status: {silent_s * 1e3:.0f} ms (links.actuator_status_timeout_s 0.5 s)")


if __name__ == "__main__":
    main()
