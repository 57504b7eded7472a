"""Link benchmarks (issue 5): AO frame published -> delay-line command received, and 1 kHz throughput.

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
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import dataclasses
import json
import multiprocessing
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zmq

from drivers.wire.actuator_states import Command
from drivers.wire.actuator import decode_command
from drivers.wire.errors import WireError
from prex_ctrl.config import Config, load_config

#: After the last frame the node is polled until no command came for this long (a controller
#: that fell behind works off its queue and those answers are stamped too), s ...
_DRAIN_QUIET_S = 0.5
#: ... but for this long at most, s.
_DRAIN_MAX_S = 20.0


# ---------------------------------------------------------------------- process memory


def rss_bytes(pid: int | str = "self") -> int:
    """Resident set size of a process from ``/proc/<pid>/status`` (``VmRSS``), bytes.

    Raises
    ------
    RuntimeError
        If the file has no ``VmRSS`` line (a zombie, or not Linux).
    """
    with open(f"/proc/{pid}/status", encoding="ascii") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024  # the kernel reports kB
    raise RuntimeError(f"/proc/{pid}/status has no VmRSS line")


# ---------------------------------------------------------------------- instrumentation


class ArrivalStamps:
    """Receive stamps of the track commands at an emulated delay-line node.

    Installed on a :class:`hil_sim.nodes.delay_line_node.DelayLineNodeGroup` instance: its
    ``_receive`` hook is wrapped to stamp ``time.time_ns()`` as a message comes out of the
    transport, its ``_dispatch`` hook to book that stamp (and the command's own
    ``timestamp_ns``) to the line's k-th accepted track command. Arrays are preallocated
    and touched at once, so the stamps do not grow the plant process's memory.

    Parameters
    ----------
    node : DelayLineNodeGroup
        The node (ZeroMQ or CAN; the command decoder here is the ZeroMQ one).
    capacity : int
        Track commands per line to keep.
    """

    def __init__(self, node: Any, capacity: int) -> None:
        self.lines = list(node.lines)
        self.receive_ns = np.full((len(self.lines), capacity), -1, dtype=np.int64)
        self.command_ns = np.full((len(self.lines), capacity), -1, dtype=np.int64)
        self.overflow = 0
        self._row = {line: i for i, line in enumerate(self.lines)}
        self._nodes = node.nodes
        self._last_ns = 0
        receive, dispatch = node._receive, node._dispatch

        def stamped_receive(timeout_s: float):
            raw = receive(timeout_s)
            if raw is not None:
                self._last_ns = time.time_ns()
            return raw

        def booked_dispatch(raw, now_s: float) -> None:
            try:
                msg = decode_command(raw)
            except WireError:
                msg = None
            line_node = None if msg is None else self._nodes.get(msg.line)
            before = -1 if line_node is None else line_node.counts["setpoints"]
            dispatch(raw, now_s)
            if line_node is not None and line_node.counts["setpoints"] > before and msg.command == Command.TRACK:
                row = self._row[msg.line]
                if before < self.receive_ns.shape[1]:
                    self.receive_ns[row, before] = self._last_ns
                    self.command_ns[row, before] = msg.timestamp_ns
                else:
                    self.overflow += 1

        node._receive = stamped_receive
        node._dispatch = booked_dispatch


class BusyPeriods:
    """Wall-clock intervals (``time.time_ns``) of the calls of a wrapped callable, preallocated."""

    def __init__(self, capacity: int) -> None:
        self.start_ns = np.full(capacity, -1, dtype=np.int64)
        self.end_ns = np.full(capacity, -1, dtype=np.int64)
        self.n = 0

    def wrap(self, fn):
        def timed(*args, **kwargs):
            t0 = time.time_ns()
            out = fn(*args, **kwargs)
            if self.n < self.start_ns.size:
                self.start_ns[self.n], self.end_ns[self.n] = t0, time.time_ns()
                self.n += 1
            return out
        return timed


class ControllerProbe:
    """What the controller did with each frame set, and how long each part took (ns).

    Wraps, on the instances, ``ControllerNode._on_frame_set`` (counter, entry and exit
    time), the RTC client's per-message ``_handle`` (when the set's first message was taken,
    and the decode + assembly time of its messages), ``PrexPipeline.on_frames``,
    ``TwoStageController.on_ao_frame`` and the actuator's ``send``. Preallocated arrays,
    touched at once, so the controller's memory stays what the production loop's is.
    """

    PARTS = ("decode", "pipeline", "controller", "send")

    def __init__(self, node: Any, capacity: int) -> None:
        def full() -> np.ndarray:
            return np.full(capacity, -1, dtype=np.int64)

        self.counter, self.enter_ns, self.exit_ns, self.first_message_ns = full(), full(), full(), full()
        self.part_ns = {name: full() for name in self.PARTS}
        self.n = 0
        self._current = dict.fromkeys(self.PARTS, 0)
        self._first = 0
        handle_set, handle_message = node._on_frame_set, node.rtc._handle

        def probed_set(frames) -> None:
            t0 = time.time_ns()
            handle_set(frames)
            i = self.n
            if i < capacity:
                self.counter[i], self.enter_ns[i], self.exit_ns[i] = frames.frame_counter, t0, time.time_ns()
                self.first_message_ns[i] = self._first
                for name in self.PARTS:
                    self.part_ns[name][i] = self._current[name]
            self._current = dict.fromkeys(self.PARTS, 0)
            self._first = 0
            self.n = i + 1

        def probed_message(parts):
            t0 = time.time_ns()
            out = handle_message(parts)
            if parts and bytes(parts[0])[:3] == b"ao/":  # FT measurements are not part of a set
                if not self._first:
                    self._first = t0
                self._current["decode"] += time.time_ns() - t0
            return out

        node._on_frame_set = probed_set
        node.rtc._handle = probed_message
        node.pipeline.on_frames = self._timed("pipeline", node.pipeline.on_frames)
        node.controller.on_ao_frame = self._timed("controller", node.controller.on_ao_frame)
        node.actuator.send = self._timed("send", node.actuator.send)

    def _timed(self, name: str, fn):
        def timed(*args, **kwargs):
            t0 = time.time_ns()
            out = fn(*args, **kwargs)
            self._current[name] += time.time_ns() - t0
            return out
        return timed


# ---------------------------------------------------------------------- plant side (child process)


def _plant_source(config: Config, seconds: float, out_path: str) -> None:
    """Child process: the real-time :class:`PlantNode`, instrumented; results to ``out_path``."""
    from hil_sim.nodes.plant_node import PlantNode

    n_frames = round(seconds * config.ao.frame_rate_hz) + 2
    n_ticks = round(seconds * config.simulation.clock_rate_hz)
    with PlantNode(config, pacing="realtime", start_timeout_s=120.0) as pn:
        stamps = ArrivalStamps(pn.node, n_frames)
        lateness = np.full(n_ticks, np.nan)
        ticks = [0]
        # The plant receives commands only while it idles between ticks: keep those periods.
        idle_periods = BusyPeriods(n_ticks)
        idle = idle_periods.wrap(pn._idle_until)

        def idle_until(t_perf: float, t_sim: float) -> None:
            # How far behind its wall-clock schedule the plant reaches each tick, s.
            if ticks[0] < n_ticks:
                lateness[ticks[0]] = time.perf_counter() - t_perf
            ticks[0] += 1
            idle(t_perf, t_sim)

        pn._idle_until = idle_until
        run = pn.run(seconds)
        _drain(pn.node, lambda: pn.node.poll(pn.plant.time_s, timeout_s=0.01))
        np.savez(out_path, publish_ns=run.publish_ns, node_arrival_ns=run.setpoint_arrival_ns,
                 receive_ns=stamps.receive_ns, command_ns=stamps.command_ns, lateness_s=lateness,
                 idle_start_ns=idle_periods.start_ns[:idle_periods.n],
                 idle_end_ns=idle_periods.end_ns[:idle_periods.n],
                 wall_s=run.wall_s, overflow=stamps.overflow,
                 counters=json.dumps(pn.counters(), default=str))


def _drain(node: Any, wait: Any) -> None:
    """Call ``wait()`` until ``node`` accepted no track command for `_DRAIN_QUIET_S` (at most `_DRAIN_MAX_S`)."""
    start = last_change = time.monotonic()
    seen = int(node.setpoints_received().sum())
    while True:
        now = time.monotonic()
        if now - last_change >= _DRAIN_QUIET_S or now - start >= _DRAIN_MAX_S:
            return
        wait()
        count = int(node.setpoints_received().sum())
        if count != seen:
            seen, last_change = count, time.monotonic()


class ReplayRTC:
    """The plant's recorded AO and FT output, cycled on the links at the AO rate in real time.

    ``record_s`` of the plant (open loop, delay lines at rest) are stepped first; then frame
    set ``n`` is the recorded set ``n mod n_recorded`` with counter ``n`` and time ``n / rate``,
    published by this thread on the wall clock, the FT measurements of that recorded frame
    with counters and times shifted by whole cycles. The emulated delay-line node runs in its
    own thread (it owns its sockets), as a real node is its own device. Not modelled: the
    plant's response to the commands (the node's targets go nowhere) and any continuity of
    the telemetry across a cycle boundary.
    """

    def __init__(self, config: Config, record_s: float, seed: int | None = None) -> None:
        from hil_sim.nodes.plant_node import link_security, open_delay_line_node
        from hil_sim.plant import HILPlant
        from hil_sim.nodes.rtc_emulator import EmulatedRTC

        self.config = config
        plant = HILPlant(config, seed=seed)
        n_ticks = round(record_s * config.simulation.clock_rate_hz)
        res: list[list[np.ndarray]] = []
        cmd: list[list[np.ndarray]] = []
        ft: list[list[tuple[float, np.ndarray]]] = []
        for _ in range(n_ticks):
            step = plant.step()
            if step.ao_frames:
                res.append([f.residual_slopes for f in step.ao_frames])
                cmd.append([f.commands for f in step.ao_frames])
                ft.append([])
            if ft:  # FT measurements go out with the next frame set published
                ft[-1].extend((m.available_s, np.asarray(m.opd_m)) for m in step.fringe_measurements)
        if not res:
            raise ValueError(f"record_s={record_s} s holds no AO frame at {config.ao.frame_rate_hz} Hz")
        self.names = list(plant.names)
        self.residual = np.array(res)
        self.commands = np.array(cmd)
        self.fringe = ft
        self.n_recorded = len(res)
        self.n_ft_recorded = sum(len(f) for f in ft)
        self.record_s = self.n_recorded / config.ao.frame_rate_hz
        security = link_security(config)
        links = config.links
        self.context = zmq.Context()
        self.rtc = EmulatedRTC.from_plant(
            plant, telemetry_endpoint=links.telemetry_endpoint, static_endpoint=links.static_endpoint,
            security=security, context=self.context, dtype=np.float64, fringe_endpoint=links.fringe_endpoint)
        self.node = open_delay_line_node(config, security, self.context)

    def wait_for_controller(self, timeout_s: float) -> None:
        """Serve static data until the controller subscribed and reached every delay line."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.rtc.serve_static(timeout_s=0.0)
            self.node.poll(0.0, timeout_s=0.005)
            if self.rtc.has_subscriber() and self.node.all_lines_heard():
                return
        raise TimeoutError(f"no controller within {timeout_s} s (lines heard: {self.node.lines_heard()})")

    def run(self, seconds: float) -> tuple[np.ndarray, np.ndarray, float]:
        """Publish ``seconds`` of frames; (publish_ns, lateness_s, wall_s) per frame set."""
        rate = self.config.ao.frame_rate_hz
        n_frames = round(seconds * rate)
        publish_ns = np.zeros(n_frames, dtype=np.int64)
        lateness = np.empty(n_frames)
        stop = threading.Event()
        t0_s = time.monotonic()

        def node_loop() -> None:
            while not stop.is_set():
                self.node.poll(time.monotonic() - t0_s, timeout_s=0.001)

        worker = threading.Thread(target=node_loop, name="delay-line-node", daemon=True)
        worker.start()
        t0 = time.perf_counter()
        ft_per_cycle = self.n_ft_recorded
        # FT counter of the first measurement published with recorded frame j.
        ft_offset = np.concatenate([[0], np.cumsum([len(f) for f in self.fringe])])
        try:
            for n in range(n_frames):
                due = t0 + n / rate
                wait = due - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
                lateness[n] = time.perf_counter() - due
                cycle, j = divmod(n, self.n_recorded)
                t_ns = round(n / rate * 1e9)
                for i, name in enumerate(self.names):
                    self.rtc.publish_frame(name, n, t_ns, self.residual[j, i], self.commands[j, i])
                publish_ns[n] = time.time_ns()
                for k, (available_s, opd) in enumerate(self.fringe[j]):
                    index = cycle * ft_per_cycle + int(ft_offset[j]) + k
                    self.rtc.publish_fringe(index, round((available_s + cycle * self.record_s) * 1e9), opd)
                self.rtc.serve_static(timeout_s=0.0)
            wall = time.perf_counter() - t0
            _drain(self.node, lambda: time.sleep(0.01))  # the node thread receives meanwhile
        finally:
            stop.set()
            worker.join(timeout=5.0)
        return publish_ns, lateness, wall

    def close(self) -> None:
        """Close the sockets."""
        try:
            self.node.close()
            self.rtc.close()
        finally:
            self.context.term()


