"""prex-wire 1 (docs/protocol.md): AO telemetry frames, the frame ledger and the delay-line CAN frames.

The "independent client" tests decode with nothing but struct, numpy and pyzmq, written from
docs/protocol.md alone, so that the document (not the project's code) is the contract.
"""

from __future__ import annotations

import struct
import uuid

import can
import cantools
import numpy as np
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.wire.actuator_states import Command, ControllerState, DelayLineFault
from drivers.wire.can_frames import SetpointCodec, crc8_sae_j1850
from drivers.wire.ao import (
    AOFrameDecoder,
    StaticData,
    WireError,
    decode_ao_frame,
    decode_static_reply,
    decode_static_request,
    encode_ao_frame,
    encode_error_reply,
    encode_static_reply,
    encode_static_request,
)
from drivers.wire.ledger import MessageLedger

FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
REASONS = {
    "not bytes", "missing frames", "extra frames", "bad topic", "truncated", "bad magic",
    "unknown version", "bad header", "dtype", "shape mismatch",
}


def sample_frame(n: int = 9, a: int = 60, dtype: str = "<f4", seed: int = 0):
    rng = np.random.default_rng(seed)
    slopes = rng.normal(size=(2, n, n)).astype(dtype)
    slopes[:, 0, 0] = np.nan
    commands = rng.normal(size=a).astype(dtype)
    return slopes, commands


# ------------------------------------------------------------------ AO frames: round trip


@pytest.mark.parametrize("dtype", ["<f4", "<f8"])
def test_ao_round_trip_is_exact_and_zero_copy(dtype):
    slopes, commands = sample_frame(dtype=dtype)
    parts = encode_ao_frame(1, 42, 1_700_000_000_123_456_789, slopes, commands, telescope="UT1")
    assert parts[0] == b"ao/UT1"
    assert len(parts[1]) == 46
    assert np.shares_memory(np.frombuffer(parts[2], dtype=dtype), slopes)  # encoder: no copy
    frame = decode_ao_frame(parts)
    assert (frame.telescope, frame.telescope_id, frame.counter) == ("UT1", 1, 42)
    assert frame.timestamp_ns == 1_700_000_000_123_456_789
    np.testing.assert_array_equal(frame.residual_slopes, slopes)  # NaNs compare equal here
    np.testing.assert_array_equal(frame.commands, commands)
    assert frame.residual_slopes.dtype == np.dtype(dtype)
    assert np.shares_memory(frame.residual_slopes, slopes)  # decoder maps the buffer: no copy
    assert np.shares_memory(frame.commands, commands)


def test_ao_decoder_maps_received_bytes_without_copy():
    slopes, commands = sample_frame()
    parts = [bytes(p) for p in encode_ao_frame(2, 7, 0, slopes, commands)]
    frame = decode_ao_frame(parts)
    assert frame.telescope == "2"  # default topic: decimal id
    assert frame.residual_slopes.base is not None and not frame.residual_slopes.flags.writeable
    assert np.shares_memory(frame.commands, np.frombuffer(parts[3], dtype="<f4"))


def test_ao_encoder_converts_big_endian_and_strided_input():
    slopes, commands = sample_frame(dtype="<f8")
    big = slopes.astype(">f8")
    strided = np.repeat(commands, 2)[::2]
    frame = decode_ao_frame([bytes(p) for p in encode_ao_frame(0, 1, 2, big, strided)])
    np.testing.assert_array_equal(frame.residual_slopes, slopes)
    np.testing.assert_array_equal(frame.commands, commands)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(residual_slopes=np.zeros((2, 3, 4))),
        dict(residual_slopes=np.zeros((3, 3, 3))),
        dict(commands=np.zeros((2, 3))),
        dict(commands=np.zeros(3, dtype=int)),
        dict(telescope_id=70000),
        dict(counter=-1),
    ],
)
def test_ao_encoder_rejects_what_the_wire_cannot_carry(kwargs):
    args = dict(telescope_id=1, counter=0, timestamp_ns=0,
                residual_slopes=np.zeros((2, 3, 3)), commands=np.zeros(3))
    args.update(kwargs)
    with pytest.raises(ValueError):
        encode_ao_frame(**args)


