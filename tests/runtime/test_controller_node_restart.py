"""The controller node across an RTC restart (docs/protocol.md section 8), on real sockets.

An emulated RTC in this process feeds a ControllerNode over ipc, with the virtual actuator;
the RTC is then closed and a new one bound on the same endpoints, counting from 0 again, as
a restarted RTC does. The closed loop across a restart is in test_hil_links.py; here the
node's own rules: its clock, and the refusal of a restart with other static data.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from drivers.zmq_security import LinkSecurity
from hil_sim.plant import HILPlant
from hil_sim.nodes.rtc_emulator import EmulatedRTC
from prex_ctrl.runtime.node import ControllerNode, RTCRestartError, static_changes
from hil_sim.config import load_plant_config

TWO_UTS = [{"name": "U1", "x_m": -9.925, "y_m": -20.335}, {"name": "U2", "x_m": 14.887, "y_m": 30.502}]
PERIOD_NS = 2_000_000  # 500 Hz


@pytest.fixture(scope="module")
def static():
    config = load_plant_config(None, overrides={"simulation.duration_s": 1.0, "array.telescopes": TWO_UTS})
    plant = HILPlant(config, seed=1)
    with EmulatedRTC.from_plant(plant, telemetry_endpoint="inproc://static-only",
                                static_endpoint="inproc://static-only-rep",
                                security=LinkSecurity.plain_local()) as rtc:
        return dict(rtc.static)


@pytest.fixture
def setup(tmp_path, static):
    config = load_plant_config(None, overrides={
        "simulation.duration_s": 1.0, "array.telescopes": TWO_UTS, "links.actuator": "virtual",
        "links.telemetry_endpoint": f"ipc://{tmp_path}/telemetry", "links.static_endpoint": f"ipc://{tmp_path}/static",
        "links.status_endpoint": f"ipc://{tmp_path}/status", "controller.wind_fit_runner": "inline"})
    made = []

    def rtc(data=None) -> EmulatedRTC:
        emulator = EmulatedRTC(data or static, config.links.telemetry_endpoint, config.links.static_endpoint,
                               security=LinkSecurity.plain_local())
        emulator.start_static_server()
        made.append(emulator)
        return emulator

    first = rtc()
    node = ControllerNode(config, "prex+woofer", 0.2, 0.0, record=True)
    assert first.wait_for_subscribers(5.0)
    yield config, node, first, rtc
    node.close()
    for emulator in made:
        emulator.close()


def publish(rtc: EmulatedRTC, static, counters, first_timestamp_ns: int) -> None:
    rng = np.random.default_rng(0)
    for k, counter in enumerate(counters):
        for name, data in static.items():
            n = data.subap_mask.shape[0]
            slopes = np.where(data.subap_mask, rng.normal(0, 1e-7, (2, n, n)), np.nan)
            rtc.publish_frame(name, counter, first_timestamp_ns + k * PERIOD_NS, slopes,
                              np.zeros(data.interaction_matrix.shape[1]))


def resubscribed(node: ControllerNode, rtc: EmulatedRTC, timeout_s: float = 30.0) -> bool:
    """Step the node while the restarted RTC waits for its subscription.

    libzmq re-attaches a reconnected SUB only when its owner touches the socket, as the
    running loop does at every step.
    """
    for _ in range(int(timeout_s / 0.02)):
        node.step(timeout_s=0.01)
        if rtc.wait_for_subscribers(0.01):
            return True
    return False


def act_on(node: ControllerNode, n_sets: int) -> None:
    acted = 0
    for _ in range(20 * n_sets):
        acted += node.step(timeout_s=0.05)
        if acted == n_sets:
            return
    raise AssertionError(f"only {acted} of {n_sets} frame sets arrived")


def test_the_verdict_is_ok_only_once_frame_sets_are_acted_on(setup, static):
    config, node, first, rtc = setup
    for _ in range(5):
        node.step(timeout_s=0.01)
    assert node.verdict().startswith("waiting") and node.status()["verdict"].startswith("waiting")
    publish(first, static, range(0, 10), 10**15)
    act_on(node, 10)
    assert node.verdict() == "ok"


def test_after_a_restart_the_clock_runs_on_by_the_exposure_times(setup, static):
    config, node, first, rtc = setup
    publish(first, static, range(500, 600), 10**15)
    act_on(node, 100)
    assert node.last_frame_index == 599 and node.rtc_restarts == 0
    first.close()
    again = rtc()  # the restarted RTC: same endpoints, same static data, counting from 0
    assert resubscribed(node, again)
    # Down for 1 s: its first new exposure ends 1 s + one frame after the last old one.
    publish(again, static, range(0, 50), 10**15 + 99 * PERIOD_NS + 10**9 + PERIOD_NS)
    # A restart needs a consistent new stream: its first CONFIRM - 1 frames are dropped as
    # stale, the CONFIRM-th begins the new stream.
    confirm = node.rtc.restart_confirm_frames
    act_on(node, 50 - (confirm - 1))
    assert node.rtc_restarts == 1 and node.status()["counters"]["rtc restarts"] == 1
    assert node.rtc.ledgers["U1"].dropped == {"stale": confirm - 1}
    assert node.last_counter == 49 and node.last_frame_index == 599 + 500 + 1 + 49
    log = np.array(node.log.frame_counter)
    assert np.all(np.diff(log) > 0), "the controller's frame index never runs backwards"
    assert node.pipeline.frames == 50 - (confirm - 1)  # P-REx started over with the new stream
    assert node.actuator.state != "safe", node.actuator.alarms


def test_a_restart_with_other_static_data_holds_the_lines_and_says_what_changed(setup, static):
    config, node, first, rtc = setup
    publish(first, static, range(100, 120), 10**15)
    act_on(node, 20)
    first.close()
    changed = {name: dataclasses.replace(data, interaction_matrix=1.1 * data.interaction_matrix,
                                         loop_delay_frames=data.loop_delay_frames + 1)
               for name, data in static.items()}
    again = rtc(changed)
    assert resubscribed(node, again)
    publish(again, changed, range(0, node.rtc.restart_confirm_frames), 10**15 + 10**9)
    with pytest.raises(RTCRestartError, match=r"U1: interaction_matrix.*U1: loop_delay_frames 2 -> 3"):
        act_on(node, 1)
    assert node.actuator.state == "hold" and node.actuator.last_reason == "RTC restarted with other static data"
    assert node.pipeline.frames == 20  # nothing of the new stream reached P-REx


def test_static_changes_names_each_field(static):
    data = static["U1"]
    assert static_changes(data, data) == []
    mask = data.subap_mask.copy()
    mask[0, 0] = not mask[0, 0]
    other = dataclasses.replace(data, subap_mask=mask, frame_rate_hz=1000.0, slope_units="arcsec")
    assert static_changes(data, other) == ["subap_mask", "frame_rate_hz 500.0 -> 1000.0",
                                           "slope_units 'rad' -> 'arcsec'"]
