"""`drivers.zmq_wait.wait_readable` over real ipc sockets: it sees queued and arriving messages."""

from __future__ import annotations

import threading

import zmq

from drivers.zmq_wait import wait_readable


def test_no_message_is_not_readable(pair):
    _, pull = pair
    assert wait_readable(pull, 0.0) is False
    assert wait_readable(pull, 0.0003) is False


def test_a_queued_message_is_readable_at_once_and_can_be_received(pair):
    push, pull = pair
    push.send(b"x")
    assert wait_readable(pull, 5.0)
    assert pull.recv(zmq.NOBLOCK) == b"x"
    assert wait_readable(pull, 0.0) is False


def test_a_message_sent_during_the_wait_ends_it(pair):
    push, pull = pair
    sender = threading.Timer(0.05, lambda: push.send(b"late"))
    sender.start()
    try:
        # 30 s is a deadlock guard: the wait returns when the message comes.
        assert wait_readable(pull, 30.0)
    finally:
        sender.join()
    assert pull.recv(zmq.NOBLOCK) == b"late"


def test_many_messages_in_a_row_are_each_seen(pair):
    push, pull = pair
    got = []
    for k in range(200):
        push.send(str(k).encode())
        assert wait_readable(pull, 5.0)
        got.append(int(pull.recv(zmq.NOBLOCK)))
    assert got == list(range(200))
