r"""The woofer loop model against hand-derived margins and a time-domain Monte-Carlo; the tuner; the plots.

Analytic margins of the integrator with a pure delay. With the exposure and a latency of a
whole number of samples the loop is :math:`L = g z^{-K}/(1 - z^{-1})`, ``K`` = 1 (exposure)
+ latency in samples. On the unit circle :math:`z = e^{i\omega}`,
:math:`1/(1 - e^{-i\omega}) = e^{i\omega/2} / (2i\sin(\omega/2))`, so

.. math:: |L| = \frac{g}{2\sin(\omega/2)}, \qquad \arg L = -\frac{\pi}{2} - (K - \tfrac12)\,\omega.

Phase crossover :math:`\omega_{180} = \pi/(2K - 1)`, gain margin
:math:`GM = 2\sin(\pi/(2(2K-1)))/g`: the stability limit is ``g < 2`` for ``K = 1`` (closed-loop
pole ``1 - g``), ``g < 1`` for ``K = 2``, ``g < 0.618`` for ``K = 3``. Gain crossover
:math:`\omega_c = 2\arcsin(g/2)`, phase margin :math:`PM = \pi/2 - (K - \tfrac12)\,\omega_c`.
Half a sample of latency, :math:`P = z^{-1}(1 + z^{-1})/2`: :math:`|L| = (g/2)\cot(\omega/2)`,
:math:`\arg L = -\pi/2 - \omega`, so :math:`GM = 2/g` (at :math:`\omega = \pi/2`) and
:math:`PM = \pi/2 - 2\arctan(g/2)`.
"""

import math

import control
import numpy as np
import pytest

from prex_ctrl.design import (
    NoAdmissibleDesignError,
    crossover_highpass,
    exposure_plant,
    highpass_response,
    predicted_residual_rms,
    residual_budget,
    second_order_actuator,
    tune,
    woofer_input_psd,
    woofer_loop,
)
from prex_ctrl.reporting.loop_plots import plot_bode, plot_rejection
from prex_ctrl.control.woofer import WooferController


def piston_like_psd(f, variance_scale=1e-11, f0=0.5):
    """Flat below f0, f^-17/3 above (single-aperture piston's high-frequency law), m^2/Hz."""
    return variance_scale / (1.0 + (f / f0) ** 2) ** (17.0 / 6.0)


def ou_psd(f, scale=1e-12, f0=1.0):
    """Ornstein-Uhlenbeck (f^-2 above f0): keeps real power above the FT Nyquist frequency, m^2/Hz."""
    return scale / (1.0 + (f / f0) ** 2)


# ------------------------------------------------------------------ margins
@pytest.mark.parametrize("k_total", [1, 2, 3])
@pytest.mark.parametrize("g", [0.002, 0.3, 0.5])
def test_integrator_margins_match_the_analytic_values(k_total, g):
    rate = 1000.0
    loop = woofer_loop("integrator", g, rate, (k_total - 1) / rate)
    assert loop.delay_whole == k_total - 1 and loop.delay_fraction == 0.0
    w180 = math.pi / (2 * k_total - 1)
    wc = 2.0 * math.asin(g / 2.0)
    assert loop.gain_margin == pytest.approx(2.0 * math.sin(w180 / 2.0) / g, rel=1e-9)
    assert loop.phase_margin_deg == pytest.approx(math.degrees(math.pi / 2 - (k_total - 0.5) * wc), rel=1e-9)
    assert loop.phase_crossover_hz == pytest.approx(w180 * rate / (2 * math.pi), rel=1e-9)
    assert loop.gain_crossover_hz == pytest.approx(wc * rate / (2 * math.pi), rel=1e-9)
    assert loop.stable == (loop.gain_margin > 1.0)


@pytest.mark.parametrize("k_total, g_max", [(1, 2.0), (2, 1.0), (3, 2 * math.sin(math.pi / 10))])
def test_integrator_stability_limit(k_total, g_max):
    rate = 500.0
    below = woofer_loop("integrator", 0.99 * g_max, rate, (k_total - 1) / rate)
    above = woofer_loop("integrator", 1.01 * g_max, rate, (k_total - 1) / rate)
    assert below.stable and below.gain_margin == pytest.approx(1 / 0.99)
    assert not above.stable
    assert not above.admissible()


