"""``prex run``, the production loop, as a user runs it: against an emulated telescope.

The "telescope" is the HIL plant node (plant, emulated RTC, emulated ZeroMQ delay-line node)
in a spawned process on the endpoints of a config file; ``prex run --config FILE`` runs in a
subprocess, and this test listens to its status PUB like an engineering display.
"""

import json
import multiprocessing
import subprocess
import sys
import time

import pytest
import zmq

from hil_sim.nodes.plant_node import PlantRun, plant_process_main
from hil_sim.config import load_plant_config

SECONDS = 6.0


def write_site_config(tmp_path, controller=(), **links):
    endpoints = {
        "telemetry_endpoint": f"ipc://{tmp_path}/telemetry", "static_endpoint": f"ipc://{tmp_path}/static",
        "status_endpoint": f"ipc://{tmp_path}/status", "actuator_command_endpoint": f"ipc://{tmp_path}/dl-command",
        "actuator_status_endpoint": f"ipc://{tmp_path}/dl-status", **links,
    }
    text = "\n".join([
        'base = "ideal"',
        "[simulation]", f"duration_s = {SECONDS}",
        "[[array.telescopes]]", 'name = "U1"', "x_m = -9.925", "y_m = -20.335",
        "[[array.telescopes]]", 'name = "U2"', "x_m = 14.887", "y_m = 30.502",
        "[links]", *[f'{k} = "{v}"' for k, v in endpoints.items()],
        "[controller]", 'mode = "prex+woofer"', "woofer_gain = 0.2", *controller,
    ])
    path = tmp_path / "site.toml"
    path.write_text(text + "\n")
    return path