# ------------------------------------------------------------------ independent client


def client_decode(parts: list[bytes]):
    """Decode an AO message from docs/protocol.md section 1 alone: struct + numpy."""
    topic, header, slopes_buf, cmd_buf = parts
    assert topic.startswith(b"ao/")
    magic, version, tel_id, counter, t_ns, n_arrays, _flags = struct.unpack_from("<4sHHqqBB", header, 0)
    assert (magic, version, n_arrays) == (b"PRXT", 1, 2)
    dtypes = {1: "<f4", 2: "<f8", 3: "u1"}
    offset, arrays = 26, []
    for buf in (slopes_buf, cmd_buf):
        code, ndim = struct.unpack_from("<BB", header, offset)
        shape = struct.unpack_from(f"<{ndim}I", header, offset + 2)
        offset += 2 + 4 * ndim
        arrays.append(np.frombuffer(buf, dtype=dtypes[code]).reshape(shape))
    assert offset == len(header)
    return topic[3:].decode(), tel_id, counter, t_ns, arrays[0], arrays[1]


@pytest.mark.parametrize("transport", ["tcp", "inproc"])
def test_independent_client_decodes_a_real_pub_sub_stream(transport):
    slopes, commands = sample_frame(n=9, a=60, dtype="<f8")
    ctx = zmq.Context()
    pub, sub = ctx.socket(zmq.PUB), ctx.socket(zmq.SUB)
    try:
        pub.setsockopt(zmq.LINGER, 0)
        sub.setsockopt(zmq.LINGER, 0)
        if transport == "tcp":
            port = pub.bind_to_random_port("tcp://127.0.0.1")
            sub.connect(f"tcp://127.0.0.1:{port}")
        else:
            endpoint = f"inproc://wire-{uuid.uuid4().hex}"
            pub.bind(endpoint)
            sub.connect(endpoint)
        sub.setsockopt(zmq.SUBSCRIBE, b"ao/")
        received = None
        for counter in range(500):  # slow joiner: publish until the subscription is live
            pub.send_multipart(
                encode_ao_frame(3, counter, 1_000 + counter, slopes, commands, telescope="UT3"),
                copy=False,
            )
            if sub.poll(10):
                received = sub.recv_multipart()
                break
        assert received is not None, "nothing received in 5 s"
        name, tel_id, counter, t_ns, got_slopes, got_cmds = client_decode(received)
        assert (name, tel_id, t_ns) == ("UT3", 3, 1_000 + counter)
        np.testing.assert_array_equal(got_slopes, slopes)
        np.testing.assert_array_equal(got_cmds, commands)
        assert np.isnan(got_slopes[:, 0, 0]).all()
        frame = decode_ao_frame(received)  # and the project's decoder agrees
        assert frame.counter == counter
    finally:
        pub.close()
        sub.close()
        ctx.term()


def test_independent_client_parses_the_static_reply():
    mask = np.zeros((4, 4), bool)
    mask[1:3, :] = True
    im = np.arange(2 * mask.sum() * 5, dtype=float).reshape(-1, 5)
    parts = [bytes(p) for p in encode_static_reply(StaticData(1, mask, im, 0.91, 500.0, 2, "arcsec"))]
    header = parts[0]
    magic, version, tel, delay, pitch, rate, n_arrays, units_len = struct.unpack_from("<4sHHIddBB", header)
    assert (magic, version, tel, delay, pitch, rate, n_arrays) == (b"PRXS", 1, 1, 2, 0.91, 500.0, 2)
    assert struct.unpack_from("<BBII", header, 30) == (3, 2, 4, 4)
    assert struct.unpack_from("<BBII", header, 40) == (2, 2, im.shape[0], 5)
    assert header[50:].decode() == "arcsec" and len(header) == 50 + units_len
    np.testing.assert_array_equal(np.frombuffer(parts[1], "u1").reshape(4, 4), mask)
    np.testing.assert_array_equal(np.frombuffer(parts[2], "<f8").reshape(im.shape), im)
    static = decode_static_reply(parts)
    assert static.slope_units == "arcsec" and static.loop_delay_frames == 2
    np.testing.assert_array_equal(static.subap_mask, mask)