def test_half_sample_latency_is_modelled_exactly_or_rounded_up():
    g, rate = 0.5, 100.0
    loop = woofer_loop("integrator", g, rate, 0.5 / rate)
    assert loop.delay_fraction == pytest.approx(0.5)
    assert loop.gain_margin == pytest.approx(2.0 / g, rel=1e-9)
    assert loop.phase_margin_deg == pytest.approx(math.degrees(math.pi / 2 - 2 * math.atan(g / 2)), rel=1e-9)
    rounded = woofer_loop("integrator", g, rate, 0.5 / rate, fractional_latency="round_up")
    whole = woofer_loop("integrator", g, rate, 1.0 / rate)
    assert rounded.gain_margin == pytest.approx(whole.gain_margin) and rounded.gain_margin < loop.gain_margin
    # the exact fractional plant interpolates between the whole-sample delays: z^-1 (0.9 + 0.1 z^-1)
    num, den = control.tfdata(exposure_plant(rate, 0.1 / rate))
    np.testing.assert_allclose(num[0][0], [0.9, 0.1])
    np.testing.assert_allclose(den[0][0], [1.0, 0.0, 0.0])


# ------------------------------------------------------------------ transfer functions
@pytest.mark.parametrize("kind, kw", [("integrator", {}), ("leaky_integrator", {"leak": 0.02}),
                                      ("pi", {"integral_time_s": 0.05})])
def test_rejection_plus_noise_transfer_is_one(kind, kw):
    loop = woofer_loop(kind, 0.3, 100.0, 3e-3, **kw)
    assert loop.sensitivity.dt == loop.noise_transfer.dt == loop.open_loop.dt == pytest.approx(0.01)
    r = loop.response()
    assert r.f_hz[-1] == pytest.approx(loop.nyquist_hz)
    np.testing.assert_allclose(r.sensitivity + r.noise_transfer, 1.0, atol=1e-12)
    np.testing.assert_allclose(r.sensitivity, 1.0 / (1.0 + r.open_loop), rtol=1e-9)
    total = control.minreal(loop.sensitivity + loop.noise_transfer, verbose=False)
    np.testing.assert_allclose(total(np.exp(1j * np.array([0.1, 1.0, 3.0]))), 1.0, atol=1e-9)


@pytest.mark.parametrize("kind, kw", [("integrator", {}), ("pi", {"integral_time_s": 0.02})])
def test_rejection_rises_at_20_db_per_decade_at_low_frequency(kind, kw):
    loop = woofer_loop(kind, 0.4, 1000.0, 1e-3, **kw)
    f = np.geomspace(0.01, 0.1, 20)
    slope = np.polyfit(np.log10(f), 20 * np.log10(np.abs(loop.response(f).sensitivity)), 1)[0]
    assert slope == pytest.approx(20.0, abs=0.05)
    assert 1.0 < loop.rejection_bandwidth_hz < loop.nyquist_hz


def test_leaky_integrator_rejection_is_flat_at_dc():
    g, leak = 0.3, 0.05
    loop = woofer_loop("leaky_integrator", g, 100.0, 1e-3, leak=leak)
    s = np.abs(loop.response(np.array([1e-5, 1e-4])).sensitivity)
    np.testing.assert_allclose(s, 1.0 / (1.0 + g / leak), rtol=1e-4)


def test_noise_gain_is_the_integral_of_the_noise_transfer():
    g = 0.5
    one_sample = woofer_loop("integrator", g, 1000.0, 0.0)  # N = g z^-1 / (1 - (1 - g) z^-1)
    assert one_sample.noise_gain == pytest.approx(g / (2 - g), rel=1e-9)
    loop = woofer_loop("pi", 0.3, 100.0, 2e-3, integral_time_s=0.03)
    f = np.linspace(0, loop.nyquist_hz, 200001)
    n2 = np.abs(loop.response(f).noise_transfer) ** 2
    assert loop.noise_gain == pytest.approx(np.trapezoid(n2, f) / loop.nyquist_hz, rel=1e-6)


def test_actuator_option_tends_to_the_ideal_plant_and_costs_phase():
    rate, lat = 1000.0, 0.4e-3
    ideal = woofer_loop("integrator", 0.4, rate, lat)
    fast = woofer_loop("integrator", 0.4, rate, lat, actuator=second_order_actuator(2e5))
    slow = woofer_loop("integrator", 0.4, rate, lat, actuator=second_order_actuator(150.0))
    f = np.geomspace(0.1, 500, 50)
    z = np.exp(2j * np.pi * f / rate)
    np.testing.assert_allclose(fast.plant(z), ideal.plant(z), atol=2e-2)
    assert abs(slow.plant(1.0) - 1.0) < 1e-9  # unit DC gain kept by the discretisation
    assert slow.phase_margin_deg < ideal.phase_margin_deg - 5.0
    assert slow.gain_margin < ideal.gain_margin


