"""Actuator link speed: median wall time of one ``ActuatorBackend.send`` for 4 lines.

Backends: the in-memory twin; CAN on a python-can virtual bus and on the host-local zmq_ipc
bus (node on the same bus);
ZeroMQ over ipc and over tcp loopback (node bound in the same process). The node is
polled between sends, outside the timed region, so queues stay short; one heartbeat
every 25 sends (50 ms at a 2 ms period) is included in the timing.

Run::

    python benchmarks/bench_actuator.py [--sends N]
"""

from __future__ import annotations

import argparse
import tempfile
import time
import uuid

import numpy as np

from drivers.actuators import open_actuator
from hil_sim.nodes.delay_line_node_can import CanDelayLineNode
from hil_sim.nodes.delay_line_node_zmq import ZmqDelayLineNode

LINES = [0, 1, 2, 3]
LIMITS = {"stroke_m": 1e-3, "max_step_m": 2e-6, "status_timeout_s": 1e9}
DT = 0.002


def _links(tmp: str):
    yield "virtual", open_actuator("virtual", lines=LINES, **LIMITS), None
    channel = f"bench-{uuid.uuid4().hex}"
    node = CanDelayLineNode(LINES, interface="virtual", channel=channel, stroke_m=1e-3)
    yield "can (virtual bus)", open_actuator("can", lines=LINES, interface="virtual", channel=channel, **LIMITS), node
    # The host-local bus between processes; both members here, so the timing is the medium's.
    node = CanDelayLineNode(LINES, interface="zmq_ipc", channel=f"{tmp}/can", stroke_m=1e-3)
    yield "can (zmq_ipc bus)", open_actuator("can", lines=LINES, interface="zmq_ipc", channel=f"{tmp}/can",
                                             **LIMITS), node
    for name, eps in (("zmq ipc", (f"ipc://{tmp}/c", f"ipc://{tmp}/s")),
                      ("zmq tcp loopback", ("tcp://127.0.0.1:*", "tcp://127.0.0.1:*"))):
        node = ZmqDelayLineNode(LINES, *eps, stroke_m=1e-3)
        act = open_actuator("zmq", lines=LINES, command_endpoint=node.command_endpoint,
                            status_endpoint=node.status_endpoint, **LIMITS)
        time.sleep(0.05)  # slow joiner
        yield name, act, node


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sends", type=int, default=3000)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        for name, act, node in _links(tmp):
            times = []
            x = np.zeros(len(LINES))
            for k in range(args.sends):
                x = np.clip(x + rng.uniform(-1e-6, 1e-6, len(LINES)), -5e-4, 5e-4)
                t0 = time.perf_counter()
                act.send(x, now_s=k * DT)
                times.append(time.perf_counter() - t0)
                if node is not None:
                    node.poll(k * DT)
                act.poll_status(now_s=k * DT)
            assert act.state == "tracking", (name, act.alarms)
            act.close()
            if node is not None:
                node.close()
            q = np.percentile(times, [50, 99]) * 1e6
            print(f"{name:18s} send() 4 lines: median {q[0]:7.1f} us, p99 {q[1]:7.1f} us ({args.sends} sends)")


if __name__ == "__main__":
    main()
