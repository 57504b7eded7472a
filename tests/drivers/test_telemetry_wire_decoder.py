"""The stream decoder (`AOFrameDecoder`, used by the RTC client's `MessageLedger`) agrees with `decode_ao_frame`.

The decoder skips re-validating a telescope's unchanging layout once a message has passed
every check; these tests hold it to the full decoder's result and reason on valid streams,
on layout changes and on every kind of malformed message that follows a valid one.
"""

from __future__ import annotations

import numpy as np
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.wire.ao import (
    AOFrameDecoder,
    WireError,
    decode_ao_frame,
    encode_ao_frame,
)
from drivers.wire.ledger import MessageLedger


def message(counter: int, *, n: int = 4, a: int = 6, dtype=np.float32, telescope: str = "U1",
            telescope_id: int = 1, timestamp_ns: int | None = None) -> list[bytes]:
    slopes = (np.arange(2 * n * n, dtype=dtype).reshape(2, n, n) + counter).astype(dtype)
    slopes[:, 0, 0] = np.nan
    commands = np.linspace(-1.0, 1.0, a).astype(dtype) * counter
    ts = 1_700_000_000_000_000_000 + counter * 2_000_000 if timestamp_ns is None else timestamp_ns
    return [bytes(p) for p in encode_ao_frame(telescope_id, counter, ts, slopes, commands, telescope=telescope)]


def outcome(decode, parts):
    """What a decoder makes of ``parts``: the frame's fields, or the WireError's reason and detail."""
    try:
        f = decode(parts)
    except WireError as exc:
        return ("error", exc.reason, exc.detail)
    return ("frame", f.telescope, f.telescope_id, f.counter, f.timestamp_ns, f.version,
            f.residual_slopes.dtype.str, f.residual_slopes.shape, f.residual_slopes.tobytes(),
            f.residual_slopes.flags.writeable, f.commands.dtype.str, f.commands.shape,
            f.commands.tobytes(), f.commands.flags.writeable)


@pytest.mark.parametrize("as_frames", [False, True], ids=["bytes", "zmq.Frame"])
def test_valid_stream_decodes_as_decode_ao_frame_through_layout_changes(as_frames):
    decoder = AOFrameDecoder()
    stream = [message(c) for c in range(5)]
    stream += [message(5, dtype=np.float64), message(6, dtype=np.float64)]  # dtype changes
    stream += [message(7, n=5, a=3), message(8, n=5, a=3)]  # shape changes
    stream += [message(9, telescope="U2", telescope_id=2), message(10)]  # another topic, then back
    stream += [message(11, timestamp_ns=-5)]  # timestamps may be anything int64
    for parts in stream:
        if as_frames:
            parts = [zmq.Frame(p) for p in parts]
        assert outcome(decoder.decode, parts) == outcome(decode_ao_frame, parts)


def test_arrays_are_views_on_the_received_buffers():
    decoder = AOFrameDecoder()
    decoder.decode(message(1))
    parts = [zmq.Frame(p) for p in message(2)]
    frame = decoder.decode(parts)
    assert np.shares_memory(frame.residual_slopes, np.frombuffer(parts[2], dtype=np.uint8))
    assert np.shares_memory(frame.commands, np.frombuffer(parts[3], dtype=np.uint8))


def _mutations(parts: list[bytes]):
    """Named malformations of a valid message, each a different failing check."""
    topic, header, slopes, commands = parts
    yield "negative counter", [topic, header[:8] + (-1).to_bytes(8, "little", signed=True) + header[16:], slopes, commands]
    yield "short slopes", [topic, header, slopes[:-4], commands]
    yield "long commands", [topic, header, slopes, commands + b"\0" * 4]
    yield "extra frame", parts + [b""]
    yield "missing frame", parts[:3]
    yield "two frames", parts[:2]
    yield "bad magic", [topic, b"XXXX" + header[4:], slopes, commands]
    yield "version 2", [topic, header[:4] + b"\x02\x00" + header[6:], slopes, commands]
    yield "other telescope id", [topic, header[:6] + b"\x07\x00" + header[8:], slopes, commands]
    yield "n_arrays 3", [topic, header[:24] + b"\x03" + header[25:], slopes, commands]
    yield "flags set", [topic, header[:25] + b"\x01" + header[26:], slopes, commands]
    yield "dtype code 3", [topic, header[:26] + b"\x03" + header[27:], slopes, commands]
    yield "trailing header byte", [topic, header + b"\0", slopes, commands]
    yield "short header", [topic, header[:-1], slopes, commands]
    yield "other topic", [b"ao/U9", header, slopes, commands]
    yield "bad topic", [b"ao/U 1", header, slopes, commands]
    yield "str part", [topic, header, "slopes", commands]
    yield "int part", [topic, header, slopes, 7]
    yield "tuple", tuple(parts)
    yield "bytearray parts", [bytearray(p) for p in parts]
    yield "memoryview parts", [memoryview(p) for p in parts]
    yield "not a sequence", b"".join(parts)
    yield "empty", []


@pytest.mark.parametrize("name", [name for name, _ in _mutations(message(1))])
def test_each_malformation_after_a_valid_message_gets_the_full_decoders_reason(name):
    mutated = dict(_mutations(message(2)))[name]
    decoder = AOFrameDecoder()
    decoder.decode(message(1))
    assert outcome(decoder.decode, mutated) == outcome(decode_ao_frame, mutated)
    # ... and leaves the decoder able to take the stream up again.
    assert outcome(decoder.decode, message(3)) == outcome(decode_ao_frame, message(3))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(part=st.integers(0, 3), position=st.integers(0, 200), value=st.integers(0, 255),
       cut=st.integers(-3, 3))
def test_random_byte_changes_decode_as_decode_ao_frame(part, position, value, cut):
    decoder = AOFrameDecoder()
    decoder.decode(message(1))
    parts = message(2)
    raw = bytearray(parts[part])
    if raw:
        raw[position % len(raw)] = value
    if cut < 0:
        raw = raw[:cut]
    elif cut > 0:
        raw += bytes(cut)
    parts[part] = bytes(raw)
    assert outcome(decoder.decode, parts) == outcome(decode_ao_frame, parts)


def test_ledger_counts_through_the_stream_decoder_exactly():
    ledger = MessageLedger(AOFrameDecoder().decode)
    good = [message(c) for c in range(1, 6)]
    bad = [message(6)[:3], [b"ao/U1", b"PRXT", b"", b""], message(7)[:2] + [b"", b"", b""]]
    for parts in good[:2] + bad + good[2:]:
        ledger.decode(parts)
    assert (ledger.received, ledger.used, ledger.decoded) == (8, 5, 5)
    assert dict(ledger.dropped) == {"missing frames": 1, "truncated": 1, "extra frames": 1}
    assert ledger.is_exact()
