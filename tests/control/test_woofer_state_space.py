"""The state-space woofer in a closed loop written here: exposure-mean FT, latency, held commands, pure delay.

The loop is independent of the plant's code: a disturbance (lines + a slow drift), a fringe
tracker that averages over its exposure and adds white noise, a measurement latency, commands
every AO frame that reach the delay line after a pure delay.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from prex_ctrl.config import ConfigError
from prex_ctrl.control.two_stage import TwoStageController
from prex_ctrl.control.woofer import WooferController
from prex_ctrl.control.woofer_state_space import StateSpaceWoofer

TICK = 5e-4          # the loop's own clock, s
FT_RATE = 1000.0     # Hz
AO_RATE = 500.0      # Hz
LATENCY = 1e-3       # FT read-out, s
DELAY = 2e-3         # command to delay line, s
NOISE = 10e-9        # FT noise, m rms


def closed_loop(controller, lines, seconds=5.0, seed=1, drift_to=None):
    """Residual of a loop driven by ``controller`` (WooferController or StateSpaceWoofer), per tick."""
    rng = np.random.default_rng(seed)
    n = int(round(seconds / TICK))
    per_exposure = int(round(1 / FT_RATE / TICK))
    per_frame = int(round(1 / AO_RATE / TICK))
    lat, dly = int(round(LATENCY / TICK)), int(round(DELAY / TICK))
    t = np.arange(n) * TICK
    x = 80e-9 * np.sin(2 * math.pi * 0.2 * t)
    for f, rms in lines:
        if drift_to is None:
            phase = 2 * math.pi * f * t
        else:  # the line moves linearly from f to drift_to over the second half of the run
            f_t = np.where(t < seconds / 2, f, f + (drift_to - f) * np.minimum((t - seconds / 2) / 0.5, 1.0))
            phase = 2 * math.pi * np.cumsum(f_t) * TICK
        x = x + math.sqrt(2) * rms * np.sin(phase + 0.7)
    applied = np.zeros(n + dly + 1)
    residual = np.empty(n)
    acc, pending, u = 0.0, [], np.zeros(1)
    state_space = isinstance(controller, StateSpaceWoofer)
    for k in range(n):
        residual[k] = x[k] - applied[k]
        acc += residual[k]
        if (k + 1) % per_exposure == 0:
            centroid = (k + 1 - per_exposure + 0.5 * (per_exposure - 1)) * TICK
            pending.append((k + 1 + lat, acc / per_exposure + NOISE * rng.standard_normal(), centroid))
            acc = 0.0
        while pending and pending[0][0] <= k + 1:
            _, m, centroid = pending.pop(0)
            if state_space:
                controller.step([m], centroid)
            else:
                u = controller.step([m])
        if (k + 1) % per_frame == 0:
            if state_space:
                u = controller.command_at((k + 1) * TICK)
            applied[k + 1 + dly:] = u[0]
    return t, residual


def line_power(t, r, f, t0):
    """Power of the residual's component at ``f`` (lock-in over t >= t0), m^2."""
    sel = t >= t0
    z = np.exp(-2j * math.pi * f * t[sel])
    return 2.0 * abs(np.mean(r[sel] * z)) ** 2


def _woofer(**kw):
    return StateSpaceWoofer(0.3, FT_RATE, 1, NOISE, command_delay_s=DELAY, hold_s=1 / AO_RATE, **kw)


@pytest.mark.parametrize("f_line", [18.5, 47.0, 72.0])
def test_a_pure_line_is_rejected_10_db_more_than_by_the_integrator(f_line):
    lines = [(f_line, 100e-9)]
    t, r_int = closed_loop(WooferController("integrator", 0.3, FT_RATE, 1), lines)
    woofer = _woofer()
    t, r_ss = closed_loop(woofer, lines)
    gain_db = 10 * math.log10(line_power(t, r_ss, f_line, 3.0) / line_power(t, r_int, f_line, 3.0))
    assert gain_db <= -10.0, f"state space only {gain_db:.1f} dB below the integrator at {f_line} Hz"
    assert any(abs(m.frequency_hz - f_line) < 0.2 for m in woofer.modes[0])
    # and the whole residual, noise included, is smaller
    assert np.std(r_ss[t >= 3.0]) < 0.5 * np.std(r_int[t >= 3.0])


