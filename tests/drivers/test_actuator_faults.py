"""Faults on the actuator link: send errors, bus-off, silent node, watchdog, corruption, gaps."""

from __future__ import annotations

import uuid

import can
import numpy as np
import pytest

from drivers.wire.actuator_states import Command, ControllerState, DelayLineFault
from drivers.actuators import open_actuator
from hil_sim.faults.can_bus import FaultyBus
from hil_sim.nodes.delay_line_node import DelayLineNode
from hil_sim.nodes.delay_line_node_can import CanDelayLineNode

LINES = [0, 1, 2, 3]
DT = 0.002
LIMITS = {"stroke_m": 1e-3, "max_step_m": 2e-6}


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def can_pair(*, controller_faults=None, node_faults=None, clock=None, **options):
    """Backend and CAN node on one virtual bus; either side optionally behind a FaultyBus."""
    channel = f"prex-{uuid.uuid4().hex}"
    rng = np.random.default_rng(7)
    cbus = can.Bus(interface="virtual", channel=channel)
    nbus = can.Bus(interface="virtual", channel=channel)
    if controller_faults is not None:
        cbus = FaultyBus(cbus, rng, clock=clock or Clock(), **controller_faults)
    if node_faults is not None:
        nbus = FaultyBus(nbus, rng, **node_faults)
    act = open_actuator("can", lines=LINES, bus=cbus, **{**LIMITS, **options})
    node = CanDelayLineNode(LINES, nbus, stroke_m=1e-3)
    return act, node, cbus, nbus


def close_all(act, node, cbus, nbus) -> None:
    act.close()
    node.close()
    cbus.shutdown()
    nbus.shutdown()


def injected_are_counted(act, bus) -> None:
    """Every injected send failure is a retry, a final failure or a failed safe-state frame."""
    c = act.counters()
    injected = bus.log["send error"] + bus.log["bus off"]
    assert injected == (c["retries"] + c["send failures"] + c["heartbeat failures"]
                        + c["safe-state send failures"]), (dict(bus.log), c)


def test_send_errors_are_retried_within_the_bound_then_safe_state():
    act, node, cbus, nbus = can_pair(controller_faults={"error_rate": 0.3})
    try:
        for k in range(200):
            act.send(np.full(4, 1e-7 * (k % 5)), now_s=k * DT)
            node.poll(k * DT)
            act.poll_status(now_s=k * DT)
            if act.state == "safe":
                break
        c = act.counters()
        # With p = 0.3 and 3 retries a frame is lost for good with p^4 = 0.8 %: in 200
        # periods of 5 frames it happens; before that every error was absorbed by a retry.
        assert act.state == "safe" and c["send failures"] == 1 and c["retries"] > 0
        assert act.alarms[-1].startswith("line ") and "after 3 retries" in act.alarms[-1]
        injected_are_counted(act, cbus)
        # The node saw every frame that got through, in sequence.
        assert all(n.counts["stale"] == 0 for n in node.nodes.values())
    finally:
        close_all(act, node, cbus, nbus)


def test_a_dead_bus_gives_exactly_send_retries_retries_then_safe():
    act, node, cbus, nbus = can_pair(controller_faults={"error_rate": 1.0}, send_retries=2)
    try:
        act.send(np.zeros(4), now_s=0.0)
        c = act.counters()
        assert act.state == "safe" and c["sent"] == 0
        assert c["heartbeat failures"] == 4 and c["send failures"] == 0  # the heartbeat failed first
        assert c["retries"] == 4 * 2 and c["safe-state send failures"] == 4
        injected_are_counted(act, cbus)
        act.send(np.zeros(4), now_s=DT)
        # The first send's setpoints came after its failed heartbeat: refused too.
        assert act.counters()["refused: safe state"] == 2
    finally:
        close_all(act, node, cbus, nbus)


def test_bus_off_gives_safe_state_and_alarm_and_nothing_is_lost_in_the_counters():
    clock = Clock()
    act, node, cbus, nbus = can_pair(controller_faults={"bus_off": (0.1, 0.2)}, clock=clock)
    try:
        t_safe = None
        for k in range(150):
            clock.t = k * DT
            act.send(np.full(4, 1e-7), now_s=clock.t)
            node.poll(clock.t)
            act.poll_status(now_s=clock.t)
            if act.state == "safe" and t_safe is None:
                t_safe = clock.t
        assert t_safe == pytest.approx(0.1)
        assert "failed after 3 retries" in act.alarms[0] and len(act.alarms) == 1
        injected_are_counted(act, cbus)
        assert cbus.log["bus off"] > 0
        # After the window: reset and track again.
        act.reset_fault()
        node.poll(clock.t)
        act.send(np.full(4, 2e-7), now_s=clock.t + DT)
        node.poll(clock.t + DT)
        assert act.state == "tracking" and {n.mode for n in node.nodes.values()} == {"track"}
    finally:
        close_all(act, node, cbus, nbus)


