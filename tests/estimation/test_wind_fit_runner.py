"""The wind fit off the frame path (prex_ctrl.estimation.wind_fit_runner): same result, fixed frame, robust.

A worker process fits on a shared-memory ring while the pipeline goes on; the fit's wind takes
effect D frames after its window, whichever runner computed it. Checked on plant telemetry:
the pistons of an inline and a process pipeline are identical, the wind changes exactly at
frame window + D, and a worker that dies or stops answering is replaced by inline fits
(counted) without changing a single piston.
"""

from __future__ import annotations

import dataclasses
import os
import signal
from multiprocessing.shared_memory import SharedMemory

import numpy as np
import pytest

from hil_sim.plant import HILPlant
from prex_ctrl.hil.in_process import plant_geometry
from prex_ctrl.runtime.assembly import make_pipeline, pipeline_settings
from prex_ctrl.config import ConfigError
from hil_sim.config import load_plant_config
from prex_ctrl.estimation.wind_fit_runner import InlineFitRunner, ProcessFitRunner, WindFitTask, make_fit_runner

WINDOW_S, EVERY_S, DELAY_S = 1.0, 0.5, 0.1
N_FRAMES = 1120  # fits submitted at frames 499, 749, 999; applied 50 frames later


@pytest.fixture(scope="module")
def telemetry():
    """(config, plant, residual slopes (F, 2 tel, 2, N, N), commands (F, 2 tel, A)) of 2 UTs, open loop."""
    base = load_plant_config("vlti_gravity")
    config = load_plant_config("vlti_gravity", overrides={
        "simulation.duration_s": 3.0, "simulation.seed": 7,
        "array.telescopes": [dataclasses.asdict(t) for t in base.array.telescopes[:2]]})
    plant = HILPlant(config)
    res, cmd = [], []
    while len(res) < N_FRAMES:
        step = plant.step(None)
        if step.ao_frames:
            res.append(np.stack([f.residual_slopes for f in step.ao_frames]))
            cmd.append(np.stack([f.commands for f in step.ao_frames]))
    return config, plant, np.array(res), np.array(cmd)


def _run(pipeline, res, cmd, after=None):
    """Pistons (F, n_tel) and the frames where a wind took effect; ``after(k)`` runs after frame k."""
    pistons, fitted = [], []
    for k in range(res.shape[0]):
        out = pipeline.on_frames(res[k], cmd[k], k * pipeline.dt)
        pistons.append(out.pistons)
        if out.fitted:
            fitted.append(k)
        if after is not None:
            after(k)
    return np.array(pistons), fitted


def _pipeline(plant, runner, **runner_options):
    return make_pipeline(plant.config, plant_geometry(plant), wind_window_s=WINDOW_S, wind_every_s=EVERY_S, fit_delay_s=DELAY_S,
                         fit_runner=runner, fit_runner_options=runner_options or None)


@pytest.fixture(scope="module")
def inline_run(telemetry):
    _, plant, res, cmd = telemetry
    with _pipeline(plant, "inline") as pipe:
        pistons, fitted = _run(pipe, res, cmd)
        return pistons, fitted, pipe.fit_history


def test_process_runner_gives_the_inline_pistons_and_applies_at_the_same_frame(telemetry, inline_run):
    _, plant, res, cmd = telemetry
    pistons, fitted, history = inline_run
    # Windows end at frames W-1 + j*every; each wind takes effect D = 50 frames later.
    assert fitted == [499 + 50, 749 + 50, 999 + 50]
    assert sum(est.ok for _, ests, _ in history for est in ests) >= 4  # of 6 (1 s windows)
    assert np.ptp(pistons[:549]) == 0.0 and np.ptp(pistons[549:]) > 0.0  # silent until the first wind
    with _pipeline(plant, "process") as pipe:
        got, got_fitted = _run(pipe, res, cmd)
        assert pipe.fit_runner.kind == "process" and pipe.fit_runner.fallbacks == 0
        assert got_fitted == fitted
        np.testing.assert_array_equal(got, pistons)
        assert len(pipe.fit_waits_s) == 3


def test_zero_delay_applies_in_the_frame_that_completes_the_window(telemetry):
    _, plant, res, cmd = telemetry
    with make_pipeline(plant.config, plant_geometry(plant), wind_window_s=WINDOW_S, wind_every_s=EVERY_S, fit_delay_s=0.0) as pipe:
        _, fitted = _run(pipe, res[:760], cmd[:760])
    assert fitted == [499, 749]