def test_a_drifting_line_is_identified_again():
    woofer = _woofer(identify_window_s=2.0)
    t, r = closed_loop(woofer, [(20.0, 100e-9)], seconds=8.0, drift_to=23.0)
    assert any(abs(m.frequency_hz - 23.0) < 0.3 for m in woofer.modes[0]), woofer.modes
    assert woofer.identifications >= 2
    assert line_power(t, r, 23.0, 6.5) < 0.1 * (100e-9) ** 2  # >= 10 dB below the line's power


def test_without_lines_it_models_the_turbulence_alone():
    woofer = _woofer()
    t, r = closed_loop(woofer, [], seconds=4.0)
    assert woofer.modes == [[]]
    assert np.std(r[t >= 2.0]) < 20e-9  # noise-limited: the slow drift is tracked


def test_the_two_stage_controller_runs_it_and_projects_on_the_delay_lines():
    ctrl = TwoStageController(n_telescopes=3, ao_rate_hz=AO_RATE, ft_rate_hz=FT_RATE, woofer_gain=0.3,
                              crossover_hz=0.0, stroke_m=1e-3, slew_m_s=1.0, mode="woofer",
                              woofer_model="state_space",
                              woofer_options={"noise_rms_m": NOISE, "command_delay_s": DELAY})
    assert isinstance(ctrl.woofer, StateSpaceWoofer)
    for k in range(50):
        ctrl.on_fringe_measurement(np.array([1e-7, 0.0, -1e-7]), time_s=k * 1e-3)
        sp = ctrl.on_ao_frame(None, now_s=k * 1e-3 + 5e-4)
    assert np.all(np.isfinite(sp))
    assert sp[0] == 0.0  # the reference delay line holds
    assert ctrl.counters["ft_measurements"] == 50
    with pytest.raises(ValueError, match="woofer_model"):
        TwoStageController(n_telescopes=2, ao_rate_hz=AO_RATE, ft_rate_hz=FT_RATE, woofer_gain=0.3,
                           crossover_hz=0.0, stroke_m=1e-3, slew_m_s=1.0, woofer_model="kalman")


def test_bad_settings_name_the_parameter():
    with pytest.raises(ValueError, match="gain must be in \\(0, 1\\)"):
        StateSpaceWoofer(1.2, FT_RATE, 1, NOISE, command_delay_s=DELAY, hold_s=0.002)
    with pytest.raises(ValueError, match="measured_residual_opd must have shape"):
        _woofer().step([0.0, 0.0], 0.0)


def test_config_refuses_unknown_models_and_large_gains():
    from hil_sim.config import load_plant_config
    with pytest.raises(ConfigError, match="controller.woofer_model"):
        load_plant_config("vlti_vibrations", {"controller.woofer_model": "lqr"})
    with pytest.raises(ConfigError, match="controller.woofer_gain"):
        load_plant_config("vlti_vibrations", {"controller.woofer_model": "state_space",
                                               "controller.woofer_gain": 1.5})


def test_accelerometers_make_a_line_above_the_ft_nyquist_frequency_a_mode_and_reject_it():
    """FT at 100 Hz, a 72 Hz line: alone the woofer cannot see it; with the accelerometers (their
    response: the documented 2nd-order Butterworth band-pass, applied here with scipy) it can."""
    from scipy import signal

    ft_rate, noise, f_line, rms = 100.0, 50e-9, 72.0, 70e-9
    tick, n = 1e-3, 6000
    rng = np.random.default_rng(4)
    t = np.arange(n) * tick
    w = 2 * math.pi * f_line
    x = math.sqrt(2) * rms * np.sin(w * t + 0.4)
    sos = signal.butter(2, [1.0, 400.0], btype="bandpass", fs=1 / tick, output="sos")
    acc = signal.sosfilt(sos, -w * w * x) + 2e-5 * math.sqrt(500.0) * rng.standard_normal(n)
    spec = {"rate_hz": 1000.0, "highpass_hz": 1.0, "lowpass_hz": 400.0, "noise_m_s2_rthz": 2e-5}

    def run(with_acc):
        woofer = StateSpaceWoofer(0.3, ft_rate, 1, noise, command_delay_s=1.5e-3, hold_s=2e-3,
                                  accelerometer=spec if with_acc else None)
        applied = np.zeros(n + 3)
        residual = np.empty(n)
        acc_sum, pending = 0.0, []
        for k in range(n):
            if with_acc:
                woofer.on_acceleration([acc[k]], k * tick)
            residual[k] = x[k] - applied[k]
            acc_sum += residual[k]
            if (k + 1) % 10 == 0:
                pending.append((k + 3, acc_sum / 10 + noise * rng.standard_normal(), (k - 4.5) * tick))
                acc_sum = 0.0
            while pending and pending[0][0] <= k + 1:
                _, m, centroid = pending.pop(0)
                woofer.step([m], centroid)
            if (k + 1) % 2 == 0:
                applied[k + 3:] = woofer.command_at((k + 1) * tick)[0]  # reaches samples 2 ticks later
        return residual, woofer

    r_ft, w_ft = run(False)
    r_acc, w_acc = run(True)
    assert not any(abs(m.frequency_hz - f_line) < 0.5 for m in w_ft.modes[0])
    assert any(abs(m.frequency_hz - f_line) < 0.5 for m in w_acc.modes[0])
    gain_db = 10 * math.log10(line_power(t, r_acc, f_line, 3.0) / line_power(t, r_ft, f_line, 3.0))
    assert gain_db <= -6.0, f"accelerometers only {gain_db:.1f} dB"


