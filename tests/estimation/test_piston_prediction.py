"""P-REx piston prediction: frozen-flow sign and magnitude, streaming predictor, leak, OPD order."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from prex_ctrl.estimation.piston import (
    PistonPredictor,
    baseline_pairs,
    opd_from_pistons,
    piston_increments,
)

D_TEL = 8.2  # m


class FrozenScreen:
    """Smooth analytic OPD screen: a sum of plane waves, evaluated on pupil points.

    ``W(x, t) = W0(x - s(t))`` with ``s(t)`` the displacement of the layer, so the pupil
    mean and the pupil-mean gradient are exact (no finite differences).
    """

    def __init__(self, rng: np.random.Generator, n_waves: int = 12, n_grid: int = 31) -> None:
        self.k = 2 * np.pi * rng.uniform(-0.4, 0.4, (n_waves, 2))  # rad/m; scales >= 2.5 m
        self.amp = rng.normal(0.0, 1e-7, n_waves)  # m
        self.phase = rng.uniform(0.0, 2 * np.pi, n_waves)
        g = np.linspace(-D_TEL / 2, D_TEL / 2, n_grid)
        x, y = np.meshgrid(g, g)
        inside = x**2 + y**2 <= (D_TEL / 2) ** 2
        self.px, self.py = x[inside], y[inside]

    def piston_and_tt(self, shift: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pupil-mean W (m) and mean gradient (m/m) for displacements ``shift`` (T, 2), m."""
        shift = np.atleast_2d(shift)
        arg = (
            self.k[None, :, 0, None] * (self.px[None, None, :] - shift[:, None, 0, None])
            + self.k[None, :, 1, None] * (self.py[None, None, :] - shift[:, None, 1, None])
            + self.phase[None, :, None]
        )
        s = np.sin(arg).mean(axis=-1)  # (T, K)
        c = np.cos(arg).mean(axis=-1)
        piston = s @ self.amp
        tt = np.stack([c @ (self.amp * self.k[:, 0]), c @ (self.amp * self.k[:, 1])], axis=-1)
        return piston, tt


@pytest.fixture(scope="module")
def screen() -> FrozenScreen:
    return FrozenScreen(np.random.default_rng(20210))


V45 = 10.0 * np.array([math.cos(math.pi / 4), math.sin(math.pi / 4)])


def test_sign_and_magnitude_single_frame(screen):
    # Per frame, dP from the tip/tilt at the start of the frame is first-order accurate:
    # the error halves with dt and stays at the 1e-2 level for AO frame rates.
    errors = []
    for dt in (2e-3, 1e-3, 5e-4):
        t = np.arange(round(0.4 / dt) + 1) * dt  # the same 0.4 s for every dt
        piston, tt = screen.piston_and_tt(np.outer(t, V45))
        true = np.diff(piston)
        pred = piston_increments(tt[:-1], V45[0], V45[1], dt)
        errors.append(np.max(np.abs(pred - true)) / np.max(np.abs(true)))
        # the opposite sign (the paper's eq. 2 as printed, with our v) is wrong by ~200 %
        assert np.max(np.abs(-pred - true)) / np.max(np.abs(true)) > 1.5
    assert errors[0] < 0.03
    assert errors[1] / errors[0] == pytest.approx(0.5, rel=0.1)
    assert errors[2] / errors[1] == pytest.approx(0.5, rel=0.1)


def test_integrated_prediction_matches_true_piston_change(screen):
    # Over 1 s at 1 kHz, with the frame-mean tip/tilt (trapezoid), the integrated prediction
    # follows the true pupil-mean change to 1e-4 of the piston's rms.
    dt, n = 1e-3, 1000
    t = np.arange(n + 1) * dt
    piston, tt = screen.piston_and_tt(np.outer(t, V45))
    tt_mid = 0.5 * (tt[:-1] + tt[1:])
    predicted = np.cumsum(piston_increments(tt_mid, V45[0], V45[1], dt))
    true = piston[1:] - piston[0]
    assert np.std(piston) > 1e-9  # a real signal, several wavelengths crossed
    assert np.max(np.abs(predicted - true)) < 1e-4 * np.std(piston)


def test_time_varying_wind_arrays(screen):
    # The wind turns and speeds up; the layer's displacement is the integral of v.
    dt, n = 1e-3, 2000
    t = np.arange(n + 1) * dt
    speed = 8.0 + 4.0 * t
    angle = np.deg2rad(30.0 + 40.0 * t)
    v = np.stack([speed * np.cos(angle), speed * np.sin(angle)], axis=-1)
    shift = np.concatenate([[[0.0, 0.0]], np.cumsum(0.5 * (v[:-1] + v[1:]) * dt, axis=0)])
    piston, tt = screen.piston_and_tt(shift)
    v_mid = 0.5 * (v[:-1] + v[1:])
    predicted = np.cumsum(piston_increments(0.5 * (tt[:-1] + tt[1:]), v_mid[:, 0], v_mid[:, 1], dt))
    assert np.max(np.abs(predicted - (piston[1:] - piston[0]))) < 1e-3 * np.std(piston)


def test_piston_increments_validation():
    tt = np.zeros((5, 2))
    with pytest.raises(ValueError, match="tip_tilt"):
        piston_increments(np.zeros((5, 3)), 1.0, 1.0, 1e-3)
    with pytest.raises(ValueError, match="vx"):
        piston_increments(tt, np.zeros(4), 1.0, 1e-3)
    with pytest.raises(ValueError, match="vy"):
        piston_increments(tt, 1.0, math.nan, 1e-3)
    with pytest.raises(ValueError, match="dt_s"):
        piston_increments(tt, 1.0, 1.0, 0.0)
    with pytest.raises(ValueError, match="tip_tilt"):
        piston_increments(np.full((5, 2), np.nan), 1.0, 1.0, 1e-3)


