"""The plant side of a HIL run over real transports: plant + emulated RTC + delay-line node.

One process runs the simulated interferometer (:class:`hil_sim.plant.HILPlant`), publishes
its AO telemetry and fringe-tracker measurements through an :class:`EmulatedRTC` (ZeroMQ,
prex-wire 1) and lets an emulated delay-line node (ZeroMQ or python-can) turn the
controller's setpoints into the plant's delay-line commands. The controller runs in
another process and sees nothing but the wire.

Pacing (``pacing``):

- ``"lockstep"``: after each AO frame the plant waits until every delay line has received
  the controller's answer to it (or ``answer_timeout_s`` passes, counted as ``late``), then
  applies it at the next tick, exactly as the in-process loop does: the same seed gives the
  same run, as fast as the two processes allow. Tests and ``prex hil``.
- ``"realtime"``: ticks follow the wall clock (``clock_rate_hz``); the delay lines take
  whatever setpoint has arrived by then. Latency benchmarks and demos.

The run's truth (residual and true OPD per tick, true OPD per AO frame, FT measurements)
and the link counters are returned as a :class:`PlantRun` (and written to an NPZ by
:func:`plant_process_main` for a parent process).

Setpoint arrivals (``PlantRun.setpoint_arrival_ns``): the node stamps every accepted
command as its transport hands it over (``time.time_ns()`` before decoding, in
``DelayLineNodeGroup.receipts``), and :class:`SetpointArrivals` books each track command to
the AO frame it answers by its sequence number (rule in that class). The plant drains the
stamps after every poll of the node: while it idles (real time), while it waits for an
answer (lock-step), in the poll of a tick without AO frames and while waiting for the
controller. What remains: the node receives only when the plant polls, so a command that
arrives while the plant steps (or publishes) is stamped when it is read, up to one plant
step late (~1 ms at 1 kHz). A receiver thread would not remove that cheaply: it needs the
GIL to take its stamp, which the stepping thread holds between numpy calls for up to the
interpreter's switch interval (5 ms by default), and it would wake the plant's core on
every command. An exact figure needs a stamp taken outside Python (the kernel's receive
timestamp, e.g. python-can's ``Message.timestamp`` on socketcan) or a node in its own
process.
"""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import zmq

from drivers.wire.actuator_states import Command
from drivers.zmq_security import LinkSecurity
from hil_sim.nodes.accelerometer_stream import AccelerometerStream
from hil_sim.nodes.delay_line_node import ReceiptBatch
from hil_sim.plant import HILPlant
from hil_sim.stream.closed_plant import StreamPlant
from hil_sim.stream.store import StreamStore
from hil_sim.recording.recorder import TelemetryRecorder
from hil_sim.nodes.rtc_emulator import EmulatedRTC
from hil_sim.config import PlantConfig

Pacing = Literal["lockstep", "realtime"]


