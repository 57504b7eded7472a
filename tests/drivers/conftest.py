"""Fixtures shared by the driver tests."""

from __future__ import annotations

import pytest
import zmq


@pytest.fixture
def pair(tmp_path):
    """A connected (PUSH, PULL) pair of real ZeroMQ sockets over ipc, linger 0."""
    ctx = zmq.Context()
    pull = ctx.socket(zmq.PULL)
    push = ctx.socket(zmq.PUSH)
    for s in (pull, push):
        s.setsockopt(zmq.LINGER, 0)
    endpoint = f"ipc://{tmp_path}/pair"
    pull.bind(endpoint)
    push.connect(endpoint)
    yield push, pull
    push.close()
    pull.close()
    ctx.term()
