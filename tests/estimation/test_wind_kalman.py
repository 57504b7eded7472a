"""Kalman filter on wind estimates: noise reduction, outlier gating, layer changes, seeds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from prex_ctrl.estimation.wind_kalman import WindKalman, WindState, process_noise_from_variability, wind_direction_deg

SIGMA = 0.5  # m/s, per-estimate noise of the covariance-map fit
Q_TRUE = 1e-3  # (m/s)^2 per second: ~0.25 m/s rms over a minute


def wind(speed: float, direction_deg: float) -> np.ndarray:
    a = math.radians(direction_deg)
    return speed * np.array([math.cos(a), math.sin(a)])


def stream(rng: np.random.Generator, n: int, start: np.ndarray, q: float = Q_TRUE):
    """Times (irregular, 0.5-1.5 s apart), true winds (random walk) and noisy estimates."""
    dt = rng.uniform(0.5, 1.5, n)
    dt[0] = 0.0
    t = np.cumsum(dt)
    steps = rng.normal(0.0, 1.0, (n, 2)) * np.sqrt(q * dt)[:, None]
    truth = start + np.cumsum(steps, axis=0)
    meas = truth + rng.normal(0.0, SIGMA, (n, 2))
    return t, truth, meas


def run(kf: WindKalman, t, meas, sigma=SIGMA) -> list[WindState]:
    return [kf.update(m[0], m[1], (sigma, sigma), tk) for tk, m in zip(t, meas)]


@pytest.mark.parametrize("drift", [False, True])
def test_filter_beats_raw_estimates(drift):
    rng = np.random.default_rng(45)
    t, truth, meas = stream(rng, 600, wind(10.0, 45.0))
    kf = WindKalman(Q_TRUE, drift=drift)
    states = run(kf, t, meas)
    est = np.array([[s.vx, s.vy] for s in states])
    burn = 20
    rms_raw = np.sqrt(np.mean(np.sum((meas - truth)[burn:] ** 2, axis=1)))
    rms_kf = np.sqrt(np.mean(np.sum((est - truth)[burn:] ** 2, axis=1)))
    assert rms_kf < rms_raw / 2.0
    assert kf.layer_changes == 0
    assert sum(not s.accepted for s in states) <= 6  # 0.3 % false rejections expected
    # the reported covariance is honest: normalised errors have ~unit variance per axis
    nees = [
        (e - tr) @ np.linalg.solve(s.covariance, e - tr) for e, tr, s in zip(est[burn:], truth[burn:], states[burn:])
    ]
    assert 0.5 < np.mean(nees) / 2.0 < 2.0
    last = states[-1]
    assert last.speed == pytest.approx(math.hypot(last.vx, last.vy))
    assert 0.0 <= last.direction_deg < 360.0
    assert last.speed_err == pytest.approx(math.sqrt(last.covariance[0, 0]), rel=0.5)


@pytest.mark.parametrize("drift", [False, True])
def test_isolated_outlier_is_rejected(drift):
    rng = np.random.default_rng(7)
    t, truth, meas = stream(rng, 60, wind(10.0, 45.0))
    kf = WindKalman(Q_TRUE, drift=drift)
    run(kf, t[:50], meas[:50])
    before = kf.state
    jump = np.array([8.0, 0.0])
    out = meas[50] + jump
    s = kf.update(out[0], out[1], (SIGMA, SIGMA), t[50])
    assert not s.accepted and not s.layer_change
    assert s.rejected_count == before.rejected_count + 1
    assert s.consecutive_rejected == 1
    assert s.mahalanobis > math.sqrt(kf.gate_d2)
    moved = math.hypot(s.vx - before.vx, s.vy - before.vy)
    assert moved < 0.1 * np.linalg.norm(jump)
    assert np.trace(s.covariance) >= np.trace(before.covariance)  # predicted, not updated
    after = run(kf, t[51:], meas[51:])
    assert all(a.accepted for a in after)
    assert after[-1].consecutive_rejected == 0


def test_inconsistent_outliers_do_not_make_a_layer():
    rng = np.random.default_rng(8)
    t, truth, meas = stream(rng, 40, wind(10.0, 45.0))
    kf = WindKalman(Q_TRUE)
    run(kf, t[:30], meas[:30])
    ref = kf.state
    for k, jump in zip(range(30, 34), ([8, 0], [0, -8], [-8, 0], [0, 8])):
        z = meas[k] + np.array(jump, float)
        s = kf.update(z[0], z[1], (SIGMA, SIGMA), t[k])
        assert not s.accepted and not s.layer_change
    assert s.consecutive_rejected == 3  # the window holds the last n_consecutive
    assert math.hypot(s.vx - ref.vx, s.vy - ref.vy) == pytest.approx(0.0, abs=1e-12)
    assert run(kf, t[34:35], meas[34:35])[0].accepted


@pytest.mark.parametrize("drift", [False, True])
def test_layer_change_is_followed(drift):
    rng = np.random.default_rng(120)
    n0, n1 = 40, 20
    t, _, meas0 = stream(rng, n0 + n1, wind(10.0, 45.0), q=0.0)
    new = wind(15.0, 120.0)
    meas = meas0.copy()
    meas[n0:] = new + rng.normal(0.0, SIGMA, (n1, 2))
    kf = WindKalman(Q_TRUE, drift=drift)
    states = run(kf, t, meas)
    flags = [s.layer_change for s in states]
    assert sum(flags) == 1 and kf.layer_changes == 1
    k = flags.index(True)
    assert k - n0 + 1 <= 5  # detected within 5 updates of the change (3 by default)
    s = states[k]
    assert s.accepted
    assert math.hypot(s.vx - new[0], s.vy - new[1]) < 1.0  # ~ the mean of the 3 new estimates
    assert abs(s.speed - 15.0) < 1.0 and abs(s.direction_deg - 120.0) < 5.0
    final = states[-1]
    assert math.hypot(final.vx - new[0], final.vy - new[1]) < 0.5
    assert kf.age_s(t[-1] + 2.0) == pytest.approx(2.0)


def test_reproducible_with_seeded_generator():
    def once():
        rng = np.random.default_rng(2021)
        t, _, meas = stream(rng, 100, wind(10.0, 45.0))
        return np.array([[s.vx, s.vy, s.covariance[0, 0]] for s in run(WindKalman(Q_TRUE), t, meas)])

    np.testing.assert_array_equal(once(), once())


def test_full_covariance_measurements_and_drift_extrapolation():
    # A wind ramping at 0.02 m/s^2: the drift model learns the trend and extrapolates it.
    rng = np.random.default_rng(5)
    t = np.arange(0.0, 300.0, 1.0)
    rate = np.array([0.02, -0.01])
    truth = wind(10.0, 45.0) + t[:, None] * rate
    cov = np.array([[0.25, 0.1], [0.1, 0.16]])
    meas = truth + rng.multivariate_normal([0.0, 0.0], cov, t.size)
    kf = WindKalman(1e-4, drift=True, drift_process_noise=1e-7)
    for tk, m in zip(t, meas):
        kf.update(m[0], m[1], cov, tk)
    ahead = kf.predict_state(t[-1] + 10.0)
    expected = truth[-1] + 10.0 * rate
    assert math.hypot(ahead.vx - expected[0], ahead.vy - expected[1]) < 0.3
    assert kf.time_s == t[-1]  # predict_state does not advance the filter
    assert kf.layer_changes == 0


def test_validation_and_housekeeping():
    kf = WindKalman()
    assert not kf.is_initialised and kf.age_s(5.0) == math.inf and kf.state is None
    s = kf.update(3.0, 4.0, 0.5, 10.0)
    assert s.accepted and kf.is_initialised and s.speed == pytest.approx(5.0)
    np.testing.assert_allclose(s.covariance, 0.25 * np.eye(2))
    assert kf.age_s(12.5) == pytest.approx(2.5)
    with pytest.raises(ValueError, match="vx"):
        kf.update(math.nan, 1.0, 0.5, 11.0)
    with pytest.raises(ValueError, match="vy"):
        kf.update(1.0, math.inf, 0.5, 11.0)
    with pytest.raises(ValueError, match="cov"):
        kf.update(1.0, 1.0, np.zeros((3, 3)), 11.0)
    with pytest.raises(ValueError, match="cov"):
        kf.update(1.0, 1.0, (0.5, -0.1), 11.0)
    with pytest.raises(ValueError, match="cov"):
        kf.update(1.0, 1.0, [[1.0, 2.0], [2.0, 1.0]], 11.0)
    with pytest.raises(ValueError, match="time_s"):
        kf.update(1.0, 1.0, 0.5, 9.0)
    with pytest.raises(ValueError, match="gate_probability"):
        WindKalman(gate_probability=1.0)
    with pytest.raises(ValueError, match="process_noise"):
        WindKalman(process_noise=-1.0)
    assert kf.gate_d2 == pytest.approx(-2.0 * math.log(1 - 0.997))  # chi-square 2 dof
    kf.reset()
    assert not kf.is_initialised and kf.rejected_count == 0


def test_helpers():
    assert process_noise_from_variability(0.5, 60.0) == pytest.approx(0.25 / 60.0)
    assert wind_direction_deg(1.0, 0.0) == 0.0
    assert wind_direction_deg(0.0, 1.0) == pytest.approx(90.0)
    assert 0.0 <= wind_direction_deg(1.0, -1e-300) < 360.0
    assert wind_direction_deg(1.0, -1.0) == pytest.approx(315.0)
    assert 0.0 <= wind_direction_deg(-1.0, -1e-17) < 360.0
