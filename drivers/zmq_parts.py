"""Sending and receiving multipart ZeroMQ messages at a real-time loop's rate.

``zmq.Socket.send_multipart`` and ``recv_multipart`` combine their flags as `enum.IntFlag`
members for every part, and check every part's type: at 1 kHz with five messages of
four parts per tick that is ~40 us of a 1-ms tick (measured with pyzmq 27 on this
project's 2-core machine). These do the same sends and receives with the flags as plain
integers. The parts on the wire are the same: a receiver cannot tell them apart.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import zmq

__all__ = ["send_parts", "recv_parts"]

_SNDMORE = int(zmq.SNDMORE)
_NOBLOCK = int(zmq.NOBLOCK)
_RCVMORE = int(zmq.RCVMORE)


def send_parts(socket: zmq.Socket, parts: Sequence[Any], flags: int = 0) -> None:
    """Send ``parts`` (bytes or buffers) as one multipart message, copying them.

    Parameters
    ----------
    socket : zmq.Socket
        A sending socket.
    parts : sequence of bytes-like
        At least one part.
    flags : int, default 0
        Further send flags (e.g. ``zmq.NOBLOCK``), applied to every part.

    Raises
    ------
    ValueError
        If ``parts`` is empty.
    zmq.ZMQError
        As ``zmq.Socket.send`` (e.g. ``zmq.Again`` with NOBLOCK on a full queue, raised on
        the first part, before anything was queued).
    """
    if not parts:
        raise ValueError("a message needs at least one part")
    more = int(flags) | _SNDMORE
    last = len(parts) - 1
    for i in range(last):
        socket.send(parts[i], more)
    socket.send(parts[last], int(flags))


def recv_parts(socket: zmq.Socket, flags: int = 0) -> list[bytes]:
    """Receive one multipart message as a list of bytes (as ``recv_multipart()``).

    Parameters
    ----------
    socket : zmq.Socket
        A receiving socket.
    flags : int, default 0
        Receive flags of the first part (e.g. ``zmq.NOBLOCK``: raises ``zmq.Again`` when
        nothing is waiting); the further parts of a message are already there.
    """
    parts = [socket.recv(int(flags))]
    while socket.getsockopt(_RCVMORE):
        parts.append(socket.recv(_NOBLOCK))
    return parts
