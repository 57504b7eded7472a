"""``prex layers`` as a user runs it: montage, layer table, verdict, JSON, bad files, site wind."""

import json
import subprocess
import sys

import pytest

from hil_sim.plant import HILPlant
from hil_sim.recording.recorder import record_run
from prex_ctrl.estimation.site_wind import site_comparison
from hil_sim.config import load_plant_config
from prex_ctrl.estimation.wind_fit import WindEstimate

ONE_UT = [{"name": "U1", "x_m": -9.925, "y_m": -20.335}]
#: The CIAO folder's site monitor: 1 m/s below the simulated 10 m/s; the WFS +x axis points
#: 90 deg East of North, so the layer moving towards 45 deg (WFS) blows from 45 + 90 + 180.
CIAO_SITE_SPEED, CIAO_SKY_ROTATION = 9.0, 90.0


def prex(*args):
    return subprocess.run([sys.executable, "-m", "prex_ctrl.cli.main", *args],
                          capture_output=True, text=True, timeout=120, check=False)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    folder = tmp_path_factory.mktemp("layers")
    for preset in ("vlti_gravity", "three_layer"):
        config = load_plant_config(preset, overrides={"simulation.duration_s": 4.0, "array.telescopes": ONE_UT})
        record_run(HILPlant(config)).write(folder, formats=("npz",))
    return folder


@pytest.fixture(scope="module")
def ciao_folder(tmp_path_factory):
    """A raw ESO CIAO loop-data folder whose header carries the site monitor's wind."""
    pytest.importorskip("aotpy")
    from hil_sim.recording.eso_writer import write_ciao_recording

    config = load_plant_config("vlti_gravity", overrides={"simulation.duration_s": 2.5, "simulation.seed": 6,
                                                    "array.telescopes": ONE_UT})
    record = record_run(HILPlant(config)).records()[0]
    return write_ciao_recording(record, tmp_path_factory.mktemp("eso") / "CIAO_2018-06-27T03-00",
                                site_wind_speed_m_s=CIAO_SITE_SPEED, sky_rotation_deg=CIAO_SKY_ROTATION)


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
    # a project NPZ carries no site monitor: the comparison keys are there and empty
    assert payload["site_speed_m_s"] is None and payload["speed_minus_site_m_s"] is None
    assert payload["direction_minus_site_deg"] is None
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


def test_eso_folder_is_compared_with_the_site_monitor(ciao_folder):
    result = prex("layers", str(ciao_folder), "--json", "--sky-rotation-deg", str(CIAO_SKY_ROTATION))
    assert result.returncode == 0, result.stderr
    payload = json.loads(result.stdout)
    assert payload["verdict"] == "single dominant layer"
    assert payload["site_speed_m_s"] == CIAO_SITE_SPEED
    assert payload["site_from_deg"] == pytest.approx((45.0 + CIAO_SKY_ROTATION + 180.0) % 360.0)
    assert payload["sky_rotation_deg"] == CIAO_SKY_ROTATION
    speed = payload["wind"]["speed_m_s"]
    assert payload["speed_minus_site_m_s"] == pytest.approx(speed - CIAO_SITE_SPEED)
    assert abs(payload["speed_minus_site_m_s"] - 1.0) < 0.5   # the simulated 10 m/s vs the site's 9
    assert abs(payload["direction_minus_site_deg"]) < 3.0      # rotated to the sky, the winds agree
    # the P-REx wind compared is the one prex wind (and prex survey) fit
    wind = prex("wind", str(ciao_folder), "--json")
    assert wind.returncode == 0, wind.stderr
    assert speed == pytest.approx(json.loads(wind.stdout)["speed_m_s"], rel=1e-9)


def test_site_line_in_the_table_needs_the_sky_rotation(ciao_folder):
    result = prex("layers", str(ciao_folder))   # WFS axes taken as the sky's: 90 deg off
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    site = next(l for l in lines if "site monitor wind" in l)
    assert f"{CIAO_SITE_SPEED:.2f} m/s from 315.0 deg" in site and "sky rotation 0 deg" in site
    diff = next(l for l in lines if "P-REx - site" in l)
    direction = float(diff.split("direction ")[-1].split()[0])
    assert direction == pytest.approx(-CIAO_SKY_ROTATION, abs=3.0)
    speed = float(diff.split("speed ")[-1].split()[0])
    assert abs(speed - 1.0) < 0.5


def _estimate(speed, direction):
    nan = float("nan")
    return WindEstimate(speed_m_s=speed, direction_deg=direction, vx_m_s=nan, vy_m_s=nan,
                        speed_err_m_s=nan, direction_err_deg=nan, quality="ok")


def test_site_comparison_conventions():
    # towards 350 deg (WFS), rotated by 20 -> 10 deg on the sky; the site wind from 190 blows
    # towards 10: no difference, across the 0/360 wrap
    got = site_comparison(_estimate(12.0, 350.0), 10.5, 190.0, sky_rotation_deg=20.0)
    assert got["speed_minus_site_m_s"] == pytest.approx(1.5)
    assert got["direction_minus_site_deg"] == pytest.approx(0.0, abs=1e-9)
    assert site_comparison(_estimate(12.0, 100.0), 10.0, 270.0)["direction_minus_site_deg"] == pytest.approx(10.0)
    assert site_comparison(_estimate(12.0, 80.0), 10.0, 270.0)["direction_minus_site_deg"] == pytest.approx(-10.0)
    # a speed without a direction, no site wind at all, no fitted wind
    assert site_comparison(_estimate(12.0, 80.0), 10.0, None)["direction_minus_site_deg"] is None
    assert site_comparison(_estimate(12.0, 80.0), None, None)["speed_minus_site_m_s"] is None
    assert site_comparison(_estimate(float("nan"), float("nan")), 10.0, 270.0)["speed_minus_site_m_s"] is None
    with pytest.raises(ValueError, match="--sky-rotation-deg"):
        site_comparison(_estimate(12.0, 80.0), 10.0, 270.0, sky_rotation_deg=float("inf"))


def test_layers_write_their_estimates_back_as_aot(tmp_path):
    from drivers.files.aot_read import read_atmospheric_estimate
    from hil_sim.plant import HILPlant
    from hil_sim.recording.recorder import record_run
    from hil_sim.config import load_plant_config

    plant = HILPlant(load_plant_config(overrides={"simulation.duration_s": 3.0,
                                            "array.telescopes": [{"name": "U1", "x_m": 0.0, "y_m": 0.0}]}))
    paths = record_run(plant).write(tmp_path, formats=("npz",))
    result = prex("layers", str(paths[0]), "--json", "--write-aot", str(tmp_path / "aot"))
    assert result.returncode == 0, result.stderr
    layers = json.loads(result.stdout)["layers"]
    back = read_atmospheric_estimate(tmp_path / "aot" / f"{paths[0].stem}_prex.fits")
    assert back["speed_m_s"].ravel()[0] == pytest.approx(layers[0]["speed_m_s"], rel=1e-6)
