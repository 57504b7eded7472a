"""Receive cost of the RTC link: RTCClient.receive per complete FrameSet, over ipc.

Four telescopes; the emulator publishes batches of frame sets, the script waits until
they are queued at the client, then times each ``receive(0)`` that returns a FrameSet
(4 messages read, decoded, counted and assembled). Transport time is excluded: this is
the controller thread's cost per AO frame.

Run::

    python benchmarks/bench_rtc_link.py [--sets 2000] [--case vlti_gravity|gravity_plus]
"""

from __future__ import annotations

import argparse
import time
import uuid

import numpy as np

from drivers.rtc_client import FrameSet, RTCClient
from drivers.wire.ao import StaticData
from drivers.zmq_security import LinkSecurity
from hil_sim.nodes.rtc_emulator import EmulatedRTC

CASES = {"vlti_gravity": (9, 62), "gravity_plus": (40, 1300)}  # (N subapertures, A commands)
NAMES = ("U1", "U2", "U3", "U4")
BATCH = 200  # sets per batch: 800 messages, below the default high-water marks (1000)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", type=int, default=2000)
    parser.add_argument("--case", choices=sorted(CASES), default="vlti_gravity")
    args = parser.parse_args()
    n, a = CASES[args.case]
    mask = np.ones((n, n), bool)
    static = {name: StaticData(i + 1, mask, np.zeros((2 * n * n, a)), 0.5, 500.0, 2, "rad")
              for i, name in enumerate(NAMES)}
    sec = LinkSecurity.plain_local()
    tag = uuid.uuid4().hex
    rtc = EmulatedRTC(static, f"ipc://@bench-ao-{tag}", f"ipc://@bench-st-{tag}", security=sec)
    client = RTCClient(*rtc.endpoints, NAMES, security=sec)
    rng = np.random.default_rng(0)
    slopes = rng.normal(size=(2, n, n)).astype(np.float32)
    commands = rng.normal(size=a).astype(np.float32)
    try:
        assert rtc.wait_for_subscribers(5.0), "no subscriber"
        times = []
        counter = 0
        while len(times) < args.sets:
            for _ in range(BATCH):
                for name in NAMES:
                    rtc.publish_frame(name, counter, counter, slopes, commands)
                counter += 1
            time.sleep(0.2)  # let the batch reach the client's queue
            for _ in range(BATCH):
                t0 = time.perf_counter_ns()
                item = client.receive(0.0)
                dt = time.perf_counter_ns() - t0
                if not isinstance(item, FrameSet):
                    raise RuntimeError(f"set {counter}: expected a FrameSet, got {item!r}")
                times.append(dt)
        times = np.array(times[BATCH:] if len(times) > BATCH else times) / 1e3  # first batch: warm-up
        c = client.counters()
        dropped = sum(sum(c[t]["dropped"].values()) for t in NAMES)
        print(f"case {args.case}: {len(NAMES)} telescopes, slopes (2, {n}, {n}) float32, {a} commands, ipc")
        print(f"receive per FrameSet: median {np.median(times):.1f} us, p10 {np.percentile(times, 10):.1f} us, "
              f"p99 {np.percentile(times, 99):.1f} us over {times.size} sets; dropped {dropped}")
    finally:
        client.close()
        rtc.close()


if __name__ == "__main__":
    main()
