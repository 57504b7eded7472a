"""Spectral diagnostics on synthetic signals of known spectra."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from prex_ctrl.estimation.spectra import (
    band_mean,
    band_rms,
    coherence,
    default_nperseg,
    piston_amplitude_trend_17_6,
    piston_trend_17_3,
    psd,
    reverse_cumulative_rms,
    turnover_frequency,
)

FS = 500.0


def test_white_noise_flat_psd_at_the_right_level():
    rng = np.random.default_rng(1)
    sigma = 2.0e-7
    x = rng.normal(0.0, sigma, 100_000)
    f, p = psd(x, FS)
    assert f[0] == 0.0 and f[-1] == pytest.approx(FS / 2)
    level = 2 * sigma**2 / FS  # one-sided density of white noise, m^2/Hz
    assert band_mean(f, p, 1.0, 240.0) == pytest.approx(level, rel=0.02)
    # flat: the low and high halves agree
    assert band_mean(f, p, 1.0, 100.0) == pytest.approx(band_mean(f, p, 150.0, 240.0), rel=0.05)


def test_sinusoid_rms_and_reverse_cumulative():
    rng = np.random.default_rng(2)
    t = np.arange(50_000) / FS
    amp, f0 = 3.0, 37.0
    x = amp * np.sin(2 * np.pi * f0 * t + 0.3) + rng.normal(0.0, 0.1, t.size)
    f, p = psd(x, FS, nperseg=4096)
    assert band_rms(f, p, f0 - 1.0, f0 + 1.0) == pytest.approx(amp / math.sqrt(2), rel=0.01)
    rc = reverse_cumulative_rms(f, p)
    assert rc[0] == pytest.approx(np.std(x), rel=0.01)
    assert np.all(np.diff(rc) <= 1e-15)
    # everything above the line is the noise only: 0.1 * sqrt((250 - 40) / 250)
    k = np.searchsorted(f, f0 + 3.0)
    assert rc[k] == pytest.approx(0.1 * math.sqrt((FS / 2 - f[k]) / (FS / 2)), rel=0.05)


def test_reverse_cumulative_rms_at_zero_is_the_std_of_coloured_noise():
    rng = np.random.default_rng(3)
    b, a = signal.butter(2, 5.0, fs=FS)
    x = signal.lfilter(b, a, rng.normal(size=(3, 40_000)), axis=-1)[:, 2000:]
    f, p = psd(x, FS)
    assert p.shape == (3, f.size)
    np.testing.assert_allclose(reverse_cumulative_rms(f, p)[:, 0], x.std(axis=-1), rtol=0.03)


def test_coherence_of_a_known_coherent_part():
    rng = np.random.default_rng(4)
    n = 60_000
    common = rng.normal(size=n)
    # x = s + n1, y = s + n2 with equal powers: C = Ss^2 / ((Ss + Sn1)(Ss + Sn2)) = 1/4
    x = common + rng.normal(size=n)
    y = common + rng.normal(size=n)
    f, c = coherence(x, y, FS, nperseg=512)
    assert band_mean(f, c, 5.0, 240.0) == pytest.approx(0.25, abs=0.02)
    # a coherent part confined below 10 Hz: coherence high there, at the bias level above
    b, a = signal.butter(4, 10.0, fs=FS)
    low = signal.lfilter(b, a, rng.normal(size=n)) * 10.0
    x2 = low + 0.1 * rng.normal(size=n)
    y2 = -2.0 * low + 0.1 * rng.normal(size=n)  # gain and sign do not matter
    f, c2 = coherence(x2, y2, FS, nperseg=512)
    assert band_mean(f, c2, 1.0, 5.0) > 0.98
    assert band_mean(f, c2, 100.0, 240.0) < 0.05
    with pytest.raises(ValueError, match="same shape"):
        coherence(x, y[:-1], FS)


def _constructed(rng, f_t, n_avg=16):
    # OPD ~ f^-17/3 above 0.3 Hz; residual = OPD (f / f_t)^4, so it crosses at f_t exactly.
    f = np.arange(0, 2049) * (FS / 4096)
    with np.errstate(divide="ignore"):
        opd = np.where(f > 0.3, f, 0.3) ** (-17 / 3)
    res = opd * (np.maximum(f, f[1]) / f_t) ** 4
    noise = lambda: rng.chisquare(2 * n_avg, f.size) / (2 * n_avg)  # Welch-like scatter
    return f, res * noise(), opd * noise()


def test_turnover_on_constructed_spectra():
    rng = np.random.default_rng(5)
    for f_t in (1.5, 3.3, 12.0):
        f, res, opd = _constructed(rng, f_t)
        assert turnover_frequency(f, res, opd) == pytest.approx(f_t, rel=0.1)
    # never above -> NaN; a single noisy spike does not count
    f, res, opd = _constructed(rng, 1e6)
    assert math.isnan(turnover_frequency(f, res, opd))
    spiky = res.copy()
    spiky[(f > 4.0) & (f < 4.3)] = 1e3 * opd[(f > 4.0) & (f < 4.3)]
    assert math.isnan(turnover_frequency(f, spiky, opd))
    # residual above from the start -> the lowest frequency searched
    assert turnover_frequency(f, opd * 10, opd, f_min=0.5) == f[f >= 0.5][0]


def test_turnover_on_welch_estimates_of_signals():
    # OPD: red noise; residual: a small copy of it plus white noise. Its crossing is where
    # 0.01 S_opd(f) + S_white = S_opd(f) -> S_opd(f_t) = S_white / 0.99.
    rng = np.random.default_rng(6)
    n = 5000  # 10 s at 500 Hz, as in the paper's figure 1
    b, a = signal.butter(3, 2.0, fs=FS)
    opd = signal.lfilter(b, a, rng.normal(size=n)) * 1e-6
    white = 1.2e-7
    residual = 0.1 * opd + rng.normal(0.0, white, n)
    f, p_opd = psd(opd, FS)
    _, p_res = psd(residual, FS)
    f_fine = np.linspace(0.01, FS / 2, 25_000)
    _, h = signal.freqz(b, a, worN=f_fine, fs=FS)
    s_opd = 2 * (1e-6) ** 2 / FS * np.abs(h) ** 2
    s_white = 2 * white**2 / FS
    f_true = f_fine[np.argmax(s_opd < s_white / 0.99)]  # ~4.4 Hz
    assert 3.0 < f_true < 6.0
    assert turnover_frequency(f, p_res, p_opd) == pytest.approx(f_true, rel=0.15)


def test_piston_trends():
    f = np.array([1.0, 2.0, 10.0])
    p = piston_trend_17_3(f, 2.0, 1e-14)
    assert p[1] == pytest.approx(1e-14)
    assert np.log(p[2] / p[0]) / np.log(10.0) == pytest.approx(-17 / 3)
    amp = piston_amplitude_trend_17_6(f, 2.0, 1e-7)
    np.testing.assert_allclose(amp, np.sqrt(piston_trend_17_3(f, 2.0, 1e-14)), rtol=1e-12)
    with pytest.raises(ValueError, match="f_ref"):
        piston_trend_17_3(f, 0.0, 1.0)


def test_validation():
    x = np.zeros(100)
    with pytest.raises(ValueError, match="fs"):
        psd(x, 0.0)
    with pytest.raises(ValueError, match="x"):
        psd(np.full(100, np.nan), FS)
    with pytest.raises(ValueError, match="nperseg"):
        psd(x, FS, nperseg=1000)
    f, p = psd(np.random.default_rng(0).normal(size=1000), FS)
    with pytest.raises(ValueError, match="P"):
        reverse_cumulative_rms(f, p[:-1])
    with pytest.raises(ValueError, match="no frequency"):
        band_mean(f, p, 300.0, 400.0)
    with pytest.raises(ValueError, match="f_lo"):
        band_mean(f, p, 2.0, 1.0)
    with pytest.raises(ValueError, match="psd_opd"):
        turnover_frequency(f, p, p[:-1])
    assert default_nperseg(5000) == 1024
    assert default_nperseg(10) == 8