def _replay_source(config: Config, seconds: float, out_path: str, record_s: float) -> None:
    """Child process: :class:`ReplayRTC` with the same instrumentation; results to ``out_path``."""
    replay = ReplayRTC(config, record_s)
    try:
        stamps = ArrivalStamps(replay.node, round(seconds * config.ao.frame_rate_hz) + 2)
        replay.wait_for_controller(120.0)
        publish_ns, lateness, wall = replay.run(seconds)
        counters = {"rtc": {"published": {k.decode(): v for k, v in replay.rtc.published.items()}},
                    "node": replay.node.counters(), "recorded_frames": replay.n_recorded}
    finally:
        replay.close()
    np.savez(out_path, publish_ns=publish_ns, node_arrival_ns=np.zeros((0, len(stamps.lines)), np.int64),
             receive_ns=stamps.receive_ns, command_ns=stamps.command_ns, lateness_s=lateness,
             idle_start_ns=np.zeros(0, np.int64), idle_end_ns=np.zeros(0, np.int64), wall_s=wall,
             overflow=stamps.overflow, counters=json.dumps(counters, default=str))


def _plant_process(source: str, config: Config, seconds: float, out_path: str, record_s: float) -> None:
    """Spawn target of the plant side."""
    if source == "plant":
        _plant_source(config, seconds, out_path)
    elif source == "replay":
        _replay_source(config, seconds, out_path, record_s)
    else:
        raise ValueError(f"source must be 'plant' or 'replay', got {source!r}")