def test_static_request_and_error_reply():
    assert encode_static_request("UT2") == b"static UT2"
    assert decode_static_request(b"static UT2") == "UT2"
    for bad in (b"static ", b"statik UT2", b"static U T", 5):
        with pytest.raises(WireError):
            decode_static_request(bad)
    with pytest.raises(WireError) as err:
        decode_static_reply(encode_error_reply("unknown telescope"))
    assert err.value.reason == "error reply" and "unknown telescope" in str(err.value)


# ------------------------------------------------------------------ AO frames: bad messages


def test_each_documented_drop_reason_and_the_ledger():
    slopes, commands = sample_frame(n=3, a=4)
    good = [bytes(p) for p in encode_ao_frame(1, 5, 0, slopes, commands, telescope="UT1")]
    header = bytearray(good[1])
    bad_version = bytearray(header)
    bad_version[4:6] = struct.pack("<H", 2)
    bad_dtype = bytearray(header)
    bad_dtype[26] = 9
    cases = {
        "not bytes": [good[0], 12, good[2], good[3]],
        "missing frames": good[:3],
        "extra frames": good + [b""],
        "bad topic": [b"xx/UT1"] + good[1:],
        "truncated": [good[0], good[1][:20], good[2], good[3]],
        "bad magic": [good[0], b"XXXX" + good[1][4:], good[2], good[3]],
        "unknown version": [good[0], bytes(bad_version), good[2], good[3], b"v2 may have more"],
        "bad header": [good[0], good[1] + b"\0", good[2], good[3]],
        "dtype": [good[0], bytes(bad_dtype), good[2], good[3]],
        "shape mismatch": [good[0], good[1], good[2][:-1], good[3]],
    }
    ledger = MessageLedger(AOFrameDecoder().decode)
    assert ledger.decode(good) is not None
    for reason, parts in cases.items():
        with pytest.raises(WireError) as err:
            decode_ao_frame(parts)
        assert err.value.reason == reason
        assert ledger.decode(parts) is None
    ledger.reject("duplicate")
    assert ledger.received == 1 + len(cases)
    assert ledger.used == 0 and ledger.decoded == 1
    assert ledger.dropped == {**{r: 1 for r in cases}, "duplicate": 1}
    assert ledger.is_exact()
    assert ledger.as_dict()["dropped"]["bad magic"] == 1


part = st.one_of(st.binary(max_size=64), st.sampled_from([b"ao/UT1", b"PRXT", b"PRXT\x01\x00"]))


@FAST
@given(st.one_of(st.lists(part, max_size=6), st.none(), st.integers(), st.binary(), st.text()))
def test_random_messages_only_raise_wire_error_and_are_counted(parts):
    ledger = MessageLedger(AOFrameDecoder().decode)
    try:
        decode_ao_frame(parts)
    except WireError as exc:
        assert exc.reason in REASONS, exc
    ledger.decode(parts)
    assert ledger.received == 1 and ledger.is_exact()


@st.composite
def valid_message(draw):
    n = draw(st.integers(1, 6))
    a = draw(st.integers(0, 8))
    dtype = draw(st.sampled_from(["<f4", "<f8"]))
    slopes, commands = sample_frame(n, a, dtype, seed=draw(st.integers(0, 2**16)))
    counter = draw(st.integers(0, 2**63 - 1))
    t_ns = draw(st.integers(-(2**63), 2**63 - 1))
    return [bytes(p) for p in encode_ao_frame(draw(st.integers(0, 65535)), counter, t_ns, slopes, commands,
                                              telescope=draw(st.sampled_from(["UT1", "AT4", "7"])))]