# ------------------------------------------------------------------ complementary split
def test_crossover_highpass_and_its_complement():
    fc, ao = 0.5, 500.0
    h = crossover_highpass(fc, ao)
    assert h.dt == pytest.approx(1 / ao)
    f = np.array([1e-4, fc, 10.0, 249.0])
    resp = highpass_response(f, fc, ao)
    np.testing.assert_allclose(resp, h(np.exp(2j * np.pi * f / ao)), rtol=1e-9, atol=1e-12)
    assert abs(resp[0]) < 1e-3
    assert abs(resp[1]) ** 2 == pytest.approx(0.5, rel=0.01)  # -3 dB at the crossover
    assert abs(resp[3]) == pytest.approx(1.0, abs=0.01)
    assert abs(1 - highpass_response(np.array([1e-6]), fc, ao)[0]) == pytest.approx(1.0, abs=1e-5)


def test_woofer_input_psd_limits_and_cross_spectrum_form():
    f = np.linspace(0.01, 50, 500)
    x, e = piston_like_psd(f), 1e-15 * np.ones_like(f)
    np.testing.assert_allclose(woofer_input_psd(f, x, e, 0.0), e)      # P-REx unfiltered: its error
    np.testing.assert_allclose(woofer_input_psd(f, x, e, np.inf), x)   # P-REx off: the OPD
    # p = x - eps with eps independent: S_pp = X + E, csd(x, p) = X -> the uncorrelated form
    exact = woofer_input_psd(f, x, crossover_hz=1.0, prex_psd=x + e, cross_psd=x.astype(complex))
    np.testing.assert_allclose(exact, woofer_input_psd(f, x, e, 1.0), rtol=1e-9, atol=1e-30)
    with pytest.raises(ValueError, match="prex_error_psd"):
        woofer_input_psd(f, x, None, 1.0)


# ------------------------------------------------------------------ tuner
F = np.linspace(0.0, 250.0, 5001)[1:]


def test_tuner_refuses_inadmissible_designs():
    x = piston_like_psd(F)
    with pytest.raises(NoAdmissibleDesignError, match="unstable"):
        tune(x, F, 10e-9, 1000.0, 1e-3, gains=[1.2, 3.0])  # K = 2: unstable above g = 1
    with pytest.raises(ValueError, match="gain margin >= 2"):
        tune(x, F, 10e-9, 1000.0, 1e-3, gains=[0.6, 0.9])  # stable but GM < 2
    with pytest.raises(NoAdmissibleDesignError):
        tune(x, F, 10e-9, 1000.0, 1e-3, min_phase_margin_deg=89.99)


def test_tuner_gain_follows_the_disturbance_and_the_noise():
    x = piston_like_psd(F)
    base = tune(x, F, 100e-9, 100.0, 1e-3)
    larger = tune(100 * x, F, 100e-9, 100.0, 1e-3)
    noisier = tune(x, F, 300e-9, 100.0, 1e-3)
    assert larger.gain > 1.2 * base.gain
    assert noisier.gain < base.gain / 1.2
    for r in (base, larger, noisier):
        assert r.gain_margin >= 2.0 - 1e-9 and r.phase_margin_deg >= 45.0 - 1e-9 and r.loop.stable
        assert r.crossover_hz is None
        # the refined optimum is at least as good as every admissible grid point
        assert r.predicted_rms_m <= np.nanmin(r.grid_rms_m) * (1 + 1e-9)
    # the budget adds up, and the margin-limited design sits on the GM = 2 boundary
    assert base.budget.rms_m == pytest.approx(base.predicted_rms_m)
    assert larger.gain_margin == pytest.approx(2.0, rel=1e-3)


def test_tuner_uses_a_good_prex_and_pushes_a_bad_one_out():
    x = piston_like_psd(F)
    turnover = 3.3  # Hz
    good_error = x / 200 + 2 * x * (F / turnover) ** 2 / (1 + (F / turnover) ** 2)
    alone = tune(x, F, 150e-9, 100.0, 1e-3)
    good = tune(x, F, 150e-9, 100.0, 1e-3, prex_error_psd=good_error)
    bad = tune(x, F, 150e-9, 100.0, 1e-3, prex_error_psd=10 * x, crossovers_hz=[0.1, 1.0, 10.0])
    assert good.crossover_hz is not None and good.predicted_rms_m < 0.8 * alone.predicted_rms_m
    assert bad.crossover_hz == 10.0