def test_predictor_matches_cumulative_increments():
    rng = np.random.default_rng(3)
    n_tel, n, dt = 4, 500, 2e-3
    tt = rng.normal(0, 1e-6, (n, n_tel, 2))
    wind = rng.normal(5.0, 2.0, (n, n_tel, 2))
    pred = PistonPredictor(n_tel, dt)
    out = np.array([pred.update(tt[k], wind[k]).copy() for k in range(n)])
    expected = np.stack(
        [np.cumsum(piston_increments(tt[:, i], wind[:, i, 0], wind[:, i, 1], dt)) for i in range(n_tel)], axis=-1
    )
    np.testing.assert_allclose(out, expected, rtol=1e-12, atol=1e-20)
    assert pred.frames == n
    np.testing.assert_allclose(pred.last_increment, expected[-1] - expected[-2], rtol=1e-9, atol=1e-22)
    # lists are accepted too
    pred.update(tt[0].tolist(), wind[0].tolist())


def test_leak_is_the_documented_filter_and_bounds_a_random_walk():
    rng = np.random.default_rng(11)
    n_tel, n, dt, tau = 2, 40_000, 2e-3, 0.5
    tt = rng.normal(0.0, 1e-6, (n, n_tel, 2))  # white tip/tilt -> white increments: a random walk
    wind = np.full((n_tel, 2), 7.0)
    leaky = PistonPredictor(n_tel, dt, tau_s=tau)
    pure = PistonPredictor(n_tel, dt)
    p_leak = np.empty((n, n_tel))
    p_pure = np.empty((n, n_tel))
    for k in range(n):
        p_leak[k] = leaky.update(tt[k], wind)
        p_pure[k] = pure.update(tt[k], wind)
    a = math.exp(-dt / tau)
    assert leaky.leak_factor == pytest.approx(a)
    assert leaky.corner_frequency_hz == pytest.approx(1 / (2 * math.pi * tau), rel=1e-9)
    # P[n] = a P[n-1] + dP[n]  <=>  H(z) = 1 / (1 - a z^-1) on the increments
    dp = -(tt[..., 0] * wind[:, 0] + tt[..., 1] * wind[:, 1]) * dt
    np.testing.assert_allclose(p_leak, signal.lfilter([1.0], [1.0, -a], dp, axis=0), rtol=1e-9, atol=1e-20)
    # stationary variance s^2 / (1 - a^2), while the pure integrator wanders ~ s sqrt(n)
    s = dp.std()
    expected_std = s / math.sqrt(1 - a**2)
    np.testing.assert_allclose(p_leak[n // 4 :].std(axis=0), expected_std, rtol=0.2)
    assert np.all(np.abs(p_leak) < 6 * expected_std)
    assert np.all(np.max(np.abs(p_pure), axis=0) > 3 * expected_std)


def test_predictor_validation_and_state_safety():
    pred = PistonPredictor(4, 1e-3)
    tt = np.full((4, 2), 1e-6)
    wind = np.full((4, 2), 10.0)
    p = pred.update(tt, wind).copy()
    bad = wind.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="wind"):
        pred.update(tt, bad)
    bad_tt = tt.copy()
    bad_tt[0, 0] = np.inf
    with pytest.raises(ValueError, match="tt"):
        pred.update(bad_tt, wind)
    np.testing.assert_array_equal(pred.piston, p)  # unchanged by the rejected frames
    with pytest.raises(ValueError, match="tt"):
        pred.update(np.zeros((3, 2)), wind)
    with pytest.raises(ValueError, match="wind"):
        pred.update(tt, np.zeros((4,)))
    with pytest.raises(ValueError):
        pred.piston[0] = 1.0  # read-only view
    with pytest.raises(ValueError, match="tau_s"):
        PistonPredictor(4, 1e-3, tau_s=-1.0)
    with pytest.raises(ValueError, match="n_telescopes"):
        PistonPredictor(0, 1e-3)
    with pytest.raises(ValueError, match="dt_s"):
        PistonPredictor(4, math.nan)
    pred.update(tt.astype(np.float32), wind)  # other dtypes are converted
    pred.reset()
    np.testing.assert_array_equal(pred.piston, 0.0)
    assert pred.frames == 0
    pred.reset([1.0, 2.0, 3.0, 4.0])
    np.testing.assert_array_equal(pred.piston, [1.0, 2.0, 3.0, 4.0])


def test_opd_ordering_and_shapes():
    assert baseline_pairs(4) == [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    p = np.array([1.0, 2.0, 4.0, 8.0])
    np.testing.assert_array_equal(opd_from_pistons(p), [-1.0, -3.0, -7.0, -2.0, -6.0, -4.0])
    series = np.arange(20.0).reshape(5, 4) ** 2
    opd = opd_from_pistons(series)
    assert opd.shape == (5, 6)
    np.testing.assert_array_equal(opd[:, 5], series[:, 2] - series[:, 3])
    np.testing.assert_array_equal(opd_from_pistons(p, [(3, 0), (1, 2)]), [7.0, -2.0])
    assert opd_from_pistons(p[:1]).shape == (0,)
    with pytest.raises(ValueError, match="baselines"):
        opd_from_pistons(p, [(0, 4)])
    with pytest.raises(ValueError, match="baselines"):
        opd_from_pistons(p, [(0, 1, 2)])
