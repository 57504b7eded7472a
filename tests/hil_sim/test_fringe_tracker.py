"""Fringe tracker: photon-noise level, exposure averaging, latency, timing, presets."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil_sim.interferometer.fringe_tracker import BRIGHT, FAINT, FringeTracker, photon_noise_opd_m

DT = 1.0 / 2000.0


def collect(ft: FringeTracker, residual, n_ticks: int):
    """Drive ``residual(tick) -> (n_baselines,)`` for n_ticks; all measurements polled."""
    out = []
    for k in range(n_ticks):
        ft.observe(residual(k))
        ft.step()
        out.extend(ft.poll())
    return out


def test_photon_noise_formula():
    # sigma_phi = sqrt(2) / (V sqrt(N)), OPD = sigma_phi lambda / 2 pi
    assert photon_noise_opd_m(1e4, 1.0, 2.2e-6) == pytest.approx(
        math.sqrt(2) / 100 * 2.2e-6 / (2 * math.pi), rel=1e-12)
    assert FringeTracker.bright(DT).noise_rms_m == pytest.approx(9.79e-9, rel=1e-3)
    assert FringeTracker.faint(DT).noise_rms_m == pytest.approx(154.7e-9, rel=1e-3)
    assert FringeTracker(DT, noise_rms_m=42e-9).noise_rms_m == 42e-9


@pytest.mark.parametrize("preset", ["bright", "faint"])
def test_noise_std_matches_configuration(preset):
    ft = getattr(FringeTracker, preset)(DT, n_baselines=6, rng=np.random.default_rng(1))
    n_exp = 4000
    zeros = np.zeros(6)
    meas = collect(ft, lambda k: zeros, n_exp * ft.ticks_per_exposure)
    opd = np.array([m.opd_m for m in meas])
    assert opd.shape[0] >= n_exp - 2
    # 24000 samples: std of the std ~0.5 %
    assert np.std(opd) == pytest.approx(ft.noise_rms_m, rel=0.02)
    assert abs(np.mean(opd)) < 4 * ft.noise_rms_m / math.sqrt(opd.size)
    # baselines independent
    corr = np.corrcoef(opd.T)
    assert np.max(np.abs(corr - np.eye(6))) < 0.1


@pytest.mark.parametrize("freq_hz", [7.0, 37.0, 80.0, 100.0, 137.0])
def test_exposure_average_is_a_discrete_sinc(freq_hz):
    dt, rate = 1.0 / 1000.0, 100.0
    ft = FringeTracker(dt, rate_hz=rate, n_baselines=1, latency_s=0.0, noise_rms_m=0.0)
    n = ft.ticks_per_exposure
    amp, phi = 1e-6, 0.3
    meas = collect(ft, lambda k: [amp * math.sin(2 * math.pi * freq_hz * k * dt + phi)], 200 * n)
    t = np.array([m.time_s for m in meas])
    y = np.array([m.opd_m[0] for m in meas])
    w = math.pi * freq_hz * dt
    gain = math.sin(n * w) / (n * math.sin(w))  # mean of n samples of a sinusoid
    # each measurement is the sinusoid scaled by the gain at the exposure centroid
    np.testing.assert_allclose(y, amp * gain * np.sin(2 * math.pi * freq_hz * t + phi), rtol=0, atol=1e-15)
    # ... which the continuous sinc approximates
    assert abs(gain) == pytest.approx(abs(np.sinc(freq_hz / rate)), abs=0.01)


def test_linear_drift_equals_value_at_time_s():
    ft = FringeTracker(DT, rate_hz=250.0, n_baselines=2, latency_s=0.0, noise_rms_m=0.0)
    rate = np.array([1e-6, -3e-6])  # m/s
    meas = collect(ft, lambda k: rate * k * DT, 2000)
    for m in meas:
        np.testing.assert_allclose(m.opd_m, rate * m.time_s, rtol=1e-12, atol=1e-20)


@pytest.mark.parametrize("latency_s", [0.0, 0.5e-3, 1e-3, 3.5e-3, 20e-3])
def test_latency_exact_in_ticks(latency_s):
    ft = FringeTracker(DT, rate_hz=200.0, n_baselines=3, latency_s=latency_s, noise_rms_m=0.0)
    n, lat = ft.ticks_per_exposure, round(latency_s / DT)
    assert ft.latency_ticks == lat
    arrivals = []  # (tick after which poll returned it, measurement)
    for k in range(20 * n):
        ft.observe(np.full(3, float(k // n)))  # exposure j sees the constant j
        ft.step()
        arrivals.extend((ft.tick, m) for m in ft.poll())
    assert [m.index for _, m in arrivals] == list(range(len(arrivals)))
    for tick, m in arrivals:
        j = m.index
        assert tick == (j + 1) * n + lat  # not one tick earlier, not later
        assert m.available_s == pytest.approx(tick * DT, abs=1e-15)
        assert m.time_s == pytest.approx((j * n + (n - 1) / 2) * DT, abs=1e-15)
        np.testing.assert_array_equal(m.opd_m, np.full(3, float(j)))
    assert len(arrivals) == (20 * n - lat) // n


def test_poll_returns_each_measurement_once_and_queues_when_not_polled():
    ft = FringeTracker(DT, rate_hz=1000.0, n_baselines=1, latency_s=1e-3, noise_rms_m=0.0)
    ft.evolve_until(0.02)
    got = ft.poll()
    assert [m.index for m in got] == list(range(19))  # the 20th is still in latency
    assert ft.poll() == []
    ft.step()
    ft.step()
    assert [m.index for m in ft.poll()] == [19]
    with pytest.raises(ValueError):
        got[0].opd_m[0] = 1.0  # measurements are read-only


@pytest.mark.parametrize("rate_hz", [300.0, 3000.0, 0.0, 1500.0])
def test_rate_not_dividing_clock_rejected(rate_hz):
    with pytest.raises(ValueError, match="rate_hz"):
        FringeTracker(DT, rate_hz=rate_hz)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"latency_s": 0.3e-3}, "latency_s"),
        ({"latency_s": -1e-3}, "latency_s"),
        ({"n_baselines": 0}, "n_baselines"),
        ({"visibility": 1.5}, "visibility"),
        ({"photons_per_exposure": 0.0}, "photons_per_exposure"),
        ({"noise_rms_m": -1e-9}, "noise_rms_m"),
        ({"wavelength_m": 0.0}, "wavelength_m"),
    ],
)
def test_invalid_parameters(kwargs, name):
    with pytest.raises(ValueError, match=name):
        FringeTracker(DT, **kwargs)


def test_observe_checks_shape_and_finiteness():
    ft = FringeTracker(DT, n_baselines=6)
    with pytest.raises(ValueError, match="shape"):
        ft.observe(np.zeros(4))
    with pytest.raises(ValueError, match="finite"):
        ft.observe(np.full(6, np.nan))


def test_reproducible_from_seed_and_reset():
    def run(seed):
        ft = FringeTracker.faint(DT, n_baselines=6, rng=np.random.default_rng(seed))
        r = np.linspace(-1e-7, 1e-7, 6)
        return ft, np.array([m.opd_m for m in collect(ft, lambda k: r, 2000)])

    ft, a = run(11)
    _, b = run(11)
    _, c = run(12)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    ft.reset()
    assert ft.time_s == 0.0 and ft.poll() == []
    r = np.linspace(-1e-7, 1e-7, 6)
    np.testing.assert_array_equal(np.array([m.opd_m for m in collect(ft, lambda k: r, 2000)]), a)


def test_presets_and_overrides():
    assert FringeTracker.bright(DT).rate_hz == BRIGHT["rate_hz"] == 1000.0
    ft = FringeTracker.faint(DT, n_baselines=1, latency_s=0.0)
    assert ft.rate_hz == FAINT["rate_hz"] == 100.0 and ft.latency_ticks == 0
    assert ft.ticks_per_exposure == 20