# ---------------------------------------------------------------------- wire floor (no controller)


def _floor_plant(config: Config, rounds: int, out_path: str) -> None:
    """Child process of ``floor``: publish one AO-sized message per telescope, time the answer.

    The sockets are those of the run (XPUB telemetry and SUB command bound here, the same
    security); the other side answers with one 29-byte message per delay line. No encoding,
    no decoding, no controller: the wake-ups and the transport only.
    """
    from drivers.zmq_security import secure_server, start_authenticator
    from hil_sim.nodes.plant_node import link_security

    security = link_security(config)
    links = config.links
    ctx = zmq.Context()
    auth = start_authenticator(ctx, security) if security.curve else None
    pub, sub = ctx.socket(zmq.XPUB), ctx.socket(zmq.SUB)
    try:
        for sock, endpoint in ((pub, links.telemetry_endpoint), (sub, links.actuator_command_endpoint)):
            sock.setsockopt(zmq.LINGER, 0)
            secure_server(sock, endpoint, security)
            sock.bind(endpoint)
        sub.setsockopt(zmq.SUBSCRIBE, b"dl/")
        if not pub.poll(60_000):
            raise TimeoutError("floor: no subscriber within 60 s")
        pub.recv()
        n_tel, n_lines = len(config.array.telescopes), len(config.delay_line_indices)
        n = config.wfs.subapertures
        size = (2 * n * n + config.dm.actuators + 2) * 8  # float64 slopes and commands of one frame
        payload = [b"header" * 8, bytes(size)]
        rate = config.ao.frame_rate_hz
        rtt = np.full(rounds, -1, dtype=np.int64)
        time.sleep(0.5)  # the SUB's subscription to our XPUB has arrived; let the other side settle
        t0 = time.perf_counter()
        for i in range(rounds):
            wait = t0 + i / rate - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            start = time.time_ns()
            for k in range(n_tel):
                pub.send_multipart([b"ao/%d" % k, *payload])
            got = 0
            while got < n_lines and sub.poll(100):
                sub.recv_multipart()
                got += 1
            if got == n_lines:
                rtt[i] = time.time_ns() - start
        pub.send_multipart([b"ao/end", b""])
        np.save(out_path, rtt)
    finally:
        pub.close(0)
        sub.close(0)
        if auth is not None:
            auth.stop()
        ctx.term()