def test_prex_run_closes_the_loop_on_the_configured_links_and_publishes_its_status(tmp_path):
    site = write_site_config(tmp_path, controller=["gain_calibration = true"])
    config = load_plant_config(site)
    result = tmp_path / "plant.npz"
    plant = multiprocessing.get_context("spawn").Process(
        target=plant_process_main, args=(config, SECONDS, str(result), None, None, {}), daemon=True)
    plant.start()
    ctx = zmq.Context()
    display = ctx.socket(zmq.SUB)
    display.setsockopt(zmq.SUBSCRIBE, b"status")
    display.connect(config.links.status_endpoint)
    try:
        run = subprocess.Popen([sys.executable, "-m", "prex_ctrl.cli", "run", "--config", str(site),
                                "--seconds", "60", "--json"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        statuses = []
        deadline = time.monotonic() + 120
        while plant.is_alive() and time.monotonic() < deadline:
            if display.poll(100):
                topic, body = display.recv_multipart()
                statuses.append(json.loads(body))
        plant.join(timeout=30)
        run.send_signal(2)  # Ctrl-C: the loop leaves the delay lines holding, prints its status, exits 130
        out, err = run.communicate(timeout=60)
    finally:
        display.close(0)
        ctx.term()
        if plant.is_alive():
            plant.terminate()
    assert plant.exitcode == 0
    assert run.returncode == 130 and "Traceback" not in err, err  # 128 + SIGINT, after a clean stop
    final = json.loads(out)
    truth = PlantRun.load(result)
    frames = int(SECONDS * config.ao.frame_rate_hz)
    assert truth.late_frames == 0 and final["frame_counter"] == frames - 1
    assert final["counters"]["rtc"]["frame sets"]["completed"] == frames
    for required in ("protocol", "timestamp_ns", "frame_counter", "verdict", "wind", "predicted_opd_m",
                     "commands_m", "counters"):
        assert required in final
    assert final["protocol"] == "prex-wire 1" and set(final["predicted_opd_m"]) == {"U1-U2"}
    assert abs(final["wind"]["U1"]["speed_m_s"] - 10.0) < 0.5 and final["wind"]["U1"]["quality"] == "ok"
    # P-REx's gain calibration learnt on the FT, its state on the display's socket: the geometric
    # sensor's POL tip/tilt is ~0.9x the truth (docs/plant.md), so the gains sit a little above 1.
    calibration = statuses[-1]["gain_calibration"]
    assert calibration["enabled"] and set(calibration["gains"]) == {"U1", "U2"}
    assert calibration["accepted"] >= 10 and calibration["rejected"] <= 2, calibration
    assert all(0.9 < g < 1.4 for g in calibration["gains"].values()), calibration
    assert all(0.0 < s < 0.6 for s in calibration["gain_sigma"].values()), calibration  # prior: 1
    assert final["gain_calibration"]["windows"] >= calibration["windows"]
    # The display saw the status stream at about 10 Hz, "ok" while frames flowed, then "frozen"
    # once the telescope stopped sending (the delay lines hold).
    flowing = [s["verdict"] for s in statuses if 0 <= s["frame_counter"] < frames - 1]
    assert len(statuses) >= 3 * SECONDS and flowing and set(flowing) == {"ok"}, [s["verdict"] for s in statuses]
    assert final["verdict"].startswith("frozen")
    assert "frame" in err  # one summary line per second on stderr
    # The loop closed: the residual after the wind's first fit is far below the open OPD.
    settled = truth.tick_time_s > 3.5
    assert truth.residual_opd_m[settled].std() < 0.05 * truth.true_opd_m[settled].std()


@pytest.mark.parametrize("body, message", [
    ('[links]\nactuator = "serial"\n', "links.actuator: expected one of virtual, can, zmq"),
    ('[controller]\nmode = "tweeter"\n', "controller.mode: expected one of"),
    ('[controller]\ngain_calibration_window_s = 0.0\n', "controller.gain_calibration_window_s"),
    ('[controller]\ngain_calibration_min = 2.0\ngain_calibration_max = 1.5\n',
     "controller.gain_calibration_min: must be below gain_calibration_max"),
])
def test_prex_run_bad_config_names_the_key(tmp_path, body, message):
    bad = tmp_path / "bad.toml"
    bad.write_text(body)
    result = subprocess.run([sys.executable, "-m", "prex_ctrl.cli", "run", "--config", str(bad), "--seconds", "1"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and message in result.stderr and "Traceback" not in result.stderr


def test_prex_run_without_a_telescope_says_which_endpoint(tmp_path):
    site = write_site_config(tmp_path)
    text = site.read_text().replace('[controller]', 'request_timeout_s = 0.2\nrequest_retries = 1\n[controller]')
    site.write_text(text)
    result = subprocess.run([sys.executable, "-m", "prex_ctrl.cli", "run", "--config", str(site), "--seconds", "1"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "static" in result.stderr and "Traceback" not in result.stderr


def test_prex_run_feeds_the_accelerometers_on_their_own_endpoint_to_the_state_space_woofer(tmp_path):
    """With ``accelerometers.enabled`` and the state-space woofer, ``prex run`` subscribes to the
    samples on ``links.accelerometer_endpoint``, takes every one, and says ``ok`` only while they
    come (``accelerometers.state`` live)."""
    seconds = 3.0
    site = write_site_config(
        tmp_path, accelerometer_endpoint=f"ipc://{tmp_path}/accelerometers",
        controller=['woofer_model = "state_space"', "[accelerometers]", "enabled = true"])
    text = site.read_text().replace('mode = "prex+woofer"', 'mode = "woofer"')
    # A lock-stepped plant on a loaded machine pauses: no telemetry stall may be taken for one here.
    text = text.replace("[links]\n", "[links]\nstall_timeout_s = 30.0\n")
    site.write_text(text.replace(f"duration_s = {SECONDS}", f"duration_s = {seconds}"))
    config = load_plant_config(site)
    result = tmp_path / "plant.npz"
    plant = multiprocessing.get_context("spawn").Process(
        target=plant_process_main, args=(config, seconds, str(result), None, None, {}), daemon=True)
    plant.start()
    ctx = zmq.Context()
    display = ctx.socket(zmq.SUB)
    display.setsockopt(zmq.SUBSCRIBE, b"status")
    display.connect(config.links.status_endpoint)
    try:
        run = subprocess.Popen([sys.executable, "-m", "prex_ctrl.cli", "run", "--config", str(site),
                                "--seconds", "60", "--json"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        statuses = []
        deadline = time.monotonic() + 120
        while plant.is_alive() and time.monotonic() < deadline:
            if display.poll(100):
                statuses.append(json.loads(display.recv_multipart()[1]))
        plant.join(timeout=30)
        run.send_signal(2)
        out, err = run.communicate(timeout=60)
    finally:
        display.close(0)
        ctx.term()
        if plant.is_alive():
            plant.terminate()
    assert plant.exitcode == 0
    assert run.returncode == 130 and "Traceback" not in err, err
    final = json.loads(out)
    samples = int(seconds * config.accelerometers.rate_hz)
    assert PlantRun.load(result).counters["rtc"]["published"]["acc"] == samples
    assert final["counters"]["rtc"]["accelerometers"] == {"received": samples, "used": samples, "dropped": {},
                                                          "gaps": 0}
    assert final["accelerometers"]["fed"] == samples and final["accelerometers"]["stalls"] == 0
    flowing = [s for s in statuses if 0 <= s["frame_counter"] < int(seconds * config.ao.frame_rate_hz) - 1]
    assert flowing and {s["verdict"] for s in flowing} == {"ok"}
    assert {s["accelerometers"]["state"] for s in flowing} == {"live"}