@pytest.mark.parametrize("kind", ["can", "virtual"])
def test_a_node_that_stops_answering_raises_alarm_and_safe_state_in_time(kind):
    timeout = 0.05
    if kind == "can":
        act, node, cbus, nbus = can_pair(status_timeout_s=timeout)
    else:
        act, node = open_actuator("virtual", lines=LINES, status_timeout_s=timeout, **LIMITS), None
    try:
        t_silent, t_safe = 0.1, None
        for k in range(1, 200):
            t = k * DT
            if t >= t_silent:
                if node is not None:
                    node.silent = True
                else:
                    act.silent = True
            act.send(np.zeros(4), now_s=t)
            if node is not None:
                node.poll(t)
            act.poll_status(now_s=t)
            if act.state == "safe":
                t_safe = t
                break
        assert t_safe is not None
        # The last status came one period before t_silent at the latest.
        assert t_silent - DT + timeout < t_safe <= t_silent + timeout + DT
        assert sorted(act.alarms) == sorted(f"line {line} silent" for line in LINES)
    finally:
        if node is not None:
            close_all(act, node, cbus, nbus)
        else:
            act.close()


def test_drive_fault_at_the_node_puts_the_backend_in_the_safe_state():
    act, node, cbus, nbus = can_pair()
    try:
        act.send(np.zeros(4), now_s=DT)
        node.poll(DT)
        node.nodes[2].drive_fault()
        node.poll(2 * DT)
        act.poll_status(now_s=2 * DT)
        assert act.state == "safe" and act.alarms == ["line 2 drive fault"]
        node.poll(3 * DT)
        assert {n.mode for n in node.nodes.values()} == {"safe"}
    finally:
        close_all(act, node, cbus, nbus)


# ---------------------------------------------------------------------------- node side


def test_node_watchdog_holds_with_f_watchdog_after_50_ms_of_silence():
    node = DelayLineNode(0, stroke_m=1e-3, watchdog_s=0.05)
    node.on_setpoint(1, 5000, Command.TRACK, 0.0)
    assert node.mode == "track" and node.target_m == pytest.approx(5e-6)
    assert node.tick(0.0)  # a status is due after an applied setpoint
    node.status()
    assert not node.tick(0.01)
    node.tick(0.049)
    assert node.mode == "track" and not node.faults & DelayLineFault.WATCHDOG
    assert node.tick(0.051)  # the expiry makes a status due at once
    status = node.status(position_m=4.9e-6)
    assert node.mode == "hold" and status.faults & DelayLineFault.WATCHDOG and status.faults & DelayLineFault.HOLD
    assert node.target_m == pytest.approx(5e-6)
    node.on_setpoint(2, 6000, Command.TRACK, 0.06)  # traffic again: tracking resumes
    assert node.mode == "track" and not node.faults & DelayLineFault.WATCHDOG


def test_heartbeats_alone_keep_the_node_watchdog_fed():
    node = DelayLineNode(0, stroke_m=1e-3, watchdog_s=0.05)
    node.on_setpoint(1, 5000, Command.TRACK, 0.0)
    for k in range(1, 10):
        node.on_heartbeat(k, ControllerState.RUNNING, 0.03 * k)
        node.tick(0.03 * k)
    assert node.mode == "track" and not node.faults & DelayLineFault.WATCHDOG


def test_watchdog_over_can_when_the_controller_stops():
    act, node, cbus, nbus = can_pair()
    try:
        act.send(np.full(4, 1e-6), now_s=0.0)
        node.poll(0.0)
        node.poll(0.049)
        assert {n.mode for n in node.nodes.values()} == {"track"}
        node.poll(0.051)
        status = act.poll_status(now_s=0.051)
        assert {n.mode for n in node.nodes.values()} == {"hold"}
        assert all(s.faults & DelayLineFault.WATCHDOG for s in status.values())
    finally:
        close_all(act, node, cbus, nbus)


def test_corrupted_frames_are_counted_as_checksum_at_the_node_with_f_checksum():
    act, node, cbus, nbus = can_pair(node_faults={"corrupt_rate": 1.0})
    try:
        for k in range(5):
            act.send(np.full(4, 1e-7 * k), now_s=k * DT)
            node.poll(k * DT)
        status = act.poll_status(now_s=5 * DT)
        frames = nbus.log["corrupted"]
        assert frames == act.counters()["frames sent"] + 4 * act.counters()["heartbeats"]
        assert node.ledger.dropped == {"checksum": frames} and node.ledger.used == 0
        assert node.ledger.is_exact()
        assert all(s.faults & DelayLineFault.CHECKSUM for s in status.values())
        assert all(n.mode == "idle" for n in node.nodes.values())  # nothing corrupted was applied
    finally:
        close_all(act, node, cbus, nbus)