def run_floor(config: Config, seconds: float, transport: str = "tcp", busy_poll: bool = False) -> dict[str, Any]:
    """The wire's floor of publish -> command: a two-process echo over the run's sockets, s.

    One round: the child publishes one AO-sized message per telescope; this process, on
    the last one, sends one 29-byte message per delay line; the child times the round trip.
    Paced at the AO rate, as the real loop (every wake-up is a cold one). With ``busy_poll``
    this process spins on its socket instead of sleeping in poll, as the controller does with
    ``links.busy_poll``: the wake-up on this side is gone, the child's remains.
    """
    from drivers.zmq_security import secure_client
    from hil_sim.nodes.plant_node import link_security
    from prex_ctrl.hil.over_links import private_links

    load_before = os.getloadavg()
    rounds = round(seconds * config.ao.frame_rate_hz)
    with tempfile.TemporaryDirectory(prefix="prex-bench-floor-") as tmp:
        run_config = private_links(config, Path(tmp), transport, "zmq")
        out_path = str(Path(tmp) / "rtt.npy")
        proc = multiprocessing.get_context("spawn").Process(
            target=_floor_plant, args=(run_config, rounds, out_path), daemon=True)
        proc.start()
        security = link_security(run_config)
        links = run_config.links
        ctx = zmq.Context()
        sub, pub = ctx.socket(zmq.SUB), ctx.socket(zmq.PUB)
        n_tel = len(config.array.telescopes)
        answer = [bytes(29)]
        try:
            for sock, endpoint in ((sub, links.telemetry_endpoint), (pub, links.actuator_command_endpoint)):
                sock.setsockopt(zmq.LINGER, 0)
                secure_client(sock, endpoint, security)
                sock.connect(endpoint)
            sub.setsockopt(zmq.SUBSCRIBE, b"ao/")
            seen = 0
            while proc.is_alive():
                if busy_poll:
                    try:
                        topic = sub.recv_multipart(zmq.NOBLOCK)[0]
                    except zmq.Again:
                        continue
                elif not sub.poll(100):
                    continue
                else:
                    topic = sub.recv_multipart()[0]
                if topic == b"ao/end":
                    break
                seen += 1
                if seen % n_tel == 0:
                    for line in config.delay_line_indices:
                        pub.send_multipart([b"dl/%d" % line, *answer])
        finally:
            sub.close(0)
            pub.close(0)
            ctx.term()
            proc.join(timeout=30.0)
        if proc.exitcode != 0:
            raise RuntimeError(f"the floor's child process failed (exit code {proc.exitcode})")
        rtt = np.load(out_path)
    return {"setup": {"telescopes": n_tel, "frame_rate_hz": config.ao.frame_rate_hz, "seconds": seconds,
                      "transport": transport + (" + CURVE" if transport == "tcp" else ""), "source": "echo",
                      "busy_poll": busy_poll},
            "round_trip_us": _quantiles_us(rtt[rtt > 0]), "lost_rounds": int(np.sum(rtt < 0)),
            "load_average": {"before": list(load_before), "after": list(os.getloadavg())}}


