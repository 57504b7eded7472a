"""One back-to-back suite over the actuator backends, each against its emulated node.

Links: the in-memory twin; CAN over a python-can virtual bus with the CAN node on it; ZeroMQ
over ipc and over tcp loopback with the ZeroMQ node; CAN between two processes over the
host-local zmq_ipc bus, and over python-can's udp_multicast inside a private network namespace
(never on the machine's own interfaces); hardware (socketcan) when ``PREX_CAN_CHANNEL`` names a
channel.
"""

from __future__ import annotations

import multiprocessing
import os
import time
import uuid

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.wire.actuator_states import Command, DelayLineFault
from drivers.wire.can_frames import SetpointCodec
from drivers.actuators import BACKENDS, open_actuator
from drivers.actuators.base import ActuatorBackend
from hil_sim.nodes.delay_line_node_can import CanDelayLineNode
from hil_sim.nodes.delay_line_node_zmq import ZmqDelayLineNode

LINES = [0, 1, 2, 3]
STROKE = 1e-3
STEP = 2e-6
DT = 0.002
LIMITS = {"stroke_m": STROKE, "max_step_m": STEP}


class Link:
    """A backend and, except for the twin, the emulated node it talks to."""

    def __init__(self, act: ActuatorBackend, node=None, wait_s: float = 0.0) -> None:
        self.act, self.node, self.wait_s = act, node, wait_s
        self.now = 0.0

    def step(self, setpoints=None) -> np.ndarray | None:
        """One command period: send (if given), let the node answer, read the status."""
        self.now += DT
        sent = None if setpoints is None else self.act.send(setpoints, self.now)
        self.settle()
        return sent

    def settle(self, timeout_s: float = 2.0) -> None:
        """Until the node has applied what was sent and the backend has its echo."""
        deadline = time.monotonic() + timeout_s
        while True:
            if self.node is not None:
                self.node.poll(self.now, timeout_s=self.wait_s)
            self.act.poll_status(timeout_s=self.wait_s, now_s=self.now)
            if self.act.in_sync() or time.monotonic() > deadline:
                return

    def node_modes(self) -> dict[int, str]:
        if self.node is None:
            return {line: {Command.TRACK: "track", Command.HOLD: "hold", Command.SAFE: "safe"}[c]
                    for line, c in self.act.modes.items()}
        return {line: n.mode for line, n in self.node.nodes.items()}

    def node_targets_m(self) -> np.ndarray:
        return self.act.positions_m if self.node is None else self.node.targets_m

    def close(self) -> None:
        self.act.close()
        if self.node is not None:
            self.node.close()


def make_link(kind: str, tmp_path=None, **options) -> Link:
    limits = {**LIMITS, **options}
    if kind == "virtual":
        return Link(open_actuator("virtual", lines=LINES, **limits))
    if kind == "can":
        channel = f"prex-{uuid.uuid4().hex}"
        node = CanDelayLineNode(LINES, interface="virtual", channel=channel, stroke_m=STROKE)
        act = open_actuator("can", lines=LINES, interface="virtual", channel=channel, **limits)
        return Link(act, node)
    if kind in ("zmq-ipc", "zmq-tcp"):
        if kind == "zmq-ipc":
            base = f"ipc://{tmp_path}/dl"
            endpoints = (base + "-cmd", base + "-status")
        else:
            endpoints = ("tcp://127.0.0.1:*", "tcp://127.0.0.1:*")
        node = ZmqDelayLineNode(LINES, *endpoints, stroke_m=STROKE)
        act = open_actuator("zmq", lines=LINES, command_endpoint=node.command_endpoint,
                            status_endpoint=node.status_endpoint, **limits)
        assert node.wait_ready(2.0), "the backend never subscribed to the node's status"
        link = Link(act, node, wait_s=0.002)
        # Slow joiner: hold until every line echoes (the node takes its first frame as the start).
        deadline = time.monotonic() + 3.0
        while not act.in_sync():
            assert time.monotonic() < deadline, "ZeroMQ link never came up"
            act.hold("link up")
            link.settle(0.05)
        return link
    raise ValueError(kind)


KINDS = ["virtual", "can", "zmq-ipc", "zmq-tcp"]


@pytest.fixture(params=KINDS)
def link(request, tmp_path):
    lk = make_link(request.param, tmp_path)
    yield lk
    lk.close()


# ---------------------------------------------------------------------------- registry


