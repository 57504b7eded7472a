"""A new user's first hour with ``prex``, as a subprocess: one test per complaint it answers.

Instant commands (no numba, scipy or matplotlib for ``--help``/``--version``, checked by the
modules loaded, not by a time), one vocabulary of flags, every bad value refused up front
naming its flag or key and the allowed range, and a reason with every failed wind fit.
"""
from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from drivers.files.npz import read_npz, write_npz
from hil_sim.config import load_plant_config
from hil_sim.plant import HILPlant
from hil_sim.recording.recorder import record_run

COMMANDS = ("hil", "wind", "run", "layers", "replay", "tune", "survey", "emulate", "monitor")
HEAVY = ("numba", "scipy", "matplotlib", "control", "astropy", "aotpy", "filterpy", "zmq", "can", "distributed")


def prex(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "prex_ctrl", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    folder = tmp_path_factory.mktemp("run")
    plant = HILPlant(load_plant_config(overrides={"simulation.duration_s": 2.5}))
    record_run(plant).write(folder, formats=("npz",))
    return folder / "vlti_gravity_U1.npz"


# --------------------------------------------------------------------------- instant commands

LOADED = """
import sys
from prex_ctrl.cli.main import main
code = main(sys.argv[1:])
print("LOADED", " ".join(sorted({m.split(".")[0] for m in sys.modules})))
"""


@pytest.mark.parametrize("args", [["--help"], ["--version"], *[[c, "--help"] for c in COMMANDS]],
                         ids=lambda a: " ".join(a))
def test_help_and_version_load_no_numerical_library(args):
    done = subprocess.run([sys.executable, "-c", LOADED, *args], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    loaded = set(done.stdout.split("LOADED", 1)[1].split())
    assert "prex_ctrl" in loaded and not loaded & set(HEAVY), sorted(loaded & set(HEAVY))


def test_python_dash_m_prex_ctrl_is_prex():
    done = prex("--version")
    assert done.returncode == 0 and done.stdout.startswith("prex-ctrl ")
    assert "examples" in prex("--help").stdout


# --------------------------------------------------------------------------- one vocabulary


def help_of(command):
    done = prex(command, "--help")
    assert done.returncode == 0
    return " ".join(done.stdout.split())


@pytest.mark.parametrize("command", ["hil", "replay", "tune", "layers", "survey"])
def test_every_command_that_writes_files_takes_report_dir(command):
    assert "--report DIR" in help_of(command)


@pytest.mark.parametrize("command", COMMANDS)
def test_json_and_quiet_on_every_command(command):
    text = help_of(command)
    assert "--json" in text and "--quiet" in text


@pytest.mark.parametrize("command", ["wind", "layers", "survey", "replay"])
def test_start_and_duration_are_the_data_window_everywhere(command):
    text = help_of(command)
    assert "--start-s START_S start of the analysed data" in text
    assert "--duration-s DURATION_S length of the analysed data" in text


@pytest.mark.parametrize("command", ["layers", "survey"])
def test_the_subaperture_flags_come_together(command):
    text = help_of(command)
    assert "--on-grid" in text and "--all-subapertures" in text and "subapertures:" in text


def test_layers_report_writes_the_montage_and_json_and_takes_the_window(recording, tmp_path):
    done = prex("layers", str(recording), "--report", str(tmp_path / "out"), "--start-s", "0.5",
                "--duration-s", "1.5", "--quiet", "--json")
    assert done.returncode == 0, done.stderr
    assert done.stderr == ""  # --quiet
    payload = json.loads(done.stdout)
    assert payload["figure"] == str(tmp_path / "out" / "layers.png")
    assert (tmp_path / "out" / "layers.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "out" / "layers.json").read_text()) == payload
    # The window is the data analysed: a different window gives different per-offset peaks.
    whole = json.loads(prex("layers", str(recording), "--json", "--quiet").stdout)
    assert whole["lags"] != payload["lags"]


def test_survey_report_writes_csv_and_json(recording, tmp_path):
    done = prex("survey", str(recording.parent), "--report", str(tmp_path / "s"), "--jobs", "1", "--quiet")
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "s" / "survey.csv").read_text().startswith("path,kind")
    n_files = len(list(recording.parent.glob("*.npz")))
    assert json.loads((tmp_path / "s" / "survey.json").read_text())["summary"]["n_sources"] == n_files


def test_replay_start_s_cuts_the_data_and_stats_start_s_moves_the_statistics(recording, tmp_path):
    done = prex("replay", str(recording), "--start-s", "0.2", "--stats-start-s", "2.1", "--json", "--quiet")
    assert done.returncode == 0, done.stderr
    payload = json.loads(done.stdout)
    assert payload["n_frames"] == 1150 and payload["start_s"] == pytest.approx(2.1)


# --------------------------------------------------------------------------- bad values, up front


@pytest.mark.parametrize("value", ["-1", "0", "nan"])
def test_wind_duration_must_be_positive(recording, value):
    done = prex("wind", str(recording), "--duration-s", value)
    assert done.returncode == 2 and "argument --duration-s" in done.stderr and "(0, inf)" in done.stderr
    assert "pol_slopes" not in done.stderr and "Traceback" not in done.stderr


def test_a_window_past_the_data_names_the_flag_and_the_range(recording):
    done = prex("wind", str(recording), "--start-s", "1", "--duration-s", "5")
    assert done.returncode == 2 and "--duration-s 5: only 1.5 s recorded" in done.stderr


@pytest.mark.parametrize("command", ["hil", "tune"])
def test_seconds_nan_names_the_flag(command):
    done = prex(command, "--seconds", "nan")
    assert done.returncode == 2 and "argument --seconds" in done.stderr and "[5, inf)" in done.stderr
    assert "simulation.duration_s" not in done.stderr


def test_a_bad_toml_value_is_not_overridden_by_a_flag(tmp_path):
    config = tmp_path / "neg.toml"
    config.write_text('base = "vlti_gravity"\n[simulation]\nduration_s = -5\n')
    done = prex("hil", "--config", str(config), "--seconds", "6", "--links", "in-process")
    assert done.returncode == 2 and "neg.toml: simulation.duration_s: -5.0 is out of range" in done.stderr
    assert "s of sky" not in done.stderr  # refused before any simulation


def test_survey_of_a_file_says_it_is_a_file(recording):
    done = prex("survey", str(recording))
    assert done.returncode == 2 and "a file, not a folder" in done.stderr and "prex wind" in done.stderr


@pytest.mark.parametrize("command", [["hil", "--seconds", "6", "--links", "in-process"], ["tune"]])
def test_report_under_a_file_fails_before_the_first_simulation(tmp_path, command):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    done = prex(*command, "--report", str(blocker / "report"), timeout=60)
    assert done.returncode == 2 and f"--report {blocker / 'report'}: is under {blocker}, a file" in done.stderr
    assert "s of sky" not in done.stderr


# --------------------------------------------------------------------------- verdicts with a reason


def variant(recording, tmp_path, name, **changes):
    rec = read_npz(recording)
    path = tmp_path / f"{name}.npz"
    write_npz(dataclasses.replace(rec, **changes), path)
    return path


def test_all_nan_slopes_are_the_reason(recording, tmp_path):
    rec = read_npz(recording)
    path = variant(recording, tmp_path, "nan", residual_slopes=np.full_like(rec.residual_slopes, np.nan))
    payload = json.loads(prex("wind", str(path), "--json").stdout)
    assert payload["quality"] != "ok" and "every residual slope" in payload["reason"]
    table = prex("layers", str(path), "--quiet").stdout
    assert "reason: every residual slope of the analysed frames is NaN" in table


def test_a_nan_command_column_is_the_reason(recording, tmp_path):
    rec = read_npz(recording)
    commands = rec.dm_commands.copy()
    commands[:, 7] = np.nan
    path = variant(recording, tmp_path, "column", dm_commands=commands)
    done = prex("wind", str(path))
    assert done.returncode == 0
    assert f"reason: DM command column 7 (of {commands.shape[1]}) is NaN in {rec.n_frames} of {rec.n_frames} frames" \
        in done.stdout


def test_too_few_frames_are_the_reason(recording, tmp_path):
    rec = read_npz(recording)
    cut = {k: getattr(rec, k)[:50] for k in ("residual_slopes", "dm_commands", "frame_counter", "timestamp_s",
                                             "true_piston_m") if getattr(rec, k) is not None}
    path = variant(recording, tmp_path, "short", ft_opd_m=None, ft_time_s=None, **cut)
    payload = json.loads(prex("wind", str(path), "--json").stdout)
    assert payload["quality"] != "ok" and payload["reason"].startswith("only 50 frames (0.1 s) analysed")
    survey = prex("survey", str(tmp_path), "--jobs", "1", "--quiet").stdout
    assert "only 50 frames" in survey


def test_a_good_recording_has_no_reason(recording):
    payload = json.loads(prex("wind", str(recording), "--json").stdout)
    assert payload["quality"] == "ok" and payload["reason"] is None


def test_the_layer_montage_draws_the_tracks_it_reports_inside_its_maps(recording):
    """The montage of `prex layers --report`: verdict in the title, each layer's track end
    (r = v dt / pitch) inside every map, the fitted peaks on the tracks' line, legend off the data."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from prex_ctrl.cli.layers_command import analyse_layers
    from prex_ctrl.reporting.layer_plots import VERDICTS, layer_montage_figure

    report, _, maps, lags = analyse_layers(read_npz(recording))
    assert report.classification == "single"
    fig = layer_montage_figure(maps, lags, report, title="U1")
    FigureCanvasAgg(fig)
    fig.canvas.draw()
    assert VERDICTS["single"] in fig._suptitle.get_text()
    map_axes = [ax for ax in fig.axes if ax.get_visible() and ax.images]
    assert len(map_axes) == 12
    for ax in map_axes:
        ends = [ln for ln in ax.lines if ln.get_marker() == "+"]
        assert len(ends) == len(report.layers)
        x0, x1 = ax.get_xlim()
        y0, y1 = ax.get_ylim()
        for end in ends:
            assert x0 < end.get_xdata()[0] < x1 and y0 < end.get_ydata()[0] < y1
    tracks = [ax for ax in fig.axes if ax.get_visible() and not ax.images and ax.lines and ax.get_legend()][0]
    line = tracks.lines[0]
    slope = np.polyfit(line.get_xdata(), line.get_ydata(), 1)[0]
    dots = [ln for ln in tracks.lines if ln.get_marker() == "o"]
    assert len(dots) >= 3
    for dot in dots:
        assert dot.get_ydata()[0] == pytest.approx(slope * dot.get_xdata()[0], abs=0.3)
    renderer = fig.canvas.get_renderer()
    legend = tracks.get_legend().get_window_extent(renderer)
    for ax in map_axes + [tracks]:
        assert not legend.overlaps(ax.get_window_extent(renderer))
