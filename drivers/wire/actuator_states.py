"""The delay-line commands, controller states and fault bits: the same values on every link.

The values are those of docs/protocol.md sections 3-5: a command byte (track, hold, safe),
the controller state of the CAN heartbeat, and the eight fault bits of a status. They belong
to no transport: the ZeroMQ codec (`drivers.wire.actuator`), the CAN codec
(`drivers.wire.can_frames`), the actuator backends and the emulated nodes all import them
from here.
"""

from __future__ import annotations

import enum

__all__ = ["Command", "ControllerState", "DelayLineFault"]


class Command(enum.IntEnum):
    """Setpoint command: track the setpoint, hold the position, go to the safe state."""

    TRACK = 0
    HOLD = 1
    SAFE = 2


class ControllerState(enum.IntEnum):
    """Heartbeat state of the controller."""

    RUNNING = 0
    HOLD = 1
    SHUTDOWN = 2


class DelayLineFault(enum.IntFlag):
    """Fault bits of a status (bit n: CAN DBC bit 48 + n, ZeroMQ ``faults`` bit n)."""

    NONE = 0
    STROKE_LIMIT = 1 << 0
    SLEW_LIMIT = 1 << 1
    BUS_ERROR = 1 << 2
    WATCHDOG = 1 << 3
    CHECKSUM = 1 << 4
    SEQUENCE = 1 << 5
    HOLD = 1 << 6
    DRIVE = 1 << 7