def test_registry_names_and_unknown_backend_error():
    assert set(BACKENDS) == {"virtual", "can", "zmq"}
    with pytest.raises(ValueError, match=r"unknown actuator backend 'ethercat'.*'virtual', 'can', 'zmq'"):
        open_actuator("ethercat", lines=[0])


# ---------------------------------------------------------------------------- back to back


def test_setpoints_arrive_as_the_integers_sent_and_positions_follow(link):
    rng = np.random.default_rng(1)
    x = np.zeros(len(LINES))
    for _ in range(25):
        x = x + rng.uniform(-STEP, STEP, len(LINES))
        sent = link.step(x)
        np.testing.assert_array_equal(np.round(sent * 1e9), np.round(x * 1e9))
        np.testing.assert_array_equal(np.round(link.node_targets_m() * 1e9), np.round(x * 1e9))
        status = link.act.poll_status(now_s=link.now)
        np.testing.assert_array_equal([round(status[line].position_m * 1e9) for line in LINES],
                                      np.round(x * 1e9))
    if link.node is not None:
        for n in link.node.nodes.values():
            assert n.last_setpoint_nm == round(x[LINES.index(n.line)] * 1e9)
            assert n.counts["stale"] == 0 and n.counts["bad frames"] == 0
        assert link.node.ledger.is_exact() and not link.node.ledger.dropped
    counters = link.act.counters()
    assert counters["sent"] == 25 and counters["retries"] == 0 and link.act.state == "tracking"
    assert counters["status"]["dropped"] == {} and link.act.ledger.is_exact()
    assert sum(counters["refused: out of envelope"].values()) == 0


def test_sequences_are_consecutive_at_the_node(link):
    if link.node is None:
        pytest.skip("the twin checks no sequences")
    start = {line: n.sequence for line, n in link.node.nodes.items()}
    for k in range(10):
        link.step(np.full(len(LINES), k * 1e-7))
    link.act.hold("check")
    link.settle()
    mod = link.node.nodes[0].sequence_modulus
    for line, n in link.node.nodes.items():
        assert n.sequence == ((start[line] or 0) + 11) % mod
        assert n.counts["stale"] == 0
    status = link.act.poll_status(now_s=link.now)
    assert all(not (s.faults & DelayLineFault.SEQUENCE) for s in status.values())


def test_hold_and_safe_states_reach_the_node(link):
    link.step(np.full(len(LINES), 1e-6))
    link.act.hold("operator")
    link.settle()
    assert link.act.state == "hold" and set(link.node_modes().values()) == {"hold"}
    status = link.act.poll_status(now_s=link.now)
    assert all(s.faults & DelayLineFault.HOLD for s in status.values())
    link.step(np.full(len(LINES), 2e-6))
    assert link.act.state == "tracking" and set(link.node_modes().values()) == {"track"}
    link.act.safe_state("test alarm")
    link.settle()
    assert link.act.state == "safe" and link.act.alarms == ["test alarm"]
    assert set(link.node_modes().values()) == {"safe"}
    held = link.node_targets_m().copy()
    returned = link.step(np.full(len(LINES), 3e-6))  # refused: nothing leaves
    np.testing.assert_array_equal(np.round(returned * 1e9), 2000)
    np.testing.assert_array_equal(link.node_targets_m(), held)
    assert link.act.counters()["refused: safe state"] == 1
    link.act.reset_fault()
    link.settle()
    assert set(link.node_modes().values()) == {"hold"}
    link.step(np.full(len(LINES), 3e-6))
    assert set(link.node_modes().values()) == {"track"}
    np.testing.assert_allclose(link.node_targets_m(), 3e-6, atol=1e-12)


def test_close_leaves_the_node_holding_and_is_idempotent(link):
    link.step(np.full(len(LINES), 1e-6))
    link.act.close()
    link.act.close()
    assert link.act.closed
    if link.node is not None:
        deadline = time.monotonic() + 2.0
        while set(link.node_modes().values()) != {"hold"} and time.monotonic() < deadline:
            link.node.poll(link.now, timeout_s=0.01)
    assert set(link.node_modes().values()) == {"hold"}
    with pytest.raises(RuntimeError, match="closed"):
        link.act.send(np.zeros(len(LINES)), link.now)


