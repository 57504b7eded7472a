"""The controller's status stream, received on a thread: one SUB socket, a ledger, a callback.

The status is a ZeroMQ PUB of two frames, topic ``b"status"`` and a UTF-8 JSON object
(docs/protocol.md section 6). :class:`StatusSubscriber` connects to it with the security of the
config's ``[links.security]`` (CURVE where it says so, :func:`drivers.zmq_security.secure_client`),
decodes each message and hands the object, with its arrival time, to a callback. A malformed
message is counted by reason and dropped, never raised.
"""

from __future__ import annotations

import json
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import zmq

from drivers.zmq_security import LinkSecurity, secure_client

__all__ = ["PROTOCOL", "StatusDecodeError", "StatusSubscriber", "decode_status"]

#: The protocol the status says it speaks.
PROTOCOL = "prex-wire 1"
TOPIC = b"status"


class StatusDecodeError(ValueError):
    """A status message that is not one; ``reason`` is the ledger's drop reason."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def decode_status(frames: list[bytes]) -> dict:
    """The status object of one multipart message.

    Raises
    ------
    StatusDecodeError
        ``missing frames``, ``extra frames``, ``bad topic``, ``not JSON``, ``not an object`` or
        ``unknown protocol``, checked in that order.
    """
    if len(frames) < 2:
        raise StatusDecodeError("missing frames")
    if len(frames) > 2:
        raise StatusDecodeError("extra frames")
    if frames[0] != TOPIC:
        raise StatusDecodeError("bad topic")
    try:
        status = json.loads(frames[1].decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        raise StatusDecodeError("not JSON") from None
    if not isinstance(status, dict):
        raise StatusDecodeError("not an object")
    if status.get("protocol") != PROTOCOL:
        raise StatusDecodeError("unknown protocol")
    return status


class StatusSubscriber:
    """Receive the controller's status on a background thread.

    Parameters
    ----------
    endpoint : str
        The controller's ``links.status_endpoint``.
    security : drivers.zmq_security.LinkSecurity
        The link's security (the client side: ``client_secret_key_file``,
        ``server_public_key_file`` with CURVE).
    on_status : callable
        ``on_status(status, arrival_s)`` for every well-formed message, ``arrival_s`` on the
        ``time.monotonic`` clock; called on the receiving thread. A KeyError, TypeError,
        ValueError or IndexError it raises drops the message as ``bad field``.

    Raises
    ------
    drivers.zmq_security.LinkSecurityError
        If the endpoint or the keys are refused by the security policy (at construction).
    """

    def __init__(self, endpoint: str, security: LinkSecurity, on_status: Callable[[dict, float], None]) -> None:
        self.endpoint = endpoint
        self._on_status = on_status
        self._context = zmq.Context()
        self._socket = self._context.socket(zmq.SUB)
        try:
            self._socket.setsockopt(zmq.LINGER, 0)
            secure_client(self._socket, endpoint, security)
            self._socket.setsockopt(zmq.SUBSCRIBE, TOPIC)
            self._socket.connect(endpoint)
        except BaseException:
            self._socket.close(linger=0)
            self._context.term()
            raise
        self._lock = threading.Lock()
        self._received = 0
        self._used = 0
        self._dropped: Counter[str] = Counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="prex-monitor-status", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        poller = zmq.Poller()
        poller.register(self._socket, zmq.POLLIN)
        while not self._stop.is_set():
            if not poller.poll(100):
                continue
            try:
                frames = self._socket.recv_multipart(flags=zmq.NOBLOCK)
            except zmq.Again:
                continue
            except zmq.ZMQError:  # the socket closed under us: stop() is running
                return
            arrival = time.monotonic()
            with self._lock:
                self._received += 1
            try:
                status = decode_status(frames)
            except StatusDecodeError as exc:
                with self._lock:
                    self._dropped[exc.reason] += 1
                continue
            try:
                self._on_status(status, arrival)
            except (KeyError, TypeError, ValueError, IndexError):  # a field of the wrong kind
                with self._lock:
                    self._dropped["bad field"] += 1
                continue
            with self._lock:
                self._used += 1

    def ledger(self) -> dict[str, Any]:
        """``{"received", "used", "dropped": {reason: n}}`` of the messages so far."""
        with self._lock:
            return {"received": self._received, "used": self._used, "dropped": dict(self._dropped)}

    def close(self) -> None:
        """Stop the thread, close the socket and the context."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._socket.close(linger=0)
        self._context.term()

    def __enter__(self) -> StatusSubscriber:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
