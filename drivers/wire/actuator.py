"""Delay-line commands and status on ZeroMQ (prex-wire 1): encode and decode one message.

The contract is ``docs/protocol.md`` sections 3 and 4. A command travels as two ZeroMQ
frames ``[b"dl/<line>", payload]`` with the 29-byte payload ``"<4sHHIqqB"`` (magic
``b"PRXA"``, version, line, uint32 sequence, int64 timestamp in ns, int64 setpoint in nm,
uint8 command); a status as ``[b"dls/<line>", payload]`` with the 30-byte payload
``"<4sHHIqqH"`` (magic ``b"PRXD"``, version, line, sequence of the last applied command,
timestamp in ns, position in nm, uint16 fault bits). Setpoints and positions are integers,
so no NaN or infinity can travel.

Decoders follow "Receiver obligations": checks in the documented order, the first failing
one gives the `WireError` reason, and nothing but `WireError` escapes. Nothing here opens a
socket: the transports are the ZeroMQ actuator backend and the emulated node.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from drivers.wire.actuator_states import Command, DelayLineFault
from drivers.wire.protocol import (
    VERSION,
    WireError,
    as_bytes,
    check_int,
    check_version,
    decoder_safety_net,
    require_parts,
)

__all__ = [
    "COMMAND_MAGIC",
    "STATUS_MAGIC",
    "VERSION",
    "MAX_LINE",
    "CommandMessage",
    "StatusMessage",
    "command_topic",
    "status_topic",
    "encode_command",
    "decode_command",
    "encode_status",
    "decode_status",
    "decode_status_fields",
]

COMMAND_MAGIC = b"PRXA"
STATUS_MAGIC = b"PRXD"
#: Highest delay-line index: the same indices as on CAN (the identifier's low nibble, 0-7).
MAX_LINE = 7

_COMMAND = struct.Struct("<4sHHIqqB")  # magic, version, line, sequence, t_ns, setpoint_nm, command
_STATUS = struct.Struct("<4sHHIqqH")  # magic, version, line, sequence, t_ns, position_nm, faults
_VERSION_BYTES = struct.pack("<H", VERSION)
_PARTS = 2
_FAULT_BITS = 0xFF  # bits 8-15 of `faults` are reserved: sent as 0, ignored on receipt
_INT64 = (-(2**63), 2**63 - 1)
#: Fault bits 0-7 -> DelayLineFault: a lookup instead of an enum call per status.
_FAULTS = tuple(DelayLineFault(bits) for bits in range(_FAULT_BITS + 1))
_COMMAND_TOPICS = tuple(b"dl/%d" % line for line in range(MAX_LINE + 1))
_STATUS_TOPICS = tuple(b"dls/%d" % line for line in range(MAX_LINE + 1))
# Topic -> line, for the decoders' fast path: exactly the spellings the topic check accepts.
_LINE_OF_TOPIC = {b"dl/": {t: i for i, t in enumerate(_COMMAND_TOPICS)},
                  b"dls/": {t: i for i, t in enumerate(_STATUS_TOPICS)}}


@dataclass(frozen=True)
class CommandMessage:
    """One decoded delay-line command (docs/protocol.md section 3).

    Attributes
    ----------
    line : int
        Delay-line index, 0-7.
    sequence : int
        Controller sequence counter, uint32 (+1 per command, wraps).
    timestamp_ns : int
        When the command was computed, ns since the Unix epoch.
    setpoint_nm : int
        Commanded optical path, nm.
    command : Command
        Track, hold or safe.
    """

    line: int
    sequence: int
    timestamp_ns: int
    setpoint_nm: int
    command: Command


@dataclass(frozen=True)
class StatusMessage:
    """One decoded delay-line status (docs/protocol.md section 4).

    Attributes
    ----------
    line : int
        Delay-line index, 0-7.
    sequence : int
        Sequence of the last command applied, uint32.
    timestamp_ns : int
        Node time of the readback, ns since the Unix epoch.
    position_nm : int
        Measured optical path (metrology), nm.
    faults : DelayLineFault
        Active fault bits (the reserved bits 8-15 are dropped).
    """

    line: int
    sequence: int
    timestamp_ns: int
    position_nm: int
    faults: DelayLineFault


def command_topic(line: int) -> bytes:
    """ZeroMQ topic of the commands to ``line``: ``b"dl/<line>"``."""
    return b"dl/%d" % _check_line(line)


def status_topic(line: int) -> bytes:
    """ZeroMQ topic of the status of ``line``: ``b"dls/<line>"``."""
    return b"dls/%d" % _check_line(line)


# ---------------------------------------------------------------------------- encoders


def _check_line(line: int) -> int:
    if isinstance(line, bool) or not isinstance(line, int) or not 0 <= line <= MAX_LINE:
        raise ValueError(f"delay-line index must be an integer 0-{MAX_LINE}, got {line!r}")
    return line


def encode_command(
    line: int, sequence: int, timestamp_ns: int, setpoint_nm: int, command: Command = Command.TRACK
) -> list[bytes]:
    """Encode one delay-line command.

    Parameters
    ----------
    line : int
        Delay-line index, 0-7.
    sequence : int
        Sequence counter, 0 to 2**32 - 1 (the caller wraps it).
    timestamp_ns : int
        When the command was computed, ns since the Unix epoch (int64).
    setpoint_nm : int
        Commanded optical path, integer nm (int64).
    command : Command
        Track (default), hold or safe.

    Returns
    -------
    list of bytes
        ``[b"dl/<line>", payload]`` for ``zmq.Socket.send_multipart``.

    Raises
    ------
    ValueError
        For a value the layout cannot carry (never wrapped or truncated).
    """
    # Fast path for what the actuator backend passes (plain ints and a Command member):
    # struct refuses any field outside its range (uint32, int64), the same bounds as the
    # checks below, which then run to name the field.
    if (type(line) is int and type(sequence) is int and type(timestamp_ns) is int
            and type(setpoint_nm) is int and type(command) is Command and 0 <= line <= MAX_LINE):
        try:
            return [_COMMAND_TOPICS[line], _COMMAND.pack(
                COMMAND_MAGIC, VERSION, line, sequence, timestamp_ns, setpoint_nm, command)]
        except struct.error:
            pass
    line = _check_line(line)
    sequence = check_int(sequence, "sequence", 0, 2**32 - 1)
    timestamp_ns = check_int(timestamp_ns, "timestamp_ns", *_INT64)
    setpoint_nm = check_int(setpoint_nm, "setpoint_nm", *_INT64)
    try:
        code = int(Command(command))
    except ValueError:
        raise ValueError(f"command must be 0 (track), 1 (hold) or 2 (safe), got {command!r}") from None
    payload = _COMMAND.pack(COMMAND_MAGIC, VERSION, line, sequence, timestamp_ns, setpoint_nm, code)
    return [command_topic(line), payload]


def encode_status(
    line: int, sequence: int, timestamp_ns: int, position_nm: int, faults: DelayLineFault = DelayLineFault.NONE
) -> list[bytes]:
    """Encode one delay-line status.

    Parameters
    ----------
    line : int
        Delay-line index, 0-7.
    sequence : int
        Sequence of the last command applied, 0 to 2**32 - 1.
    timestamp_ns : int
        Node time of the readback, ns since the Unix epoch (int64).
    position_nm : int
        Measured optical path, integer nm (int64).
    faults : DelayLineFault
        Active fault bits (bits 0-7).

    Returns
    -------
    list of bytes
        ``[b"dls/<line>", payload]``.

    Raises
    ------
    ValueError
        For a value the layout cannot carry, or fault bits outside 0-7.
    """
    # Fast path as in `encode_command`; a DelayLineFault member's bits are checked here.
    if (type(line) is int and type(sequence) is int and type(timestamp_ns) is int
            and type(position_nm) is int and type(faults) is DelayLineFault
            and 0 <= line <= MAX_LINE and 0 <= faults <= _FAULT_BITS):
        try:
            return [_STATUS_TOPICS[line], _STATUS.pack(
                STATUS_MAGIC, VERSION, line, sequence, timestamp_ns, position_nm, faults)]
        except struct.error:
            pass
    line = _check_line(line)
    sequence = check_int(sequence, "sequence", 0, 2**32 - 1)
    timestamp_ns = check_int(timestamp_ns, "timestamp_ns", *_INT64)
    position_nm = check_int(position_nm, "position_nm", *_INT64)
    bits = check_int(int(faults), "faults", 0, _FAULT_BITS)
    payload = _STATUS.pack(STATUS_MAGIC, VERSION, line, sequence, timestamp_ns, position_nm, bits)
    return [status_topic(line), payload]


# ---------------------------------------------------------------------------- decoders


def _decode(parts: Sequence[Any], prefix: bytes, magic: bytes, layout: struct.Struct) -> tuple:
    """Checks shared by both messages, in the documented order; the unpacked payload."""
    # Fast path: two bytes parts, a known topic, a payload of the exact size with magic and
    # version 1, and the payload's line equal to the topic's pass every check below.
    if type(parts) is list and len(parts) == _PARTS:
        topic, payload = parts
        if type(topic) is bytes and type(payload) is bytes and len(payload) == layout.size:
            line = _LINE_OF_TOPIC[prefix].get(topic)
            if line is not None and payload.startswith(magic) and payload[4:6] == _VERSION_BYTES:
                fields = layout.unpack(payload)
                if fields[2] == line:
                    return fields
    require_parts(parts)
    raw = [as_bytes(p) for p in parts]
    if len(raw) < _PARTS:
        raise WireError("missing frames", f"{len(raw)} of {_PARTS}")
    topic, payload = raw[0], raw[1]
    name = topic[len(prefix):]
    # Decimal line index, no sign, no leading zeros: one spelling per line.
    if (not topic.startswith(prefix) or not name.isdigit() or not name.isascii()
            or (len(name) > 1 and name[:1] == b"0")):
        raise WireError("bad topic", repr(topic[:40]))
    check_version(payload, magic)
    if len(raw) > _PARTS:
        raise WireError("extra frames", f"{len(raw)} of {_PARTS}")
    if len(payload) < layout.size:
        raise WireError("truncated", f"payload {len(payload)} bytes < {layout.size}")
    if len(payload) > layout.size:
        raise WireError("bad header", f"{len(payload) - layout.size} trailing payload bytes")
    fields = layout.unpack(payload)
    line = fields[2]
    if line > MAX_LINE:
        raise WireError("bad value", f"line {line} > {MAX_LINE}")
    if int(name) != line:
        raise WireError("bad topic", f"topic {topic!r} for line {line}")
    return fields


@decoder_safety_net
def decode_command(parts: Sequence[Any]) -> CommandMessage:
    """Decode one delay-line command message.

    Checks, in order (docs/protocol.md, "Receiver obligations"): byte buffers (``not
    bytes``); at least 2 frames (``missing frames``); topic ``dl/<decimal line>`` (``bad
    topic``); payload long enough for magic and version (``truncated``); magic ``PRXA``
    (``bad magic``); version 1 (``unknown version``); exactly 2 frames (``extra frames``);
    payload of exactly 29 bytes (``truncated`` / ``bad header``); line 0-7 and command in
    {0, 1, 2} (``bad value``); topic's line equal to the payload's (``bad topic``).

    Parameters
    ----------
    parts : sequence of bytes-like or zmq.Frame
        The received multipart message.

    Returns
    -------
    CommandMessage

    Raises
    ------
    WireError
        On any malformed input, with its ``reason``; never any other exception.
    """
    _, _, line, sequence, t_ns, setpoint_nm, code = _decode(parts, b"dl/", COMMAND_MAGIC, _COMMAND)
    if code not in Command._value2member_map_:
        raise WireError("bad value", f"command {code}")
    return CommandMessage(line, sequence, t_ns, setpoint_nm, Command(code))


def decode_status(parts: Sequence[Any]) -> StatusMessage:
    """Decode one delay-line status message.

    The checks are those of `decode_command` with topic ``dls/<line>``, magic ``PRXD`` and
    a 30-byte payload; the reserved fault bits 8-15 are ignored (protocol: "reserved fields
    are sent as zero and ignored on receipt").

    Raises
    ------
    WireError
        On any malformed input, with its ``reason``; never any other exception.
    """
    return StatusMessage(*decode_status_fields(parts))


@decoder_safety_net
def decode_status_fields(parts: Sequence[Any]) -> tuple[int, int, int, int, DelayLineFault]:
    """`decode_status` without the `StatusMessage`: for a receiver that builds its own record.

    Returns
    -------
    tuple
        ``(line, sequence, timestamp_ns, position_nm, faults)``, the fields of
        `StatusMessage` in its order.

    Raises
    ------
    WireError
        On any malformed input, with its ``reason``; never any other exception.
    """
    _, _, line, sequence, t_ns, position_nm, bits = _decode(parts, b"dls/", STATUS_MAGIC, _STATUS)
    return line, sequence, t_ns, position_nm, _FAULTS[bits & _FAULT_BITS]