# ---------------------------------------------------------------------- controller side (this process)


def bench_config(n_telescopes: int, seconds: float, frame_rate_hz: float | None = None,
                 clock_rate_hz: float | None = None, extra: dict[str, Any] | None = None) -> Config:
    """``vlti_gravity`` with its first ``n_telescopes`` UTs, long enough for ``seconds``.

    ``extra``: further dotted overrides (``{"controller.wind_fit_runner": "inline"}``).

    Raises
    ------
    ValueError
        If ``n_telescopes`` is not 2-4 (the woofer needs a baseline; the preset has four UTs).
    """
    base = load_config("vlti_gravity")
    if not 2 <= n_telescopes <= len(base.array.telescopes):
        raise ValueError(f"n_telescopes must be 2..{len(base.array.telescopes)} (the woofer needs a "
                         f"baseline), got {n_telescopes}")
    overrides: dict[str, Any] = {
        "simulation.duration_s": float(seconds),
        "array.telescopes": [dataclasses.asdict(t) for t in base.array.telescopes[:n_telescopes]],
    }
    if frame_rate_hz is not None:
        overrides["ao.frame_rate_hz"] = float(frame_rate_hz)
    if clock_rate_hz is not None:
        overrides["simulation.clock_rate_hz"] = float(clock_rate_hz)
    overrides.update(extra or {})
    return load_config("vlti_gravity", overrides=overrides)


