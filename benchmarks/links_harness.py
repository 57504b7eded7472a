"""Shared harness of the link benchmarks: instrumentation, configuration and statistics.

What `links_latency` (a run over the links with the production controller), `links_floor`
(the two-process echo under it) and `links_plant_side` (the plant process) share: the
arrival stamps of commands at the emulated delay-line node, the controller probe, process
memory, the run's configuration, the drain after the last frame and the quantiles every
figure is given in. `bench_links.py` is the command line.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from drivers.wire.actuator import decode_command
from drivers.wire.actuator_states import Command
from drivers.wire.errors import WireError
from hil_sim.config import PlantConfig, load_plant_config

__all__ = ["DRAIN_QUIET_S", "DRAIN_MAX_S", "rss_bytes", "ArrivalStamps", "BusyPeriods", "ControllerProbe",
           "bench_config", "drain", "quantiles_us"]

#: After the last frame the node is polled until no command came for this long (a controller
#: that fell behind works off its queue and those answers are stamped too), s ...
DRAIN_QUIET_S = 0.5
#: ... but for this long at most, s.
DRAIN_MAX_S = 20.0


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


def bench_config(n_telescopes: int, seconds: float, frame_rate_hz: float | None = None,
                 clock_rate_hz: float | None = None, extra: dict[str, Any] | None = None) -> PlantConfig:
    """``vlti_gravity`` with its first ``n_telescopes`` UTs, long enough for ``seconds``.

    ``extra``: further dotted overrides (``{"controller.wind_fit_runner": "inline"}``).

    Raises
    ------
    ValueError
        If ``n_telescopes`` is not 2-4 (the woofer needs a baseline; the preset has four UTs).
    """
    base = load_plant_config("vlti_gravity")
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
    return load_plant_config("vlti_gravity", overrides=overrides)


def drain(node: Any, wait: Any) -> None:
    """Call ``wait()`` until ``node`` accepted no track command for `DRAIN_QUIET_S` (at most `DRAIN_MAX_S`)."""
    start = last_change = time.monotonic()
    seen = int(node.setpoints_received().sum())
    while True:
        now = time.monotonic()
        if now - last_change >= DRAIN_QUIET_S or now - start >= DRAIN_MAX_S:
            return
        wait()
        count = int(node.setpoints_received().sum())
        if count != seen:
            seen, last_change = count, time.monotonic()


def quantiles_us(values_ns: np.ndarray) -> dict[str, float | int]:
    v = np.asarray(values_ns, dtype=float) / 1e3
    if v.size == 0:
        return {"n": 0}
    q = np.percentile(v, [50, 90, 99])
    return {"n": int(v.size), "p50": float(q[0]), "p90": float(q[1]), "p99": float(q[2]), "max": float(v.max())}