def test_a_bounded_fit_history_keeps_the_latest_updates(telemetry, inline_run):
    _, plant, res, cmd = telemetry
    _, _, history = inline_run
    with make_pipeline(plant.config, plant_geometry(plant), wind_window_s=WINDOW_S, wind_every_s=EVERY_S, fit_delay_s=DELAY_S,
                       fit_history_limit=2) as pipe:
        _run(pipe, res, cmd)
        kept = pipe.fit_history
        assert [t for t, _, _ in kept] == [t for t, _, _ in history[-2:]]
        assert len(pipe.fit_durations_s) == len(pipe.fit_waits_s) == 2
        assert pipe.fit_count == len(history) == 3  # the count covers the run
        assert pipe.longest_fit_wait_s == 0.0  # inline: the fit is computed, not waited for
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="fit_history_limit"):
            make_pipeline(plant.config, plant_geometry(plant), fit_history_limit=bad)


def test_a_killed_worker_is_replaced_by_inline_fits(telemetry, inline_run):
    _, plant, res, cmd = telemetry
    with _pipeline(plant, "process") as pipe:
        runner = pipe.fit_runner

        def kill_after_first_fit(k):
            if k == 600:
                os.kill(runner.worker_pid, signal.SIGKILL)

        got, fitted = _run(pipe, res, cmd, kill_after_first_fit)
        assert not runner.alive
        assert runner.fallbacks == 2  # the fits of frames 749 and 999
        assert fitted == inline_run[1]
        np.testing.assert_array_equal(got, inline_run[0])


def test_a_stopped_worker_times_out_then_fits_go_inline(telemetry, inline_run):
    _, plant, res, cmd = telemetry
    with _pipeline(plant, "process", timeout_s=0.3) as pipe:
        runner = pipe.fit_runner

        def stop_after_first_fit(k):
            if k == 600:
                os.kill(runner.worker_pid, signal.SIGSTOP)

        got, _ = _run(pipe, res, cmd, stop_after_first_fit)
        assert runner.fallbacks == 2 and not runner.alive
        assert any("no answer within 0.3 s" in r for r in runner.fallback_reasons)
        assert max(pipe.fit_waits_s) >= 0.3
        np.testing.assert_array_equal(got, inline_run[0])


def test_close_stops_the_worker_and_frees_the_shared_ring(telemetry):
    _, plant, _, _ = telemetry
    pipe = _pipeline(plant, "process")
    runner = pipe.fit_runner
    name, pid = runner._shm.name, runner.worker_pid
    pipe.close()
    assert not runner.alive
    with pytest.raises(FileNotFoundError):
        SharedMemory(name=name)
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)


def test_runner_direct_api_fits_the_ring_window(telemetry, inline_run):
    """submit/collect on a ring filled by hand: the worker sees the parent's writes."""
    _, plant, _, _ = telemetry
    _, _, history = inline_run
    with _pipeline(plant, "inline") as pipe:
        task = pipe.fit_runner.task
    inline = InlineFitRunner(task)
    rng = np.random.default_rng(3)
    inline.ring[:] = rng.standard_normal(task.ring_shape) * 1e-7
    with ProcessFitRunner(task) as worker:
        worker.ring[:] = inline.ring
        for end in (task.window_frames - 1, task.ring_frames + 30):
            a = worker.collect(worker.submit(end))
            b = inline.collect(inline.submit(end))
            assert [e.quality for e in a.estimates] == [e.quality for e in b.estimates]
            assert [e.zero_lag_variance for e in a.estimates] == [e.zero_lag_variance for e in b.estimates]
        with pytest.raises(KeyError, match="ticket"):
            worker.collect(12345)
    assert history  # the module's inline run produced fits to compare the API against


def test_bad_settings_are_refused(telemetry):
    _, plant, _, _ = telemetry
    with pytest.raises(ValueError, match="shorter than wind_every_s"):
        make_pipeline(plant.config, plant_geometry(plant), wind_window_s=1.0, wind_every_s=0.5, fit_delay_s=0.5)
    with pytest.raises(ValueError, match="fit_delay_s"):
        make_pipeline(plant.config, plant_geometry(plant), fit_delay_s=-0.1)
    with pytest.raises(ValueError, match="wind fit runner"):
        make_pipeline(plant.config, plant_geometry(plant), fit_runner="thread")
    with pytest.raises(ValueError, match="timeout_s"):
        make_fit_runner("process", WindFitTask(1, 8, 9, np.ones((2, 2), bool), np.ones((2, 2), bool),
                                               100.0, 1.0), timeout_s=0.0)
    with pytest.raises(ConfigError, match="wind_fit_delay_s"):
        load_plant_config("vlti_gravity", overrides={"controller.wind_fit_delay_s": 1.0})
    with pytest.raises(ConfigError, match="wind_fit_runner"):
        load_plant_config("vlti_gravity", overrides={"controller.wind_fit_runner": "thread"})
    assert pipeline_settings(load_plant_config("vlti_gravity").controller)["fit_delay_s"] == 0.1
