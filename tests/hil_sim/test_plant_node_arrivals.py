"""Setpoint arrivals at the HIL plant: stamped at receipt, booked to the AO frame they answer.

A scripted controller (a thread here) reads the plant's AO telemetry from its real ZeroMQ
socket and answers over a real ZeroMQ socket or a python-can virtual bus with the
prex-wire 1 messages, knowing exactly which frame each answer is for: late by one to
three frames, some answers lost (their sequence numbers used), start-up and mid-run holds.
The plant (``PlantNode``, real time and lock-step) must book every answer to that frame.
The booking rule and the node's receipt log are also checked directly.
"""

from __future__ import annotations

import threading
import time
import uuid

import can
import numpy as np
import pytest
import zmq

from drivers.wire.actuator_states import Command
from drivers.wire.can_frames import SetpointCodec
from drivers.wire.actuator import encode_command
from drivers.wire.ao import decode_ao_frame
from hil_sim.nodes.delay_line_node import NO_TIMESTAMP, CommandReceipts, ReceiptBatch
from hil_sim.nodes.delay_line_node_zmq import ZmqDelayLineNode
from hil_sim.nodes import plant_node
from hil_sim.nodes.plant_node import PlantNode, PlantRun, SetpointArrivals
from hil_sim.config import load_plant_config

TWO_UTS = [{"name": "U1", "x_m": -9.925, "y_m": -20.335}, {"name": "U2", "x_m": 14.887, "y_m": 30.502}]
TRACK, HOLD = int(Command.TRACK), int(Command.HOLD)


def _overrides(actuator: str, seconds: float) -> dict:
    return {
        "simulation.duration_s": seconds, "array.telescopes": TWO_UTS,
        "links.telemetry_endpoint": "tcp://127.0.0.1:*", "links.static_endpoint": "tcp://127.0.0.1:*",
        "links.fringe_endpoint": "tcp://127.0.0.1:*",
        "links.actuator_command_endpoint": "tcp://127.0.0.1:*", "links.actuator_status_endpoint": "tcp://127.0.0.1:*",
        "links.security.curve": False, "links.security.allow_plain": True, "links.actuator": actuator,
        "links.can.interface": "virtual", "links.can.channel": f"arrivals-{uuid.uuid4().hex}",
    }


def _config(actuator: str, seconds: float):
    return load_plant_config(None, overrides=_overrides(actuator, seconds))