# ------------------------------------------------------------------ Monte-Carlo
def synthesize(psd_fn, fs, n, rng):
    """Gaussian series of length n at fs whose one-sided PSD is psd_fn (periodic, via FFT)."""
    f = np.fft.rfftfreq(n, 1.0 / fs)
    x_psd = np.zeros_like(f)
    x_psd[1:] = psd_fn(f[1:])
    coef = n * np.sqrt(x_psd * fs / n) / 2 * (rng.standard_normal(f.size) + 1j * rng.standard_normal(f.size))
    coef[-1] = coef[-1].real * math.sqrt(2.0)
    return np.fft.irfft(coef, n), f, x_psd


def simulate(ctrl, x, ticks_per_exposure, latency_ticks, noise_rms_m, rng):
    """The FT loop on a fine clock: exposure means, white noise, latency, held correction."""
    n, ns = x.size, ticks_per_exposure
    c = np.zeros(n)
    noise = noise_rms_m * rng.standard_normal(n // ns)
    for j in range(n // ns):
        m = np.mean(x[j * ns:(j + 1) * ns] - c[j * ns:(j + 1) * ns]) + noise[j]
        start = (j + 1) * ns + latency_ticks
        c[start:start + ns] = ctrl.step([m])[0]
    return x - c


@pytest.mark.parametrize("case", [
    # kind, gain, FT rate, latency, ticks per exposure, noise, PSD, duration
    ("integrator", 0.3, 100.0, 1e-3, 20, 50e-9, ou_psd, 150.0),         # faint: 0.1-sample latency
    ("integrator", 0.5, 1000.0, 1e-3, 4, 10e-9, ou_psd, 30.0),         # bright: whole-sample latency
    ("leaky_integrator", 0.3, 100.0, 5e-3, 10, 30e-9, ou_psd, 150.0),
    ("pi", 0.2, 100.0, 2e-3, 10, 30e-9, piston_like_psd, 150.0),
], ids=["faint", "bright", "leaky", "pi"])
def test_predicted_residual_matches_a_time_domain_monte_carlo(case):
    kind, g, rate, lat, ns, sigma, psd_fn, duration = case
    kw = {"leak": 0.02} if kind == "leaky_integrator" else {"integral_time_s": 0.04} if kind == "pi" else {}
    rng = np.random.default_rng(2024)
    fs = rate * ns
    x, f, x_psd = synthesize(psd_fn, fs, int(duration * fs), rng)
    r = simulate(WooferController(kind, g, rate, 1, **kw), x, ns, round(lat * fs), sigma, rng)
    burn = r.size // 10
    loop = woofer_loop(kind, g, rate, lat, **kw)
    predicted = predicted_residual_rms(loop, f, x_psd, sigma)
    measured = np.std(r[burn:])
    assert measured == pytest.approx(predicted, rel=0.10)
    assert measured < 0.7 * np.std(x)  # the loop does something
    # the exposure means of the residual: the textbook |S|^2 X + |N|^2 W
    means = r[burn // ns * ns:].reshape(-1, ns).mean(axis=1)
    pred_mean = predicted_residual_rms(loop, f, x_psd, sigma, residual="exposure_mean")
    assert np.std(means) == pytest.approx(pred_mean, rel=0.10)


def test_tuned_design_holds_in_monte_carlo():
    rate, lat, sigma, ns = 100.0, 1e-3, 150e-9, 10
    rng = np.random.default_rng(7)
    fs = rate * ns
    x, f, x_psd = synthesize(piston_like_psd, fs, int(150 * fs), rng)
    best = tune(x_psd, f, sigma, rate, lat)
    r = simulate(WooferController("integrator", best.gain, rate, 1), x, ns, round(lat * fs), sigma, rng)
    assert np.std(r[r.size // 10:]) == pytest.approx(best.predicted_rms_m, rel=0.10)


def test_aliasing_options():
    loop = woofer_loop("integrator", 0.3, 100.0, 0.0)
    f = np.linspace(0, 500, 5001)
    x = ou_psd(f)
    low, high = np.where(f <= 50, x, 0.0), np.where(f > 50, x, 0.0)
    fold = residual_budget(loop, f, x, 0.0)
    ignore = residual_budget(loop, f, x, 0.0, aliasing="ignore")
    # "ignore": the power above the Nyquist frequency counts in full, unrejected
    assert ignore.total_m2 == pytest.approx(residual_budget(loop, f, low, 0.0).total_m2
                                            + np.trapezoid(high, f), rel=1e-12)
    # "fold": it goes through |S| at its alias, which can amplify it (|S| > 1 near Nyquist),
    # so ignoring aliasing is not conservative
    assert abs(fold.total_m2 / ignore.total_m2 - 1) > 1e-3
    assert residual_budget(loop, f, low, 0.0).total_m2 == pytest.approx(
        residual_budget(loop, f, low, 0.0, aliasing="ignore").total_m2)
    per_baseline = predicted_residual_rms(loop, f, np.stack([x, 4 * x]), [1e-8, 2e-8])
    assert per_baseline.shape == (2,) and per_baseline[1] == pytest.approx(2 * per_baseline[0])


# ------------------------------------------------------------------ bad inputs
def test_loop_functions_reject_bad_arguments():
    with pytest.raises(ValueError, match="kind"):
        woofer_loop("pid", 0.3, 100.0, 1e-3)
    with pytest.raises(ValueError, match="latency_s"):
        woofer_loop("integrator", 0.3, 100.0, -1e-3)
    with pytest.raises(ValueError, match="fractional_latency"):
        woofer_loop("integrator", 0.3, 100.0, 1e-3, fractional_latency="nearest")
    with pytest.raises(ValueError, match="actuator"):
        woofer_loop("integrator", 0.3, 100.0, 1e-3, actuator=control.tf([1], [1, 1], 0.01))
    loop = woofer_loop("integrator", 0.3, 100.0, 1e-3)
    f = np.linspace(0, 50, 11)
    with pytest.raises(ValueError, match="opd_psd"):
        predicted_residual_rms(loop, f, np.ones(10), 1e-8)
    with pytest.raises(ValueError, match="f_hz"):
        predicted_residual_rms(loop, f[::-1], np.ones(11), 1e-8)
    with pytest.raises(ValueError, match="noise_rms_m"):
        predicted_residual_rms(loop, f, np.ones(11), -1.0)
    with pytest.raises(ValueError, match="residual"):
        predicted_residual_rms(loop, f, np.ones(11), 1e-8, residual="rms")
    with pytest.raises(ValueError, match="crossovers_hz"):
        tune(np.ones(11), f, 1e-8, 100.0, 1e-3, crossovers_hz=[1.0])


# ------------------------------------------------------------------ plots
def test_plots_write_png(tmp_path):
    loop = woofer_loop("integrator", 0.3, 100.0, 1e-3)
    bode = plot_bode(loop, tmp_path / "bode.png")
    f = np.linspace(0, 500, 2001)
    rej = plot_rejection(loop, tmp_path / "rejection.png", opd_psd=piston_like_psd(f), f=f, noise_rms_m=150e-9)
    bare = plot_rejection(woofer_loop("leaky_integrator", 0.3, 1000.0, 1e-3), tmp_path / "leaky.png")
    for path in (bode, rej, bare):
        data = path.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    with pytest.raises(ValueError, match="png"):
        plot_bode(loop, tmp_path / "bode.pdf")
    with pytest.raises(ValueError, match="together"):
        plot_rejection(loop, tmp_path / "x.png", opd_psd=piston_like_psd(f))


@pytest.mark.parametrize("k_total, g", [(1, 0.5), (3, 0.17), (4, 0.3)])
def test_a_ramp_leaves_the_lag_of_the_velocity_error_constant(k_total, g):
    """Hand-simulated: exposure means of x = v t, the integrator u[n+1] = u[n] + g e[n], the
    correction applied ``k_total - 1`` samples late; its steady lag is v T / g whatever the
    delay, the model's ``ramp_error_s`` times v, and the budget's drift term its square."""
    rate, v, n = 1000.0, 2e-6, 4000
    dt = 1.0 / rate
    loop = woofer_loop("integrator", g, rate, (k_total - 1) * dt)
    assert loop.ramp_error_s == pytest.approx(dt / g, rel=1e-6)
    u = np.zeros(n + k_total)
    e = np.zeros(n)
    for i in range(n):
        x_mean = v * (i + 0.5) * dt  # the exposure [i T, (i + 1) T]
        e[i] = x_mean - u[i]
        u[i + k_total] = u[i + k_total - 1] + g * e[i]
    lag = e[-200:].mean()
    assert lag == pytest.approx(v * loop.ramp_error_s, rel=1e-3)
    budget = residual_budget(loop, [1.0, 2.0], [0.0, 0.0], 0.0, drift_m_s=v)
    assert budget.drift_m2 == pytest.approx(lag ** 2, rel=2e-3) and budget.total_m2 == budget.drift_m2
    leaky = woofer_loop("leaky_integrator", 0.3, rate, 0.0, leak=0.99)
    assert leaky.ramp_error_s == math.inf
    assert residual_budget(leaky, [1.0, 2.0], [0.0, 0.0], 0.0, drift_m_s=v).drift_m2 == math.inf
    with pytest.raises(ValueError, match="drift_m_s"):
        residual_budget(loop, [1.0, 2.0], np.zeros((2, 2)), 0.0, drift_m_s=[v, v, v])