@FAST
@given(valid_message(), st.data())
def test_mutated_messages_are_dropped_with_their_reason(parts, data):
    kind = data.draw(st.sampled_from(["truncate", "flip", "version", "drop part", "extra part", "append"]))
    index = data.draw(st.integers(0, len(parts) - 1))
    mutated = list(parts)
    expected: set[str] | None = None  # None: the mutation may leave a valid message
    if kind == "truncate":
        cut = data.draw(st.integers(0, max(len(parts[index]) - 1, 0)))
        mutated[index] = parts[index][:cut]
        if index == 1:
            expected = {"truncated", "bad header", "bad magic"}
        elif index == 0:  # a shorter name is still a name, unless "ao/x" is cut
            expected = {"bad topic"} if cut <= 3 else None
        elif len(parts[index]):
            expected = {"shape mismatch"}
    elif kind == "flip":
        if not parts[index]:
            return
        pos = data.draw(st.integers(0, len(parts[index]) - 1))
        buf = bytearray(parts[index])
        buf[pos] ^= 1 << data.draw(st.integers(0, 7))
        mutated[index] = bytes(buf)
        if index == 1 and pos < 6:
            expected = {"bad magic", "unknown version"}
    elif kind == "version":
        version = data.draw(st.integers(0, 65535).filter(lambda v: v != 1))
        mutated[1] = parts[1][:4] + struct.pack("<H", version) + parts[1][6:]
        expected = {"unknown version"}
    elif kind == "drop part":
        del mutated[index]
        expected = {"missing frames", "bad topic", "bad magic"}
    elif kind == "extra part":
        mutated.insert(index + 1, data.draw(st.binary(max_size=16)))
        expected = REASONS - {"not bytes"}
    else:  # append to a part
        mutated[index] = parts[index] + data.draw(st.binary(min_size=1, max_size=16))
        expected = None if index == 0 else REASONS  # a longer printable name is valid
    ledger = MessageLedger(AOFrameDecoder().decode)
    frame = ledger.decode(mutated)
    assert ledger.is_exact() and ledger.received == 1
    if expected is not None:
        assert frame is None
    if frame is None:
        (reason,) = ledger.dropped
        assert reason in (expected if expected is not None else REASONS), (kind, index, reason)


# ------------------------------------------------------------------ CAN


@pytest.fixture(scope="module")
def codec():
    return SetpointCodec()


def test_the_dbc_loads_with_cantools_and_the_codec_uses_the_packaged_copy(codec):
    from importlib import resources

    path = resources.files("prex_ctrl.presets").joinpath("prex_actuator.dbc")
    db = cantools.database.load_file(str(path))
    assert {m.name for m in db.messages} >= {"DL0_Setpoint", "DL0_Status", "DL0_Heartbeat"}
    assert db.get_message_by_name("DL5_Setpoint").frame_id == 0x205
    assert codec.lines == list(range(8))
    sp = db.get_message_by_name("DL0_Setpoint").get_signal_by_name("Setpoint_nm")
    assert (sp.length, sp.is_signed, sp.byte_order, sp.unit) == (40, True, "little_endian", "nm")


def test_crc8_check_value():
    assert crc8_sae_j1850(b"123456789") == 0x4B


@pytest.mark.parametrize("setpoint_m", [0.0, 1e-9, -1e-9, 12.345678912, -60.0, 549.7])
def test_setpoint_round_trip_through_cantools(codec, setpoint_m):
    arb, data = codec.encode_setpoint(2, round(setpoint_m * 1e9), 300, Command.TRACK)
    assert arb == 0x202 and len(data) == 8
    raw = codec.db.decode_message(arb, data, decode_choices=False)  # plain cantools agrees
    assert raw["Setpoint_nm"] == round(setpoint_m * 1e9) and raw["Sequence"] == 300 & 0xFF
    frame = codec.decode_setpoint(arb, data)
    assert (frame.line, frame.setpoint_nm, frame.sequence, frame.command) == (
        2, round(setpoint_m * 1e9), 44, Command.TRACK)


@pytest.mark.parametrize("setpoint_m", [550.0, -550.0, float("nan"), float("inf")])
def test_setpoint_outside_the_dbc_range_is_refused_not_wrapped(codec, setpoint_m):
    with pytest.raises(ValueError):
        codec.encode_setpoint(0, setpoint_m * 1e9, 0)


def test_unknown_line_is_refused(codec):
    with pytest.raises(ValueError):
        codec.encode_setpoint(8, 0, 0)


def test_status_and_heartbeat_round_trip(codec):
    faults = DelayLineFault.STROKE_LIMIT | DelayLineFault.WATCHDOG | DelayLineFault.DRIVE
    status = codec.decode_status(*codec.encode_status(7, -1500, 258, faults))
    assert (status.line, status.position_nm, status.sequence_echo, status.faults) == (7, -1500, 2, faults)
    beat = codec.decode_heartbeat(*codec.encode_heartbeat(1, 513, ControllerState.HOLD))
    assert (beat.line, beat.counter, beat.state) == (1, 1, ControllerState.HOLD)


