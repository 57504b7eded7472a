"""Microbenchmark of the controller's per-frame driver path: telemetry in, commands out.

In one process, over real ZeroMQ sockets (inproc by default, or ipc or loopback tcp), this times:

1. ``RTCClient.receive`` of one complete AO frame set of 2 and 4 telescopes: ZeroMQ receive,
   decode (`drivers.wire.ao`) and assembly. A real `hil_sim.nodes.rtc_emulator.EmulatedRTC`
   publishes the AO frames of a real `hil_sim.plant.HILPlant` (``vlti_gravity``: CIAO 9x9,
   float32 on the wire) with increasing counters; the whole set is queued before the timer
   starts, so the figure is the client's work, not the link's latency. Two rows time the
   decoding alone on a received ``zmq.Frame`` list: `decode_ao_frame`, and
   `MessageLedger.decode` (the per-telescope decoder and counting that ``receive`` uses).
2. ``ActuatorBackend.send`` for 2 and 4 delay lines: the policy (validation, stroke and slew
   limits, sequences, heartbeat clock) and the transport, for the in-memory twin (policy
   only), the ZeroMQ backend talking to a real `hil_sim.nodes.delay_line_node_zmq.ZmqDelayLineNode`,
   and the CAN backend on a python-can virtual bus with a `CanDelayLineNode`. The node is
   polled after each send, outside the timer; then ``poll_status`` drains its answers (one
   status per line) under a timer of its own, as the control loop calls it every frame.
   An ``encode`` row times `drivers.wire.actuator.encode_command` alone.

Run::

    python benchmarks/bench_frame_path.py [--frames 3000] [--telescopes 2 4] [--lines 2 4]
                                          [--transport inproc|ipc|tcp] [--json out.json]

Prints the median and the 99th percentile of each row in microseconds, with the load average
and the file the ``drivers`` package was imported from (so that a run against a copy of the
original code, ``PYTHONPATH=<copy> python benchmarks/bench_frame_path.py``, says so).
Nothing is asserted.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import dataclasses
import json
import time
import uuid
from collections.abc import Callable
from typing import Any

import numpy as np
import zmq

import drivers
from drivers.wire.actuator_states import Command
from drivers.wire.actuator import encode_command
from drivers.actuators import open_actuator
from drivers.rtc_client import FrameSet, RTCClient
from drivers.wire.ao import AOFrameDecoder, decode_ao_frame
from drivers.wire.ledger import MessageLedger
from drivers.zmq_security import LinkSecurity
from hil_sim.nodes.delay_line_node_can import CanDelayLineNode
from hil_sim.nodes.delay_line_node_zmq import ZmqDelayLineNode
from hil_sim.plant import HILPlant
from hil_sim.nodes.rtc_emulator import EmulatedRTC
from hil_sim.config import load_plant_config

#: Frames (or sends) run before timing starts: caches, numba-free paths and zmq pipes warm up.
_WARM_UP = 200
#: AO period of the ``vlti_gravity`` preset, s: the ``now_s`` step of the actuator clock.
_DT_S = 0.002
#: Delay-line limits of the benchmark, m: far from every limit, so nothing is clipped.
_STROKE_M = 1e-3
_MAX_STEP_M = 2e-6


def _stats_us(ns: np.ndarray) -> dict[str, float]:
    """Median and 99th percentile of durations in ns, as us."""
    us = np.asarray(ns, dtype=np.float64) * 1e-3
    return {"p50_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)), "n": int(us.size)}


def _time_calls(fn: Callable[[int], Any], n: int, between: Callable[[int], Any] | None = None) -> np.ndarray:
    """Durations (ns) of ``fn(i)`` for i in 0..n-1; ``between(i)`` runs untimed after each."""
    out = np.empty(n, dtype=np.int64)
    clock = time.perf_counter_ns
    for i in range(n):
        t0 = clock()
        fn(i)
        out[i] = clock() - t0
        if between is not None:
            between(i)
    return out


def _endpoint(transport: str) -> str:
    if transport == "tcp":
        return "tcp://127.0.0.1:*"  # plain loopback; the binder resolves the port
    tag = uuid.uuid4().hex
    return f"inproc://bench-{tag}" if transport == "inproc" else f"ipc://@bench-{tag}"


# ---------------------------------------------------------------------- RTC side


def plant_frames(n_telescopes: int) -> tuple[HILPlant, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """A ``vlti_gravity`` plant with its first ``n_telescopes`` UTs and one AO frame of each."""
    base = load_plant_config("vlti_gravity")
    telescopes = [dataclasses.asdict(t) for t in base.array.telescopes[:n_telescopes]]
    config = load_plant_config("vlti_gravity", overrides={"array.telescopes": telescopes, "simulation.duration_s": 1.0})
    plant = HILPlant(config, seed=1)
    frames: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    while len(frames) < n_telescopes:
        for f in plant.step().ao_frames:
            frames[f.telescope] = (np.asarray(f.residual_slopes), np.asarray(f.commands))
    return plant, frames


def bench_receive(n_telescopes: int, n_frames: int, transport: str) -> dict[str, dict[str, float]]:
    """``RTCClient.receive`` of complete frame sets, and ``decode_ao_frame`` alone."""
    plant, frames = plant_frames(n_telescopes)
    names = list(frames)
    ctx = zmq.Context()
    plain = LinkSecurity.plain_local()
    rtc = EmulatedRTC.from_plant(plant, telemetry_endpoint=_endpoint(transport),
                                 static_endpoint=_endpoint(transport), security=plain, context=ctx)
    client = RTCClient(*rtc.endpoints, names, security=plain, context=ctx)
    try:
        if not rtc.wait_for_subscribers(5.0):
            raise RuntimeError("the RTC client never subscribed")
        counter = 0
        kept: list[list[zmq.Frame]] = []

        def publish(_i: int = 0) -> None:
            nonlocal counter
            counter += 1
            t_ns = time.time_ns()
            for name in names:
                slopes, commands = frames[name]
                rtc.publish_frame(name, counter, t_ns, slopes, commands)
            if transport != "inproc":
                # ipc and tcp go through the I/O threads: wait until the last telescope's frame is in.
                deadline = time.monotonic() + 1.0
                while client.pending_sets == 0 and time.monotonic() < deadline:
                    if not client._subs[0].poll(1):  # noqa: SLF001 - bench only: wait, read nothing
                        continue
                    break
                time.sleep(200e-6)

        def receive(_i: int) -> None:
            got = client.receive(0.5)
            if not isinstance(got, FrameSet) or got.frame_counter != counter:
                raise RuntimeError(f"expected frame set {counter}, got {got!r} ({client.counters()})")

        for i in range(_WARM_UP):
            publish()
            receive(i)
        publish()
        receive_ns = _time_calls(receive, n_frames, between=publish)
        client.receive(0.0)  # the last publish's set, untimed
        # Decode alone: keep received multipart messages (zero-copy frames) and decode them again.
        probe = ctx.socket(zmq.SUB)
        probe.subscribe(b"ao/")
        probe.connect(rtc.endpoints[0])
        rtc.wait_for_subscribers(5.0, count=2)
        time.sleep(0.05)
        publish()
        for _ in names:
            if not probe.poll(1000):
                raise RuntimeError("the probe socket received nothing")
            kept.append(probe.recv_multipart(copy=False))
        probe.close(0)
        decode_ns = _time_calls(lambda i: decode_ao_frame(kept[i % len(kept)]), n_frames)
        ledger = MessageLedger(AOFrameDecoder().decode)  # the stream's decoder, as RTCClient uses it (one ledger per telescope)
        ledger_ns = _time_calls(lambda i: ledger.decode(kept[0]), n_frames)
        ledgers_exact = all(ledger.is_exact() for ledger in client.ledgers.values())
        if not ledgers_exact:
            raise RuntimeError(f"ledgers not exact: {client.counters()}")
    finally:
        client.close()
        rtc.close()
        ctx.term()
    return {f"receive {n_telescopes} telescopes": _stats_us(receive_ns),
            "decode_ao_frame 1 AO message": _stats_us(decode_ns),
            "MessageLedger.decode 1 AO message": _stats_us(ledger_ns)}


# ---------------------------------------------------------------------- actuator side


def _actuator_link(kind: str, lines: list[int], transport: str) -> tuple[Any, Any]:
    limits = {"stroke_m": _STROKE_M, "max_step_m": _MAX_STEP_M}
    if kind == "virtual":
        return open_actuator("virtual", lines=lines, **limits), None
    if kind == "can":
        channel = f"bench-{uuid.uuid4().hex}"
        node = CanDelayLineNode(lines, interface="virtual", channel=channel, stroke_m=_STROKE_M, watchdog_s=10.0)
        return open_actuator("can", lines=lines, interface="virtual", channel=channel, **limits), node
    node = ZmqDelayLineNode(lines, _endpoint(transport), _endpoint(transport), stroke_m=_STROKE_M, watchdog_s=10.0)
    act = open_actuator("zmq", lines=lines, command_endpoint=node.command_endpoint,
                        status_endpoint=node.status_endpoint, **limits)
    if not node.wait_ready(5.0):
        raise RuntimeError("the ZeroMQ backend never subscribed to the node's status")
    return act, node


def bench_send(kind: str, n_lines: int, n_frames: int, transport: str) -> dict[str, dict[str, float]]:
    """``ActuatorBackend.send`` per call for ``kind`` with ``n_lines`` delay lines, and the
    ``poll_status`` that follows it (the node's answer to every line queued, as in the loop)."""
    lines = list(range(n_lines))
    act, node = _actuator_link(kind, lines, transport)
    rng = np.random.default_rng(3)
    steps = rng.uniform(-0.4 * _MAX_STEP_M, 0.4 * _MAX_STEP_M, (n_frames + 2 * _WARM_UP, n_lines))
    setpoints = np.cumsum(steps, axis=0)
    now = [0.0]
    poll_ns = np.zeros(n_frames, dtype=np.int64)
    late = [0]  # polls that found the echo of the last send missing (answer still in flight)

    def serve(i: int = -1) -> None:
        if node is not None:
            node.poll(now[0])
        if kind == "zmq" and transport != "inproc":
            act._sub.poll(100)  # noqa: SLF001 - bench only: wait for the answer, read nothing
            time.sleep(200e-6)
        t0 = time.perf_counter_ns()
        act.poll_status(0.0, now_s=now[0])
        if i >= 0:
            poll_ns[i] = time.perf_counter_ns() - t0
            deadline = time.monotonic() + 1.0
            while not act.in_sync() and time.monotonic() < deadline:
                if i >= 0:
                    late[0] += 1
                    i = -1
                time.sleep(100e-6)
                if node is not None:  # over ipc or tcp the command may reach the node only now
                    node.poll(now[0])
                act.poll_status(0.0, now_s=now[0])

    try:
        deadline = time.monotonic() + 5.0
        while not act.in_sync():  # slow joiner: hold until every line echoes
            if time.monotonic() > deadline:
                raise RuntimeError(f"{kind} link never came up: {act.counters()}")
            act.hold("bench link up")
            for _ in range(20):
                time.sleep(0.001)
                serve()

        def send(i: int) -> None:
            now[0] += _DT_S
            act.send(setpoints[i], now[0])

        for i in range(_WARM_UP):
            send(i)
            serve()
        send_ns = _time_calls(lambda i: send(_WARM_UP + i), n_frames, between=serve)
        counters = act.counters()
        if act.state != "tracking" or counters["send failures"] or sum(counters["refused: out of envelope"].values()):
            raise RuntimeError(f"{kind}: the run did not track cleanly: {counters}")
    finally:
        act.close()
        if node is not None:
            node.close()
    poll = _stats_us(poll_ns)
    poll["late"] = late[0]
    return {f"send {kind} {n_lines} lines": _stats_us(send_ns), f"poll_status {kind} {n_lines} lines": poll}


def bench_encode(n_frames: int) -> dict[str, float]:
    """``encode_command`` alone (one 29-byte ZeroMQ command)."""
    t_ns = time.time_ns()
    return _stats_us(_time_calls(lambda i: encode_command(i & 7, i, t_ns, 1000 + i, Command.TRACK), n_frames))


# ---------------------------------------------------------------------- main


def run(n_frames: int, telescopes: list[int], line_counts: list[int], transport: str) -> dict[str, Any]:
    """Every row; a JSON-ready dict of ``{row: {p50_us, p99_us, n}}``."""
    rows: dict[str, Any] = {}
    for n in telescopes:
        for key, value in bench_receive(n, n_frames, transport).items():
            rows[key if key.startswith("receive") else f"{key} ({n} telescopes run)"] = value
    for kind in ("virtual", "zmq", "can"):
        for n in line_counts:
            rows.update(bench_send(kind, n, n_frames, transport))
    rows["encode 1 command"] = bench_encode(n_frames)
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=3000, help="timed calls per row (default 3000)")
    parser.add_argument("--telescopes", type=int, nargs="+", default=[2, 4], help="default 2 4")
    parser.add_argument("--lines", type=int, nargs="+", default=[2, 4], help="default 2 4")
    parser.add_argument("--transport", choices=("inproc", "ipc", "tcp"), default="inproc")
    parser.add_argument("--json", help="also write the rows to this file")
    args = parser.parse_args(argv)
    if args.frames < 1:
        parser.error("--frames must be >= 1")
    rows = run(args.frames, args.telescopes, args.lines, args.transport)
    load = os.getloadavg()
    print(f"drivers from {os.path.dirname(drivers.__file__)}; transport {args.transport}; "
          f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print(f"{'row':<52} {'p50 us':>9} {'p99 us':>9} {'n':>6}")
    for key, q in rows.items():
        late = f"  ({q['late']} found an answer still in flight)" if q.get("late") else ""
        print(f"{key:<52} {q['p50_us']:9.1f} {q['p99_us']:9.1f} {q['n']:6d}{late}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump({"transport": args.transport, "load_average": load, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
