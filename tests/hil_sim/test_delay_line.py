"""Delay line: latency, settling, bandwidth, hard limits, slewing, reset, reproducibility."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil_sim.interferometer.delay_line import DelayLine

DT = 1.0 / 2000.0


def run(dl: DelayLine, commands) -> np.ndarray:
    """Command then step once per value; positions after each step."""
    out = np.empty(len(commands))
    for k, u in enumerate(commands):
        dl.command(u)
        dl.step()
        out[k] = dl.position_m
    return out


def gain_at(freq_hz: float, dt_s: float = DT, amplitude_m: float = 10e-9) -> float:
    """|position / command| for a small sinusoid, by lock-in over a whole number of periods."""
    dl = DelayLine(dt_s)
    n_settle, n = round(0.2 / dt_s), round(1.0 / dt_s)  # 1 s: integer number of periods
    k = np.arange(n_settle + n)
    y = run(dl, amplitude_m * np.sin(2 * np.pi * freq_hz * k * dt_s))[n_settle:]
    t = k[n_settle:] * dt_s
    return abs(2.0 / n * np.sum(y * np.exp(-2j * np.pi * freq_hz * t))) / amplitude_m


@pytest.mark.parametrize("latency_s", [0.0, 0.5e-3, 1e-3, 5e-3])
def test_no_motion_before_latency(latency_s):
    dl = DelayLine(DT, latency_s=latency_s)
    x = run(dl, [5e-6] * 20)
    n_lat = round(latency_s / DT)
    assert dl.latency_ticks == n_lat
    # position at t_cmd + latency is untouched; the first ZOH tick after it moves.
    assert np.all(x[:n_lat] == 0.0)
    assert x[n_lat] > 0.0


@pytest.mark.parametrize("step_m", [10e-6, -25e-6, 1e-3])
def test_step_settles_to_1nm(step_m):
    dl = DelayLine(DT)
    x = run(dl, [step_m] * round(2.0 / DT))
    err = np.abs(x - step_m)
    t_settle = (np.flatnonzero(err > 1e-9)[-1] + 1) * DT
    assert t_settle < 1.5
    assert err[-1] < 1e-12
    # the carriage has taken over: piezo back to mid-stroke
    assert abs(dl.piezo_position_m) < 1e-9
    assert dl.carriage_position_m == pytest.approx(step_m, abs=1e-9)


def test_small_step_is_taken_by_the_piezo():
    x = run(DelayLine(DT), [1e-6] * round(0.5 / DT))
    err = np.abs(x - 1e-6)

    def settle_s(tol_m):
        return (np.flatnonzero(err > tol_m)[-1] + 1) * DT

    # within 5 % after a few piezo time constants (1/(2 pi 200 Hz) ~ 0.8 ms) + latency;
    # the last nm waits for the carriage to stop moving under the piezo (its lag
    # ~ 2 zeta / w_p times the carriage speed).
    assert settle_s(50e-9) < 0.005
    assert settle_s(1e-9) < 0.3


def test_minus_3db_bandwidth_near_piezo_bandwidth():
    freqs = np.arange(160.0, 241.0, 10.0)
    gains = np.array([gain_at(f) for f in freqs])
    assert np.all(np.diff(gains) < 0)
    f3db = float(np.interp(-1 / math.sqrt(2), -gains, freqs))
    # 200 Hz configured; the ZOH sampling at 2 kHz costs a few per cent
    assert f3db == pytest.approx(200.0, rel=0.05)
    assert gain_at(20.0) == pytest.approx(1.0, abs=0.02)


def test_large_move_is_slewed_by_the_carriage():
    dl = DelayLine(DT)
    x = run(dl, [1.0] * round(3.5 / DT))
    v = np.diff(np.concatenate([[0.0], x])) / DT
    assert np.max(np.abs(v)) <= dl.slew_rate_m_s * (1 + 1e-9)
    at_slew = np.abs(v - dl.slew_rate_m_s) < 1e-9 * dl.slew_rate_m_s
    # 1 m at 0.5 m/s: ~2 s at the slew rate, then the carriage servo lands it
    assert at_slew.sum() * DT == pytest.approx(1.0 / dl.slew_rate_m_s, abs=0.1)
    assert abs(x[-1] - 1.0) < 1e-9
    assert abs(dl.piezo_position_m) < 1e-9


def test_end_stop_and_recovery():
    dl = DelayLine(DT, carriage_stroke_m=1e-3, slew_rate_m_s=0.05)
    x = run(dl, [1.0] * round(0.5 / DT))  # far beyond the travel
    assert dl.setpoint_m == dl.stroke_m
    assert x[-1] == pytest.approx(dl.stroke_m, abs=1e-12)
    x = run(dl, [0.0] * round(2.0 / DT))  # comes back cleanly, no wind-up
    assert abs(x[-1]) < 1e-9


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_command_rejected(bad):
    dl = DelayLine(DT)
    dl.command(1e-6)
    with pytest.raises(ValueError, match="setpoint_m"):
        dl.command(bad)
    assert dl.setpoint_m == 1e-6  # the held setpoint is unchanged


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"dt_s": 0.0}, "dt_s"),
        ({"latency_s": 0.3e-3}, "latency_s"),
        ({"latency_s": -1e-3}, "latency_s"),
        ({"piezo_bandwidth_hz": 1500.0}, "piezo_bandwidth_hz"),
        ({"carriage_bandwidth_hz": 0.0}, "carriage_bandwidth_hz"),
        ({"carriage_bandwidth_hz": 300.0}, "carriage_bandwidth_hz"),
        ({"piezo_damping": 0.0}, "piezo_damping"),
        ({"piezo_stroke_m": -1.0}, "piezo_stroke_m"),
        ({"carriage_stroke_m": math.nan}, "carriage_stroke_m"),
        ({"slew_rate_m_s": 0.0}, "slew_rate_m_s"),
        ({"readback_noise_m": -1e-9}, "readback_noise_m"),
    ],
)
def test_invalid_parameters(kwargs, name):
    kwargs = {"dt_s": DT, **kwargs}
    with pytest.raises(ValueError, match=name):
        DelayLine(**kwargs)


configs = st.fixed_dictionaries(
    {
        "dt_s": st.sampled_from([1 / 1000, 1 / 2000]),
        "latency_s": st.sampled_from([0.0, 1e-3, 3e-3]),
        "piezo_bandwidth_hz": st.floats(20.0, 400.0),
        "piezo_damping": st.floats(0.1, 2.0),
        "piezo_stroke_m": st.floats(1e-6, 1e-4),
        "carriage_bandwidth_hz": st.floats(0.5, 20.0),
        "carriage_damping": st.floats(0.1, 2.0),
        "carriage_stroke_m": st.floats(1e-5, 30.0),
        "slew_rate_m_s": st.floats(1e-3, 1.0),
    }
)
finite = st.one_of(
    st.floats(-1e-4, 1e-4),  # within the piezo
    st.floats(-50.0, 50.0),  # carriage moves and end stops
    st.floats(allow_nan=False, allow_infinity=False),  # anything finite, up to +-1.8e308
)
segments = st.lists(
    st.tuples(st.one_of(finite, st.sampled_from([math.nan, math.inf, -math.inf])),
              st.integers(1, 40), st.floats(0.0, 1e-3)),  # (setpoint, hold ticks, noise rms)
    min_size=1, max_size=12,
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(config=configs, segs=segments, seed=st.integers(0, 2**32 - 1))
def test_limits_hold_for_any_command_sequence(config, segs, seed):
    dl = DelayLine(**config)
    rng = np.random.default_rng(seed)
    slew_tick = dl.slew_rate_m_s * dl.dt_s
    eps = 8 * np.spacing(dl.stroke_m)  # rounding of positions near the stroke
    prev = dl.position_m
    for setpoint, hold, noise in segs:
        for _ in range(hold):
            u = setpoint + noise * rng.standard_normal() if math.isfinite(setpoint) else setpoint
            if not math.isfinite(u):
                with pytest.raises(ValueError):
                    dl.command(u)
            else:
                dl.command(u)
            dl.step()
            x = dl.position_m
            assert math.isfinite(x)
            assert abs(x) <= dl.stroke_m
            assert abs(x - prev) <= slew_tick + eps
            assert abs(dl.carriage_position_m) <= dl.carriage_stroke_m
            assert abs(dl.piezo_position_m) <= dl.piezo_stroke_m + eps
            prev = x


def test_reset_restores_initial_state():
    dl = DelayLine(DT, readback_noise_m=3e-9, rng=np.random.default_rng(7))
    cmds = np.concatenate([np.full(300, 0.2), np.linspace(0, 1e-5, 300)])
    first = run(dl, cmds)
    reads_a = [dl.readback_m()]
    dl.reset()
    assert dl.time_s == 0.0 and dl.position_m == 0.0 and dl.setpoint_m == 0.0
    assert dl.carriage_position_m == 0.0 and dl.piezo_position_m == 0.0
    np.testing.assert_array_equal(run(dl, cmds), first)
    assert [dl.readback_m()] == reads_a


def test_readback_noise_and_reproducibility():
    def readbacks(seed):
        dl = DelayLine(DT, readback_noise_m=5e-9, rng=np.random.default_rng(seed))
        dl.command(1e-6)
        out = np.empty(5000)
        for k in range(out.size):
            dl.step()
            out[k] = dl.readback_m()
            assert dl.readback_m() == out[k]  # fixed within a tick
        return out - 1e-6, dl

    a, dl = readbacks(3)
    b, _ = readbacks(3)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, readbacks(4)[0])
    assert np.std(a[2000:]) == pytest.approx(5e-9, rel=0.05)
    assert dl.position_m == pytest.approx(1e-6, abs=1e-12)  # noise is readback only


def test_evolve_until_and_time():
    dl = DelayLine(DT)
    dl.evolve_until(0.1)
    assert dl.tick == 200 and dl.time_s == pytest.approx(0.1)
    dl.evolve_until(0.1)  # already there
    assert dl.tick == 200
    with pytest.raises(ValueError, match="t_s"):
        dl.evolve_until(0.05)
