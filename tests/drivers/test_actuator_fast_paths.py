"""The actuator path's per-frame shortcuts agree with the rules they replace.

- `ActuatorBackend` checks and quantises setpoints per line in scalar arithmetic: held here
  to the vectorised statement of the rule (a request beyond the stroke or the step from the
  previous accepted request by more than the 0.5 nm rounding refuses the command and enters
  the safe state, counted per line; inside, the rounded request within the integer envelope)
  on random limits and requests.
- `encode_command` / `encode_status` pack plain ints directly: the same bytes, and the same
  errors, as the checked path.
- `decode_command` / `decode_status` accept the common message without the step-by-step
  checks: a list (fast path) and a tuple (which always takes every check) decode alike.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.wire.actuator_states import Command, DelayLineFault
from drivers.wire.actuator import (
    decode_command,
    decode_status,
    decode_status_fields,
    encode_command,
    encode_status,
)
from drivers.actuators.virtual import VirtualActuator
from drivers.wire.errors import WireError


class Reference:
    """The envelope rule in numpy, on arrays (the form the backend's docstring states)."""

    def __init__(self, stroke, step, centre) -> None:
        self.stroke, self.step, self.centre = (np.asarray(v, dtype=float) for v in (stroke, step, centre))
        self.lo = np.ceil((self.centre - self.stroke) * 1e9).astype(np.int64)
        self.hi = np.floor((self.centre + self.stroke) * 1e9).astype(np.int64)
        self.step_nm = np.floor(self.step * 1e9).astype(np.int64)
        self.prev = np.round(self.centre * 1e9).astype(np.int64)
        self.request = self.centre.copy()
        self.refused = np.zeros(self.lo.size, dtype=np.int64)
        self.safe = False

    def send(self, requested) -> np.ndarray:
        q = np.asarray(requested, dtype=float)
        if self.safe:
            return self.prev * 1e-9
        half = 0.5e-9
        outside = (np.abs(q - self.centre) > self.stroke + half) | (np.abs(q - self.request) > self.step + half)
        if outside.any():
            self.refused += outside
            self.safe = True
            return self.prev * 1e-9
        target = np.clip(np.round(q * 1e9), self.lo, self.hi).astype(np.int64)
        self.prev = np.clip(target, self.prev - self.step_nm, self.prev + self.step_nm)
        self.request = q
        return self.prev * 1e-9


metres = st.floats(min_value=-2e-3, max_value=2e-3, allow_nan=False)
# Requests near the limits, on exact half-nanometre ties, and far beyond any float stroke.
requests = st.one_of(
    metres,
    st.integers(-2_000_000, 2_000_000).map(lambda k: (k + 0.5) * 1e-9),
    st.sampled_from([1e300, -1e300, 1.7e308, -1.7e308, 0.0, -0.0, 5e-324]),
)


@settings(max_examples=150, deadline=None)
@given(
    n=st.integers(1, 4),
    stroke_nm=st.integers(1, 1_500_000),
    step_nm=st.floats(1.0, 5e4),
    centre_nm=st.floats(-5e5, 5e5),
    data=st.data(),
)
def test_sent_setpoints_and_refusal_counts_follow_the_vectorised_rule(n, stroke_nm, step_nm, centre_nm, data):
    stroke, step, centre = stroke_nm * 1e-9 + 0.3e-9, step_nm * 1e-9, centre_nm * 1e-9
    act = VirtualActuator(list(range(n)), stroke_m=stroke, max_step_m=step, centre_m=centre)
    ref = Reference(np.full(n, stroke), np.full(n, step), np.full(n, centre))
    for k in range(data.draw(st.integers(1, 12))):
        if data.draw(st.booleans()):  # a request the controller's limiter could have made: inside
            f = np.array(data.draw(st.lists(st.floats(-1.0, 1.0), min_size=n, max_size=n)))
            q = np.clip(ref.request + f * step, centre - stroke, centre + stroke).tolist()
        else:
            q = data.draw(st.lists(requests, min_size=n, max_size=n))
        sent = act.send(q, now_s=0.002 * (k + 1))
        expected = ref.send(q)
        np.testing.assert_array_equal(sent, expected)
        assert sent.dtype == np.float64 and sent.shape == (n,)
    c = act.counters()
    assert [c["refused: out of envelope"][str(i)] for i in range(n)] == ref.refused.tolist()
    assert (act.state == "safe") == ref.safe
    np.testing.assert_array_equal(act.positions_m, ref.prev * 1e-9)


def test_non_finite_setpoint_is_refused_naming_its_line_and_nothing_is_sent():
    act = VirtualActuator([2, 5], stroke_m=1e-3, max_step_m=1e-6)
    with pytest.raises(ValueError, match=r"setpoints_m\[1\] \(line 5\) is not finite"):
        act.send([0.0, np.inf], now_s=0.1)
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        act.send([0.0, 0.0, 0.0], now_s=0.1)
    assert act.counters()["frames sent"] == 0


# ---------------------------------------------------------------------------- encoders


_COMMAND = struct.Struct("<4sHHIqqB")
_STATUS = struct.Struct("<4sHHIqqH")
u32 = st.integers(0, 2**32 - 1)
i64 = st.integers(-(2**63), 2**63 - 1)


@given(line=st.integers(0, 7), sequence=u32, t_ns=i64, nm=i64, command=st.sampled_from(list(Command)))
def test_encode_command_packs_the_documented_layout_for_plain_and_numpy_ints(line, sequence, t_ns, nm, command):
    expected = [b"dl/%d" % line, _COMMAND.pack(b"PRXA", 1, line, sequence, t_ns, nm, int(command))]
    assert encode_command(line, sequence, t_ns, nm, command) == expected
    # numpy integers and an int command code take the checked path: the same bytes.
    assert encode_command(line, np.uint32(sequence), t_ns, np.int64(nm), int(command)) == expected


@given(line=st.integers(0, 7), sequence=u32, t_ns=i64, nm=i64, bits=st.integers(0, 255))
def test_encode_status_packs_the_documented_layout(line, sequence, t_ns, nm, bits):
    expected = [b"dls/%d" % line, _STATUS.pack(b"PRXD", 1, line, sequence, t_ns, nm, bits)]
    assert encode_status(line, sequence, t_ns, nm, DelayLineFault(bits)) == expected
    assert encode_status(line, sequence, t_ns, nm, bits) == expected


@pytest.mark.parametrize("args, field", [
    ((0, 2**32, 0, 0), "sequence"),
    ((0, -1, 0, 0), "sequence"),
    ((0, 0, 2**63, 0), "timestamp_ns"),
    ((0, 0, 0, -(2**63) - 1), "setpoint_nm"),
    ((8, 0, 0, 0), "delay-line index"),
    ((True, 0, 0, 0), "delay-line index"),
    ((0, 1.5, 0, 0), "sequence"),
])
def test_encode_command_refuses_what_the_layout_cannot_carry_naming_the_field(args, field):
    with pytest.raises(ValueError, match=field):
        encode_command(*args, Command.TRACK)


# ---------------------------------------------------------------------------- decoders


def _outcome(decode, parts):
    try:
        return ("ok", decode(parts))
    except WireError as exc:
        return ("error", exc.reason, exc.detail)


@settings(max_examples=400, deadline=None)
@given(kind=st.sampled_from(["command", "status"]), part=st.integers(0, 1), position=st.integers(0, 40),
       value=st.integers(0, 255), cut=st.integers(-2, 2), line=st.integers(0, 7))
def test_fast_and_checked_decoding_agree_on_any_byte_change(kind, part, position, value, cut, line):
    if kind == "command":
        parts, decode = encode_command(line, 77, 123_456, -9, Command.HOLD), decode_command
    else:
        parts, decode = encode_status(line, 77, 123_456, -9, DelayLineFault.HOLD | DelayLineFault.DRIVE), decode_status
    raw = bytearray(parts[part])
    raw[position % len(raw)] = value
    raw = raw[:cut] if cut < 0 else raw + bytes(cut)
    parts = list(parts)
    parts[part] = bytes(raw)
    # A tuple is never taken by the fast path: it goes through every check in order.
    assert _outcome(decode, parts) == _outcome(decode, tuple(parts))


def test_status_fields_are_the_status_message_in_order():
    parts = encode_status(3, 9, 11, -13, DelayLineFault.WATCHDOG)
    msg = decode_status(parts)
    assert decode_status_fields(parts) == (msg.line, msg.sequence, msg.timestamp_ns, msg.position_nm, msg.faults)
    assert decode_status_fields(parts)[4] is DelayLineFault.WATCHDOG
    with pytest.raises(WireError, match="bad topic"):
        decode_status_fields([b"dls/4", parts[1]])