class ScriptedController(threading.Thread):
    """Answers the plant's AO frame sets on the actuator link, on a script.

    Every command takes the line's next sequence number, as the production backend does.
    Frame ``n``'s answer goes out once frame ``n + lag(n)`` has arrived (answers in frame
    order); frames in ``lost`` use their sequence numbers but are not sent; after the
    answer to each frame in ``hold_after`` one hold goes to every line. Before the first
    frame it sends holds every 20 ms (the start-up holds, whose first ones a ZeroMQ slow
    joiner may lose). ``sent`` keeps ``(frame, line, sequence, timestamp_ns, send_ns)``.
    """

    def __init__(self, pn: PlantNode, transport: str, lag=lambda n: 0, lost=(), hold_after=()) -> None:
        super().__init__(daemon=True)
        self.lines = list(pn.node.lines)
        self.names = list(pn.plant.names)
        self.transport = transport
        self.lag, self.lost, self.hold_after = lag, set(lost), set(hold_after)
        self.sequence = dict.fromkeys(self.lines, 1)
        self.sent: list[tuple[int, int, int, int, int]] = []
        self.start_holds = 0
        self.first_counter: int | None = None
        self.stop = threading.Event()
        self.error: BaseException | None = None
        self._context = zmq.Context()
        self._sub = self._context.socket(zmq.SUB)
        self._sub.setsockopt(zmq.LINGER, 0)
        self._sub.setsockopt(zmq.SUBSCRIBE, b"ao/")
        self._sub.connect(pn.rtc.endpoints[0])
        if transport == "zmq":
            self._pub = self._context.socket(zmq.PUB)
            self._pub.setsockopt(zmq.LINGER, 0)
            self._pub.connect(pn.node.command_endpoint)
        else:
            links = pn.config.links
            self._bus = can.Bus(interface=links.can.interface, channel=links.can.channel)
            self._codec = SetpointCodec()

    def _send(self, line: int, command: Command, frame: int | None) -> None:
        seq = self.sequence[line]
        self.sequence[line] = seq + 1
        if frame is not None and frame in self.lost:
            return
        stamp = time.time_ns()
        if self.transport == "zmq":
            self._pub.send_multipart(encode_command(line, seq & 0xFFFFFFFF, stamp, 1000 * line, command))
        else:
            f = self._codec.encode_setpoint(line, 1000 * line, seq, command)
            self._bus.send(can.Message(arbitration_id=f.arbitration_id, data=f.data, is_extended_id=False))
        if frame is not None:
            self.sent.append((frame, line, seq, stamp, stamp))

    def run(self) -> None:
        try:
            self._run()
        except BaseException as exc:  # reported by the test
            self.error = exc
        finally:
            self._sub.close(0)
            if self.transport == "zmq":
                self._pub.close(0)
            else:
                self._bus.shutdown()
            self._context.term()

    def _run(self) -> None:
        parts: dict[int, int] = {}
        queue: list[int] = []
        last_frame = None
        next_hold = 0.0
        while not self.stop.is_set():
            if self.first_counter is None and time.monotonic() >= next_hold:
                for line in self.lines:
                    self._send(line, Command.HOLD, None)
                self.start_holds += 1
                next_hold = time.monotonic() + 0.02
            if not self._sub.poll(5):
                if last_frame is not None and time.monotonic() - last_frame > 0.2:
                    newest = max(queue, default=-1) + 1000  # the plant is done: answer the rest
                    self._answer(queue, newest)
                continue
            frame = decode_ao_frame(self._sub.recv_multipart())
            last_frame = time.monotonic()
            parts[frame.counter] = parts.get(frame.counter, 0) + 1
            if parts[frame.counter] < len(self.names):
                continue
            del parts[frame.counter]
            if self.first_counter is None:
                self.first_counter = frame.counter
            queue.append(frame.counter - self.first_counter)
            self._answer(queue, queue[-1])

    def _answer(self, queue: list[int], newest: int) -> None:
        while queue and queue[0] + self.lag(queue[0]) <= newest:
            n = queue.pop(0)
            for line in self.lines:
                self._send(line, Command.TRACK, n)
            if n in self.hold_after:
                for line in self.lines:
                    self._send(line, Command.HOLD, None)


def _run_scripted(actuator: str, pacing: str, seconds: float, **script) -> tuple[PlantRun, ScriptedController]:
    config = _config(actuator, seconds)
    with PlantNode(config, pacing=pacing, answer_timeout_s=0.2 if pacing == "lockstep" else 0.5,
                   start_timeout_s=20.0) as pn:
        controller = ScriptedController(pn, actuator, **script)
        controller.start()
        try:
            run = pn.run(seconds)
        finally:
            controller.stop.set()
            controller.join(5.0)
    assert controller.error is None, controller.error
    return run, controller


def _check_booking(run: PlantRun, controller: ScriptedController, modulus: int, carries_timestamp: bool) -> None:
    n_frames, n_lines = run.setpoint_arrival_ns.shape
    assert controller.first_counter == 0 and controller.start_holds >= 1
    expected = np.zeros((n_frames, n_lines), dtype=bool)
    row = {line: i for i, line in enumerate(controller.lines)}
    for frame, line, seq, stamp, send_ns in controller.sent:
        if frame >= n_frames:
            continue
        r = row[line]
        expected[frame, r] = True
        assert run.setpoint_sequence[frame, r] == seq % modulus, (frame, line)
        if carries_timestamp:
            assert run.setpoint_command_ns[frame, r] == stamp, (frame, line)
        else:
            assert run.setpoint_command_ns[frame, r] == NO_TIMESTAMP
        assert run.setpoint_arrival_ns[frame, r] >= send_ns
    booked = run.setpoint_arrival_ns > 0
    np.testing.assert_array_equal(booked, expected)  # lost answers (and none else) are missing
    assert np.all(run.setpoint_arrival_ns[booked] >= np.broadcast_to(run.publish_ns[:, None], booked.shape)[booked])
    arrivals = run.counters["arrivals"]
    assert arrivals["unbooked"] == {} and arrivals["booked"] == int(expected.sum())
    assert arrivals["frames without answer"] == [int(v) for v in (~expected).sum(axis=0)]
    assert run.counters["node"]["receipts"]["dropped (log full)"] == 0


