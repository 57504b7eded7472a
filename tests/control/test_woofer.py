"""The woofer: baseline-to-delay-line least squares and the FT controller laws."""

import control
import numpy as np
import pytest

from hil_sim.interferometer.array import ArrayGeometry
from prex_ctrl.control.woofer import BaselineToDelayLines, WooferController


# ------------------------------------------------------------------ baselines <-> delay lines
@pytest.mark.parametrize("n_tel", [2, 3, 4, 5])
@pytest.mark.parametrize("reference", [0, 1, None])
def test_least_squares_map_is_exact_for_opds_consistent_with_pistons(n_tel, reference):
    rng = np.random.default_rng(n_tel)
    mapping = BaselineToDelayLines(n_tel, reference=reference)
    pistons = rng.normal(scale=1e-6, size=(7, n_tel))
    opd = mapping.to_baselines(pistons)
    d = mapping.to_delay_lines(opd)
    assert d.shape == (7, n_tel)
    np.testing.assert_allclose(mapping.to_baselines(d), opd, atol=1e-21)
    if reference is None:
        np.testing.assert_allclose(d.mean(axis=-1), 0.0, atol=1e-21)
        np.testing.assert_allclose(d, pistons - pistons.mean(axis=-1, keepdims=True), atol=1e-21)
    else:
        assert np.all(d[:, reference] == 0.0)  # held exactly at 0, not just approximately
        np.testing.assert_allclose(d, pistons - pistons[:, [reference]], atol=1e-21)


@pytest.mark.parametrize("n_tel", [3, 4])
def test_least_squares_map_solves_the_normal_equations_for_inconsistent_opds(n_tel):
    rng = np.random.default_rng(0)
    mapping = BaselineToDelayLines(n_tel, reference=0)
    opd = rng.normal(size=mapping.n_baselines)  # does not close around triangles
    d = mapping.to_delay_lines(opd)
    b = mapping.incidence
    np.testing.assert_allclose(b.T @ (b @ d - opd), 0.0, atol=1e-12)
    # the closure-consistent part is a projection
    proj = mapping.project(opd)
    np.testing.assert_allclose(mapping.project(proj), proj, atol=1e-12)
    assert np.linalg.norm(proj) < np.linalg.norm(opd)


def test_baseline_order_and_sign_match_the_plant():
    mapping = BaselineToDelayLines(4)
    geometry = ArrayGeometry(["U1", "U2", "U3", "U4"], np.zeros((4, 2)) + np.arange(4)[:, None])
    np.testing.assert_array_equal(mapping.incidence, geometry.incidence_matrix())
    assert mapping.baselines == ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
    # a delay line at d_0 = 1 removes path from telescope 0: baselines (0, j) corrected by +1
    np.testing.assert_array_equal(mapping.to_baselines([1.0, 0, 0, 0]), [1, 1, 1, 0, 0, 0])
    # complete graph: B^+ = B^T / n
    np.testing.assert_allclose(BaselineToDelayLines(4, None).matrix, mapping.incidence.T / 4, atol=1e-15)


def test_map_rejects_bad_arguments():
    with pytest.raises(ValueError, match="n_telescopes"):
        BaselineToDelayLines(1)
    with pytest.raises(ValueError, match="reference"):
        BaselineToDelayLines(3, reference=3)
    with pytest.raises(ValueError, match="reference"):
        BaselineToDelayLines(3, reference=True)
    mapping = BaselineToDelayLines(3)
    with pytest.raises(ValueError, match="opd"):
        mapping.to_delay_lines(np.zeros(4))
    with pytest.raises(ValueError, match="delay_lines"):
        mapping.to_baselines(np.zeros(3 + 1))
    with pytest.raises(ValueError):
        mapping.matrix[0, 0] = 1.0  # read-only


# ------------------------------------------------------------------ controller laws
def run(ctrl, e):
    return np.array([ctrl.step(np.atleast_1d(x)) for x in e])[:, 0]


def test_dt_and_transfer_functions_state_the_ft_rate():
    for kind, kw in (("integrator", {}), ("leaky_integrator", {"leak": 0.05}), ("pi", {"integral_time_s": 0.05})):
        ctrl = WooferController(kind, 0.4, 500.0, 6, **kw)
        assert ctrl.dt == pytest.approx(2e-3)
        tf = ctrl.transfer_function()
        assert isinstance(tf, control.TransferFunction) and tf.dt == pytest.approx(2e-3)
        assert tf.input_labels == ["residual_opd"] and tf.output_labels == ["correction"]


def test_integrator_step_and_ramp_responses():
    g = 0.3
    ctrl = WooferController("integrator", g, 1000.0, 1)
    n = np.arange(20)
    np.testing.assert_allclose(run(ctrl, np.ones(20)), g * (n + 1))
    ctrl.reset()
    np.testing.assert_allclose(run(ctrl, n.astype(float)), g * n * (n + 1) / 2)


def test_leaky_integrator_step_response_saturates_at_g_over_leak():
    g, leak = 0.2, 0.1
    ctrl = WooferController("leaky_integrator", g, 100.0, 1, leak=leak)
    n = np.arange(200)
    u = run(ctrl, np.ones(200))
    np.testing.assert_allclose(u, g / leak * (1 - (1 - leak) ** (n + 1)))
    assert u[-1] == pytest.approx(g / leak, rel=1e-6)


def test_pi_step_response_has_the_proportional_kick_then_integrates():
    g, ti, rate = 0.2, 0.05, 100.0
    ctrl = WooferController("pi", g, rate, 1, integral_time_s=ti)
    n = np.arange(30)
    np.testing.assert_allclose(run(ctrl, np.ones(30)), g + g * (1 / rate / ti) * (n + 1))


