"""The network guard of conftest: it refuses what would leave the host, here and in children.

Each test that provokes a refusal removes its own log entries afterwards, so that the guard's
autouse fixture judges only what was not expected.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys

import pytest
import zmq

import prex_network_guard as guard
from tests.conftest import GUARD_LOG, guard_entries_since, guard_log_size

# TEST-NET-1 (RFC 5737): never routed, so even a guard that failed would send nothing anywhere.
UNROUTED = "192.0.2.1"


@pytest.fixture
def expected_refusals():
    """The refusals recorded during the test, then erased from the log."""
    start = guard_log_size()
    refused: list[dict] = []
    yield lambda: refused.extend(guard_entries_since(start)) or refused
    os.truncate(GUARD_LOG, start)


def test_a_connection_beyond_the_host_is_refused_before_the_call_and_recorded(expected_refusals):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
        with pytest.raises(guard.NonLocalAddressError, match=UNROUTED):
            udp.connect((UNROUTED, 9))
        with pytest.raises(guard.NonLocalAddressError, match="239.74.163.2"):
            udp.sendto(b"x", ("239.74.163.2", 9))
        with pytest.raises(guard.NonLocalAddressError, match="every interface"):
            udp.bind(("", 0))
    entries = expected_refusals()
    assert [e["call"] for e in entries] == ["connect", "sendto", "bind"]
    assert all(e["pid"] == os.getpid() for e in entries)


def test_multicast_membership_and_zmq_endpoints_beyond_the_host_are_refused(expected_refusals):
    import can

    with pytest.raises(can.CanInitializationError):
        can.Bus(interface="udp_multicast", channel="239.74.163.2", port=43119)
    context = zmq.Context()
    sock = context.socket(zmq.PUB)
    sock.setsockopt(zmq.LINGER, 0)
    try:
        for endpoint in ("tcp://*:43120", f"tcp://{UNROUTED}:43120", "tcp://eth0:43120", "epgm://eth0;239.1.1.1:5555"):
            with pytest.raises(guard.NonLocalAddressError):
                sock.bind(endpoint) if "*" in endpoint or "epgm" in endpoint else sock.connect(endpoint)
    finally:
        sock.close()
        context.term()
    assert [e["call"] for e in expected_refusals()] == ["bind", "zmq bind", "zmq connect", "zmq connect", "zmq bind"]


def test_loopback_unix_sockets_and_ipc_pass(tmp_path, expected_refusals):
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as tcp:
        tcp.bind(("127.0.0.1", 0))
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as udp6:
        udp6.sendto(b"x", ("::1", 9))
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as unix:
        unix.bind(str(tmp_path / "s"))
    context = zmq.Context()
    sock = context.socket(zmq.PUB)
    sock.setsockopt(zmq.LINGER, 0)
    try:
        sock.bind("tcp://127.0.0.1:*")
        sock.bind(f"ipc://{tmp_path / 'z'}")
        sock.connect("tcp://localhost:43121")
    finally:
        sock.close()
        context.term()
    assert expected_refusals() == []


def test_every_python_process_a_test_starts_is_guarded_too(expected_refusals):
    code = f"import socket; s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.connect(({UNROUTED!r}, 9))"
    child = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert child.returncode != 0 and "NonLocalAddressError" in child.stderr
    (entry,) = expected_refusals()
    assert entry["pid"] != os.getpid() and entry["call"] == "connect"


def test_a_private_network_namespace_of_the_test_s_own_is_exempt(expected_refusals):
    if shutil.which("unshare") is None or subprocess.run(["unshare", "--net", "true"]).returncode != 0:
        pytest.skip("no private network namespace can be made here")
    code = (f"import socket; s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
            f"try:\n    s.connect(({UNROUTED!r}, 9))\nexcept OSError as e:\n    print(type(e).__name__)\n")
    child = subprocess.run(["unshare", "--net", "--", sys.executable, "-c", code], capture_output=True,
                           text=True, timeout=60)
    # Not refused by the guard: the namespace has no route at all, so the kernel says so.
    assert child.stdout.strip() == "OSError" and "network guard" not in child.stderr, child.stderr
    assert expected_refusals() == []
