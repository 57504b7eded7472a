"""Instrument vibrations: lines and broadband recovered from PSDs, zeros, reset, seeds."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from hil_sim.interferometer.vibrations import InstrumentVibrations, VibrationLine

DT = 1.0 / 2000.0


def record(vib: InstrumentVibrations, n_ticks: int) -> np.ndarray:
    """OPD at ticks 0 .. n_ticks-1, shape (n_ticks, n_telescopes)."""
    out = np.empty((n_ticks, vib.n_telescopes))
    for k in range(n_ticks):
        vib.opd_m(out=out[k])
        vib.step()
    return out


def test_lines_recovered_from_welch_psd():
    lines = [
        VibrationLine(0, 18.3, 40e-9),
        VibrationLine(0, 47.0, 25e-9),
        VibrationLine(2, 73.1, 60e-9, phase_rad=1.0),
        VibrationLine(3, 200.0, 10e-9),
    ]
    vib = InstrumentVibrations(DT, 4, lines, rng=np.random.default_rng(5))
    x = record(vib, round(20.0 / DT))
    freqs, psd = signal.welch(x, fs=1 / DT, nperseg=8192, axis=0)  # 0.24 Hz bins
    df = freqs[1] - freqs[0]
    for line in lines:
        p = psd[:, line.telescope]
        near = np.abs(freqs - line.frequency_hz) < 1.5
        peak = freqs[near][np.argmax(p[near])]
        assert abs(peak - line.frequency_hz) <= df
        band = np.abs(freqs - line.frequency_hz) <= 4 * df  # the Hann main lobe and some
        assert math.sqrt(np.sum(p[band]) * df) == pytest.approx(line.amplitude_m, rel=0.02)
    # rms per telescope: lines add in power; telescope 1 has none
    rms = np.sqrt(np.mean(x**2, axis=0))
    np.testing.assert_allclose(rms[[0, 2, 3]], [math.hypot(40e-9, 25e-9), 60e-9, 10e-9], rtol=0.01)
    assert np.all(x[:, 1] == 0.0)


def test_explicit_phase_and_amplitude_are_rms():
    vib = InstrumentVibrations(DT, 1, [VibrationLine(0, 50.0, 1e-6, phase_rad=0.25)])
    x = record(vib, 400)[:, 0]
    t = np.arange(400) * DT
    np.testing.assert_allclose(x, math.sqrt(2) * 1e-6 * np.sin(2 * np.pi * 50.0 * t + 0.25), rtol=0, atol=1e-18)


@pytest.mark.parametrize("corner_hz", [2.0, 10.0, 100.0])
def test_broadband_rms_and_corner(corner_hz):
    rms = 30e-9
    vib = InstrumentVibrations(DT, 4, broadband_rms_m=rms, broadband_corner_hz=corner_hz,
                               rng=np.random.default_rng(2))
    x = record(vib, round(100.0 / DT))
    # ~100 s / (1 / (2 pi f_c)) independent samples per telescope: rms to < 3 %
    np.testing.assert_allclose(np.sqrt(np.mean(x**2, axis=0)), rms, rtol=0.04)
    assert np.sqrt(np.mean(x**2)) == pytest.approx(rms, rel=0.03)
    # shape: one-sided Lorentzian 2 sigma^2 / (pi f_c) / (1 + (f/f_c)^2) at f << Nyquist
    freqs, psd = signal.welch(x, fs=1 / DT, nperseg=4096, axis=0)
    model = 2 * rms**2 / (math.pi * corner_hz) / (1 + (freqs / corner_hz) ** 2)
    band = (freqs > corner_hz / 4) & (freqs < min(4 * corner_hz, 200.0))
    ratio = psd[band].mean(axis=1) / model[band]
    assert np.median(ratio) == pytest.approx(1.0, rel=0.1)


def test_broadband_is_stationary_from_the_first_tick():
    # many independent realisations: the rms at tick 0 and tick 1500 (2nd block) match
    vals = []
    for seed in range(400):
        vib = InstrumentVibrations(DT, 4, broadband_rms_m=1.0, broadband_corner_hz=5.0, rng=seed)
        first = vib.opd_m()
        vib.evolve_until(1500 * DT)
        vals.append((first, vib.opd_m()))
    vals = np.array(vals)  # (400, 2, 4)
    np.testing.assert_allclose(np.sqrt(np.mean(vals**2, axis=(0, 2))), 1.0, rtol=0.08)


def test_broadband_continuous_across_blocks():
    # the AR(1) state crosses block boundaries: lag-1 correlation is rho everywhere
    vib = InstrumentVibrations(DT, 1, broadband_rms_m=1.0, broadband_corner_hz=1.0, rng=3)
    x = record(vib, 20 * 1024)[:, 0]
    steps = np.diff(x)
    rho = math.exp(-2 * math.pi * 1.0 * DT)
    expected = math.sqrt(2 * (1 - rho))  # std of x[k+1] - x[k]
    at_boundaries = steps[1023::1024]
    assert np.std(steps) == pytest.approx(expected, rel=0.03)
    assert np.sqrt(np.mean(at_boundaries**2)) < 4 * expected


def test_zero_configuration_gives_exact_zeros():
    vib = InstrumentVibrations(DT, 4, rng=np.random.default_rng(0))
    x = record(vib, 3000)
    assert np.all(x == 0.0)
    vib = InstrumentVibrations(DT, 2, [VibrationLine(1, 10.0, 0.0)], broadband_rms_m=0.0)
    assert np.all(record(vib, 2000) == 0.0)


def test_reproducible_and_reset():
    lines = [VibrationLine(0, 18.0, 1e-8), VibrationLine(1, 33.0, 2e-8)]  # random phases

    def make(seed):
        return InstrumentVibrations(DT, 2, lines, broadband_rms_m=[5e-9, 0.0], rng=np.random.default_rng(seed))

    a_vib = make(9)
    a = record(a_vib, 3000)
    np.testing.assert_array_equal(record(make(9), 3000), a)
    assert not np.array_equal(record(make(10), 3000), a)
    a_vib.reset()
    assert a_vib.time_s == 0.0
    np.testing.assert_array_equal(record(a_vib, 3000), a)
    # per-telescope rms: telescope 1 has only its line
    assert np.std(a[:, 1]) == pytest.approx(2e-8, rel=0.02)


def test_opd_returns_a_copy():
    vib = InstrumentVibrations(DT, 1, [VibrationLine(0, 10.0, 1e-6, phase_rad=1.0)])
    a = vib.opd_m()
    a[0] = 123.0
    assert vib.opd_m()[0] != 123.0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_telescopes": 0}, "n_telescopes"),
        ({"lines": [VibrationLine(4, 10.0, 1e-9)]}, "telescope"),
        ({"lines": [VibrationLine(0, 1000.0, 1e-9)]}, "frequency_hz"),
        ({"lines": [VibrationLine(0, -5.0, 1e-9)]}, "frequency_hz"),
        ({"lines": [VibrationLine(0, 10.0, -1e-9)]}, "amplitude_m"),
        ({"lines": [VibrationLine(0, 10.0, 1e-9, phase_rad=math.nan)]}, "phase_rad"),
        ({"broadband_rms_m": -1e-9}, "broadband_rms_m"),
        ({"broadband_rms_m": [1e-9, 1e-9]}, "broadband_rms_m"),
        ({"broadband_corner_hz": 0.0}, "broadband_corner_hz"),
        ({"dt_s": -1.0}, "dt_s"),
    ],
)
def test_invalid_parameters(kwargs, match):
    kwargs = {"dt_s": DT, "n_telescopes": 4, **kwargs}
    with pytest.raises(ValueError, match=match):
        InstrumentVibrations(**kwargs)