def run_links(config: Config, seconds: float, *, transport: str = "tcp", source: str = "plant",
              record_s: float = 2.0, start_timeout_s: float = 120.0) -> dict[str, Any]:
    """One real-time run over the links; the measured figures as a JSON-ready dict.

    Parameters
    ----------
    config : Config
        The run (telescopes, rates); endpoints and keys are replaced by private ones.
    seconds : float
        Length of the run (simulated = wall clock), s.
    transport : {"tcp", "ipc"}
        ZeroMQ transport of every link (tcp: loopback with CURVE).
    source : {"plant", "replay"}
        The real-time plant, or a replay of ``record_s`` of its frames.
    record_s : float
        Replay: plant output recorded before the run, s.
    start_timeout_s : float
        Longest wait for the plant process to serve, s.
    """
    from drivers.rtc_client import RTCLinkError
    from prex_ctrl.hil.over_links import private_links
    from prex_ctrl.runtime.node import ControllerNode

    load_before = os.getloadavg()
    ctl = config.controller
    n_frames = round(seconds * config.ao.frame_rate_hz)
    with tempfile.TemporaryDirectory(prefix="prex-bench-links-") as tmp:
        run_config = private_links(config, Path(tmp), transport, "zmq")
        out_path = str(Path(tmp) / "plant.npz")
        ctx = multiprocessing.get_context("spawn")
        plant = ctx.Process(target=_plant_process, name="bench-links-plant",
                            args=(source, run_config, seconds, out_path, record_s), daemon=True)
        plant.start()
        node = None
        rss_t: list[float] = []
        rss_ctrl: list[int] = []
        rss_plant: list[int] = []
        try:
            deadline = time.monotonic() + start_timeout_s
            while node is None:
                try:
                    node = ControllerNode(run_config, ctl.mode, ctl.woofer_gain, ctl.crossover_hz,
                                          record=False)
                except RTCLinkError:
                    if not plant.is_alive():
                        raise RuntimeError(f"the plant process exited (code {plant.exitcode}) "
                                           "before serving") from None
                    if time.monotonic() > deadline:
                        raise
            node.wait_ready(timeout_s=max(1.0, deadline - time.monotonic()))
            probe = ControllerProbe(node, n_frames + 2)
            t_start = time.monotonic()
            next_sample = [t_start]

            def should_stop() -> bool:
                now = time.monotonic()
                if now < next_sample[0]:
                    return False
                next_sample[0] = now + 1.0
                alive = plant.is_alive()
                if alive and probe.n:  # sample from the first frame set on
                    try:
                        rss_p = rss_bytes(plant.pid)
                    except (OSError, RuntimeError):
                        return not plant.is_alive()
                    rss_t.append(now - t_start)
                    rss_ctrl.append(rss_bytes())
                    rss_plant.append(rss_p)
                return not alive

            node.run(should_stop=should_stop)
            rtc_counters = node.rtc.counters()
            actuator_counters = node.actuator.counters()
            fits = {"durations_s": node.pipeline.fit_durations_s, "count": node.pipeline.fit_count,
                    "wait_max_s": node.pipeline.longest_fit_wait_s,
                    "runner": node.pipeline.fit_runner.kind, "fallbacks": node.pipeline.fit_runner.fallbacks}
        finally:
            if node is not None:
                node.close()
            plant.join(timeout=60.0)
            if plant.is_alive():
                plant.terminate()
        if plant.exitcode != 0 or not Path(out_path).is_file():
            raise RuntimeError(f"the plant process failed (exit code {plant.exitcode}); see its traceback above")
        with np.load(out_path, allow_pickle=False) as data:
            side = {k: data[k] for k in data.files}
    result = _analyse(config, seconds, side, probe, rtc_counters, actuator_counters, fits,
                      np.array(rss_t), np.array(rss_ctrl), np.array(rss_plant))
    result["setup"] = {"telescopes": len(config.array.telescopes), "frame_rate_hz": config.ao.frame_rate_hz,
                       "clock_rate_hz": config.simulation.clock_rate_hz, "seconds": seconds,
                       "transport": transport + (" + CURVE" if transport == "tcp" else ""),
                       "source": source, "mode": ctl.mode, "busy_poll": config.links.busy_poll,
                       "wind_fit_runner": ctl.wind_fit_runner}
    result["load_average"] = {"before": list(load_before), "after": list(os.getloadavg())}
    return result