@pytest.mark.parametrize("bad, match", [
    (np.zeros(3), r"setpoints_m must have shape \(4,\).*got \(3,\)"),
    (np.zeros((4, 1)), r"setpoints_m must have shape \(4,\)"),
    ([0.0, np.nan, 0.0, 0.0], r"setpoints_m\[1\] \(line 1\) is not finite"),
    ([0.0, 0.0, 0.0, np.inf], r"setpoints_m\[3\] \(line 3\) is not finite"),
    ("abc", r"setpoints_m must be an array of shape \(4,\)"),
])
def test_bad_shapes_and_non_finite_setpoints_raise_naming_the_array(link, bad, match):
    before = link.act.counters()["frames sent"]
    with pytest.raises(ValueError, match=match):
        link.act.send(bad, 0.1)
    assert link.act.counters()["frames sent"] == before


def test_constructor_errors_name_the_argument():
    with pytest.raises(ValueError, match="lines must not repeat"):
        open_actuator("virtual", lines=[1, 1], **LIMITS)
    with pytest.raises(ValueError, match="index must be an integer 0-7"):
        open_actuator("virtual", lines=[8], **LIMITS)
    with pytest.raises(ValueError, match="max_step_m must be finite and > 0"):
        open_actuator("virtual", lines=[0], stroke_m=1e-3, max_step_m=0.0)


# ---------------------------------------------------------------------------- limits on the wire


def wire_listener(channel: str):
    """A second node-side bus on the virtual channel: sees exactly what was transmitted."""
    return can.Bus(interface="virtual", channel=channel)


@given(steps=st.lists(st.floats(-5 * STROKE, 5 * STROKE, allow_nan=False), min_size=1, max_size=30),
       centre=st.floats(-1e-3, 1e-3), backend=st.sampled_from(["virtual", "can"]))
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_no_setpoint_outside_stroke_or_slew_is_ever_transmitted(steps, centre, backend):
    seen: list[tuple[int, int]] = []
    lo_nm, hi_nm = (centre - STROKE) * 1e9, (centre + STROKE) * 1e9
    if backend == "virtual":
        act = open_actuator("virtual", lines=[0, 1], centre_m=centre,
                            target=lambda line, x: seen.append((line, round(x * 1e9))), **LIMITS)
        listener = None
    else:
        channel = f"prex-{uuid.uuid4().hex}"
        listener = wire_listener(channel)
        act = open_actuator("can", lines=[0, 1], interface="virtual", channel=channel, centre_m=centre, **LIMITS)
    codec = SetpointCodec() if listener else None
    try:
        for k, q in enumerate(steps):
            act.send([q, -q], now_s=k * DT)
        if listener is not None:
            while (msg := listener.recv(timeout=0)) is not None:
                if codec.frame_kind(msg.arbitration_id)[0] == "Setpoint":
                    f = codec.decode_setpoint(msg.arbitration_id, msg.data)
                    if f.command == Command.TRACK:
                        seen.append((f.line, f.setpoint_nm))
    finally:
        act.close()
        if listener is not None:
            listener.shutdown()
    previous = {0: round(centre * 1e9), 1: round(centre * 1e9)}
    for line, nm in seen:
        assert lo_nm <= nm <= hi_nm, (line, nm)
        assert abs(nm - previous[line]) <= STEP * 1e9, (line, nm, previous[line])
        previous[line] = nm
    refused = act.counters()
    big = any(abs(q - centre) > STROKE + 1e-9 or abs(-q - centre) > STROKE + 1e-9 for q in steps)
    if big:  # refused as a fault (the safe state), not clipped: limiting is the controller's
        assert sum(refused["refused: out of envelope"].values()) > 0 and act.alarms


# ---------------------------------------------------------------------------- across processes


def _bus_node(interface: str, channel: str, bus_options: dict, ready, done) -> None:
    node = CanDelayLineNode([0, 1], interface=interface, channel=channel, bus_options=bus_options,
                            stroke_m=STROKE)
    ready.set()
    t0 = time.monotonic()
    while not done.is_set() and time.monotonic() - t0 < 10.0:
        node.poll(time.monotonic() - t0, timeout_s=0.005)
    node.close()


