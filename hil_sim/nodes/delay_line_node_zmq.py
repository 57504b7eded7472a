"""Emulated delay-line nodes on ZeroMQ: ``dl/<line>`` commands in, ``dls/<line>`` status out.

The messages are those of `drivers.wire.actuator` (docs/protocol.md sections 3-4). As the
protocol's "Who binds" says of a node, it binds its command SUB and its status PUB.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import zmq

from drivers.wire.actuator import decode_command, encode_status
from drivers.wire.errors import WireError
from drivers.zmq_parts import recv_parts, send_parts
from drivers.zmq_wait import wait_readable
from hil_sim.nodes.delay_line_node import DelayLineNodeGroup, NodeStatus

__all__ = ["ZmqDelayLineNode"]


class ZmqDelayLineNode(DelayLineNodeGroup):
    """Delay-line nodes behind ZeroMQ PUB/SUB.

    Parameters
    ----------
    lines : sequence of int
        Delay-line indices served (0-7).
    command_endpoint : str
        Endpoint the command SUB binds (subscribed to ``b"dl/"``).
    status_endpoint : str
        Endpoint the status PUB binds.
    security : object, optional
        Link security handed to ``drivers.zmq_security.secure_server`` for each socket
        before it binds; None for plain sockets (loopback or ipc only, caller's check).
    context : zmq.Context, optional
        ZeroMQ context; by default the process-wide instance.
    clock_ns : callable, default time.time_ns
        Source of the status ``timestamp_ns`` (ns since the Unix epoch).
    **node_options
        Keywords of `DelayLineNode`: ``stroke_m``, ``watchdog_s``, ...

    Notes
    -----
    Commands for lines this node does not serve are counted as ``"other line"``. The status
    socket is an XPUB (wire-compatible with PUB) so that `wait_ready` can see the
    controller subscribe.
    """

    def __init__(
        self,
        lines: Sequence[int],
        command_endpoint: str,
        status_endpoint: str,
        *,
        security: Any = None,
        context: zmq.Context | None = None,
        clock_ns: Callable[[], int] = time.time_ns,
        **node_options: Any,
    ) -> None:
        super().__init__(lines, sequence_modulus=2**32, **node_options)
        self._clock_ns = clock_ns
        self._context = context or zmq.Context.instance()
        self._sub = self._context.socket(zmq.SUB)
        self._pub = self._context.socket(zmq.XPUB)
        self._subscribed = False
        try:
            for sock in (self._sub, self._pub):
                sock.setsockopt(zmq.LINGER, 0)
            if security is not None:
                from drivers.zmq_security import secure_server  # lazy: optional collaborator

                secure_server(self._sub, command_endpoint, security)
                secure_server(self._pub, status_endpoint, security)
            self._sub.setsockopt(zmq.SUBSCRIBE, b"dl/")
            self._sub.bind(command_endpoint)
            self._pub.bind(status_endpoint)
        except Exception:
            self._sub.close(0)
            self._pub.close(0)
            raise
        #: Endpoints as bound (a ``tcp://127.0.0.1:*`` request gets its port here).
        self.command_endpoint = self._sub.getsockopt_string(zmq.LAST_ENDPOINT)
        self.status_endpoint = self._pub.getsockopt_string(zmq.LAST_ENDPOINT)

    def wait_ready(self, timeout_s: float = 2.0) -> bool:
        """Wait until a controller has subscribed to the status; True if it did in time."""
        deadline = time.monotonic() + float(timeout_s)
        while not self._subscribed:
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            if self._pub.poll(int(math.ceil(left * 1000)), zmq.POLLIN):
                if self._pub.recv(zmq.NOBLOCK)[:1] == b"\x01":
                    self._subscribed = True
        return True

    def _receive(self, timeout_s: float) -> list[bytes] | None:
        try:
            # Sub-millisecond: a real-time plant waits here between ticks 1 ms apart.
            if timeout_s > 0 and not wait_readable(self._sub, timeout_s):
                return None
            return recv_parts(self._sub, zmq.NOBLOCK)
        except zmq.Again:
            return None

    def _dispatch(self, raw: list[bytes], now_s: float) -> None:
        try:
            msg = decode_command(raw)
        except WireError as exc:
            self.ledger.drop(exc.reason)
            for node in self.nodes.values():
                node.on_bad_frame(exc.reason)
            return
        node = self.nodes.get(msg.line)
        if node is None:
            self.ledger.drop("other line")
            return
        self.ledger.use()
        self._apply_command(node, msg.sequence, msg.setpoint_nm, msg.command, msg.timestamp_ns, now_s)

    def _send_status(self, status: NodeStatus, now_s: float) -> bool:
        parts = encode_status(
            status.line, status.sequence_echo, int(self._clock_ns()), status.position_nm, status.faults)
        try:
            send_parts(self._pub, parts, zmq.NOBLOCK)
        except zmq.ZMQError:
            return False
        return True

    def _close_transport(self) -> None:
        self._sub.close(0)
        self._pub.close(0)