def test_a_stalled_accelerometer_stream_leaves_the_lines_only_it_showed_and_the_loop_on_the_ft():
    """FT at 100 Hz, a 72 Hz line seen only by the accelerometers: when their stream stops,
    the woofer forgets it at once (no blind prediction of a line it can no longer see), and
    the loop goes on as the FT-only woofer does."""
    from scipy import signal

    ft_rate, noise, f_line, rms = 100.0, 50e-9, 72.0, 70e-9
    tick, n, stop = 1e-3, 8000, 5000
    rng = np.random.default_rng(4)
    t = np.arange(n) * tick
    w = 2 * math.pi * f_line
    x = math.sqrt(2) * rms * np.sin(w * t + 0.4)
    sos = signal.butter(2, [1.0, 400.0], btype="bandpass", fs=1 / tick, output="sos")
    acc = signal.sosfilt(sos, -w * w * x) + 2e-5 * math.sqrt(500.0) * rng.standard_normal(n)
    spec = {"rate_hz": 1000.0, "highpass_hz": 1.0, "lowpass_hz": 400.0, "noise_m_s2_rthz": 2e-5}

    def run(acc_until):
        woofer = StateSpaceWoofer(0.3, ft_rate, 1, noise, command_delay_s=1.5e-3, hold_s=2e-3,
                                  accelerometer=spec)
        noise_rng = np.random.default_rng(9)
        applied = np.zeros(n + 3)
        residual = np.empty(n)
        acc_sum, pending, modes_at_stop = 0.0, [], None
        for k in range(n):
            if k < acc_until:
                woofer.on_acceleration([acc[k]], k * tick)
            elif k == acc_until:
                before = list(woofer.modes[0])
                woofer.accelerometers_stalled()
                modes_at_stop = (before, list(woofer.modes[0]))
            residual[k] = x[k] - applied[k]
            acc_sum += residual[k]
            if (k + 1) % 10 == 0:
                pending.append((k + 3, acc_sum / 10 + noise * noise_rng.standard_normal(), (k - 4.5) * tick))
                acc_sum = 0.0
            while pending and pending[0][0] <= k + 1:
                _, m, centroid = pending.pop(0)
                woofer.step([m], centroid)
            if (k + 1) % 2 == 0:
                applied[k + 3:] = woofer.command_at((k + 1) * tick)[0]
        return residual, modes_at_stop

    r_stop, (before, after) = run(stop)
    assert any(abs(m.frequency_hz - f_line) < 0.5 for m in before)
    assert not any(abs(m.frequency_hz - f_line) < 0.5 for m in after)
    r_ft, _ = run(0)  # never any sample: stalled at once
    late = t >= (stop + 500) * tick
    # After the stall the residual is the FT-only loop's (the line, not amplified), within 10 %.
    assert np.sqrt(np.mean(r_stop[late] ** 2)) == pytest.approx(np.sqrt(np.mean(r_ft[late] ** 2)), rel=0.1)
    with pytest.raises(ValueError, match="accelerometer"):
        StateSpaceWoofer(0.3, ft_rate, 1, noise, command_delay_s=1.5e-3, hold_s=2e-3).accelerometers_stalled()