def _late(n: int) -> int:
    """Late by 0-3 frames, in runs of frames (a controller behind its queue)."""
    return (n // 10) % 4


@pytest.mark.parametrize("actuator, modulus, carries_timestamp", [("zmq", 2**32, True), ("can", 256, False)])
def test_realtime_answers_late_lost_and_after_holds_are_booked_to_their_frame(actuator, modulus, carries_timestamp):
    lost = {17, 18, 61, 140}
    run, controller = _run_scripted(actuator, "realtime", 0.4, lag=_late, lost=lost, hold_after={30, 95})
    n_frames = run.publish_ns.size
    assert n_frames == 200
    _check_booking(run, controller, modulus, carries_timestamp)
    # Most frames were answered, many of them after later frames had been published.
    booked = run.setpoint_arrival_ns[:, 0] > 0
    assert booked.sum() >= n_frames - len(lost) - 5
    later = np.searchsorted(run.publish_ns, run.setpoint_arrival_ns[booked, 0]) - 1 - np.flatnonzero(booked)
    assert np.sum(later >= 2) > 20


@pytest.mark.parametrize("actuator, modulus, carries_timestamp", [("zmq", 2**32, True), ("can", 256, False)])
def test_lockstep_waits_per_frame_and_books_after_a_lost_answer(actuator, modulus, carries_timestamp):
    lost = {40, 41}
    run, controller = _run_scripted(actuator, "lockstep", 0.2, lost=lost, hold_after={10})
    assert run.publish_ns.size == 100
    # The lost answers timed out (the plant went on); every other frame waited for its answer.
    assert run.late_frames == len(lost)
    _check_booking(run, controller, modulus, carries_timestamp)


# ---------------------------------------------------------------------- the booking rule


def _batch(rows, seqs, commands, received):
    n = len(rows)
    return ReceiptBatch(np.array(rows, dtype=np.int64), np.array(seqs, dtype=np.int64),
                        np.array(commands, dtype=np.int64), np.full(n, NO_TIMESTAMP, dtype=np.int64),
                        np.array(received, dtype=np.int64))


def test_booking_unwraps_an_8_bit_counter_and_skips_holds():
    arrivals = SetpointArrivals(1, 600, 256)
    for _ in range(600):
        arrivals.published()
    # Start-up holds 250-253, first track 254 -> frame 0; the counter wraps at 256.
    seqs = [250, 251, 252, 253] + [(254 + k) % 256 for k in range(300)]
    commands = [HOLD] * 4 + [TRACK] * 300
    commands[4 + 100] = HOLD  # a mid-run hold: the next track answers frame 100, not 101
    arrivals.add(_batch([0] * len(seqs), seqs, commands, range(1, len(seqs) + 1)))
    booked = np.flatnonzero(arrivals.arrival_ns[:, 0])
    np.testing.assert_array_equal(booked, np.arange(299))
    assert arrivals.sequence[0, 0] == 254 and arrivals.sequence[2, 0] == 0  # 256 wrapped to 0
    assert arrivals.sequence[100, 0] == (254 + 101) % 256
    assert arrivals.booked == 299 and not arrivals.unbooked


def test_answers_that_cannot_be_booked_are_counted():
    arrivals = SetpointArrivals(2, 10, 2**32)
    arrivals.published()
    arrivals.published()
    # Line 1 answers frames 0, 1 and then 2, which is not published yet.
    arrivals.add(_batch([1, 1, 1], [7, 8, 9], [TRACK] * 3, [5, 6, 7]))
    assert arrivals.unbooked == {"ahead of the published frames": 1} and arrivals.booked == 2
    assert not arrivals.answered(0)  # line 0 said nothing
    counts = arrivals.counters()
    assert counts["frames without answer"] == [2, 0]
    with pytest.raises(IndexError, match="beyond the 10 frames"):
        for _ in range(9):
            arrivals.published()


def test_a_receipt_that_repeats_a_booked_sequence_is_counted_not_booked_twice():
    # The node accepts no such receipt (duplicates are stale); the rule still must not
    # overwrite a booked frame with it.
    arrivals = SetpointArrivals(1, 4, 256)
    for _ in range(4):
        arrivals.published()
    arrivals.add(_batch([0, 0, 0], [10, 10, 11], [TRACK] * 3, [1, 2, 3]))
    assert arrivals.unbooked == {"frame already answered": 1} and arrivals.booked == 2
    np.testing.assert_array_equal(arrivals.arrival_ns[:, 0], [1, 3, 0, 0])


# ---------------------------------------------------------------------- the node's receipt log


def test_receipt_log_is_bounded_and_counts_what_it_could_not_keep():
    log = CommandReceipts(capacity=8)
    for k in range(20):
        log.record(0, k, TRACK, 100 + k, 1000 + k)
    assert len(log) == 8 and log.recorded == 20 and log.dropped == 12
    batch = log.drain()
    np.testing.assert_array_equal(batch.sequence, np.arange(8))
    np.testing.assert_array_equal(batch.received_ns, 1000 + np.arange(8))
    assert len(log) == 0 and len(log.drain()) == 0
    with pytest.raises(ValueError, match="receipt capacity"):
        CommandReceipts(0)


def test_zmq_node_stamps_accepted_commands_at_receipt_and_skips_stale_ones():
    context = zmq.Context()
    node = ZmqDelayLineNode([0, 3], "tcp://127.0.0.1:*", "tcp://127.0.0.1:*", context=context, receipt_capacity=64)
    pub = context.socket(zmq.PUB)
    pub.setsockopt(zmq.LINGER, 0)
    try:
        pub.connect(node.command_endpoint)
        deadline = time.monotonic() + 5.0
        while not node.all_lines_heard() and time.monotonic() < deadline:  # slow joiner
            for line in (0, 3):
                pub.send_multipart(encode_command(line, 1, 11, 0, Command.HOLD))
            node.poll(0.0, timeout_s=0.02)
        assert node.all_lines_heard()
        node.receipts.drain()
        before = time.time_ns()
        pub.send_multipart(encode_command(3, 2, 222, 500, Command.TRACK))
        pub.send_multipart(encode_command(3, 2, 333, 600, Command.TRACK))  # duplicate: not accepted
        pub.send_multipart(encode_command(0, 5, 444, 700, Command.TRACK))  # a gap: accepted
        got = 0
        while got < 3 and time.monotonic() < deadline:
            got += node.poll(0.0, timeout_s=0.05)
        batch = node.receipts.drain()
        np.testing.assert_array_equal(batch.row, [1, 0])
        np.testing.assert_array_equal(batch.sequence, [2, 5])
        np.testing.assert_array_equal(batch.timestamp_ns, [222, 444])
        np.testing.assert_array_equal(batch.command, [TRACK, TRACK])
        assert np.all(batch.received_ns >= before) and np.all(batch.received_ns <= time.time_ns())
        assert node.counters()["receipts"]["recorded"] >= 4
    finally:
        pub.close(0)
        node.close()
        context.term()


class _SteppedClock:
    """Stands in for the ``time`` module: ``monotonic`` advances ``step_s`` per reading."""

    def __init__(self, step_s: float) -> None:
        self.step_s = step_s
        self.readings: list[float] = []

    def monotonic(self) -> float:
        self.readings.append(len(self.readings) * self.step_s)
        return self.readings[-1]

    def __getattr__(self, name):
        return getattr(time, name)


def test_the_plant_waits_links_start_timeout_for_its_controller_then_names_it(monkeypatch):
    """Nobody answers: the plant gives up after config.links.start_timeout_s, saying so."""
    config = load_plant_config(None, overrides={**_overrides("zmq", 1.0), "links.start_timeout_s": 1.5})
    with PlantNode(config) as pn:
        assert pn.start_timeout_s == 1.5
        # A fake clock for the plant's wait (0.1 s per reading): it gives up on its deadline,
        # not earlier, whatever the machine's load; the sockets' own waits stay real.
        clock = _SteppedClock(step_s=0.1)
        monkeypatch.setattr(plant_node, "time", clock)
        with pytest.raises(TimeoutError, match=r"no controller within 1\.5 s \(links\.start_timeout_s\)"):
            pn.wait_for_controller()
        monkeypatch.undo()
        assert clock.readings[-1] - clock.readings[0] >= 1.5
        assert len(clock.readings) <= 1.5 / 0.1 + 3  # and at its deadline, not later
