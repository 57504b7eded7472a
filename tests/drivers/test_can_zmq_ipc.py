"""The host-local CAN bus (python-can interface ``zmq_ipc``): a broadcast medium that stays on the host."""

from __future__ import annotations

import multiprocessing
import os
import signal
import stat
import time
from pathlib import Path

import can
import pytest

from drivers.can_zmq_ipc import INTERFACE_NAME, ZmqIpcBus, bus_directory, decode_frame, encode_frame
from drivers.wire.can_frames import SetpointCodec
from drivers.wire.actuator_states import Command


def _frame(arbitration_id: int, data: bytes = b"\x01\x02") -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


def _drain(bus: can.BusABC, timeout_s: float = 0.2) -> list[can.Message]:
    out = []
    while (msg := bus.recv(timeout_s)) is not None:
        out.append(msg)
    return out


def test_the_interface_is_registered_with_python_can_by_name(tmp_path):
    assert INTERFACE_NAME in can.interfaces.VALID_INTERFACES
    with can.Bus(interface=INTERFACE_NAME, channel=str(tmp_path / "bus")) as bus:
        assert isinstance(bus, ZmqIpcBus)


def test_every_other_member_receives_each_frame_and_the_sender_does_not(tmp_path):
    channel = str(tmp_path / "bus")
    a, b, c = (ZmqIpcBus(channel) for _ in range(3))
    try:
        for k in range(5):
            a.send(_frame(0x100 + k, bytes([k] * 8)))
        for member in (b, c):
            got = _drain(member)
            assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x100 + k, bytes([k] * 8)) for k in range(5)]
        assert _drain(a, 0.05) == []
    finally:
        for bus in (a, b, c):
            bus.shutdown()


def test_own_messages_when_asked_and_filters_applied(tmp_path):
    channel = str(tmp_path / "bus")
    a = ZmqIpcBus(channel, receive_own_messages=True)
    b = ZmqIpcBus(channel, can_filters=[{"can_id": 0x201, "can_mask": 0x7FF, "extended": False}])
    try:
        for arbitration_id in (0x200, 0x201, 0x202):
            a.send(_frame(arbitration_id))
        assert [m.arbitration_id for m in _drain(a)] == [0x200, 0x201, 0x202]
        assert [m.arbitration_id for m in _drain(b)] == [0x201]
    finally:
        a.shutdown()
        b.shutdown()


def test_a_member_that_joins_later_is_reached_from_its_first_frame(tmp_path):
    channel = str(tmp_path / "bus")
    a = ZmqIpcBus(channel)
    try:
        a.send(_frame(0x1))  # nobody listens yet: lost, as on a real bus
        b = ZmqIpcBus(channel)
        a.send(_frame(0x2))
        assert [m.arbitration_id for m in _drain(b)] == [0x2]
        b.shutdown()
        a.send(_frame(0x3))  # the member left: nothing queued for it, no error
        assert a.overruns == 0
    finally:
        a.shutdown()


def test_flags_data_and_length_survive_the_medium(tmp_path):
    channel = str(tmp_path / "bus")
    a, b = ZmqIpcBus(channel), ZmqIpcBus(channel)
    sent = [
        can.Message(arbitration_id=0x1ABCDEF, data=b"\xff" * 8, is_extended_id=True),
        can.Message(arbitration_id=0x12, is_remote_frame=True, dlc=4, is_extended_id=False),
        can.Message(arbitration_id=0x7FF, data=bytes(range(64)), is_fd=True, bitrate_switch=True,
                    is_extended_id=False),
        can.Message(arbitration_id=0x0, is_error_frame=True, is_extended_id=False),
    ]
    try:
        for msg in sent:
            a.send(msg)
        got = _drain(b)
        assert len(got) == len(sent)
        for want, have in zip(sent, got):
            assert want.equals(have, timestamp_delta=None, check_channel=False)
    finally:
        a.shutdown()
        b.shutdown()


def test_the_project_setpoint_frames_cross_unchanged(tmp_path):
    """The DBC frames (CRC, sequence) are the caller's: the medium changes no byte."""
    codec = SetpointCodec()
    channel = str(tmp_path / "bus")
    a, b = ZmqIpcBus(channel), ZmqIpcBus(channel)
    try:
        frame = codec.encode_setpoint(codec.lines[0], 123_456, 7, Command.TRACK)
        a.send(can.Message(arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=False))
        (got,) = _drain(b)
        decoded = codec.decode_setpoint(got.arbitration_id, bytes(got.data))
        assert (decoded.setpoint_nm, decoded.sequence, decoded.command) == (123_456, 7, Command.TRACK)
    finally:
        a.shutdown()
        b.shutdown()


