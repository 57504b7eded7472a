"""``prex hil`` end to end: the stream computed once and reused, AOT files in the report, progress.

Two short runs of the real command (two UTs, 6 s: the report's figures need 6) on a private stream folder: the first
computes the open-loop stream, the second finds it, and both print the same tables.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from tests.configs import TWO_UTS_TOML



def prex(*args, stream_dir):
    env = dict(os.environ, PREX_STREAM_DIR=str(stream_dir))
    return subprocess.run([sys.executable, "-m", "prex_ctrl.cli", *args], capture_output=True, text=True,
                          timeout=600, env=env)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hil")
    config = tmp / "two_uts.toml"
    config.write_text(TWO_UTS_TOML)
    streams = tmp / "streams"
    first = prex("hil", "--config", str(config), "--seconds", "6", "--json", "--report", str(tmp / "report"),
                 stream_dir=streams)
    second = prex("hil", "--config", str(config), "--seconds", "6", "--json", stream_dir=streams)
    return tmp, config, streams, first, second


def test_the_stream_is_computed_once_and_reused_with_the_same_tables(runs):
    _, config, streams, first, second = runs
    assert first.returncode == 0, first.stderr
    assert second.returncode == 0, second.stderr
    assert "open-loop stream" in first.stderr and "computed" in first.stderr
    assert "reused" in second.stderr and "computed (" not in second.stderr
    assert json.loads(first.stdout) == json.loads(second.stdout)
    assert len([p for p in streams.iterdir() if (p / "stream.json").is_file()]) == 1
    assert not list(streams.glob("*.partial-*"))


def test_progress_names_the_kernels_the_stream_and_each_mode_with_an_eta(runs):
    _, _, _, first, _ = runs
    err = first.stderr
    assert err.startswith("prex hil: 1 setting(s) x 3 modes")
    assert "numba kernels: ready" in err
    # 2 UTs x 6 s is below the size worth worker processes: computed here, one telescope at a time.
    assert "open-loop stream: 3000/6000 AO frames, ETA" in err
    for mode in ("open", "woofer", "prex+woofer"):
        assert f"{mode} " in err
    assert "Traceback" not in err


def test_report_has_an_aot_file_per_telescope_matching_its_npz(runs):
    from drivers.files.aot_read import read_aot
    from drivers.files.npz import read_npz

    tmp, config, _, first, _ = runs
    folder = tmp / "report" / str(config.stem) / "telemetry"
    for telescope in ("U1", "U2"):
        npz = read_npz(folder / f"two_uts_{telescope}.npz")
        aot = read_aot(folder / f"two_uts_{telescope}_aot.fits")
        assert aot.residual_slopes.shape == npz.residual_slopes.shape
        np.testing.assert_allclose(aot.residual_slopes, npz.residual_slopes, rtol=1e-6, atol=1e-12,
                                   equal_nan=True)
        np.testing.assert_allclose(aot.dm_commands, npz.dm_commands, rtol=1e-6, atol=1e-15)