def exchange_between_two_processes(interface: str, channel: str, bus_options: dict) -> None:
    """Ten setpoints from this process to a CAN node in another one, each echoed back exactly."""
    ctx = multiprocessing.get_context("spawn")
    ready, done = ctx.Event(), ctx.Event()
    proc = ctx.Process(target=_bus_node, args=(interface, channel, bus_options, ready, done), daemon=True)
    proc.start()
    try:
        assert ready.wait(20.0), "node process did not start"
        act = open_actuator("can", lines=[0, 1], interface=interface, channel=channel,
                            bus_options=bus_options, status_timeout_s=5.0, **LIMITS)
        try:
            # Stop and wait: each setpoint until the node process echoes it (8-bit echo).
            synced = 0
            for k in range(1, 11):
                deadline = time.monotonic() + 2.0
                act.send([k * 1e-7, -k * 1e-7], now_s=time.monotonic())
                while not act.in_sync() and time.monotonic() < deadline:
                    status = act.poll_status(timeout_s=0.01, now_s=time.monotonic())
                synced += act.in_sync()
            assert synced == 10, f"{synced} of 10 setpoints echoed: {act.counters()}"
            status = act.poll_status(timeout_s=0.05, now_s=time.monotonic())
            assert [round(status[line].position_m * 1e9) for line in (0, 1)] == [1000, -1000]
            assert act.ledger.is_exact() and act.counters()["status"]["dropped"] == {}
        finally:
            act.close()
    finally:
        done.set()
        proc.join(10.0)
    assert proc.exitcode == 0


def test_can_over_zmq_ipc_between_two_processes(tmp_path):
    """The host-local zmq_ipc bus carries the CAN link between processes, frame for frame."""
    exchange_between_two_processes("zmq_ipc", str(tmp_path / "bus"), {})


# A network namespace of the test's own: only its loopback, with multicast routed onto it.
_NAMESPACE_SETUP = ("ip link set lo up && ip link set lo multicast on && ip route add 239.0.0.0/8 dev lo "
                    "&& ip -6 route add ff00::/8 dev lo")


def _in_private_network_namespace(code: str, timeout_s: float = 60.0):
    """Run ``code`` in a fresh Python inside a new network namespace; skip where none can be made."""
    import shutil
    import subprocess
    import sys

    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.skip("udp_multicast is tested only inside a private network namespace: unshare/ip missing")
    probe = subprocess.run(["unshare", "--net", "--", "sh", "-c", _NAMESPACE_SETUP],
                           capture_output=True, text=True, timeout=30)
    if probe.returncode != 0:
        pytest.skip("udp_multicast is tested only inside a private network namespace, and none can be "
                    f"made here: {probe.stderr.strip()}")
    script = f'{_NAMESPACE_SETUP} && exec "$0" -c "$1"'
    return subprocess.run(["unshare", "--net", "--", "sh", "-c", script, sys.executable, code],
                          capture_output=True, text=True, timeout=timeout_s, cwd=os.getcwd())


def multicast_loops_back(group: str, port: int) -> bool:
    """Whether a datagram sent to ``group`` on loopback comes back to a socket that joined it."""
    import socket
    import struct

    family = socket.AF_INET6 if ":" in group else socket.AF_INET
    with socket.socket(family, socket.SOCK_DGRAM) as sock:
        sock.bind(("", port))
        if family == socket.AF_INET:
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                            socket.inet_aton(group) + socket.inet_aton("127.0.0.1"))
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
        else:
            lo = struct.pack("@I", socket.if_nametoindex("lo"))
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_JOIN_GROUP, socket.inet_pton(family, group) + lo)
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_IF, lo)
        sock.settimeout(1.0)
        sock.sendto(b"probe", (group, port))
        try:
            return sock.recv(16) == b"probe"
        except TimeoutError:
            return False


@pytest.mark.parametrize("channel", ["239.74.163.2", "ff15:7079:7468:6f6e:6465:6d6f:6d63:6173"])
def test_can_over_udp_multicast_inside_a_private_network_namespace(channel):
    """python-can's udp_multicast, which sends through the default route, only in a namespace of
    the test's own where the only interface is the namespace's loopback."""
    code = ("import os, sys; sys.path.insert(0, os.getcwd())\n"
            "from tests.drivers import test_actuator_backends as t\n"
            f"if not t.multicast_loops_back({channel!r}, 43118):\n"
            "    print('no loopback multicast'); sys.exit(0)\n"
            f"t.exchange_between_two_processes('udp_multicast', {channel!r}, {{'port': 43117}})\n"
            "print('exchanged')\n")
    done = _in_private_network_namespace(code)
    if "no loopback multicast" in done.stdout:
        pytest.skip(f"this kernel does not loop multicast to {channel} back on a namespace's loopback "
                    "(joined and sent on lo, nothing received)")
    assert done.returncode == 0 and "exchanged" in done.stdout, done.stderr[-3000:]