@dataclass
class PlantRun:
    """What the plant side saw of a run (truth and counters).

    Attributes
    ----------
    tick_time_s : ndarray, shape (n_ticks,)
        Tick times, s.
    residual_opd_m, true_opd_m : ndarray, shape (n_ticks, n_baselines)
        OPD left after the delay lines, and the atmospheric + vibration OPD, m.
    frame_time_s : ndarray, shape (n_frames,)
        AO frame times, s.
    frame_true_opd_m : ndarray, shape (n_frames, n_baselines)
        True OPD at the AO frames, m.
    ft_time_s, ft_opd_m : ndarray
        Fringe-tracker measurement times (s) and residual OPDs (m).
    publish_ns : ndarray, shape (n_frames,)
        Wall-clock time (``time.time_ns``) each AO frame set was published (taken once
        every telescope's frame of the set was handed to ZeroMQ), ns.
    setpoint_arrival_ns : ndarray, shape (n_frames, n_lines)
        Wall-clock time (``time.time_ns``) the node's transport handed over the
        controller's answer to each frame, per line, ns; 0 if no answer was booked there.
        Booked by sequence (:class:`SetpointArrivals`), stamped before decoding; a command
        that arrived while the plant stepped is stamped when it was read (module docstring).
    late_frames : int
        Lock-step frames whose answer did not come within the timeout.
    counters : dict
        JSON-ready counters of the emulated RTC, the delay-line node and the fault injection.
    wall_s : float
        Wall time of the stepping loop, s.
    setpoint_command_ns : ndarray, shape (n_frames, n_lines)
        The booked answer's own ``timestamp_ns`` (the controller's clock when it computed
        it, ns); `NO_TIMESTAMP` (-1) on CAN, which carries none; 0 where none was booked.
    setpoint_sequence : ndarray, shape (n_frames, n_lines)
        The booked answer's sequence number as received (uint32 on ZeroMQ, 8 bits on CAN);
        -1 where none was booked.
    """

    tick_time_s: np.ndarray
    residual_opd_m: np.ndarray
    true_opd_m: np.ndarray
    frame_time_s: np.ndarray
    frame_true_opd_m: np.ndarray
    ft_time_s: np.ndarray
    ft_opd_m: np.ndarray
    publish_ns: np.ndarray
    setpoint_arrival_ns: np.ndarray
    late_frames: int = 0
    counters: dict = field(default_factory=dict)
    wall_s: float = 0.0
    setpoint_command_ns: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=np.int64))
    setpoint_sequence: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=np.int64))

    def save(self, path: str | Path) -> Path:
        """Write the run as an NPZ (counters as a JSON string)."""
        path = Path(path)
        arrays = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                  if isinstance(getattr(self, f.name), np.ndarray)}
        np.savez(path, **arrays, late_frames=self.late_frames, wall_s=self.wall_s,
                 counters=json.dumps(self.counters, default=_json_default))
        return path

    @classmethod
    def load(cls, path: str | Path) -> PlantRun:
        """Read a run written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as data:
            values: dict[str, Any] = {k: data[k] for k in data.files}
        values["late_frames"] = int(values["late_frames"])
        values["wall_s"] = float(values["wall_s"])
        values["counters"] = json.loads(str(values["counters"]))
        return cls(**values)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


class SetpointArrivals:
    """Books the node's command receipts to the AO frames they answer.

    The controller sends one track command per line for every frame set it acts on, in
    frame order, and every command it sends (track, hold, safe) takes the line's next
    sequence number (docs/protocol.md section 3). So, per line:

    - the first track command answers AO frame 0 (the plant publishes nothing before the
      controller has subscribed and reached every line); the holds before it (start-up:
      the controller holds until each line echoes) are left out;
    - the track command with unwrapped sequence ``s`` answers frame
      ``s - s_first - h``, ``h`` being the holds and safe commands the node accepted in
      between (they used sequence numbers but answer no frame).

    Sequences are unwrapped forward (a node accepts a sequence only if it is not its last
    one or among the 16 before, so each accepted one is read as ahead): gaps of lost answers leave their frames unbooked, late
    answers land on their own frame however late. Answers that cannot be booked are
    counted by reason (`unbooked`), never silently dropped: ``"ahead of the published
    frames"`` (the rule names a frame not yet published: the controller sent more than one
    answer per frame set) and ``"frame already answered"`` (a receipt repeating a booked
    sequence; the node accepts none, so this is a guard).

    What the rule cannot see: a frame set the controller never completed (telemetry lost
    on the way: it sends nothing and takes no sequence number for it), or a hold lost on
    the link, moves the booking of every later answer of that line by one frame (early,
    resp. late); on CAN, a run of 240 or more lost commands is read modulo 256 (the node
    cannot tell it either). The counters of the controller's RTC client (``frame sets``)
    tell when the first can have happened.

    Parameters
    ----------
    n_lines : int
        Delay lines, in the node's `lines` order.
    n_frames : int
        AO frames the run can publish (the capacity of the arrays).
    sequence_modulus : int
        Modulus of the link's sequence numbers (2**32 on ZeroMQ, 256 on CAN).

    Attributes
    ----------
    publish_ns : ndarray, shape (n_frames,)
        Wall-clock publish time per frame, ns (set by `published`).
    arrival_ns, command_ns, sequence : ndarray, shape (n_frames, n_lines)
        Per frame and line the booked answer's receipt time (0 if none), its own
        timestamp (0 if none) and its sequence (-1 if none).
    n_published : int
        Frames published so far.
    booked : int
        Answers booked.
    unbooked : collections.Counter
        Answers not booked, by reason.
    """

    def __init__(self, n_lines: int, n_frames: int, sequence_modulus: int) -> None:
        if n_lines < 1 or n_frames < 0 or sequence_modulus < 2:
            raise ValueError(f"need n_lines >= 1, n_frames >= 0, sequence_modulus >= 2; got {n_lines}, "
                             f"{n_frames}, {sequence_modulus}")
        self.modulus = int(sequence_modulus)
        self.publish_ns = np.zeros(n_frames, dtype=np.int64)
        self.arrival_ns = np.zeros((n_frames, n_lines), dtype=np.int64)
        self.command_ns = np.zeros((n_frames, n_lines), dtype=np.int64)
        self.sequence = np.full((n_frames, n_lines), -1, dtype=np.int64)
        self.n_published = 0
        self.booked = 0
        self.unbooked: Counter = Counter()
        # Per line: last sequence seen (-1: none), unwrapped sequence, unwrapped sequence of
        # the first track command (-1: none yet), holds/safes accepted since it.
        self._last = [-1] * n_lines
        self._unwrapped = [0] * n_lines
        self._first = [-1] * n_lines
        self._others = [0] * n_lines

    def published(self) -> int:
        """Stamp the next frame as published now (``time.time_ns``); its index."""
        n = self.n_published
        if n >= self.publish_ns.size:
            raise IndexError(f"frame {n} is beyond the {self.publish_ns.size} frames this run can hold")
        self.publish_ns[n] = time.time_ns()
        self.n_published = n + 1
        return n

    def add(self, receipts: ReceiptBatch) -> None:
        """Book a batch of receipts (oldest first), as `CommandReceipts.drain` gives them."""
        if not len(receipts):
            return
        track = int(Command.TRACK)
        modulus = self.modulus
        for row, seq, command, stamp, received in zip(*(a.tolist() for a in receipts)):
            last = self._last[row]
            if last >= 0:
                self._unwrapped[row] += (seq - last) % modulus
            self._last[row] = seq
            if command != track:
                if self._first[row] >= 0:
                    self._others[row] += 1
                continue
            if self._first[row] < 0:
                self._first[row] = self._unwrapped[row]
            frame = self._unwrapped[row] - self._first[row] - self._others[row]
            if frame >= self.n_published:
                self.unbooked["ahead of the published frames"] += 1
            elif self.arrival_ns[frame, row] != 0:
                self.unbooked["frame already answered"] += 1
            else:
                self.arrival_ns[frame, row] = received
                self.command_ns[frame, row] = stamp
                self.sequence[frame, row] = seq
                self.booked += 1

    def answered(self, frame: int) -> bool:
        """Whether every line has an answer booked to ``frame``."""
        return bool(np.all(self.arrival_ns[frame] != 0))

    def counters(self) -> dict:
        """JSON-ready: answers booked, unbooked by reason, published frames without an answer per line."""
        n = self.n_published
        return {"booked": self.booked, "unbooked": dict(self.unbooked),
                "frames without answer": [int(v) for v in np.sum(self.arrival_ns[:n] == 0, axis=0)]}


def link_security(config: PlantConfig) -> LinkSecurity:
    """The transport security of ``config.links.security`` as the drivers take it."""
    return LinkSecurity(**dataclasses.asdict(config.links.security))


def open_delay_line_node(config: PlantConfig, security: LinkSecurity, context=None):
    """The emulated delay-line node for ``config.links.actuator`` (``"zmq"`` or ``"can"``).

    Its stroke and per-frame slew step are the delay line's (``delay_line`` section), the
    limits the controller also applies.
    """
    links = config.links
    lines = config.delay_line_indices
    dl = config.delay_line
    limits = {"stroke_m": dl.carriage_stroke_m + dl.piezo_stroke_m,
              "max_step_m": dl.slew_rate_m_s / config.ao.frame_rate_hz}
    if links.actuator == "zmq":
        from hil_sim.nodes.delay_line_node_zmq import ZmqDelayLineNode
        return ZmqDelayLineNode(lines, links.actuator_command_endpoint, links.actuator_status_endpoint,
                                security=security, context=context, **limits)
    if links.actuator == "can":
        from hil_sim.nodes.delay_line_node_can import CanDelayLineNode
        return CanDelayLineNode(lines, interface=links.can.interface, channel=links.can.channel,
                                bus_options=links.can.bus_options, **limits)
    raise ValueError(f"links.actuator = {links.actuator!r}: the plant has an emulated node for 'zmq' "
                     "and 'can' only (the 'virtual' backend needs no node)")


#: Faults after which the controller cannot answer the frame now (``duplicate`` delivers).
_WITHHOLDING_FAULTS = ("stall", "drop", "truncate", "corrupt", "reorder")


class PlantNode:
    """The plant, its emulated RTC and its delay-line node, stepped on one clock.

    Parameters
    ----------
    config : PlantConfig
        The run (``links`` gives the endpoints, the actuator backend and the security).
    seed : int, optional
        Overrides ``config.simulation.seed``.
    pacing : {"lockstep", "realtime"}
        See the module docstring.
    answer_timeout_s : float
        Lock-step: longest wait for the controller's answer to one AO frame, s.
    withheld_answer_timeout_s : float, optional
        Lock-step: the wait instead for a frame whose messages the RTC's ``faults`` withheld
        (stalled, dropped, damaged or held back), which the controller cannot answer now, s;
        default ``answer_timeout_s``. A fault test sets it short (a stall still costs wall
        time, as a real one) and keeps ``answer_timeout_s`` generous, so that a loaded machine
        cannot make an answered frame late.
    start_timeout_s : float, optional
        Longest wait for the controller to subscribe and to reach every delay line, s;
        default: as long as ``controller_alive()`` holds if that is given, else
        ``config.links.start_timeout_s``.
    controller_alive : callable, optional
        Whether the controller's process still runs (the start-up handshake: a controller
        that is still compiling its kernels is waited for, a dead one is not).
    stream_path : str, optional
        An open-loop stream of ``config`` and the seed (:mod:`hil_sim.stream`): the plant is
        then its closed part (:class:`hil_sim.stream.closed_plant.StreamPlant`), bit-identical.
    repeat_stream : bool, default False
        Replay the stream from its start when a run outlasts it (``StreamPlant(repeat=True)``):
        for real-time soaks of the pacing and the links only.
    give_up_s : float
        Lock-step: frames unanswered for this long (wall time) end the run with an error.
    rtc_options : dict, optional
        Further arguments of :class:`EmulatedRTC` (e.g. ``faults``).
    node_faults : callable, optional
        Called with ``(node, time_s)`` before every tick: fault injection on the node side
        (e.g. make it silent for a while).
    """

    def __init__(self, config: PlantConfig, seed: int | None = None, *, pacing: Pacing = "lockstep",
                 answer_timeout_s: float = 2.0, withheld_answer_timeout_s: float | None = None,
                 start_timeout_s: float | None = None, give_up_s: float = 30.0,
                 rtc_options: dict | None = None,
                 node_faults: Callable[[Any, float], None] | None = None,
                 controller_alive: Callable[[], bool] | None = None,
                 stream_path: str | None = None, repeat_stream: bool = False) -> None:
        if pacing not in ("lockstep", "realtime"):
            raise ValueError(f"pacing must be 'lockstep' or 'realtime', got {pacing!r}")
        self.config = config
        self.pacing = pacing
        self.answer_timeout_s = float(answer_timeout_s)
        self.withheld_answer_timeout_s = float(answer_timeout_s if withheld_answer_timeout_s is None
                                               else withheld_answer_timeout_s)
        self.give_up_s = float(give_up_s)
        if start_timeout_s is not None:
            self.start_timeout_s = float(start_timeout_s)
        else:
            self.start_timeout_s = math.inf if controller_alive is not None else float(config.links.start_timeout_s)
        self.controller_alive = controller_alive
        self.node_faults = node_faults
        if stream_path is None:
            self.plant: HILPlant | StreamPlant = HILPlant(config, seed=seed)
        else:
            self.plant = StreamPlant(config, StreamStore.open(stream_path), seed=seed, repeat=repeat_stream)
        security = link_security(config)
        links = config.links
        # One context: the RTC starts the CURVE authenticator on it, the node's sockets use it too.
        self.context = zmq.Context()
        self.rtc = EmulatedRTC.from_plant(
            self.plant, telemetry_endpoint=links.telemetry_endpoint, static_endpoint=links.static_endpoint,
            security=security, context=self.context, dtype=np.float64,
            fringe_endpoint=links.fringe_endpoint, accelerometer_endpoint=links.accelerometer_endpoint,
            **(rtc_options or {}))
        self.node = open_delay_line_node(config, security, self.context)
        # With accelerometers.enabled: their samples, before each tick's FT and AO messages.
        self.accelerometers = AccelerometerStream.for_plant(config, self.plant.seed, self.rtc)
        self._arrivals: SetpointArrivals | None = None  # the run's booking, while one is on

    # ------------------------------------------------------------------ start-up

    def wait_for_controller(self) -> None:
        """Serve static data until the controller subscribes and has reached every delay line.

        Raises
        ------
        TimeoutError
            If that does not happen within ``start_timeout_s``.
        RuntimeError
            If the controller's process ended first (``controller_alive``).
        """
        deadline = time.monotonic() + self.start_timeout_s
        next_check = 0.0
        while time.monotonic() < deadline:
            self.rtc.serve_static(timeout_s=0.0)
            self._poll_node(0.0, timeout_s=0.005)
            if self.rtc.has_subscriber() and self.node.all_lines_heard():
                return
            if self.controller_alive is not None and time.monotonic() > next_check:
                next_check = time.monotonic() + 0.25
                if not self.controller_alive():
                    raise RuntimeError("the controller's process ended before it reached the plant's links")
        raise TimeoutError(
            f"no controller within {self.start_timeout_s} s (links.start_timeout_s): subscribed to "
            f"{self.rtc.endpoints[0]}: {self.rtc.has_subscriber()}, delay lines heard: {self.node.lines_heard()}"
        )

    # ------------------------------------------------------------------ run

    def run(self, seconds: float, progress: Callable[[float], None] | None = None,
            recorder: TelemetryRecorder | None = None) -> PlantRun:
        """Step the plant for ``seconds`` of simulated time, publishing and obeying the links.

        ``recorder`` (optional) is given every plant step, to record the run's telemetry.
        In real time, after the last tick the node is polled until the last frame's
        answer reached every line, for ``answer_timeout_s`` at most.
        """
        plant, cfg = self.plant, self.config
        n_ticks = int(round(seconds * cfg.simulation.clock_rate_hz))
        if n_ticks > plant.n_ticks:  # a repeating stream has no end
            raise ValueError(f"seconds={seconds} exceeds simulation.duration_s={cfg.simulation.duration_s}")
        n_bl = plant.geometry.n_baselines
        n_lines = len(plant.delay_lines)
        n_frames_max = n_ticks // plant.ticks_per_frame + 1
        tick_time = np.empty(n_ticks)
        residual = np.empty((n_ticks, n_bl))
        true_opd = np.empty((n_ticks, n_bl))
        frame_time = np.empty(n_frames_max)
        frame_true = np.empty((n_frames_max, n_bl))
        arrivals = SetpointArrivals(n_lines, n_frames_max, self.node.sequence_modulus)
        ft_t: list[float] = []
        ft_m: list[np.ndarray] = []
        late = 0
        unanswered_since: float | None = None
        ticks_per_s = int(round(cfg.simulation.clock_rate_hz))
        dt = plant.dt_s
        self.node.receipts.drain()  # what came before this run (an earlier run) answers none of its frames
        self._arrivals = arrivals
        self.wait_for_controller()
        setpoints = None
        t_wall = time.perf_counter()
        for tick in range(n_ticks):
            t_sim = tick * dt
            if self.pacing == "realtime":
                self._idle_until(t_wall + tick * dt, t_sim)
                self._poll_node(t_sim, timeout_s=0.0)
            if self.node_faults is not None:
                self.node_faults(self.node, t_sim)
            step = plant.step(setpoints)
            if recorder is not None:
                recorder.add(step)
            # The node reports the metrology readback of this tick in its next status.
            self.node.positions_m = step.delay_line_readback_m
            for m in step.fringe_measurements:
                ft_t.append(m.time_s)
                ft_m.append(m.opd_m)
            heard = self.node.setpoints_received() if step.ao_frames else None
            # Timestamps are the plant's clock (simulated exposure times, ns).
            withheld_before = self._withheld_messages()
            if self.accelerometers is not None:
                self.accelerometers.publish_due(tick)
            self.rtc.publish_step(step)
            if step.ao_frames:
                n = arrivals.published()
                frame_time[n] = step.time_s
                frame_true[n] = step.true_opd_m
                if self.pacing == "lockstep":
                    withheld = self._withheld_messages() > withheld_before
                    if self._await_answer(heard, self.withheld_answer_timeout_s if withheld
                                          else self.answer_timeout_s):
                        unanswered_since = None
                    else:
                        late += 1
                        unanswered_since = unanswered_since or time.monotonic()
                        if time.monotonic() - unanswered_since > self.give_up_s:
                            # A controller that stopped answering (safe state, crash) would
                            # otherwise make the run crawl at one frame per timeout.
                            raise RuntimeError(
                                f"lock-step: no answer from the controller for {self.give_up_s} s "
                                f"(up to AO frame {step.ao_frames[0].counter}, {late} frames late)")
            else:
                self._poll_node(t_sim, timeout_s=0.0)
            self.rtc.serve_static(timeout_s=0.0)
            setpoints = self.node.targets_m
            tick_time[tick] = step.time_s
            residual[tick] = step.residual_opd_m
            true_opd[tick] = step.true_opd_m
            if progress is not None and (tick + 1) % ticks_per_s == 0:
                progress((tick + 1) / cfg.simulation.clock_rate_hz)
        wall = time.perf_counter() - t_wall
        if self.pacing == "realtime":
            self._await_last_answer(arrivals)
        self._arrivals = None
        n_frames = arrivals.n_published
        return PlantRun(
            tick_time_s=tick_time, residual_opd_m=residual, true_opd_m=true_opd,
            frame_time_s=frame_time[:n_frames], frame_true_opd_m=frame_true[:n_frames],
            ft_time_s=np.array(ft_t), ft_opd_m=np.array(ft_m).reshape(-1, n_bl),
            publish_ns=arrivals.publish_ns[:n_frames], setpoint_arrival_ns=arrivals.arrival_ns[:n_frames],
            setpoint_command_ns=arrivals.command_ns[:n_frames], setpoint_sequence=arrivals.sequence[:n_frames],
            late_frames=late, counters={**self.counters(), "arrivals": arrivals.counters()}, wall_s=wall,
        )

    def _poll_node(self, t_sim: float, timeout_s: float) -> None:
        """Poll the node and book what it received to this run's frames (if a run is on)."""
        self.node.poll(t_sim, timeout_s=timeout_s)
        receipts = self.node.receipts.drain()
        if self._arrivals is not None:
            self._arrivals.add(receipts)

    def _idle_until(self, t_perf: float, t_sim: float) -> None:
        """Real time: wait until ``t_perf``, stamping each answer as it arrives.

        The answers are applied, and the node's watchdogs and statuses run, at the tick's
        start (`run` polls the node there), not in the wait: the wait returns at the
        deadline with nothing left to do.
        """
        self.node.collect_until(t_perf)

    def _withheld_messages(self) -> int:
        """How many messages the RTC's faults have kept from the controller so far."""
        return sum(f.log[k] for f in self.rtc._all_faults() for k in _WITHHOLDING_FAULTS)

    def _await_answer(self, heard_before: np.ndarray, timeout_s: float) -> bool:
        """Lock-step: poll the node until every line got one more setpoint; False on timeout.

        Counted, not booked: any new track command releases the frame, as the in-process
        loop applies whatever the controller commanded last.
        """
        deadline = time.monotonic() + timeout_s
        t_sim = self.plant.time_s
        while True:
            self._poll_node(t_sim, timeout_s=0.001)
            if np.all(self.node.setpoints_received() > heard_before):
                return True
            if time.monotonic() > deadline:
                return False
            self.rtc.serve_static(timeout_s=0.0)

    def _await_last_answer(self, arrivals: SetpointArrivals) -> None:
        """Real time, after the last tick: poll until the last frame is answered on every line."""
        if arrivals.n_published == 0:
            return
        deadline = time.monotonic() + self.answer_timeout_s
        t_sim = self.plant.time_s
        while not arrivals.answered(arrivals.n_published - 1) and time.monotonic() < deadline:
            self._poll_node(t_sim, timeout_s=0.001)

    def counters(self) -> dict:
        """Counters of the emulated RTC, the delay-line node and the injected faults."""
        rtc = self.rtc
        faults = [] if rtc.faults is None else (
            list(rtc.faults.values()) if isinstance(rtc.faults, dict) else [rtc.faults])
        return {
            "rtc": {"published": {k.decode(): v for k, v in rtc.published.items()},
                    "static_requests": dict(rtc.static_requests), "restarts": rtc.restarts,
                    "injected": [dict(f.log) for f in faults],
                    "injected accelerometers": dict(rtc.accelerometer_faults.log) if rtc.accelerometer_faults else {}},
            "node": self.node.counters(),
        }

    def close(self) -> None:
        """Close the sockets and the bus."""
        try:
            self.rtc.flush()
            # The sockets close with linger 0: give the I/O thread a moment to hand the last
            # messages to the controller, which drains them before it counts.
            time.sleep(0.1)
            self.node.close()
            self.rtc.close()
        finally:
            self.context.term()

    def __enter__(self) -> PlantNode:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def plant_process_main(config: PlantConfig, seconds: float, result_path: str, seed: int | None = None,
                       record_dir: str | None = None, node_options: dict | None = None) -> None:
    """Entry point of the plant process (``multiprocessing`` spawn target): run and save.

    ``node_options`` are further arguments of :class:`PlantNode` (``pacing``,
    ``answer_timeout_s``, ``rtc_options``, ``node_faults``, ``stream_path``; all picklable).
    With ``record_dir`` the run's telemetry is also written there (NPZ per telescope). The
    parent process is the controller's: the plant waits for it while it lives (unless
    ``start_timeout_s`` is given).
    """
    parent = multiprocessing.parent_process()
    options = dict(node_options or {})
    if parent is not None:
        options.setdefault("controller_alive", parent.is_alive)
    with PlantNode(config, seed=seed, **options) as node:
        recorder = None if record_dir is None else TelemetryRecorder(node.plant)
        run = node.run(seconds, recorder=recorder)
    if recorder is not None:
        recorder.write(record_dir, formats=("npz",), overwrite=True)
    run.save(result_path)
