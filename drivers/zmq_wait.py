"""Waiting for a ZeroMQ message with microsecond, not millisecond, resolution.

``zmq_poll`` takes its timeout in whole milliseconds, so a 0.3 ms wait becomes 1 ms (rounded
up) or a busy 0 ms (rounded down). A loop paced at 1 kHz that waits for messages between
its ticks would then start each tick up to a millisecond late. The socket's ``ZMQ_FD`` is a
file descriptor that `select.select` can wait on with a microsecond timeout; it is
edge-triggered and signals any change of the socket's state, so the wait re-reads
``ZMQ_EVENTS`` (which also clears the signal) after every wake-up and before every sleep
(the pattern of the ZeroMQ guide's "ZMQ_FD" notes, libzmq ``zmq_getsockopt(3)``).
"""

from __future__ import annotations

import select
import time

import zmq

__all__ = ["wait_readable"]

_FD, _EVENTS, _POLLIN = int(zmq.FD), int(zmq.EVENTS), int(zmq.POLLIN)  # plain ints: no enum arithmetic per wait


def wait_readable(socket: zmq.Socket, timeout_s: float) -> bool:
    """Wait until ``socket`` has a message to read, for at most ``timeout_s`` seconds.

    Parameters
    ----------
    socket : zmq.Socket
        A socket that receives (SUB, PULL, DEALER, ...).
    timeout_s : float
        Longest wait, s; 0 or less checks once without waiting.

    Returns
    -------
    bool
        True if a message can be received without blocking.

    Notes
    -----
    The timeout has the resolution of ``select(2)`` (1 us, plus the kernel's timer slack,
    50 us by default), where ``zmq_poll`` rounds it to whole milliseconds.
    """
    deadline = time.perf_counter() + float(timeout_s)
    fd = socket.getsockopt(_FD)
    while True:
        # Reading ZMQ_EVENTS processes the socket's pending commands and re-arms the edge.
        if socket.getsockopt(_EVENTS) & _POLLIN:
            return True
        remaining = deadline - time.perf_counter()
        if remaining <= 0.0:
            return False
        select.select([fd], [], [], remaining)