def test_sequence_gap_duplicate_and_reorder_raise_f_sequence():
    node = DelayLineNode(0, stroke_m=1e-3, sequence_modulus=256)
    node.on_setpoint(254, 100, Command.TRACK, 0.0)
    node.on_setpoint(255, 200, Command.TRACK, 0.001)
    node.on_setpoint(0, 300, Command.TRACK, 0.002)  # wrap: consecutive
    assert not node.status().faults & DelayLineFault.SEQUENCE
    node.on_setpoint(2, 400, Command.TRACK, 0.003)  # gap: applied, flagged
    assert node.last_setpoint_nm == 400
    assert node.status().faults & DelayLineFault.SEQUENCE
    assert not node.status().faults & DelayLineFault.SEQUENCE  # an event: reported once
    node.on_setpoint(2, 999, Command.TRACK, 0.004)  # duplicate: not re-applied
    node.on_setpoint(1, 999, Command.TRACK, 0.005)  # reordered: not applied
    assert node.last_setpoint_nm == 400 and node.counts["stale"] == 2
    assert node.status().faults & DelayLineFault.SEQUENCE


def test_a_long_loss_on_the_8_bit_counter_is_a_gap_not_a_lock_out():
    """200 lost CAN frames wrap the 8-bit sequence: the next setpoint must still apply."""
    node = DelayLineNode(0, stroke_m=1e-3, sequence_modulus=256)
    node.on_setpoint(10, 100, Command.TRACK, 0.0)
    node.on_setpoint((10 + 201) % 256, 200, Command.TRACK, 0.001)  # 200 frames lost
    assert node.last_setpoint_nm == 200 and node.counts["stale"] == 0
    assert node.status().faults & DelayLineFault.SEQUENCE
    node.on_setpoint((211 - 16) % 256, 999, Command.TRACK, 0.002)  # 16 behind: a reorder
    assert node.last_setpoint_nm == 200 and node.counts["stale"] == 1


def test_a_lost_frame_on_the_bus_shows_as_f_sequence_at_the_backend():
    act, node, cbus, nbus = can_pair(node_faults={"drop_rate": 0.5})
    try:
        seen = DelayLineFault.NONE
        for k in range(20):
            act.send(np.full(4, 1e-7 * k), now_s=k * DT)
            node.poll(k * DT)
            for s in act.poll_status(now_s=k * DT).values():
                seen |= s.faults
        assert nbus.log["dropped"] > 0 and seen & DelayLineFault.SEQUENCE
    finally:
        close_all(act, node, cbus, nbus)


def test_safe_state_ignores_setpoints_until_the_reset_then_a_track():
    node = DelayLineNode(0, stroke_m=1e-3)
    node.on_setpoint(1, 100, Command.TRACK, 0.0)
    node.on_setpoint(2, 0, Command.SAFE, 0.001)
    node.on_setpoint(3, 900, Command.TRACK, 0.002)
    assert node.mode == "safe" and node.target_m == pytest.approx(1e-7) and node.counts["ignored (safe)"] == 1
    node.on_setpoint(4, 0, Command.HOLD, 0.003)  # the fault reset
    node.on_setpoint(5, 900, Command.TRACK, 0.004)
    assert node.mode == "track" and node.target_m == pytest.approx(9e-7)


def test_faulty_bus_rejects_bad_probabilities():
    with pytest.raises(ValueError, match="error_rate must be a probability"):
        FaultyBus(can.Bus(interface="virtual", channel="x"), np.random.default_rng(0), error_rate=1.5)


def test_first_setpoint_is_slew_limited_from_where_the_line_reports_after_start_up_holds():
    """Start-up holds do not make the stroke centre the slew reference: the reported position is."""
    act, node, cbus, nbus = can_pair()
    try:
        node.positions_m = np.full(len(LINES), 0.4e-3)  # the lines sit 0.4 mm from the centre
        act.hold("start-up")
        for _ in range(5):
            node.poll(0.0, timeout_s=0.01)
            act.poll_status(timeout_s=0.01, now_s=0.0)
        step = LIMITS["max_step_m"]
        sent = act.send(np.full(len(LINES), 0.4e-3 + 0.5 * step), now_s=0.001)
        np.testing.assert_allclose(sent, 0.4e-3 + 0.5 * step, rtol=0, atol=1e-9)  # not dragged to 0
    finally:
        close_all(act, node, cbus, nbus)
