"""The joint layer fit, the shared verdict and the multi-layer predictor.

Checked on maps built from the model (the fit's mechanics: same-direction layers at different
speeds, a slow layer), on frozen flow from the tests' own generator (:mod:`frozen_flow`:
nothing of the plant) and on the plant.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from expected_maps import expected_maps  # noqa: E402
from frozen_flow import generate  # noqa: E402

from prex_ctrl.control.gate import TweeterGate  # noqa: E402
from prex_ctrl.estimation.layer_prediction import (  # noqa: E402
    QUALITY_LAYERS_RESOLVED,
    LayerModel,
    layer_rate_weights,
    predict_rates,
)
from prex_ctrl.estimation.layers import CLASS_MULTIPLE, CLASS_SINGLE, classify_wind, detect_layers  # noqa: E402
from prex_ctrl.estimation.covariance import batch_maps  # noqa: E402
from prex_ctrl.estimation.layers.detection import default_layer_lags  # noqa: E402
from prex_ctrl.estimation.layers.joint_fit import fit_layers_jointly  # noqa: E402
from prex_ctrl.estimation.subapertures import fully_illuminated_mask  # noqa: E402
from prex_ctrl.estimation.layers.slope_covariance import slope_covariance  # noqa: E402
from prex_ctrl.estimation.layers.verdict import analyse_slopes, judge, single_layer_checks  # noqa: E402
from prex_ctrl.estimation.piston import PistonPredictor  # noqa: E402
from prex_ctrl.estimation.wind_fit import QUALITY_MULTIPLE_LAYERS, QUALITY_OK, estimate_wind  # noqa: E402
from prex_ctrl.estimation.wind_kalman import WindState  # noqa: E402

PITCH = 8.2 / 9
RATE = 500.0


def angle_diff(a, b):
    return abs((a - b + 180.0) % 360.0 - 180.0)


def match(found, truth, speed_tol=0.10, dir_tol=5.0):
    """Found layer matched to each true (speed, direction), or an AssertionError."""
    out, used = [], set()
    for v, a in truth:
        best = [k for k, l in enumerate(found) if k not in used
                and abs(l["speed_m_s"] - v) <= speed_tol * v and angle_diff(l["direction_deg"], a) <= dir_tol]
        assert best, (v, a, [(l["speed_m_s"], l["direction_deg"]) for l in found])
        used.add(best[0])
        out.append(found[best[0]])
    return out


def model_maps(layers, lags, n=9, noise=0.01, seed=0, constant=-0.02):
    """Maps of eq. (1) of the joint fit for layers [(variance, vx, vy m/s)], plus white noise."""
    rng = np.random.default_rng(seed)
    g = np.arange(2 * n - 1) - (n - 1)
    gx, gy = np.meshgrid(g, g)
    maps = np.zeros((len(lags), 2 * n - 1, 2 * n - 1))
    for i, lag in enumerate(lags):
        dt = lag / RATE
        for a, vx, vy in layers:
            maps[i] += a * slope_covariance("mean", gx - vx / PITCH * dt, gy - vy / PITCH * dt, PITCH)
        maps[i] += constant * (1 + dt) + rng.normal(scale=noise, size=gx.shape)
    counts = np.clip((n - np.abs(gx)) * (n - np.abs(gy)), 0, None)[None].repeat(len(lags), 0).astype(float)
    return maps, counts


LAGS = np.r_[0, np.arange(28, 241, 20)]


def test_theory_shape_is_normalised_symmetric_and_transverse_wider():
    assert slope_covariance("mean", 0.0, 0.0, PITCH) == pytest.approx(1.0, abs=1e-6)
    d = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(slope_covariance("xx", d, 0 * d, PITCH), slope_covariance("xx", -d, 0 * d, PITCH))
    np.testing.assert_allclose(slope_covariance("xx", d, 0 * d, PITCH), slope_covariance("yy", 0 * d, d, PITCH))
    # Kolmogorov gradients: the x slopes correlate further across x (transverse) than along it
    # (longitudinal), whose covariance falls off faster (Fried 1977).
    assert slope_covariance("xx", 0.0, 2.0, PITCH) > 5 * slope_covariance("xx", 2.0, 0.0, PITCH)
    assert slope_covariance("xy", 1.0, 0.0, PITCH) == pytest.approx(0.0, abs=1e-9)
    # Cov(dW/dx(0), dW/dy(d)) = D_xy(d) / 2 < 0 for d along the diagonal (D ~ r^5/3).
    assert slope_covariance("xy", 1.0, 1.0, PITCH) < 0
    with pytest.raises(ValueError, match="component"):
        slope_covariance("zz", 0.0, 0.0, PITCH)


@pytest.mark.parametrize("layers", [
    [(0.5, 5.0, 0.0), (0.3, 10.0, 0.0), (0.2, 15.0, 0.0)],       # one direction, three speeds
    [(0.6, 2.0 * math.cos(1.0), 2.0 * math.sin(1.0)), (0.4, -8.0, 9.0)],  # one slow layer (2 m/s)
])
def test_joint_fit_recovers_model_layers(layers):
    maps, counts = model_maps(layers, LAGS)
    fit = fit_layers_jointly(maps, counts, LAGS, RATE, PITCH, 1.0, outer_scale_m=25.0)
    assert fit.n_layers == len(layers)
    truth = [(math.hypot(vx, vy), math.degrees(math.atan2(vy, vx)) % 360) for _, vx, vy in layers]
    found = match(fit.layers, truth, speed_tol=0.03, dir_tol=2.0)
    for layer, (a, _, _) in zip(found, layers):
        assert layer["strength"] == pytest.approx(a, abs=0.05)
        assert 0 < layer["speed_err_m_s"] < 1.0
    assert sum(l["relative_strength"] for l in fit.layers) == pytest.approx(1.0)


FIG3 = [(0.4, 5.0, 0.0), (0.3, 10.0, 45.0), (0.3, 15.0, 180.0)]


def test_joint_fit_is_unbiased_on_the_exact_expected_maps_of_figure_3():
    # The estimator's expectation for 10 s of the figure-3 layers (block smear and the
    # record-long mean removal included), at detect_layers' offsets, then refined on its
    # longer ones: no noise, so any error is the model's.
    centres = (np.arange(9) + 0.5) * PITCH - 4.1
    r = np.hypot(centres[:, None], centres[None, :])
    mask = fully_illuminated_mask((r <= 4.1 - PITCH / 2 + 1e-9) & (r >= 1.1), 8.2, 1.1)  # the generator's pupil
    n_frames, binning = 5000, 4
    lags = np.r_[0, default_layer_lags(RATE, PITCH, n_frames, binning=binning)]
    longer = np.r_[0, default_layer_lags(RATE, PITCH, n_frames, binning=binning, n_lags=24, max_lag_s=0.96)]
    assert longer.max() > lags.max()
    noise = np.random.default_rng(0).normal(size=(n_frames, 2, 9, 9))
    layers = [(w, v * math.cos(math.radians(a)) / PITCH, v * math.sin(math.radians(a)) / PITCH) for w, v, a in FIG3]
    maps = expected_maps(layers, lags, n_frames, binning, RATE, PITCH, 25.0)
    counts = batch_maps(noise, mask, lags, binning)[1]
    refine = (expected_maps(layers, longer, n_frames, binning, RATE, PITCH, 25.0),
              batch_maps(noise, mask, longer, binning)[1], longer)
    for extra in ({}, {"refine": refine}):
        fit = fit_layers_jointly(maps, counts, lags, RATE, PITCH, 1.0, **extra)
        assert fit.n_layers == 3
        found = match(fit.layers, [(v, a) for _, v, a in FIG3], speed_tol=0.02, dir_tol=1.0)
        for layer, (w, _, _) in zip(found, FIG3):
            assert layer["strength"] == pytest.approx(w, abs=0.04)


def test_joint_fit_finds_no_layer_in_noise():
    maps, counts = model_maps([], LAGS, noise=0.05)
    maps[0, 8, 8] = 1.0
    assert fit_layers_jointly(maps, counts, LAGS, RATE, PITCH, 1.0).n_layers == 0


def test_held_out_choice_keeps_real_layers_and_no_noise_layer():
    # Two halves: the same layers, independent noise; then halves of noise only.
    layers = [(0.6, 8.0, 0.0), (0.4, -5.0, 9.0)]
    halves = tuple(model_maps(layers, LAGS, noise=0.014, seed=s) for s in (2, 3))
    full, counts = (halves[0][0] + halves[1][0]) / 2, halves[0][1]
    fit = fit_layers_jointly(full, counts, LAGS, RATE, PITCH, 1.0, outer_scale_m=25.0, halves=halves)
    assert fit.n_layers == 2 and len(fit.held_out) == 3
    assert fit.held_out[2] < fit.held_out[1] < fit.held_out[0]
    match(fit.layers, [(8.0, 0.0), (math.hypot(5.0, 9.0), math.degrees(math.atan2(9.0, -5.0)))], 0.03, 2.0)
    halves = tuple(model_maps([], LAGS, noise=0.07, seed=s) for s in (5, 6))
    noise, counts = (halves[0][0] + halves[1][0]) / 2, halves[0][1]
    for half, _ in halves:
        half[0, 8, 8] = 1.0
    noise[0, 8, 8] = 1.0
    assert fit_layers_jointly(noise, counts, LAGS, RATE, PITCH, 1.0, halves=halves).n_layers == 0


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_a_single_layer_of_an_independent_generator_is_one_layer_from_2_s(seed):
    g = generate([(1.0, 10.0, 45.0)], 2.0, seed=seed)
    report = detect_layers(g.slopes, g.mask, g.rate_hz, g.pitch_m)
    assert report.classification == CLASS_SINGLE
    assert len(report.layers) == 1, [(l["speed_m_s"], l["direction_deg"], l["strength"]) for l in report.layers]
    assert report.layers[0]["speed_m_s"] == pytest.approx(10.0, rel=0.02)
    assert angle_diff(report.layers[0]["direction_deg"], 45.0) <= 1.0


def test_refinement_at_longer_offsets_removes_the_slow_layers_speed_error():
    # Seed 9 of the tests' generator: at offsets to 0.48 s the 5 m/s layer's peak moves 2.6
    # subapertures and its speed comes out 12 % high; refined on offsets to 0.96 s every layer
    # is within 10 %/5 deg.
    g = generate(FIG3, 10.0, seed=9)
    mask = fully_illuminated_mask(g.mask, 8.2, 1.1)
    slopes = np.where(mask, g.slopes, np.nan)
    refined = detect_layers(slopes, mask, g.rate_hz, g.pitch_m)
    short = detect_layers(slopes, mask, g.rate_hz, g.pitch_m, refine_lag_s=None)
    assert refined.classification == short.classification == CLASS_MULTIPLE
    slow = match(refined.layers, [(v, a) for _, v, a in FIG3])[0]
    slow_short = min(short.layers, key=lambda l: math.hypot(l["vx_m_s"] - 5.0, l["vy_m_s"]))
    assert abs(slow_short["speed_m_s"] - 5.0) > 0.5  # the error this fixes
    assert abs(slow["speed_m_s"] - 5.0) < 0.5 * abs(slow_short["speed_m_s"] - 5.0)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [7, pytest.param(8, marks=pytest.mark.xfail(
    strict=True, reason="the joint fit keeps one blended layer (the held-out halves reject the second); "
                        "the tracked layers' 5 m/s speed is 18 % high")), 10, 11])
def test_figure_3_layers_within_10_percent_and_5_deg_from_10_s(seed):
    g = generate(FIG3, 10.0, seed=seed)
    report, wind, _, _, verdict = analyse_slopes(g.slopes, g.mask, g.rate_hz, g.pitch_m, 8.2, 1.1)
    assert verdict.classification == CLASS_MULTIPLE and wind.quality != QUALITY_OK
    match(report.layers, [(v, a) for _, v, a in FIG3])


@pytest.fixture(scope="module")
def two_layer_5s():
    return generate([(0.6, 8.0, 30.0), (0.4, 16.0, 200.0)], 5.0, seed=2)


def test_two_layers_of_an_independent_generator_from_5_s(two_layer_5s):
    g = two_layer_5s
    report, wind, _, _, verdict = analyse_slopes(g.slopes, g.mask, g.rate_hz, g.pitch_m, 8.2, 1.1)
    assert verdict.classification == CLASS_MULTIPLE and wind.quality == QUALITY_MULTIPLE_LAYERS
    slow, fast = match(report.layers, [(8.0, 30.0), (16.0, 200.0)])
    assert slow["relative_strength"] > fast["relative_strength"]
    assert report.classification == verdict.classification  # one verdict for both


@pytest.mark.parametrize("seed", [3, 4])
def test_figure_3_blend_from_2_s_is_never_ok(seed):
    g = generate([(0.4, 5.0, 0.0), (0.3, 10.0, 45.0), (0.3, 15.0, 180.0)], 2.0, seed=seed)
    report, wind, _, _, verdict = analyse_slopes(g.slopes, g.mask, g.rate_hz, g.pitch_m, 8.2, 1.1)
    assert wind.quality != QUALITY_OK and verdict.classification != CLASS_SINGLE
    assert report.classification == verdict.classification
    # The plain single-wind fit may call it "ok"; the shared verdict must not.
    plain = estimate_wind(g.slopes, g.mask, g.rate_hz, g.pitch_m)
    assert classify_wind(plain, detect_layers(g.slopes, g.mask, g.rate_hz, g.pitch_m)).quality != QUALITY_OK


def test_single_layer_checks_reject_a_peak_that_changes_velocity_or_deforms():
    g = generate([(1.0, 12.0, 120.0)], 2.0, seed=5)
    wind = estimate_wind(g.slopes, g.mask, g.rate_hz, g.pitch_m)
    assert wind.quality == QUALITY_OK and single_layer_checks(wind) == []
    from dataclasses import replace
    lags = list(wind.lags)
    moving = [i for i, f in enumerate(lags) if f.quality == QUALITY_OK]
    assert len(moving) >= 2
    i = moving[-1]
    v = lags[i].velocity_m_s
    lags[i] = replace(lags[i], velocity_m_s=(v[0] * 1.6, v[1] * 1.6))
    assert "peak changes velocity across offsets" in single_layer_checks(replace(wind, lags=tuple(lags)))
    lags = list(wind.lags)
    w = lags[i].width_subaps
    lags[i] = replace(lags[i], width_subaps=(w[0] * 1.8, w[1]))
    assert "peak deforms across offsets" in single_layer_checks(replace(wind, lags=tuple(lags)))


def test_plant_figure_3_from_2_s_never_ok_and_figure_1_single():
    from hil_sim.config import load_plant_config
    from hil_sim.plant import HILPlant

    import dataclasses

    # The presets' layers seen by the geometric, noiseless sensor (the ideal preset's).
    for preset, want_single in (("three_layer", False), ("ideal", True)):
        layers = [dataclasses.asdict(layer) for layer in load_plant_config(preset).atmosphere.layers]
        plant = HILPlant(load_plant_config("ideal", overrides={"simulation.duration_s": 2.0,
                                                               "atmosphere.layers": layers}))
        wfs, sampler = plant.telescopes[0].wfs, plant._samplers[0]
        pol = wfs.to_grid(np.array([wfs.slope_operator @ sampler.opd_m(k / 500.0) for k in range(1000)]))
        report, wind, _, _, verdict = analyse_slopes(pol, plant.subap_mask, 500.0, plant.pupil.pitch_m,
                                                     plant.pupil.diameter_m, plant.pupil.obstruction_m)
        assert (verdict.classification == CLASS_SINGLE) is want_single, verdict
        assert (wind.quality == QUALITY_OK) is want_single
        if want_single:
            assert wind.speed_m_s == pytest.approx(10.0, rel=0.02)
            assert angle_diff(wind.direction_deg, 45.0) <= 1.0


def test_judge_without_a_velocity_keeps_the_reason():
    from prex_ctrl.estimation.layers.report import LayerReport

    wind = estimate_wind(np.zeros((400, 2, 9, 9)), np.ones((9, 9), bool), RATE, PITCH)
    verdict = judge(wind, LayerReport([], "none"))
    assert verdict.classification == "none" and verdict.quality == wind.quality


def test_layer_predictor_weights_and_rates():
    mask = np.ones((5, 5), bool)
    model = LayerModel(np.array([[8.0, 0.0], [-5.0, 5.0]]), np.array([0.6, 0.4]) * 1e-12, 1e-15)
    w, explained = layer_rate_weights(model, mask, PITCH, [0, 25, 50], RATE)
    assert w.shape == (3, 2, 25) and 0 < explained <= 1
    # A uniform x slope s, constant in time, of one layer moving along +x: the rate -v s.
    one = LayerModel(np.array([[8.0, 0.0]]), np.array([1e-12]), 1e-18)
    w1, e1 = layer_rate_weights(one, mask, PITCH, [0], RATE, noise_floor=1e-4)
    s = np.zeros((1, 1, 2, 25))
    s[..., 0, :] = 1e-6
    assert predict_rates(w1, s)[0] == pytest.approx(-8.0 * 1e-6, rel=0.2)
    assert e1 > 0.8


def test_piston_predictor_integrates_rates_and_gate_trusts_resolved_layers():
    p = PistonPredictor(2, 0.002)
    p.update_rates([1e-6, -2e-6])
    np.testing.assert_allclose(p.update_rates([1e-6, -2e-6]), [4e-9, -8e-9])
    with pytest.raises(ValueError, match="rates"):
        p.update_rates([math.nan, 0.0])
    gate = TweeterGate(0.5, 0.002, 5.0)
    state = WindState(vx=1.0, vy=0.0, speed=1.0, direction_deg=0.0, covariance=np.eye(2) * 0.01, accepted=True,
                      rejected_count=0, layer_change=False, time_s=1.0, consecutive_rejected=0)
    assert gate.assess(QUALITY_LAYERS_RESOLVED, state, 1.0) == (True, "ok")
    assert gate.assess(QUALITY_MULTIPLE_LAYERS, state, 1.0)[0] is False
