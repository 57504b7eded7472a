"""PRXA commands and PRXD status on ZeroMQ (docs/protocol.md sections 3-4).

The layouts are re-derived here from the document (struct formats, offsets), not from the
module under test, so a drift of either shows.
"""

from __future__ import annotations

import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.wire.actuator_states import Command, DelayLineFault
from drivers.wire.actuator import (
    decode_command,
    decode_status,
    encode_command,
    encode_status,
)
from drivers.wire.ledger import MessageLedger
from drivers.wire.errors import WireError

FAST = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
REASONS = {"not bytes", "missing frames", "bad topic", "truncated", "bad magic", "unknown version",
           "extra frames", "bad header", "bad value"}
CMD = "<4sHHIqqB"  # from the protocol's table, section 3
STA = "<4sHHIqqH"  # section 4


def test_layout_sizes_are_the_documented_ones():
    assert struct.calcsize(CMD) == 29 and struct.calcsize(STA) == 30


@given(line=st.integers(0, 7), seq=st.integers(0, 2**32 - 1), t=st.integers(-(2**63), 2**63 - 1),
       nm=st.integers(-(2**63), 2**63 - 1), cmd=st.sampled_from(list(Command)))
@FAST
def test_command_round_trip_and_documented_bytes(line, seq, t, nm, cmd):
    parts = encode_command(line, seq, t, nm, cmd)
    assert parts[0] == f"dl/{line}".encode()
    assert parts[1] == struct.pack(CMD, b"PRXA", 1, line, seq, t, nm, int(cmd))
    msg = decode_command(parts)
    assert (msg.line, msg.sequence, msg.timestamp_ns, msg.setpoint_nm, msg.command) == (line, seq, t, nm, cmd)


@given(line=st.integers(0, 7), seq=st.integers(0, 2**32 - 1), nm=st.integers(-(2**63), 2**63 - 1),
       faults=st.integers(0, 255))
@FAST
def test_status_round_trip_and_documented_bytes(line, seq, nm, faults):
    parts = encode_status(line, seq, 123, nm, DelayLineFault(faults))
    assert parts == [f"dls/{line}".encode(), struct.pack(STA, b"PRXD", 1, line, seq, 123, nm, faults)]
    msg = decode_status(parts)
    assert (msg.line, msg.sequence, msg.timestamp_ns, msg.position_nm, int(msg.faults)) == (line, seq, 123, nm, faults)


def test_reserved_fault_bits_are_ignored_on_receipt():
    payload = struct.pack(STA, b"PRXD", 1, 2, 5, 0, 10, 0xAB00 | int(DelayLineFault.HOLD))
    assert decode_status([b"dls/2", payload]).faults == DelayLineFault.HOLD


@pytest.mark.parametrize("kwargs", [
    {"line": 8}, {"line": -1}, {"sequence": 2**32}, {"sequence": -1}, {"setpoint_nm": 2**63},
    {"setpoint_nm": 1.5}, {"command": 3}, {"timestamp_ns": 2**63},
])
def test_encoder_refuses_what_the_layout_cannot_carry(kwargs):
    args = {"line": 0, "sequence": 0, "timestamp_ns": 0, "setpoint_nm": 0, "command": Command.TRACK, **kwargs}
    with pytest.raises(ValueError):
        encode_command(**args)


def _good() -> list[bytes]:
    return [b"dl/3", struct.pack(CMD, b"PRXA", 1, 3, 7, 0, -5, 0)]


@pytest.mark.parametrize("parts, reason", [
    (b"dl/3", "not bytes"),
    ([b"dl/3", "text"], "not bytes"),
    ([b"dl/3"], "missing frames"),
    ([b"xx/3", _good()[1]], "bad topic"),
    ([b"dl/", _good()[1]], "bad topic"),
    ([b"dl/03", _good()[1]], "bad topic"),
    ([b"dl/4", _good()[1]], "bad topic"),  # topic names another line than the payload
    ([b"dl/3", b"PR"], "truncated"),
    ([b"dl/3", b"PRXA\x01"], "truncated"),
    ([b"dl/3", b"PRXT" + _good()[1][4:]], "bad magic"),
    ([b"dl/3", struct.pack(CMD, b"PRXA", 2, 3, 7, 0, -5, 0)], "unknown version"),
    ([b"dl/3", struct.pack(CMD, b"PRXA", 2, 3, 7, 0, -5, 0), b"x"], "unknown version"),  # version first
    (_good() + [b""], "extra frames"),
    ([b"dl/3", _good()[1][:-1]], "truncated"),
    ([b"dl/3", _good()[1] + b"\x00"], "bad header"),
    ([b"dl/3", struct.pack(CMD, b"PRXA", 1, 3, 7, 0, -5, 3)], "bad value"),
    ([b"dl/9", struct.pack(CMD, b"PRXA", 1, 9, 7, 0, -5, 0)], "bad value"),
])
def test_each_documented_command_drop_reason(parts, reason):
    with pytest.raises(WireError) as info:
        decode_command(parts)
    assert info.value.reason == reason


def test_status_decoder_checks_its_own_topic_and_magic():
    cmd = _good()
    with pytest.raises(WireError, match="bad topic"):
        decode_status(cmd)
    with pytest.raises(WireError, match="bad magic"):
        decode_status([b"dls/3", cmd[1] + b"\x00"])


def _ledger_decode(ledger: MessageLedger, decode, parts) -> None:
    try:
        decode(parts)
    except WireError as exc:
        assert exc.reason in REASONS, exc.reason
        ledger.drop(exc.reason)
    else:
        ledger.use()


parts_strategy = st.lists(
    st.one_of(st.binary(max_size=40), st.sampled_from([b"dl/0", b"dls/0", b"dl/7", b"PRXA\x01\x00", b"PRXD\x01\x00"]),
              st.integers(), st.text(max_size=4), st.none()),
    max_size=4)


@given(parts=st.one_of(parts_strategy, st.binary(max_size=8), st.integers()))
@FAST
def test_random_messages_only_raise_wire_error_and_are_counted(parts):
    ledger = MessageLedger()
    for decode in (decode_command, decode_status):
        _ledger_decode(ledger, decode, parts)
    assert ledger.received == 2 and ledger.is_exact()


@given(data=st.data(), which=st.sampled_from(["command", "status"]))
@FAST
def test_mutated_valid_messages_decode_or_fail_with_a_documented_reason(data, which):
    if which == "command":
        parts, decode = encode_command(2, 9, 0, 1234, Command.HOLD), decode_command
    else:
        parts, decode = encode_status(2, 9, 0, 1234, DelayLineFault.HOLD), decode_status
    payload = bytearray(parts[1])
    for _ in range(data.draw(st.integers(1, 4))):
        op = data.draw(st.sampled_from(["flip", "cut", "grow", "topic"]))
        if op == "flip" and payload:
            i = data.draw(st.integers(0, len(payload) - 1))
            payload[i] ^= 1 << data.draw(st.integers(0, 7))
        elif op == "cut":
            del payload[data.draw(st.integers(0, len(payload))):]
        elif op == "grow":
            payload += data.draw(st.binary(min_size=1, max_size=4))
        else:
            parts[0] = data.draw(st.binary(max_size=6))
    ledger = MessageLedger()
    _ledger_decode(ledger, decode, [parts[0], bytes(payload)])
    assert ledger.is_exact()