@FAST
@given(st.integers(0, 63), st.sampled_from(["setpoint", "status", "heartbeat"]))
def test_any_single_bit_error_fails_the_checksum(bit, kind):
    codec = SetpointCodec()
    arb, data = {
        "setpoint": lambda: codec.encode_setpoint(4, 3_250_000_000, 17),
        "status": lambda: codec.encode_status(4, 3_250_000_000, 17, DelayLineFault.HOLD),
        "heartbeat": lambda: codec.encode_heartbeat(4, 17),
    }[kind]()
    bit %= 8 * len(data)
    corrupted = bytearray(data)
    corrupted[bit // 8] ^= 1 << (bit % 8)
    decode = {"setpoint": codec.decode_setpoint, "status": codec.decode_status,
              "heartbeat": codec.decode_heartbeat}[kind]
    with pytest.raises(WireError) as err:
        decode(arb, bytes(corrupted))
    assert err.value.reason == "checksum"


def test_a_frame_under_another_lines_id_fails_the_checksum(codec):
    arb, data = codec.encode_status(1, 0, 0)
    with pytest.raises(WireError) as err:
        codec.decode_status(arb + 1, data)
    assert err.value.reason == "checksum"
    with pytest.raises(WireError) as err:
        codec.decode_status(0x201, codec.encode_setpoint(1, 0, 0).data)
    assert err.value.reason == "wrong frame"


CAN_REASONS = {"not bytes", "unknown id", "wrong frame", "wrong length", "checksum", "bad value"}


@FAST
@given(
    st.one_of(st.sampled_from([0x200, 0x203, 0x280, 0x287, 0x700, 0x705]), st.integers(-5, 0x800),
              st.none(), st.text(max_size=3)),
    st.one_of(st.binary(max_size=10), st.integers(), st.none(), st.text(max_size=8)),
)
def test_random_can_payloads_only_raise_wire_error(arb, data):
    codec = _CODEC
    for decode in (codec.decode_status, codec.decode_setpoint, codec.decode_heartbeat):
        try:
            decode(arb, data)
        except WireError as exc:
            assert exc.reason in CAN_REASONS, exc


@FAST
@given(st.integers(0, 7), st.binary(min_size=7, max_size=7))
def test_random_payloads_with_a_valid_checksum_decode_or_fail_cleanly(line, body):
    """Past the checksum, any 8-byte status decodes; a setpoint only fails on its command."""
    from drivers.wire.can_frames import _frame_crc

    for arb in (0x280 + line, 0x200 + line):
        data = body + bytes((_frame_crc(arb, body),))
        try:
            (_CODEC.decode_status if arb >= 0x280 else _CODEC.decode_setpoint)(arb, data)
        except WireError as exc:
            assert arb < 0x280 and exc.reason == "bad value"


_CODEC = SetpointCodec()


def test_setpoint_over_a_python_can_virtual_bus(codec):
    channel = f"prex-{uuid.uuid4().hex}"
    controller = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    node = can.Bus(interface="virtual", channel=channel)
    try:
        arb, data = codec.encode_setpoint(3, -2_500_000, 1234, Command.HOLD)
        controller.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
        message = node.recv(timeout=1.0)
        assert message is not None
        frame = codec.decode_setpoint(message.arbitration_id, message.data)
        assert (frame.line, frame.setpoint_nm, frame.sequence, frame.command) == (
            3, -2_500_000, 1234 & 0xFF, Command.HOLD)
        reply = codec.encode_status(3, frame.setpoint_nm, frame.sequence, DelayLineFault.HOLD)
        node.send(can.Message(arbitration_id=reply.arbitration_id, data=reply.data, is_extended_id=False))
        answer = controller.recv(timeout=1.0)
        status = codec.decode_status(answer.arbitration_id, answer.data)
        assert status.position_nm == -2_500_000 and status.faults == DelayLineFault.HOLD
    finally:
        controller.shutdown()
        node.shutdown()
