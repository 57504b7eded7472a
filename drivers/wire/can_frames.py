"""Delay-line CAN frames (prex-wire 1): encode and decode with the packaged DBC.

The bit layout is ``config/prex_actuator.dbc`` (shipped as ``prex_ctrl.presets``), the
semantics and the checksum are in ``docs/protocol.md`` section 5. Per delay line ``l``
(0-7): ``DL<l>_Setpoint`` (0x200 + l, controller -> node), ``DL<l>_Status`` (0x280 + l,
node -> controller) and ``DL<l>_Heartbeat`` (0x700 + l, controller -> node). The last
byte of every frame is a CRC-8/SAE-J1850 over the 11-bit identifier (2 bytes,
little-endian) and the data bytes before it.

Nothing here touches a bus: the codec turns values into ``(arbitration_id, data)`` pairs
for ``can.Message`` and back; the python-can transport lives in the actuator backend.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from importlib import resources
from typing import Any, NamedTuple

import cantools

from drivers.wire.actuator_states import Command, ControllerState, DelayLineFault
from drivers.wire.protocol import WireError, check_int, decoder_safety_net

__all__ = [
    "DBC_RESOURCE",
    "crc8_sae_j1850",
    "CanFrame",
    "SetpointFrame",
    "DelayLineStatus",
    "Heartbeat",
    "SetpointCodec",
]

DBC_RESOURCE = "prex_actuator.dbc"
_NAME = re.compile(r"^DL(\d+)_(Setpoint|Status|Heartbeat)$")
_FAULT_SIGNALS = (
    "F_StrokeLimit", "F_SlewLimit", "F_BusError", "F_Watchdog",
    "F_Checksum", "F_Sequence", "F_Hold", "F_Drive",
)


def crc8_sae_j1850(data: bytes) -> int:
    """CRC-8/SAE-J1850: poly 0x1D, init 0xFF, no reflection, final XOR 0xFF.

    Parameters
    ----------
    data : bytes
        The bytes to check.

    Returns
    -------
    int
        The CRC, 0-255; ``crc8_sae_j1850(b"123456789") == 0x4B``.
    """
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def _frame_crc(arbitration_id: int, payload: bytes) -> int:
    return crc8_sae_j1850(bytes((arbitration_id & 0xFF, arbitration_id >> 8)) + payload)


class CanFrame(NamedTuple):
    """A CAN frame ready for ``can.Message(arbitration_id=..., data=..., is_extended_id=False)``."""

    arbitration_id: int
    data: bytes


@dataclass(frozen=True)
class SetpointFrame:
    """A decoded setpoint frame.

    Attributes
    ----------
    line : int
        Delay-line index.
    setpoint_nm : int
        Commanded optical path, nm.
    sequence : int
        Low 8 bits of the controller's sequence counter.
    command : Command
        Track, hold or safe.
    """

    line: int
    setpoint_nm: int
    sequence: int
    command: Command


@dataclass(frozen=True)
class DelayLineStatus:
    """A decoded status frame.

    Attributes
    ----------
    line : int
        Delay-line index.
    position_nm : int
        Measured optical path (metrology readback), nm.
    sequence_echo : int
        Low 8 bits of the sequence of the last setpoint applied.
    faults : DelayLineFault
        Active fault bits.
    """

    line: int
    position_nm: int
    sequence_echo: int
    faults: DelayLineFault


@dataclass(frozen=True)
class Heartbeat:
    """A decoded controller heartbeat: rolling counter (8 bit) and controller state."""

    line: int
    counter: int
    state: ControllerState


class SetpointCodec:
    """Encode and decode the delay-line CAN frames of the DBC, checksum included.

    Parameters
    ----------
    dbc_path : str or path-like, optional
        DBC file to use; by default the packaged ``prex_ctrl.presets/prex_actuator.dbc``
        (read through `importlib.resources`, so an installed copy works).

    Notes
    -----
    Encoders raise `ValueError` for values the DBC cannot carry (never wrapped); decoders
    raise `WireError` with a reason (``"unknown id"``, ``"wrong frame"``, ``"wrong length"``,
    ``"checksum"``, ``"bad value"``, ``"not bytes"``) and nothing else.
    """

    def __init__(self, dbc_path: str | os.PathLike | None = None) -> None:
        if dbc_path is None:
            text = resources.files("prex_ctrl.presets").joinpath(DBC_RESOURCE).read_text("utf-8")
            self.db = cantools.database.load_string(text, database_format="dbc")
        else:
            self.db = cantools.database.load_file(os.fspath(dbc_path))
        self._ids: dict[tuple[str, int], Any] = {}
        self._by_id: dict[int, tuple[str, int, Any]] = {}
        for message in self.db.messages:
            match = _NAME.match(message.name)
            if not match:
                continue
            checksum = message.get_signal_by_name("Checksum")
            if checksum.start != 8 * (message.length - 1) or checksum.length != 8:
                raise ValueError(f"{message.name}: Checksum must be the last byte")
            kind, line = match.group(2), int(match.group(1))
            self._ids[(kind, line)] = message
            self._by_id[message.frame_id] = (kind, line, message)
        self.lines = sorted({line for _, line in self._ids})
        sp = self._message("Setpoint", self.lines[0]).get_signal_by_name("Setpoint_nm")
        #: Setpoint range the DBC can carry, nm.
        self.setpoint_range_nm = (int(sp.minimum), int(sp.maximum))

    # ------------------------------------------------------------------ helpers

    def _message(self, kind: str, line: int) -> Any:
        try:
            return self._ids[(kind, int(line))]
        except KeyError:
            raise ValueError(f"no {kind} frame for delay line {line} in the DBC") from None

    def _encode(self, message: Any, values: dict[str, int]) -> CanFrame:
        try:
            data = message.encode({**values, "Checksum": 0}, strict=True)
        except cantools.database.EncodeError as exc:
            raise ValueError(str(exc)) from None
        data = bytes(data[:-1]) + bytes((_frame_crc(message.frame_id, bytes(data[:-1])),))
        return CanFrame(message.frame_id, data)

    def _decode(self, arbitration_id: Any, data: Any, kind: str) -> tuple[int, dict[str, Any]]:
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise WireError("not bytes", type(data).__name__)
        raw = bytes(data)
        if not isinstance(arbitration_id, int) or arbitration_id not in self._by_id:
            raise WireError("unknown id", repr(arbitration_id))
        got_kind, line, message = self._by_id[arbitration_id]
        if got_kind != kind:
            raise WireError("wrong frame", f"{message.name} is not a {kind} frame")
        if len(raw) != message.length:
            raise WireError("wrong length", f"{message.name}: {len(raw)} != {message.length}")
        if raw[-1] != _frame_crc(arbitration_id, raw[:-1]):
            raise WireError("checksum", message.name)
        try:
            values = message.decode(raw, decode_choices=False, scaling=False)
        except Exception as exc:  # cantools DecodeError and friends
            raise WireError("bad value", f"{message.name}: {exc}") from None
        return line, values

    # ------------------------------------------------------------------ setpoint

    def encode_setpoint(
        self, line: int, setpoint_nm: int, sequence: int, command: Command = Command.TRACK
    ) -> CanFrame:
        """Encode a setpoint frame.

        Parameters
        ----------
        line : int
            Delay-line index (0-7).
        setpoint_nm : int
            Commanded optical path, integer nm (the DBC signal ``Setpoint_nm``).
        sequence : int
            Controller sequence counter (>= 0); its low 8 bits are sent.
        command : Command
            Track (default), hold or safe.

        Returns
        -------
        CanFrame
            ``(arbitration_id, data)``, 8 data bytes, checksum in the last.

        Raises
        ------
        ValueError
            Unknown line, a setpoint that is not an integer or outside the DBC's 40-bit
            range, negative sequence, unknown command.
        """
        low, high = self.setpoint_range_nm
        nm = check_int(setpoint_nm, "setpoint_nm", low, high)
        if int(sequence) < 0:
            raise ValueError(f"sequence {sequence} is negative")
        return self._encode(
            self._message("Setpoint", line),
            {"Setpoint_nm": nm, "Sequence": int(sequence) & 0xFF, "Command": int(Command(command))},
        )

    @decoder_safety_net
    def decode_setpoint(self, arbitration_id: int, data: bytes) -> SetpointFrame:
        """Decode a setpoint frame (checksum checked); `WireError` on any malformed frame."""
        line, v = self._decode(arbitration_id, data, "Setpoint")
        if v["Command"] not in Command._value2member_map_:
            raise WireError("bad value", f"command {v['Command']}")
        return SetpointFrame(line, int(v["Setpoint_nm"]), int(v["Sequence"]), Command(v["Command"]))

    # ------------------------------------------------------------------ status

    def encode_status(
        self, line: int, position_nm: int, sequence_echo: int, faults: DelayLineFault = DelayLineFault.NONE
    ) -> CanFrame:
        """Encode a status frame (as a node or its emulator sends it).

        Parameters
        ----------
        line : int
            Delay-line index.
        position_nm : int
            Measured optical path, integer nm (the DBC signal ``Position_nm``).
        sequence_echo : int
            Sequence of the last applied setpoint (low 8 bits sent).
        faults : DelayLineFault
            Active fault bits.

        Raises
        ------
        ValueError
            Unknown line, a position that is not an integer or outside the DBC's range.
        """
        message = self._message("Status", line)
        signal = message.get_signal_by_name("Position_nm")
        nm = check_int(position_nm, "position_nm", int(signal.minimum), int(signal.maximum))
        bits = int(DelayLineFault(faults))
        values = {"Position_nm": nm, "SequenceEcho": int(sequence_echo) & 0xFF}
        values.update({name: (bits >> i) & 1 for i, name in enumerate(_FAULT_SIGNALS)})
        return self._encode(message, values)

    @decoder_safety_net
    def decode_status(self, arbitration_id: int, data: bytes) -> DelayLineStatus:
        """Decode a status frame (checksum checked).

        Parameters
        ----------
        arbitration_id : int
            11-bit CAN identifier.
        data : bytes
            The frame's data bytes.

        Returns
        -------
        DelayLineStatus

        Raises
        ------
        WireError
            On any malformed frame, with its reason; never any other exception.
        """
        line, v = self._decode(arbitration_id, data, "Status")
        bits = sum(int(v[name]) << i for i, name in enumerate(_FAULT_SIGNALS))
        return DelayLineStatus(line, int(v["Position_nm"]), int(v["SequenceEcho"]), DelayLineFault(bits))

    # ------------------------------------------------------------------ heartbeat

    def encode_heartbeat(
        self, line: int, counter: int, state: ControllerState = ControllerState.RUNNING
    ) -> CanFrame:
        """Encode a controller heartbeat to one line (rolling counter, low 8 bits sent)."""
        return self._encode(
            self._message("Heartbeat", line),
            {"Counter": int(counter) & 0xFF, "State": int(ControllerState(state))},
        )

    @decoder_safety_net
    def decode_heartbeat(self, arbitration_id: int, data: bytes) -> Heartbeat:
        """Decode a heartbeat (checksum checked); `WireError` on any malformed frame."""
        line, v = self._decode(arbitration_id, data, "Heartbeat")
        if v["State"] not in ControllerState._value2member_map_:
            raise WireError("bad value", f"state {v['State']}")
        return Heartbeat(line, int(v["Counter"]), ControllerState(v["State"]))

    def frame_kind(self, arbitration_id: int) -> tuple[str, int] | None:
        """``("Setpoint" | "Status" | "Heartbeat", line)`` for a known id, else None."""
        entry = self._by_id.get(arbitration_id) if isinstance(arbitration_id, int) else None
        return None if entry is None else entry[:2]