@pytest.mark.parametrize("kind, kw", [("integrator", {}), ("leaky_integrator", {"leak": 0.03}),
                                      ("pi", {"integral_time_s": 0.01})])
def test_time_domain_law_matches_its_transfer_function(kind, kw):
    e = np.random.default_rng(1).normal(size=300)
    ctrl = WooferController(kind, 0.35, 200.0, 1, **kw)
    sim = control.forced_response(ctrl.transfer_function(), U=e).outputs
    np.testing.assert_allclose(run(ctrl, e), sim, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("kind, kw, expected", [
    ("integrator", {}, lambda v, g, T, ti: v * T / g),
    ("pi", {"integral_time_s": 0.04}, lambda v, g, T, ti: v * ti / g),
])
def test_closed_loop_ramp_tracking_error(kind, kw, expected):
    # residual e[n] = x[n] - u[n-2] (exposure + one sample of latency): type-1 loop, constant lag on a ramp
    g, rate, v = 0.3, 100.0, 1e-6  # m/s
    ctrl = WooferController(kind, g, rate, 1, **kw)
    u_hist = [0.0, 0.0]
    for n in range(2000):
        e = v * n / rate - u_hist[-2]
        u_hist.append(ctrl.step([e])[0])
    assert e == pytest.approx(expected(v, g, 1 / rate, kw.get("integral_time_s")), rel=1e-6)


# ------------------------------------------------------------------ hold, bumpless, anti-windup
def test_hold_freezes_and_release_is_bumpless():
    ctrl = WooferController("pi", 0.5, 100.0, 2, integral_time_s=0.02)
    ctrl.step([1.0, -1.0])
    u0 = ctrl.output
    ctrl.hold()
    assert ctrl.held
    for e in ([5.0, 5.0], [-3.0, 2.0]):
        np.testing.assert_array_equal(ctrl.step(e), u0)
    ctrl.release()
    # no proportional kick from the stale pre-hold error: only the integral increment g T/Ti e
    np.testing.assert_allclose(ctrl.step([2.0, 2.0]), u0 + 0.5 * 0.5 * 2.0)


@pytest.mark.parametrize("kind, kw", [("integrator", {}), ("pi", {"integral_time_s": 0.02})])
def test_set_output_restarts_without_a_step(kind, kw):
    ctrl = WooferController(kind, 0.4, 100.0, 3, **kw)
    ctrl.step([1e-6, 2e-6, 3e-6])
    applied = np.array([5e-6, -2e-6, 0.0])
    ctrl.set_output(applied)
    np.testing.assert_array_equal(ctrl.output, applied)
    u = ctrl.step([0.0, 0.0, 0.0])  # zero error: the correction stays where it was
    np.testing.assert_allclose(u, applied)
    ctrl.set_output(applied)
    u = ctrl.step([1e-7, 1e-7, 1e-7])  # small error: a small increment, never a proportional kick
    inc = 0.4 * 1e-7 * (0.5 if kind == "pi" else 1.0)
    np.testing.assert_allclose(u, applied + inc)


def test_anti_windup_clamp_releases_the_limit_at_once():
    g, limit = 0.5, 1.0

    def saturated_run(clamp: bool) -> np.ndarray:
        ctrl = WooferController("integrator", g, 100.0, 1)
        out = []
        for n in range(60):
            e = 1.0 if n < 40 else -1.0  # push into the limit, then reverse
            u = ctrl.step([e])
            applied = np.clip(u, -limit, limit)
            if clamp:
                ctrl.clamp(applied)
            out.append(applied[0])
        return np.array(out)

    with_aw, without = saturated_run(True), saturated_run(False)
    assert with_aw[39] == without[39] == limit
    assert with_aw[40] == pytest.approx(limit - g)  # leaves the limit on the first reversed sample
    assert without[40] == limit and without[55] == limit  # wound up: stuck at the limit


def test_missing_measurement_holds_that_baseline():
    ctrl = WooferController("integrator", 0.5, 100.0, 3)
    ctrl.step([1.0, 1.0, 1.0])
    u = ctrl.step([1.0, np.nan, 1.0])
    np.testing.assert_allclose(u, [1.0, 0.5, 1.0])
    assert ctrl.n_steps == 2
    ctrl.reset()
    np.testing.assert_array_equal(ctrl.output, 0.0)
    assert ctrl.n_steps == 0


def test_controller_rejects_bad_arguments():
    with pytest.raises(ValueError, match="kind"):
        WooferController("pid", 0.3, 100.0, 1)
    with pytest.raises(ValueError, match="gain"):
        WooferController("integrator", 0.0, 100.0, 1)
    with pytest.raises(ValueError, match="rate_hz"):
        WooferController("integrator", 0.3, -1.0, 1)
    with pytest.raises(ValueError, match="n_baselines"):
        WooferController("integrator", 0.3, 100.0, 0)
    with pytest.raises(ValueError, match="leak"):
        WooferController("integrator", 0.3, 100.0, 1, leak=0.1)
    with pytest.raises(ValueError, match="leak"):
        WooferController("leaky_integrator", 0.3, 100.0, 1, leak=1.5)
    with pytest.raises(ValueError, match="integral_time_s"):
        WooferController("pi", 0.3, 100.0, 1)
    ctrl = WooferController("integrator", 0.3, 100.0, 2)
    with pytest.raises(ValueError, match="measured_residual_opd"):
        ctrl.step([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="measured_residual_opd"):
        ctrl.step([1.0, np.inf])
    with pytest.raises(ValueError, match="u_allowed"):
        ctrl.clamp([1.0])
    with pytest.raises(ValueError, match="u"):
        ctrl.set_output([np.nan, 0.0])
