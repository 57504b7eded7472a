"""Layer detection and triage (prex_ctrl.estimation.layers.detection) on the HIL plant.

The paper's three-layer profile (Perera et al. 2021, figure 3: 0/5/10 km,
5/10/15 m/s, 0/45/180 deg, 0.4/0.3/0.3) must give three layers, each within
10 % in speed and 5 deg in direction, classified "multiple"; the single ground
layer of vlti_gravity (10 m/s at 45 deg) must be "single" with that wind,
also at the paper's faint 8 photons per subaperture per 2 ms frame.

Data: 10 s of the three-layer profile, the maps of the four UTs pooled (the
same profile over four pupils; 2 s of one UT are not enough, see
``test_two_seconds_of_one_ut_cannot_resolve_figure_3``), and 2 s of one UT
for the single layer (the paper's figure 1 case).  Open-loop slopes come
straight from the plant's WFS operator - the POL slopes of the noiseless
plant equal them exactly (tests/hil_sim/test_plant.py) - and the closed-loop POL
path (``pol_slopes_batch`` on the AO telemetry) is run for the noisy cases.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from hil_sim.plant import HILPlant
from hil_sim.config import load_plant_config
from prex_ctrl.estimation.covariance import covariance_maps
from prex_ctrl.estimation.layers import (
    CLASS_MULTIPLE,
    CLASS_NONE,
    CLASS_SINGLE,
    CLASSIFICATIONS,
    LayerReport,
    classify_wind,
    default_layer_lags,
    detect_layers,
    detect_layers_from_maps,
)
from prex_ctrl.estimation.gaussian_fit import fit_gaussians_2d
from prex_ctrl.estimation.pol import pol_slopes_batch
from prex_ctrl.estimation.wind_fit import (
    QUALITY_AT_EDGE,
    QUALITY_MULTIPLE_LAYERS,
    QUALITY_OK,
    WindEstimate,
    default_binning,
    estimate_wind,
)

#: Figure 3 of the paper: (speed m/s, direction deg, Cn2 fraction).
THREE_LAYERS = [(5.0, 0.0, 0.4), (10.0, 45.0, 0.3), (15.0, 180.0, 0.3)]
GROUND_LAYER = [(10.0, 45.0, 1.0)]
SPEED_TOL = 0.10  # relative: the accuracy bar of the layer detection
DIRECTION_TOL_DEG = 5.0  # the accuracy bar of the layer detection
FAINT = {"wfs.photons_per_subaperture": 8.0}  # the paper's 8 photons per 2 ms frame


# --------------------------------------------------------------------------- plant data


def make_plant(preset: str, seconds: float, seed: int, **overrides) -> HILPlant:
    """``preset``'s layers on the idealised sensors (the ``ideal`` preset: geometric sensor, Rousset's
    noise when photons are given, no vibrations): the detection's bars are the estimator's own."""
    layers = [dataclasses.asdict(layer) for layer in load_plant_config(preset).atmosphere.layers]
    if preset == "vlti_gravity":
        layers = [dataclasses.asdict(layer) for layer in load_plant_config("ideal").atmosphere.layers]
    over = {"simulation.duration_s": seconds, "simulation.seed": seed, "atmosphere.layers": layers, **overrides}
    return HILPlant(load_plant_config("ideal", overrides=over))


def custom_layers(layers) -> dict:
    """Config override for ground layers [(speed, direction, fraction), ...]."""
    return {"atmosphere.layers": [
        {"altitude_m": 0.0, "cn2_fraction": w, "wind_speed_m_s": v, "wind_direction_deg": d}
        for v, d, w in layers
    ]}


def open_loop_slopes(plant: HILPlant) -> list[np.ndarray]:
    """Noiseless WFS slopes (T, 2, N, N) of every telescope at the AO frame times."""
    rate = plant.config.ao.frame_rate_hz
    n_frames = round(plant.config.simulation.duration_s * rate)
    wfs = plant.telescopes[0].wfs  # the optics are shared
    out = []
    for sampler in plant._samplers:
        flat = np.array([wfs.slope_operator @ sampler.opd_m(k / rate) for k in range(n_frames)])
        out.append(wfs.to_grid(flat))
    return out


def closed_loop_pol(plant: HILPlant) -> list[np.ndarray]:
    """Run the plant; POL slopes of every telescope from its AO telemetry (eq. 1)."""
    residual = [[] for _ in plant.telescopes]
    commands = [[] for _ in plant.telescopes]
    for _ in range(plant.n_ticks):
        for i, frame in enumerate(plant.step().ao_frames):
            residual[i].append(frame.residual_slopes)
            commands[i].append(frame.commands)
    # The loop starts with the recording from flat mirrors: "zeros" is exact.
    return [
        pol_slopes_batch(np.array(r), np.array(c), plant.interaction_matrix, plant.subap_mask,
                         plant.config.ao.loop_delay_frames, initial="zeros")
        for r, c in zip(residual, commands)
    ]


def run_detection(plant: HILPlant, slopes: list[np.ndarray]) -> LayerReport:
    return detect_layers(slopes, plant.subap_mask, plant.config.ao.frame_rate_hz, plant.pupil.pitch_m)


def direction_error(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def match_layers(report: LayerReport, truth) -> list[tuple[dict, float, float]]:
    """For each true layer, the found layer nearest in velocity: (layer, speed error, direction error)."""
    out = []
    for speed, direction, _ in truth:
        vx, vy = speed * math.cos(math.radians(direction)), speed * math.sin(math.radians(direction))
        best = min(report.layers, key=lambda l: math.hypot(l["vx_m_s"] - vx, l["vy_m_s"] - vy))
        out.append((best, best["speed_m_s"] / speed - 1.0, direction_error(best["direction_deg"], direction)))
    return out


def assert_layers_right(report: LayerReport, truth, strength_tol: float) -> None:
    assert len(report.layers) == len(truth), report.layers
    matched = match_layers(report, truth)
    assert len({id(layer) for layer, _, _ in matched}) == len(truth), "two true layers matched one found"
    for (layer, speed_err, dir_err), (_, _, fraction) in zip(matched, truth):
        assert abs(speed_err) <= SPEED_TOL, (layer, speed_err)
        assert dir_err <= DIRECTION_TOL_DEG, (layer, dir_err)
        assert abs(layer["relative_strength"] - fraction) <= strength_tol, layer
        assert layer["n_lags_seen"] >= 3
    static = report.static_layer["relative_strength"] if report.static_layer else 0.0
    assert sum(l["relative_strength"] for l in report.layers) + static == pytest.approx(1.0)
    strengths = [l["strength"] for l in report.layers]
    assert strengths == sorted(strengths, reverse=True)


# --------------------------------------------------------------------------- the paper's profiles


@pytest.fixture(scope="module", params=[1, 2, 3, 4], ids=lambda s: f"seed{s}")
def three_layer_run(request):
    plant = make_plant("three_layer", 10.0, request.param)
    slopes = open_loop_slopes(plant)
    return plant, slopes, run_detection(plant, slopes)


def test_three_layers_of_figure_3_found_with_their_winds_and_classified_multiple(three_layer_run):
    _, _, report = three_layer_run
    assert report.classification == CLASS_MULTIPLE
    assert_layers_right(report, THREE_LAYERS, strength_tol=0.12)
    assert report.static_layer is None
    assert report.dominant_share < 0.6 and report.second_ratio >= 0.5
    assert report.single_layer_error > 0.5  # one wind for all three would be badly wrong


def test_three_layers_through_the_closed_loop_pol_path_at_8_photons():
    plant = make_plant("three_layer", 10.0, 5, **FAINT)
    pol = closed_loop_pol(plant)
    report = run_detection(plant, pol)
    assert report.classification == CLASS_MULTIPLE
    assert_layers_right(report, THREE_LAYERS, strength_tol=0.12)
    # The one-frame covariance removes the white WFS noise from the reference variance.
    noise = plant.slope_noise_rms_rad**2
    assert report.zero_lag_variance - report.reference_variance == pytest.approx(noise, rel=0.1)
    # The single-wind verdict of one UT, corrected by the triage.
    rate, pitch = plant.config.ao.frame_rate_hz, plant.pupil.pitch_m
    wind = estimate_wind(pol[0], plant.subap_mask, rate, pitch)
    judged = classify_wind(wind, report)
    assert judged.quality == QUALITY_MULTIPLE_LAYERS
    assert judged.layers == report.layers
    assert (judged.speed_m_s, judged.direction_deg) == (wind.speed_m_s, wind.direction_deg)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_single_ground_layer_from_two_seconds_of_one_ut_is_single(seed):
    plant = make_plant("vlti_gravity", 2.0, seed)
    pol = closed_loop_pol(plant)[:1]
    report = run_detection(plant, pol)
    assert report.classification == CLASS_SINGLE
    assert_layers_right(report, GROUND_LAYER, strength_tol=0.0)
    (layer, speed_err, dir_err), = match_layers(report, GROUND_LAYER)
    assert abs(speed_err) < 0.03 and dir_err < 1.5  # far inside the acceptance
    assert layer["strength"] > 0.85  # a lone frozen-flow layer peaks at ~the whole variance
    assert report.static_layer is None and report.single_layer_error == 0.0
    wind = estimate_wind(pol[0], plant.subap_mask, plant.config.ao.frame_rate_hz, plant.pupil.pitch_m)
    assert classify_wind(wind, report).quality == QUALITY_OK


def test_single_ground_layer_at_8_photons_is_still_single():
    plant = make_plant("vlti_gravity", 2.0, 4, **FAINT)
    report = run_detection(plant, closed_loop_pol(plant)[:1])
    assert report.classification == CLASS_SINGLE
    assert_layers_right(report, GROUND_LAYER, strength_tol=0.0)
    assert report.layers[0]["strength"] > 0.85  # noise removed from the reference variance


def test_pooled_maps_variant_gives_the_same_report(three_layer_run):
    plant, slopes, report = three_layer_run
    rate, pitch = plant.config.ao.frame_rate_hz, plant.pupil.pitch_m
    binning = default_binning(rate, pitch)
    lags = np.r_[0, default_layer_lags(rate, pitch, slopes[0].shape[0], binning=binning)]

    def pooled(offsets):
        total, pairs = 0.0, 0.0
        for s in slopes:
            maps, counts = covariance_maps(s, plant.subap_mask, offsets, binning=binning, dtype=np.float32,
                                           return_counts=True)
            total, pairs = total + maps * counts, pairs + counts
        return total, pairs

    total, pairs = pooled(lags)
    # detect_layers' refinement maps of the joint fit: twice the offsets, to 0.96 s.
    longer = np.r_[0, default_layer_lags(rate, pitch, slopes[0].shape[0], binning=binning, n_lags=24,
                                         max_lag_s=0.96)]
    assert longer.max() > lags.max()
    longer_total, longer_pairs = pooled(longer)
    again = detect_layers_from_maps(total / pairs, pairs, lags, rate, pitch,
                                    zero_lag_variance=report.zero_lag_variance,
                                    reference_variance=report.reference_variance,
                                    refine=(longer_total / longer_pairs, longer_pairs, longer))
    assert again.classification == report.classification
    for a, b in zip(again.layers, report.layers):
        assert a["vx_m_s"] == pytest.approx(b["vx_m_s"], rel=1e-6)
        assert a["vy_m_s"] == pytest.approx(b["vy_m_s"], rel=1e-6)
        assert a["strength"] == pytest.approx(b["strength"], rel=1e-6)
    # Without a zero-offset map there is no template: Gaussians on a plane, still within the acceptance.
    plain = detect_layers_from_maps((total / pairs)[1:], pairs[1:], lags[1:], rate, pitch,
                                    zero_lag_variance=report.zero_lag_variance,
                                    reference_variance=report.reference_variance)
    assert plain.classification == CLASS_MULTIPLE
    assert_layers_right(plain, THREE_LAYERS, strength_tol=0.15)


def test_per_lag_peaks_record_the_tracks(three_layer_run):
    _, _, report = three_layer_run
    lags = [lag for lag in report.lags if lag.lag_frames > 0]
    assert [lag.lag_frames for lag in lags] == sorted(lag.lag_frames for lag in lags)
    for k, layer in enumerate(report.layers):
        fitted = [(lag.dt_s, x, y) for lag in lags for j, x, y, _ in lag.fitted if j == k]
        assert len(fitted) == layer["n_lags_seen"]
        # Every fitted peak sits on the layer's line r = v dt / pitch.
        for dt, x, y in fitted:
            pred = np.array([layer["vx_m_s"], layer["vy_m_s"]]) * dt / report.pitch_m
            assert math.hypot(x - pred[0], y - pred[1]) < 0.6
    assert any(k >= 0 for lag in lags for k in lag.layer)
    text = json.dumps(report.to_dict())  # JSON-ready (NaN allowed by json)
    assert json.loads(text)["classification"] == CLASS_MULTIPLE


def test_two_seconds_of_one_ut_cannot_resolve_figure_3_but_never_call_it_single():
    """2 s of one UT: the 0.25-0.4 peaks are only ~3-6 sigma of the map noise; never "single"."""
    plant = make_plant("three_layer", 2.0, 1)
    slopes = open_loop_slopes(plant)
    reports = [run_detection(plant, [s]) for s in slopes]
    assert all(r.classification in (CLASS_MULTIPLE, CLASS_NONE) for r in reports)
    # The map noise floor at the longest offsets, relative to the variance, is what limits it.
    floor = np.median([lag.noise_floor for r in reports for lag in r.lags[-4:]])
    assert 0.03 < floor < 0.1, floor


@pytest.mark.parametrize(
    "slow, dome",
    [((0.2, 0.0, 0.4), True), ((2.5, 90.0, 0.5), False)],
    ids=["dome-seeing", "slow-layer"],
)
def test_static_or_slow_layer_is_flagged_apart(slow, dome):
    fast = (10.0, 45.0, 1.0 - slow[2])
    plant = make_plant("vlti_gravity", 10.0, 2, **custom_layers([fast, slow]))
    report = run_detection(plant, open_loop_slopes(plant))
    assert len(report.layers) == 1
    assert_layers_right(report, [(fast[0], fast[1], report.layers[0]["relative_strength"])], 0.0)
    static = report.static_layer
    assert static is not None and static["dome_seeing"] is dome
    # Where the slow layer's peak is at the longest offset, subapertures.
    reach = slow[0] * max(lag.dt_s for lag in report.lags) / plant.pupil.pitch_m
    ex, ey = reach * math.cos(math.radians(slow[1])), reach * math.sin(math.radians(slow[1]))
    assert math.hypot(static["x_subaps"] - ex, static["y_subaps"] - ey) < 0.5
    assert static["strength"] > 0.1
    if not dome:  # 0.5 / 0.5: P-REx's single layer does not hold
        assert report.classification == CLASS_MULTIPLE


# --------------------------------------------------------------------------- units


def test_joint_gaussian_fit_separates_two_blended_peaks_on_a_plane():
    yy, xx = np.mgrid[-6:7, -6:7].astype(float)
    truth = [1.0, -0.8, 0.3, 0.9, 1.0, 0.7, 1.2, 0.2, 1.1, 0.9, 0.05, 0.01, -0.02]
    z = truth[10] + truth[11] * xx + truth[12] * yy
    for k in range(2):
        a, x0, y0, sx, sy = truth[5 * k : 5 * k + 5]
        z = z + a * np.exp(-0.5 * ((xx - x0) ** 2 / sx**2 + (yy - y0) ** 2 / sy**2))
    p0 = [0.8, -1.0, 0.0, 1.0, 1.0, 0.6, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0]
    params, cov, ok = fit_gaussians_2d(xx, yy, z, p0, plane=True)
    assert ok
    np.testing.assert_allclose(params, truth, atol=1e-6)
    assert cov.shape == (13, 13)
    with pytest.raises(ValueError, match="5 K"):
        fit_gaussians_2d(xx, yy, z, p0[:-1], plane=True)


def test_default_layer_lags_reach_half_a_second_for_ciao():
    lags = default_layer_lags(500.0, 8.2 / 9, 5000, binning=4)
    assert lags.size == 12 and np.all(lags % 4 == 0) and np.all(np.diff(lags) > 0)
    assert lags[0] / 500.0 == pytest.approx(0.055, abs=0.005)  # 25 m/s moves 1.5 subapertures
    assert lags[-1] / 500.0 == pytest.approx(0.48)
    short = default_layer_lags(500.0, 8.2 / 9, 400, binning=4)
    assert short[-1] <= 100  # at most a quarter of the data


def test_white_noise_has_no_layer():
    rng = np.random.default_rng(0)
    mask = np.ones((9, 9), dtype=bool)
    report = detect_layers(rng.normal(size=(2000, 2, 9, 9)) * 1e-6, mask, 500.0, 0.9)
    assert report.classification == CLASS_NONE and report.layers == []
    assert report.static_layer is None
    assert math.isnan(report.dominant_share)
    # White noise: nothing correlates one frame apart, so almost no "signal" variance.
    assert report.reference_variance < 0.05 * report.zero_lag_variance


def test_input_shapes_and_validation():
    rng = np.random.default_rng(1)
    mask = np.ones((5, 5), dtype=bool)
    data = rng.normal(size=(2, 400, 2, 5, 5))
    a = detect_layers(data, mask, 500.0, 0.9).to_dict()
    b = detect_layers(list(data), mask, 500.0, 0.9).to_dict()
    assert json.dumps(a) == json.dumps(b)
    with pytest.raises(ValueError, match="pol_slopes"):
        detect_layers(np.zeros((10, 5, 5)), mask, 500.0, 0.9)
    with pytest.raises(ValueError, match="frame_rate_hz"):
        detect_layers(data[0], mask, 0.0, 0.9)
    with pytest.raises(ValueError, match="counts"):
        detect_layers_from_maps(np.zeros((2, 9, 9)), np.zeros((2, 7, 7)), [0, 4], 500.0, 0.9)
    with pytest.raises(ValueError, match="zero_lag_variance"):
        detect_layers_from_maps(np.zeros((1, 9, 9)), np.ones((1, 9, 9)), [4], 500.0, 0.9)
    assert set(CLASSIFICATIONS) == {CLASS_SINGLE, CLASS_MULTIPLE, CLASS_NONE}


def _estimate(quality: str, vx: float = 7.07, vy: float = 7.07) -> WindEstimate:
    speed = math.hypot(vx, vy)
    return WindEstimate(speed, 45.0, vx, vy, 0.1, 0.5, quality,
                        [{"speed_m_s": speed, "direction_deg": 45.0, "strength": 0.9}])


def _report(classification: str, vx: float = 7.07, vy: float = 7.07) -> LayerReport:
    layer = {"speed_m_s": math.hypot(vx, vy), "direction_deg": 45.0, "vx_m_s": vx, "vy_m_s": vy,
             "strength": 0.9, "relative_strength": 1.0, "n_lags_seen": 8,
             "speed_err_m_s": 0.05, "direction_err_deg": 0.3}
    return LayerReport([layer], classification)


def test_classify_wind_follows_the_triage():
    # "multiple" wins over an "ok" single-wind fit.
    assert classify_wind(_estimate(QUALITY_OK), _report(CLASS_MULTIPLE)).quality == QUALITY_MULTIPLE_LAYERS
    # "single" clears a rival peak of the single-wind fit when the winds agree ...
    assert classify_wind(_estimate(QUALITY_MULTIPLE_LAYERS), _report(CLASS_SINGLE)).quality == QUALITY_OK
    # ... but not when the fit measured another wind.
    other = classify_wind(_estimate(QUALITY_MULTIPLE_LAYERS, 5.0, 0.0), _report(CLASS_SINGLE))
    assert other.quality == QUALITY_MULTIPLE_LAYERS
    # A verdict without a velocity stays; layers come from the report.
    edge = classify_wind(_estimate(QUALITY_AT_EDGE), _report(CLASS_MULTIPLE))
    assert edge.quality == QUALITY_AT_EDGE and edge.layers[0]["n_lags_seen"] == 8
    # Nothing found: the estimate is untouched.
    none = LayerReport([], CLASS_NONE)
    assert classify_wind(_estimate(QUALITY_OK), none) == _estimate(QUALITY_OK)
