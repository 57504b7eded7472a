"""Emulated delay-line nodes on a CAN bus (python-can), speaking ``config/prex_actuator.dbc``.

One `CanDelayLineNode` serves several delay lines on one bus, as the plant's stand-in for
the real nodes: it receives ``DL<l>_Setpoint`` and ``DL<l>_Heartbeat`` frames, checks and
decodes them with `drivers.wire.can_frames.SetpointCodec`, runs a
`hil_sim.nodes.delay_line_node.DelayLineNode` per line and answers with ``DL<l>_Status``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import can

from drivers.wire.can_frames import SetpointCodec
from drivers.wire.errors import WireError
from hil_sim.nodes.delay_line_node import NO_TIMESTAMP, DelayLineNodeGroup, NodeStatus

__all__ = ["CanDelayLineNode"]


class CanDelayLineNode(DelayLineNodeGroup):
    """Delay-line nodes behind one CAN bus.

    Parameters
    ----------
    lines : sequence of int
        Delay-line indices served (0-7).
    bus : can.BusABC, optional
        An open bus (kept by the caller: not shut down by `close`). Otherwise one is
        opened from ``interface`` and ``channel``.
    interface, channel : str, optional
        python-can interface and channel, when ``bus`` is not given.
    dbc_path : str or path-like, optional
        DBC file; by default the packaged one.
    bus_options : dict, optional
        Further keyword arguments of ``can.Bus``.
    **node_options
        Keywords of `DelayLineNode`: ``stroke_m``, ``watchdog_s``,
        ``status_period_s``, ``max_step_m``, ``centre_m``.

    Notes
    -----
    Bad frames are counted in `ledger` by the CAN drop reasons of docs/protocol.md
    section 5 and raise ``F_Checksum`` at the line their identifier names (every line
    for an identifier that names none); error frames raise ``F_BusError``. Frames of other
    functions or lines are filtered out by the bus's acceptance filters. The group's
    `receipts` carry `NO_TIMESTAMP` as the command's own time: a CAN setpoint has none.
    """

    def __init__(
        self,
        lines: Sequence[int],
        bus: can.BusABC | None = None,
        *,
        interface: str | None = None,
        channel: str | None = None,
        dbc_path: str | os.PathLike | None = None,
        bus_options: dict[str, Any] | None = None,
        **node_options: Any,
    ) -> None:
        super().__init__(lines, sequence_modulus=256, **node_options)
        self.codec = SetpointCodec(dbc_path)
        missing = [line for line in self.lines if line not in self.codec.lines]
        if missing:
            raise ValueError(f"lines {missing} have no frames in the DBC (it has {self.codec.lines})")
        filters = []
        for line in self.lines:
            for kind in ("Setpoint", "Heartbeat"):
                frame_id = self.codec.db.get_message_by_name(f"DL{line}_{kind}").frame_id
                filters.append({"can_id": frame_id, "can_mask": 0x7FF, "extended": False})
        if bus is None:
            if interface is None or channel is None:
                raise ValueError("CanDelayLineNode needs a bus or both interface and channel")
            self.bus = can.Bus(interface=interface, channel=channel, can_filters=filters, **(bus_options or {}))
            self._owns_bus = True
        else:
            self.bus = bus
            self.bus.set_filters(filters)
            self._owns_bus = False

    def _receive(self, timeout_s: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout=timeout_s)
        except can.CanError:
            self.ledger.drop("receive error")
            for node in self.nodes.values():
                node.on_bus_error()
            return None

    def _dispatch(self, raw: can.Message, now_s: float) -> None:
        if raw.is_error_frame:
            self.ledger.drop("error frame")
            for node in self.nodes.values():
                node.on_bus_error()
            return
        kind = None if raw.is_extended_id else self.codec.frame_kind(raw.arbitration_id)
        try:
            if kind is None:
                raise WireError("unknown id", f"0x{raw.arbitration_id:X}")
            if kind[1] not in self.nodes:
                raise WireError("unknown id", f"0x{raw.arbitration_id:X}: line {kind[1]} not served")
            if kind[0] == "Setpoint":
                frame = self.codec.decode_setpoint(raw.arbitration_id, raw.data)
                self.ledger.use()
                # A CAN setpoint carries no timestamp (8 bytes: setpoint, sequence, command, CRC).
                self._apply_command(self.nodes[frame.line], frame.sequence, frame.setpoint_nm, frame.command,
                                    NO_TIMESTAMP, now_s)
            elif kind[0] == "Heartbeat":
                beat = self.codec.decode_heartbeat(raw.arbitration_id, raw.data)
                self.ledger.use()
                self.nodes[beat.line].on_heartbeat(beat.counter, beat.state, now_s)
            else:
                raise WireError("wrong frame", f"a {kind[0]} frame sent to a node")
        except WireError as exc:
            self.ledger.drop(exc.reason)
            targets = [self.nodes[kind[1]]] if kind is not None and kind[1] in self.nodes else self.nodes.values()
            for node in targets:
                node.on_bad_frame(exc.reason)

    def _send_status(self, status: NodeStatus, now_s: float) -> bool:
        frame = self.codec.encode_status(status.line, status.position_nm, status.sequence_echo, status.faults)
        try:
            self.bus.send(can.Message(arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=False))
        except can.CanError:
            self.nodes[status.line].on_bus_error()
            return False
        return True

    def _close_transport(self) -> None:
        if self._owns_bus:
            self.bus.shutdown()
