"""`drivers.zmq_parts` over a real ipc socket pair: the messages `send_multipart` /
`recv_multipart` would carry, part for part, and the errors of a full queue."""

from __future__ import annotations

import numpy as np
import pytest
import zmq

from drivers.zmq_parts import recv_parts, send_parts
from drivers.zmq_wait import wait_readable


def test_parts_arrive_as_sent_and_as_recv_multipart_reads_them(pair):
    push, pull = pair
    array = np.arange(12.0).reshape(3, 4)
    message = [b"ao/UT1", b"header", memoryview(array).cast("B"), b""]
    send_parts(push, message)
    push.send_multipart(message)
    assert wait_readable(pull, 5.0)
    ours = recv_parts(pull, zmq.NOBLOCK)
    theirs = pull.recv_multipart()
    assert ours == theirs == [b"ao/UT1", b"header", array.tobytes(), b""]
    send_parts(push, [b"one part"])
    assert recv_parts(pull) == [b"one part"]


def test_nothing_waiting_raises_again_with_noblock(pair):
    _, pull = pair
    with pytest.raises(zmq.Again):
        recv_parts(pull, zmq.NOBLOCK)


def test_a_full_queue_raises_again_before_any_part_is_queued(tmp_path):
    ctx = zmq.Context()
    push = ctx.socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 0)
    push.setsockopt(zmq.SNDHWM, 1)
    push.bind(f"ipc://{tmp_path}/nobody")  # no peer: nothing can be queued
    try:
        with pytest.raises(zmq.Again):
            send_parts(push, [b"a", b"b"], zmq.NOBLOCK)
    finally:
        push.close()
        ctx.term()


def test_an_empty_message_is_refused(pair):
    push, _ = pair
    with pytest.raises(ValueError, match="at least one part"):
        send_parts(push, [])
