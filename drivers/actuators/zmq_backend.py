"""Piston-actuator backend on ZeroMQ: ``dl/<line>`` commands out, ``dls/<line>`` status in.

The messages are those of `drivers.wire.actuator` (docs/protocol.md sections 3-4). The
node binds its command SUB and its status PUB ("Who binds"); this backend connects to both.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import zmq

from drivers.wire.actuator_states import Command, ControllerState
from drivers.wire.actuator import decode_status_fields, encode_command, status_topic
from drivers.actuators.base import ActuatorBackend, ActuatorStatus, ActuatorTransportError

__all__ = ["ZmqActuator"]

# Plain ints: pyzmq's flag constants are IntFlag members, whose arithmetic runs in Python.
_NOBLOCK = int(zmq.NOBLOCK)
_SNDMORE_NOBLOCK = int(zmq.SNDMORE) | _NOBLOCK
_EVENTS = int(zmq.EVENTS)
_POLLIN = int(zmq.POLLIN)

class ZmqActuator(ActuatorBackend):
    """Delay lines behind ZeroMQ PUB/SUB.

    Parameters
    ----------
    lines : sequence of int
        Delay-line indices (0-7).
    command_endpoint : str
        The node's command SUB endpoint, e.g. ``"tcp://dl-node:5601"`` or ``"ipc:///run/prex/dl"``.
    status_endpoint : str
        The node's status PUB endpoint.
    security : object, optional
        Link security (CURVE keys) handed to ``drivers.zmq_security.secure_client`` for
        each socket before it connects. None means a plain socket: the caller has checked
        that the endpoint is loopback or ipc and that the config allows it.
    context : zmq.Context, optional
        ZeroMQ context; by default the process-wide instance.
    send_hwm : int, default 1000
        Outgoing high-water mark, messages: past it a send fails (no silent drop).
    linger_s : float, default 0.2
        How long `close` waits for queued commands (the final hold) to leave, s.
    **limits
        ``stroke_m``, ``max_step_m`` and the other keywords of `ActuatorBackend`.

    Notes
    -----
    Commands go out on a PUB socket with ``XPUB_NODROP``, so a full queue raises
    ``zmq.Again`` (an `ActuatorTransportError`, retried by the base) instead of dropping
    silently. ZeroMQ's slow-joiner rule drops what is published before the node's
    subscription arrives: `ActuatorBackend.in_sync` tells when every line has echoed the
    last command (send holds until it does).
    ZeroMQ carries no heartbeat; the node's watchdog is fed by the commands.
    """

    def __init__(
        self,
        lines: Sequence[int],
        *,
        command_endpoint: str,
        status_endpoint: str,
        security: Any = None,
        context: zmq.Context | None = None,
        send_hwm: int = 1000,
        linger_s: float = 0.2,
        **limits: Any,
    ) -> None:
        super().__init__(lines, **limits)
        self.command_endpoint = str(command_endpoint)
        self.status_endpoint = str(status_endpoint)
        self._context = context or zmq.Context.instance()
        self._pub = self._context.socket(zmq.PUB)
        self._sub = self._context.socket(zmq.SUB)
        try:
            for sock in (self._pub, self._sub):
                sock.setsockopt(zmq.LINGER, max(0, int(round(float(linger_s) * 1000))))
            self._pub.setsockopt(zmq.SNDHWM, int(send_hwm))
            self._pub.setsockopt(zmq.XPUB_NODROP, 1)
            if security is not None:
                from drivers.zmq_security import secure_client  # lazy: optional collaborator

                secure_client(self._pub, self.command_endpoint, security)
                secure_client(self._sub, self.status_endpoint, security)
            for line in self.lines:
                self._sub.setsockopt(zmq.SUBSCRIBE, status_topic(line))
            self._pub.connect(self.command_endpoint)
            self._sub.connect(self.status_endpoint)
        except Exception:
            self._pub.close(0)
            self._sub.close(0)
            raise

    def _transmit_setpoint(
        self, line: int, sequence: int, setpoint_nm: int, command: Command, timestamp_ns: int
    ) -> None:
        topic, payload = encode_command(line, sequence, timestamp_ns, setpoint_nm, command)
        # Two direct sends: what send_multipart does, without its per-part Python checks.
        # Copying sends: for 29 bytes a copy is cheaper than a zero-copy Frame. Under
        # XPUB_NODROP a refusal (zmq.Again) comes at the first part: the pipes count whole
        # messages against the high-water mark, so a message is never left half sent.
        pub = self._pub
        try:
            pub.send(topic, _SNDMORE_NOBLOCK)
            pub.send(payload, _NOBLOCK)
        except zmq.Again as exc:
            raise ActuatorTransportError(f"ZeroMQ send to line {line} would block (queue full)") from exc
        except zmq.ZMQError as exc:
            raise ActuatorTransportError(f"ZeroMQ send to line {line} failed: {exc}") from exc

    def _transmit_heartbeat(self, line: int, counter: int, state: ControllerState) -> None:
        return None  # no heartbeat on ZeroMQ: the commands feed the node's watchdog

    def _receive_status(self, timeout_s: float) -> list[bytes] | None:
        sub = self._sub
        try:
            if timeout_s > 0:
                if not sub.poll(int(math.ceil(timeout_s * 1000)), _POLLIN):
                    return None
            elif not sub.getsockopt(_EVENTS) & _POLLIN:
                # Every drain ends on an empty queue: asking costs less than the raised Again.
                return None
            # recv_multipart, but reading "more" from the received Frame instead of asking
            # the socket for RCVMORE after each part; the parts of a message come together.
            frame = sub.recv(_NOBLOCK, copy=False)
            parts = [frame.bytes]
            while frame.more:
                frame = sub.recv(_NOBLOCK, copy=False)
                parts.append(frame.bytes)
            return parts
        except zmq.Again:
            return None

    def _decode_status(self, raw: list[bytes]) -> ActuatorStatus:
        line, sequence, timestamp_ns, position_nm, faults = decode_status_fields(raw)
        return ActuatorStatus(line, sequence, position_nm * 1e-9, faults, timestamp_ns)

    def _close_transport(self) -> None:
        self._pub.close()
        self._sub.close()
