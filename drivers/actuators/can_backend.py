"""Piston-actuator backend on CAN (python-can): the frames of ``config/prex_actuator.dbc``.

Setpoints and heartbeats are encoded with `drivers.wire.can_frames.SetpointCodec`
(checksum included) and sent on a python-can bus; status frames of the backend's lines are
received through acceptance filters and decoded by the same codec. Section 5 of
``docs/protocol.md`` is the contract.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import can

from drivers.wire.actuator_states import Command, ControllerState
from drivers.wire.can_frames import SetpointCodec
from drivers.actuators.base import ActuatorBackend, ActuatorStatus, ActuatorTransportError
from drivers.wire.errors import WireError

__all__ = ["CanActuator"]

_STATUS_BASE = 0x280


class CanActuator(ActuatorBackend):
    """Delay lines on a CAN bus.

    Parameters
    ----------
    lines : sequence of int
        Delay-line indices (0-7); line ``l`` uses ids 0x200 + l, 0x280 + l, 0x700 + l.
    interface : str, default "virtual"
        python-can interface name (``"socketcan"``, ``"virtual"``, ``"zmq_ipc"``, ...).
    channel : str, default "prex"
        python-can channel (``"can0"``, a virtual bus name, a ``zmq_ipc`` bus name or directory, ...).
    bitrate : int, optional
        Bus bitrate, bit/s, for interfaces that set it.
    dbc_path : str or path-like, optional
        DBC file; by default the packaged ``prex_actuator.dbc``.
    bus : can.BusABC, optional
        An open bus to use instead of opening one; the caller keeps ownership (it is not
        shut down by `close`). Its filters are replaced by the backend's.
    bus_options : dict, optional
        Further keyword arguments of ``can.Bus``.
    send_timeout_s : float, default 0.001
        Longest wait for room in the transmit queue per frame, s.
    **limits
        ``stroke_m``, ``max_step_m`` and the other keywords of `ActuatorBackend`.

    Notes
    -----
    ``can.CanError`` (and so ``can.CanOperationError``) on send becomes an
    `ActuatorTransportError`, which the base class retries and then answers with the safe
    state. Error frames on receipt are counted as ``"error frame"`` in the status ledger.
    """

    echo_mask = 0xFF  # the status frame's SequenceEcho is the low byte

    def __init__(
        self,
        lines: Sequence[int],
        *,
        interface: str = "virtual",
        channel: str = "prex",
        bitrate: int | None = None,
        dbc_path: str | os.PathLike | None = None,
        bus: can.BusABC | None = None,
        bus_options: dict[str, Any] | None = None,
        send_timeout_s: float = 0.001,
        **limits: Any,
    ) -> None:
        super().__init__(lines, **limits)
        self.codec = SetpointCodec(dbc_path)
        missing = [line for line in self.lines if line not in self.codec.lines]
        if missing:
            raise ValueError(f"lines {missing} have no frames in the DBC (it has {self.codec.lines})")
        self.send_timeout_s = float(send_timeout_s)
        filters = [{"can_id": _STATUS_BASE + line, "can_mask": 0x7FF, "extended": False} for line in self.lines]
        if bus is None:
            options = dict(bus_options or {})
            if bitrate is not None:
                options["bitrate"] = int(bitrate)
            self.bus = can.Bus(interface=interface, channel=channel, can_filters=filters, **options)
            self._owns_bus = True
        else:
            self.bus = bus
            self.bus.set_filters(filters)
            self._owns_bus = False

    def _send(self, arbitration_id: int, data: bytes) -> None:
        message = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
        try:
            self.bus.send(message, timeout=self.send_timeout_s)
        except can.CanError as exc:
            raise ActuatorTransportError(f"CAN send of id 0x{arbitration_id:03X} failed: {exc}") from exc

    def _transmit_setpoint(
        self, line: int, sequence: int, setpoint_nm: int, command: Command, timestamp_ns: int
    ) -> None:
        frame = self.codec.encode_setpoint(line, setpoint_nm, sequence, command)
        self._send(frame.arbitration_id, frame.data)

    def _transmit_heartbeat(self, line: int, counter: int, state: ControllerState) -> None:
        frame = self.codec.encode_heartbeat(line, counter, state)
        self._send(frame.arbitration_id, frame.data)

    def _receive_status(self, timeout_s: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout=timeout_s)
        except can.CanError:
            self.ledger.drop("receive error")
            return None

    def _decode_status(self, raw: can.Message) -> ActuatorStatus:
        if raw.is_error_frame:
            raise WireError("error frame", "CAN error frame")
        if raw.is_extended_id or raw.is_remote_frame:
            raise WireError("unknown id", f"0x{raw.arbitration_id:X} (extended or remote)")
        status = self.codec.decode_status(raw.arbitration_id, raw.data)
        return ActuatorStatus(status.line, status.sequence_echo, status.position_nm * 1e-9, status.faults, None)

    def _close_transport(self) -> None:
        if self._owns_bus:
            self.bus.shutdown()
