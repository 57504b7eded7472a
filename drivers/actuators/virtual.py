"""In-memory twin of a piston-actuator link: setpoints applied at once, status generated.

The virtual backend has the interface and the policy of the real ones (it is an
`ActuatorBackend`), so the controller and its tests run without a bus or a socket.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from drivers.wire.actuator_states import Command, ControllerState, DelayLineFault
from drivers.actuators.base import ActuatorBackend, ActuatorStatus

__all__ = ["VirtualActuator"]


class VirtualActuator(ActuatorBackend):
    """A delay-line link that exists only in memory.

    Each transmitted setpoint is applied immediately to an internal position per line
    (track), or leaves it where it is (hold, safe), and queues a status for `poll_status`
    with the full uint32 sequence echo and ``F_Hold`` while holding; every poll also
    reports each line's present status, standing in for the nodes' periodic status.

    What it does not model: latency and jitter, the delay line's dynamics (the position
    *is* the setpoint), metrology noise, bus errors or lost messages, checksums, the
    node's own watchdog, stroke and slew limits and sequence checks (only the backend's
    limits apply), and drive faults. Use the emulated nodes in `hil_sim` over CAN or
    ZeroMQ for those.

    Parameters
    ----------
    lines : sequence of int
        Delay-line indices (0-7).
    target : callable, optional
        Called as ``target(line, position_m)`` whenever a line's position changes, e.g. to
        command a HIL plant's delay line.
    **limits
        ``stroke_m``, ``max_step_m`` and the other keywords of `ActuatorBackend`.

    Attributes
    ----------
    silent : bool
        When True, no status is generated (an actuator that stopped answering).
    """

    def __init__(
        self,
        lines: Sequence[int],
        *,
        target: Callable[[int, float], Any] | None = None,
        stroke_m: ArrayLike,
        max_step_m: ArrayLike,
        **limits: Any,
    ) -> None:
        super().__init__(lines, stroke_m=stroke_m, max_step_m=max_step_m, **limits)
        self._target = target
        self._position_nm = {line: int(nm) for line, nm in zip(self.lines, self._last_nm)}
        self._mode = {line: Command.HOLD for line in self.lines}
        self._echo = {line: 0 for line in self.lines}
        self._queue: deque[ActuatorStatus] = deque()
        self.silent = False
        self._refreshed = False
        self.heartbeat_state: ControllerState | None = None

    @property
    def positions_m(self) -> NDArray[np.float64]:
        """Present position of each line, m, in the order of `lines`."""
        return np.array([self._position_nm[line] for line in self.lines], dtype=np.float64) * 1e-9

    @property
    def modes(self) -> dict[int, Command]:
        """Last command each line received (track, hold or safe)."""
        return dict(self._mode)

    def _transmit_setpoint(
        self, line: int, sequence: int, setpoint_nm: int, command: Command, timestamp_ns: int
    ) -> None:
        self._mode[line] = command
        self._echo[line] = sequence
        if command == Command.TRACK and setpoint_nm != self._position_nm[line]:
            self._position_nm[line] = setpoint_nm
            if self._target is not None:
                self._target(line, setpoint_nm * 1e-9)
        if not self.silent:
            faults = DelayLineFault.NONE if command == Command.TRACK else DelayLineFault.HOLD
            self._queue.append(
                ActuatorStatus(line, sequence, self._position_nm[line] * 1e-9, faults, timestamp_ns))

    def _transmit_heartbeat(self, line: int, counter: int, state: ControllerState) -> None:
        self.heartbeat_state = state

    def _receive_status(self, timeout_s: float) -> ActuatorStatus | None:
        # Stands in for the nodes' periodic status: each poll ends with every line's present one.
        if not self._queue and not self._refreshed and not self.silent:
            self._refreshed = True
            for line in self.lines:
                faults = DelayLineFault.NONE if self._mode[line] == Command.TRACK else DelayLineFault.HOLD
                self._queue.append(
                    ActuatorStatus(line, self._echo[line], self._position_nm[line] * 1e-9, faults, None))
        if self._queue:
            return self._queue.popleft()
        self._refreshed = False
        return None

    def _decode_status(self, raw: ActuatorStatus) -> ActuatorStatus:
        return raw

    def _close_transport(self) -> None:
        self._queue.clear()