def test_a_member_that_stops_reading_loses_frames_without_holding_up_the_sender(tmp_path):
    channel = str(tmp_path / "bus")
    a = ZmqIpcBus(channel, queue_frames=50)
    b = ZmqIpcBus(channel, queue_frames=50)
    try:
        # Both queues and the kernel's socket buffer fill, then frames are lost (and counted).
        sent = 0
        while a.overruns == 0 and sent < 300_000:
            a.send(_frame(0x10, sent.to_bytes(4, "little")))
            sent += 1
        assert a.overruns == 1, f"no overrun after {sent} frames"
        got = _drain(b)
        assert 50 <= len(got) < sent
        # Those that arrived are the first ones, in order and unchanged.
        counts = [int.from_bytes(bytes(m.data), "little") for m in got]
        assert counts == list(range(len(got)))
        a.send(_frame(0x11))  # reading again: reached again
        assert [m.arbitration_id for m in _drain(b)] == [0x11]
    finally:
        a.shutdown()
        b.shutdown()


def test_malformed_messages_are_counted_and_dropped():
    with pytest.raises(ValueError, match="header"):
        decode_frame(b"PC\x01", 0.0, "x")
    with pytest.raises(ValueError, match="version"):
        decode_frame(b"XX" + encode_frame(_frame(1))[2:], 0.0, "x")
    with pytest.raises(ValueError, match="announces"):
        decode_frame(encode_frame(_frame(1)) + b"\x00", 0.0, "x")


def test_a_foreign_message_on_the_endpoint_is_counted_not_delivered(tmp_path):
    import zmq

    channel = str(tmp_path / "bus")
    b = ZmqIpcBus(channel)
    context = zmq.Context()
    push = context.socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 0)
    try:
        push.connect(f"ipc://{b.path}")
        push.send(b"not a frame")
        push.send(encode_frame(_frame(0x42)))
        got = _drain(b)
        assert [m.arbitration_id for m in got] == [0x42] and b.malformed == 1
    finally:
        push.close()
        context.term()
        b.shutdown()


def test_the_bus_directory_is_private_and_a_shared_one_is_refused(tmp_path):
    channel = tmp_path / "bus"
    bus = ZmqIpcBus(str(channel))
    try:
        assert stat.S_IMODE(os.stat(channel).st_mode) == 0o700
    finally:
        bus.shutdown()
    assert list(channel.iterdir()) == []  # the member's endpoint went with it
    shared = tmp_path / "shared"
    shared.mkdir(mode=0o777)
    os.chmod(shared, 0o777)
    with pytest.raises(can.CanInitializationError, match="0700"):
        ZmqIpcBus(str(shared))


def test_named_channels_live_under_the_private_root(monkeypatch):
    import shutil
    import tempfile

    tmp_path = Path(tempfile.mkdtemp(prefix="xdg-"))  # short: a Unix socket path has 107 bytes
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    assert bus_directory("lab") == tmp_path / "prex-can" / "lab"
    with pytest.raises(ValueError, match="channel"):
        bus_directory("")
    try:
        with can.Bus(interface=INTERFACE_NAME, channel="lab"):
            assert stat.S_IMODE(os.stat(tmp_path / "prex-can").st_mode) == 0o700
    finally:
        shutil.rmtree(tmp_path)


def _member_that_dies(channel: str, ready) -> None:
    bus = ZmqIpcBus(channel)  # noqa: F841 (held open until the process is killed)
    ready.set()
    time.sleep(60)


def test_the_endpoint_of_a_killed_member_is_removed_by_the_next_sender(tmp_path):
    channel = str(tmp_path / "bus")
    ctx = multiprocessing.get_context("spawn")
    ready = ctx.Event()
    proc = ctx.Process(target=_member_that_dies, args=(channel, ready), daemon=True)
    proc.start()
    assert ready.wait(20.0)
    os.kill(proc.pid, signal.SIGKILL)
    proc.join(10.0)
    left = [p.name for p in (tmp_path / "bus").iterdir()]
    assert any(name.startswith(f"{proc.pid}-") for name in left)  # no close: its file stayed
    a = ZmqIpcBus(channel)
    try:
        a.send(_frame(0x1))
        assert not any(p.name.startswith(f"{proc.pid}-") for p in (tmp_path / "bus").iterdir())
    finally:
        a.shutdown()


def test_a_notifier_delivers_frames_to_listeners(tmp_path):
    channel = str(tmp_path / "bus")
    a, b = ZmqIpcBus(channel), ZmqIpcBus(channel)
    reader = can.BufferedReader()
    notifier = can.Notifier(b, [reader], timeout=0.05)
    try:
        a.send(_frame(0x33))
        msg = reader.get_message(timeout=2.0)
        assert msg is not None and msg.arbitration_id == 0x33
    finally:
        notifier.stop()
        a.shutdown()
        b.shutdown()