# ---------------------------------------------------------------------- analysis


def _quantiles_us(values_ns: np.ndarray) -> dict[str, float | int]:
    v = np.asarray(values_ns, dtype=float) / 1e3
    if v.size == 0:
        return {"n": 0}
    q = np.percentile(v, [50, 90, 99])
    return {"n": int(v.size), "p50": float(q[0]), "p90": float(q[1]), "p99": float(q[2]), "max": float(v.max())}


def _analyse(config: Config, seconds: float, side: dict, probe: ControllerProbe, rtc_counters: dict,
             actuator_counters: dict, fits: dict, rss_t: np.ndarray, rss_ctrl: np.ndarray,
             rss_plant: np.ndarray) -> dict[str, Any]:
    publish = side["publish_ns"]
    n_pub = publish.size
    receive, command = side["receive_ns"], side["command_ns"]
    n_acted = min(probe.n, probe.counter.size)
    counter = probe.counter[:n_acted]
    enter, leave = probe.enter_ns[:n_acted], probe.exit_ns[:n_acted]
    # Frame set of publish index n -> the controller's k (its n-th published set has counter n).
    k_of = np.full(n_pub, -1, dtype=np.int64)
    ok = (counter >= 0) & (counter < n_pub)
    k_of[counter[ok]] = np.flatnonzero(ok)
    answered = np.zeros(n_pub, dtype=bool)
    e2e = np.full((receive.shape[0], n_pub), -1, dtype=np.int64)
    booked_wrong = 0
    has_k = k_of >= 0
    kk = k_of[has_k]
    kk_in = kk < receive.shape[1]
    idx = np.flatnonzero(has_k)[kk_in]
    kk = kk[kk_in]
    rcv = receive[:, kk]
    cmd = command[:, kk]
    got = np.all(rcv > 0, axis=0)
    # Booking check: the command was computed while the controller handled that set.
    inside = np.all((cmd >= enter[kk]) & (cmd <= leave[kk]), axis=0)
    booked_wrong = int(np.sum(got & ~inside))
    good = got & inside
    answered[idx[good]] = True
    e2e[:, idx[good]] = rcv[:, good] - publish[idx[good]]
    sel = idx[good]
    ks = kk[good]
    first, last = e2e[0, sel], e2e[-1, sel]
    to_controller = enter[ks] - publish[sel]
    compute = command[0, ks] - enter[ks]
    send_first = receive[0, ks] - command[0, ks]
    send_last = receive[-1, ks] - command[-1, ks]
    handling = leave[ks] - enter[ks]
    first_message = probe.first_message_ns[:n_acted][ks]
    # FT messages are handled by the same hook: a set's first message may be an FT one.
    parts = {f"{name}": _quantiles_us(probe.part_ns[name][:n_acted][ks]) for name in probe.PARTS}
    # A stamp is the link's only if the plant was already idling (polling the node) when the
    # command was computed and still idling when it came out: otherwise it was held by the plant.
    held = np.zeros(sel.size, dtype=bool)
    i_start, i_end = side["idle_start_ns"], side["idle_end_ns"]
    if i_start.size:
        for row in (0, -1):
            j = np.searchsorted(i_start, command[row, ks], side="right") - 1
            inside_idle = (j >= 0) & (receive[row, ks] <= i_end[np.maximum(j, 0)])
            held |= ~inside_idle
    # Frames published while the controller was idle (its previous set handled): no queueing
    # behind its own work (a wind fit, a burst from a late plant); the link's own figure.
    prev_exit = np.where(ks > 0, leave[np.maximum(ks - 1, 0)], 0)
    idle = publish[sel] >= prev_exit
    node_mark = side["node_arrival_ns"]
    hil_node = {}
    if node_mark.size:
        marked = np.all(node_mark > 0, axis=1)
        hil_node = {"first": _quantiles_us(node_mark[marked, 0] - publish[marked]),
                    "last": _quantiles_us(node_mark[marked, -1] - publish[marked]),
                    "unmarked": int(n_pub - marked.sum())}
    # Frames set apart: those whose handling ran a wind fit and those queued behind it.
    slow = handling > 2_000_000
    lateness = side["lateness_s"]
    lateness = lateness[np.isfinite(lateness)]
    # The plant source paces ticks of the plant clock, the replay frame sets.
    tick_rate = config.simulation.clock_rate_hz if i_start.size else config.ao.frame_rate_hz
    ledgers = {}
    exact = True
    for name in [t.name for t in config.array.telescopes]:
        c = rtc_counters[name]
        dropped = sum(c["dropped"].values())
        ledgers[name] = {"received": c["received"], "used": c["used"], "dropped": c["dropped"], "gaps": c["gaps"]}
        exact &= c["received"] == c["used"] + dropped
    growth = {}
    after5 = rss_t >= 5.0
    if np.sum(after5) >= 2:  # growth from second 5: the start-up (JIT, first wind fit) left out
        base = int(np.argmax(after5))
        growth = {"controller_mb": float(rss_ctrl[-1] - rss_ctrl[base]) / 2**20,
                  "plant_mb": float(rss_plant[-1] - rss_plant[base]) / 2**20,
                  "from_s": float(rss_t[base]), "to_s": float(rss_t[-1]),
                  "controller_rss_mb": [float(x) / 2**20 for x in rss_ctrl],
                  "plant_rss_mb": [float(x) / 2**20 for x in rss_plant]}
    held_n = int(held.sum())
    per_frame = {"frame": sel, "publish_ns": publish[sel], "first_ns": first, "last_ns": last,
                 "to_controller_ns": to_controller, "compute_ns": compute, "send_last_ns": send_last,
                 "handling_ns": handling, "held": held, "idle": idle, "lateness_s": side["lateness_s"],
                 "hil_node_mark_first_ns": (node_mark[sel, 0] - publish[sel]) if node_mark.size else np.zeros(0)}
    return {
        "per_frame": per_frame,
        "latency_us": {
            "first_line": _quantiles_us(first), "last_line": _quantiles_us(last),
            "first_line_not_held": _quantiles_us(first[~held]), "last_line_not_held": _quantiles_us(last[~held]),
            "first_line_controller_idle": _quantiles_us(first[idle]),
            "last_line_controller_idle": _quantiles_us(last[idle]),
            "publish_to_controller": _quantiles_us(to_controller), "controller_compute": _quantiles_us(compute),
            "send_to_node_first": _quantiles_us(send_first), "send_to_node_last": _quantiles_us(send_last),
            "controller_handling": _quantiles_us(handling),
            "publish_to_first_message": _quantiles_us((first_message - publish[sel])[idle]),
            "first_message_to_set": _quantiles_us((enter[ks] - first_message)[idle]),
            "parts": parts,
        },
        "hil_node_marks_us": hil_node,
        "frames": {"published": int(n_pub), "sets_completed": rtc_counters["frame sets"]["completed"],
                   "sets_incomplete": rtc_counters["frame sets"]["incomplete"], "acted_on": int(probe.n),
                   "answered": int(answered.sum()), "without_answer": int(n_pub - answered.sum()),
                   "booked_wrong": booked_wrong, "held_by_plant": held_n,
                   "handled_over_2ms": int(slow.sum()), "stamp_overflow": int(side["overflow"])},
        "ledgers": {"exact": bool(exact), "per_telescope": ledgers, "actuator": actuator_counters},
        "plant": {"wall_s": float(side["wall_s"]), "seconds": seconds,
                  "achieved_rate_x_realtime": seconds / float(side["wall_s"]) if side["wall_s"] > 0 else None,
                  "ticks": int(lateness.size),
                  "ticks_behind_half_period": int(np.sum(lateness > 0.5 / tick_rate)),
                  "ticks_behind_1ms": int(np.sum(lateness > 1e-3)),
                  "lateness_us": _quantiles_us(np.maximum(lateness, 0.0) * 1e9)},
        "wind_fits": _fit_figures(fits),
        "memory": growth,
        "counters": json.loads(str(side["counters"])),
    }


# ---------------------------------------------------------------------- report


def _fit_figures(fits: dict) -> dict[str, Any]:
    """Wind fits: where they ran, how long they took, how long the frame path waited for them.

    The durations are those the production node keeps (its last ``FIT_HISTORY_UNRECORDED``);
    the count and the longest wait cover the whole run.
    """
    durations = np.asarray(fits["durations_s"])
    return {"runner": fits["runner"], "n": int(fits["count"]), "fallbacks": int(fits["fallbacks"]),
            "median_ms": float(np.median(durations) * 1e3) if durations.size else None,
            "max_ms": float(durations.max() * 1e3) if durations.size else None,
            "wait_max_ms": float(fits["wait_max_s"] * 1e3)}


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
