"""The accelerometers over the real-time links: plant process -> ZeroMQ (ipc) -> ControllerNode -> woofer.

Lock-stepped, the run with the accelerometers' feed-forward must be the in-process run of the
same seed to the wire's 1-nm setpoint rounding (as tests/hil/test_hil_links.py for the rest of
the loop), and must differ from the run without them (so the samples did reach the woofer).
With the samples damaged on the wire they are counted and dropped, and with the stream
stalled the loop goes on, the woofer on the FT alone, and the status says so.
"""

import numpy as np
import pytest

from hil_sim.config import load_plant_config
from hil_sim.faults.messages import MessageFaults
from prex_ctrl.hil.in_process import run_closed_loop
from prex_ctrl.hil.over_links import run_over_links

SECONDS = 3.0
GAIN = 0.3
SETTLE = 1.0  # s, statistics start: a woofer-only run need not wait for P-REx's first fits
TWO_UTS = [{"name": "U1", "x_m": -9.925, "y_m": -20.335}, {"name": "U2", "x_m": 14.887, "y_m": 30.502}]
# The vibrations of vlti_vibrations on the `ideal` sensors (a fringe tracker continuous in the
# residual: the 1-nm rounding stays 1 nm); a lock-stepped run on a loaded machine is no stall.
OVERRIDES = {"simulation.duration_s": SECONDS, "array.telescopes": TWO_UTS, "links.stall_timeout_s": 30.0,
             "controller.woofer_model": "state_space"}
FAULT_PACING = {"answer_timeout_s": 30.0}


@pytest.fixture(scope="module")
def config():
    return load_plant_config("vlti_vibrations", overrides={**OVERRIDES, "accelerometers.enabled": True})


@pytest.fixture(scope="module")
def in_process(config):
    return run_closed_loop(config, "woofer", SECONDS, woofer_gain=GAIN, settle_s=SETTLE)


def _acc_ledger(result) -> dict:
    return result.counters["links"]["controller"]["rtc"]["accelerometers"]


def test_lockstep_run_with_accelerometers_over_the_links_is_the_in_process_run(config, in_process):
    over = run_over_links(config, "woofer", SECONDS, woofer_gain=GAIN, settle_s=SETTLE)
    samples = int(SECONDS * config.accelerometers.rate_hz)
    assert over.counters["links"]["plant"]["rtc"]["published"]["acc"] == samples
    assert _acc_ledger(over) == {"received": samples, "used": samples, "dropped": {}, "gaps": 0}
    status = over.counters["links"]["accelerometers"]
    assert status["state"] == "live" and status["fed"] == samples and status["stalls"] == 0
    assert over.counters["links"]["verdict"] == "ok"
    assert over.counters["links"]["controller"]["freezes"] == 0 and over.counters["links"]["late_frames"] == 0
    assert not np.isnan(over.setpoints_m).any()
    # Setpoints travel as integer nm: each line differs by <= 0.5 nm, a baseline by <= 1 nm.
    np.testing.assert_allclose(over.setpoints_m, in_process.setpoints_m, rtol=0, atol=0.6e-9)
    assert np.max(np.abs(over.residual_opd_m - in_process.residual_opd_m)) < 1.5e-9
    # ... and the accelerometers made a difference that the rounding cannot explain.
    without = run_closed_loop(load_plant_config("vlti_vibrations", overrides=OVERRIDES), "woofer", SECONDS,
                              woofer_gain=GAIN, settle_s=SETTLE)
    assert np.max(np.abs(without.setpoints_m - in_process.setpoints_m)) > 20e-9


def test_damaged_samples_are_counted_and_a_stall_falls_back_to_the_ft_alone(config):
    """Damaged and repeated samples are dropped by reason; from 2 s on the stream is silent:
    within accelerometers.stall_timeout_s the woofer forgets them and goes on with the FT, the
    loop keeps acting on every frame, and the status is not ``ok``."""
    faults = MessageFaults(np.random.default_rng(3), truncate=0.02, corrupt=0.02, duplicate=0.02,
                           stall=(2.0, 100.0))
    over = run_over_links(config, "woofer", SECONDS, woofer_gain=GAIN, settle_s=SETTLE,
                          plant_options={**FAULT_PACING, "rtc_options": {"accelerometer_faults": faults}})
    injected = over.counters["links"]["plant"]["rtc"]["injected accelerometers"]
    ledger = _acc_ledger(over)
    assert ledger["received"] == injected["sent"] == ledger["used"] + sum(ledger["dropped"].values())
    dropped = ledger["dropped"]
    assert dropped.get("duplicate", 0) == injected["duplicate"] > 0
    assert dropped.get("truncated", 0) + dropped.get("shape mismatch", 0) == injected["truncate"] > 0
    assert dropped.get("bad magic", 0) + dropped.get("unknown version", 0) == injected["corrupt"] > 0
    assert injected["stall"] == int((SECONDS - 2.0) * config.accelerometers.rate_hz)
    status = over.counters["links"]["accelerometers"]
    assert status["state"] == "stale" and status["stalls"] == 1
    assert status["age s"] >= SECONDS - 2.0 - 0.01
    assert over.counters["links"]["verdict"].startswith("degraded: accelerometers stalled")
    # The loop never stopped: every frame acted on, no hold, no safe state.
    rtc = over.counters["links"]["controller"]["rtc"]
    assert rtc["frame sets"]["completed"] == int(SECONDS * config.ao.frame_rate_hz)
    assert over.counters["links"]["controller"]["freezes"] == 0 and over.counters["links"]["late_frames"] == 0
    assert not np.isnan(over.setpoints_m).any()
    # On the FT alone after the stall, the residual stays that of a working loop (the open
    # loop's vibrations are ~300 nm rms per baseline).
    after = over.tick_time_s >= 2.2
    assert np.sqrt(np.mean(over.residual_opd_m[after] ** 2)) < 150e-9


def test_the_integrator_woofer_has_no_use_for_them_in_process_either():
    """As the controller node does not subscribe, the in-process loop feeds no sample to an
    integrator woofer: the run is the one without accelerometers (and does not fail)."""
    base = {**OVERRIDES, "controller.woofer_model": "integrator", "simulation.duration_s": 1.0}
    on = run_closed_loop(load_plant_config("vlti_vibrations", overrides={**base, "accelerometers.enabled": True}),
                         "woofer", 1.0, woofer_gain=0.2, settle_s=0.5)
    off = run_closed_loop(load_plant_config("vlti_vibrations", overrides=base), "woofer", 1.0, woofer_gain=0.2,
                          settle_s=0.5)
    assert np.array_equal(on.setpoints_m, off.setpoints_m)
