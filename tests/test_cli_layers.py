"""``prex layers`` as a user runs it: montage, layer table, verdict, JSON, bad files."""

import json
import subprocess
import sys

import pytest

from hil_sim.plant import HILPlant
from hil_sim.recorder import record_run
from prex_ctrl.config import load_config

ONE_UT = [{"name": "U1", "x_m": -9.925, "y_m": -20.335}]


def prex(*args):
    return subprocess.run([sys.executable, "-m", "prex_ctrl.cli.main", *args],
                          capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    folder = tmp_path_factory.mktemp("layers")
    for preset in ("vlti_gravity", "three_layer"):
        config = load_config(preset, overrides={"simulation.duration_s": 4.0, "array.telescopes": ONE_UT})
        record_run(HILPlant(config)).write(folder, formats=("npz",))
    return folder


def test_single_layer_json_figure_and_verdict(recordings, tmp_path):
    figure = tmp_path / "montage.png"
    result = prex("layers", str(recordings / "vlti_gravity_U1.npz"), "--json", "--figure", str(figure))
    assert result.returncode == 0, result.stderr
    payload = json.loads(result.stdout)
    assert payload["verdict"] == "single dominant layer" and payload["classification"] == "single"
    top = payload["layers"][0]
    assert top["speed_m_s"] == pytest.approx(10.0, rel=0.05)   # the simulated 10 m/s at 45 deg
    assert top["direction_deg"] == pytest.approx(45.0, abs=3.0)
    assert top["strength"] > 0.6 and len(payload["layers"]) == 1
    assert payload["figure"] == str(figure)
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and figure.stat().st_size > 30_000
    # the montage's offsets: 0 first (the template), then increasing up to ~0.48 s
    dts = [lag["dt_s"] for lag in payload["lags"]]
    assert dts[0] == 0 and dts == sorted(dts) and 0.3 < dts[-1] <= 0.5 and len(dts) >= 7


def test_three_layers_are_multiple_in_the_table(recordings):
    result = prex("layers", str(recordings / "three_layer_U1.npz"))
    assert result.returncode == 0, result.stderr
    first = result.stdout.splitlines()[0]
    assert "multiple strong layers" in first
    assert "speed m/s" in result.stdout and "strength" in result.stdout
    # the 0.4-strength 5 m/s ground layer leads; it does not dominate
    row = result.stdout.splitlines()[2].split()
    assert row[0] == "1" and float(row[1]) == pytest.approx(5.0, rel=0.15)


def test_help_teaches():
    result = prex("layers", "--help")
    assert result.returncode == 0 and "examples" in result.stdout and "--figure" in result.stdout
    assert "layers" in prex("--help").stdout


def test_bad_files_are_named_without_a_traceback(recordings, tmp_path):
    missing = prex("layers", str(tmp_path / "absent.npz"))
    assert missing.returncode == 2 and "absent.npz: no such file" in missing.stderr
    junk = tmp_path / "junk.npz"
    junk.write_text("not telemetry")
    result = prex("layers", str(junk))
    assert result.returncode == 2 and "junk.npz: not a telemetry file" in result.stderr
    cut = tmp_path / "cut.npz"
    data = (recordings / "vlti_gravity_U1.npz").read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    result = prex("layers", str(cut))
    assert result.returncode == 2 and "cut.npz" in result.stderr
    for r in (missing, result):
        assert "Traceback" not in r.stderr


def test_bad_figure_path_is_named(recordings, tmp_path):
    result = prex("layers", str(recordings / "vlti_gravity_U1.npz"), "--figure", str(tmp_path / "m.jpg"))
    assert result.returncode == 2 and "m.jpg" in result.stderr and ".png" in result.stderr
