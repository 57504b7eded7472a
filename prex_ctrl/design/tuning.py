r"""The woofer's tuner: the gain (and the P-REx crossover) that minimise the predicted residual.

:func:`tune` grid-searches the gain (and the crossover when a P-REx error model is given),
then refines the gain by a bounded 1-D search, minimising the predicted residual
(:func:`prex_ctrl.design.residual_budget.residual_budget`) among the designs
(:func:`prex_ctrl.design.loop_model.woofer_loop`) that are closed-loop stable with gain
margin >= 2 and phase margin >= 45 deg.

References: Perera et al. (2021, MNRAS, P-REx II) for the two-stage idea; the loop algebra
is standard sampled-data control (e.g. Franklin, Powell & Workman, *Digital Control of
Dynamic Systems*, ch. 4 and 6).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import control
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import optimize

from prex_ctrl.control.woofer import WOOFER_KINDS
from prex_ctrl.design.arguments import check_choice, check_frequency_grid, check_psd
from prex_ctrl.design.loop_model import LoopModel, woofer_loop
from prex_ctrl.design.residual_budget import (
    ALIASING_MODES,
    RESIDUALS,
    ResidualBudget,
    drift_term,
    residual_budget,
    residual_terms,
    woofer_input_psd,
)
from prex_ctrl.validation import non_negative_finite, positive_finite

__all__ = [
    "TuningResult",
    "NoAdmissibleDesignError",
    "tune",
    "DEFAULT_GAINS",
    "DEFAULT_CROSSOVERS_HZ",
]

#: Gain grid of :func:`tune` when none is given (geometric, 1e-3 to 2).
DEFAULT_GAINS: NDArray[np.float64] = np.geomspace(1e-3, 2.0, 48)
#: Crossover grid of :func:`tune` when a P-REx error model is given, Hz (geometric, 0.02 to 20 Hz).
DEFAULT_CROSSOVERS_HZ: NDArray[np.float64] = np.geomspace(0.02, 20.0, 31)


class NoAdmissibleDesignError(ValueError):
    """No design on the search grid is stable with the required gain and phase margins."""


@dataclass(frozen=True)
class TuningResult:
    """Outcome of :func:`tune`.

    Attributes
    ----------
    gain : float
        Chosen woofer gain.
    crossover_hz : float or None
        Chosen P-REx crossover, Hz (None without a P-REx error model).
    predicted_rms_m : float or ndarray
        Predicted residual OPD rms, m (per leading index of the PSD, e.g. per baseline).
    gain_margin, phase_margin_deg : float
        Margins of the chosen loop.
    loop : LoopModel
        The chosen loop.
    budget : ResidualBudget
        Its residual by term.
    gains, crossovers_hz : ndarray
        The search grid (``crossovers_hz`` is ``[inf]`` without P-REx).
    grid_rms_m : ndarray, shape (n_gains, n_crossovers)
        Predicted rms on the grid (mean variance over the leading axes, square-rooted), m;
        NaN where the design is not admissible.
    """

    gain: float
    crossover_hz: float | None
    predicted_rms_m: float | NDArray[np.float64]
    gain_margin: float
    phase_margin_deg: float
    loop: LoopModel = field(repr=False)
    budget: ResidualBudget = field(repr=False)
    gains: NDArray[np.float64] = field(repr=False)
    crossovers_hz: NDArray[np.float64] = field(repr=False)
    grid_rms_m: NDArray[np.float64] = field(repr=False)


def tune(
    opd_psd: ArrayLike,
    f_hz: ArrayLike,
    noise_rms_m: float | ArrayLike,
    rate_hz: float,
    latency_s: float,
    kind: Literal["integrator", "leaky_integrator", "pi"] = "integrator",
    prex_error_psd: ArrayLike | None = None,
    crossovers_hz: ArrayLike | None = None,
    gains: ArrayLike | None = None,
    min_gain_margin: float = 2.0,
    min_phase_margin_deg: float = 45.0,
    *,
    ao_rate_hz: float = 500.0,
    prex_psd: ArrayLike | None = None,
    cross_psd: ArrayLike | None = None,
    leak: float | None = None,
    integral_time_s: float | None = None,
    fractional_latency: Literal["exact", "round_up"] = "exact",
    actuator: control.LTI | None = None,
    residual: Literal["true", "exposure_mean"] = "true",
    aliasing: Literal["fold", "ignore"] = "fold",
    refine: bool = True,
    drift_m_s: float | ArrayLike | None = None,
) -> TuningResult:
    r"""Woofer gain (and P-REx crossover) minimising the predicted residual OPD, within the margins.

    Every gain of ``gains`` (default :data:`DEFAULT_GAINS`) gives a :func:`woofer_loop`;
    those not closed-loop stable with gain margin >= ``min_gain_margin`` and phase margin
    >= ``min_phase_margin_deg`` are refused. With a P-REx model (``prex_error_psd``, or
    ``prex_psd`` and ``cross_psd``) each crossover of ``crossovers_hz`` (default
    :data:`DEFAULT_CROSSOVERS_HZ`) gives the woofer's input PSD (:func:`woofer_input_psd`).
    The admissible (gain, crossover) pair with the least predicted residual variance
    (:func:`residual_budget`, averaged over the PSD's leading axes, e.g. baselines) wins;
    with ``refine`` its gain is then refined by a bounded scalar search between its grid
    neighbours (bounded by the admissibility limit, found by bisection), and the crossover
    re-picked from the grid for that gain.

    Parameters
    ----------
    opd_psd : array_like, shape (..., n_f)
        One-sided PSD of the OPD, m^2/Hz (measured from telemetry or from the plant).
    f_hz : array_like, shape (n_f,)
        Its frequencies, Hz.
    noise_rms_m : float or array_like
        FT noise per measurement, m rms.
    rate_hz, latency_s : float
        FT rate (Hz) and latency (s), see :func:`woofer_loop`.
    kind : {"integrator", "leaky_integrator", "pi"}, default "integrator"
        Control law; ``leak`` and ``integral_time_s`` are passed on.
    prex_error_psd : array_like or None
        PSD of true OPD minus P-REx OPD, m^2/Hz; None: the woofer alone.
    crossovers_hz, gains : array_like or None
        Search grids (crossovers in Hz, > 0; 0 means P-REx unfiltered, inf P-REx off).
    min_gain_margin, min_phase_margin_deg : float
        Admissibility (defaults 2 and 45 deg).
    ao_rate_hz : float, default 500
        Rate of the crossover high-pass, Hz.
    prex_psd, cross_psd, fractional_latency, actuator, residual, aliasing
        See :func:`woofer_input_psd`, :func:`woofer_loop`, :func:`residual_budget`.
    refine : bool, default True
        Refine the gain between grid points.
    drift_m_s : float or array_like, optional
        Mean OPD rate of the record the PSD comes from, m/s (per leading axis): each design's
        residual then holds the lag it leaves (:func:`~prex_ctrl.design.residual_budget.drift_term`).

    Returns
    -------
    TuningResult

    Raises
    ------
    NoAdmissibleDesignError
        (a ValueError) when no gain of the grid is admissible.
    """
    f = check_frequency_grid(f_hz)
    x = check_psd(opd_psd, f.size, "opd_psd")
    sigma = np.asarray(noise_rms_m, dtype=float)
    if not np.isfinite(sigma).all() or (sigma < 0.0).any():
        raise ValueError(f"noise_rms_m must be finite and >= 0 m, got {noise_rms_m!r}")
    try:
        lead = np.broadcast_shapes(sigma.shape, x.shape[:-1])
    except ValueError as exc:
        raise ValueError(f"noise_rms_m of shape {sigma.shape} does not broadcast against the PSD's "
                         f"leading shape {x.shape[:-1]}") from exc
    positive_finite(rate_hz, "rate_hz", "Hz")
    non_negative_finite(latency_s, "latency_s", "s")
    check_choice(kind, "kind", WOOFER_KINDS)
    check_choice(residual, "residual", RESIDUALS)
    check_choice(aliasing, "aliasing", ALIASING_MODES)
    gm_min = positive_finite(min_gain_margin, "min_gain_margin", "(dimensionless)")
    try:
        pm_min = float(min_phase_margin_deg)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"min_phase_margin_deg must be a number of degrees, got {min_phase_margin_deg!r}") from exc
    if not (math.isfinite(pm_min) and 0.0 <= pm_min < 180.0):
        raise ValueError(f"min_phase_margin_deg must be in [0, 180) deg, got {min_phase_margin_deg!r}")
    g_grid = np.sort(np.asarray(DEFAULT_GAINS if gains is None else gains, dtype=float).ravel())
    if not g_grid.size or not np.isfinite(g_grid).all() or (g_grid <= 0.0).any():
        raise ValueError(f"gains must be a non-empty array of finite gains > 0, got {gains!r}")
    use_prex = prex_error_psd is not None or prex_psd is not None or cross_psd is not None
    if use_prex:
        c_grid = np.asarray(DEFAULT_CROSSOVERS_HZ if crossovers_hz is None else crossovers_hz, dtype=float).ravel()
        if not c_grid.size or np.isnan(c_grid).any() or (c_grid < 0.0).any():
            raise ValueError(f"crossovers_hz must be a non-empty array of crossovers >= 0 Hz, got {crossovers_hz!r}")
        inputs = np.stack([woofer_input_psd(f, x, prex_error_psd, fc, ao_rate_hz,
                                            prex_psd=prex_psd, cross_psd=cross_psd) for fc in c_grid])
    else:
        if crossovers_hz is not None:
            raise ValueError("crossovers_hz needs a P-REx model (prex_error_psd, or prex_psd and cross_psd)")
        c_grid = np.array([math.inf])
        inputs = x[np.newaxis]
    noise_var = np.broadcast_to(sigma**2, lead)

    def build(g: float) -> LoopModel:
        return woofer_loop(kind, g, rate_hz, latency_s, leak=leak, integral_time_s=integral_time_s,
                           fractional_latency=fractional_latency, actuator=actuator)

    def variances(loop: LoopModel) -> NDArray[np.float64]:
        """Mean residual variance over the leading axes, one per crossover, m^2."""
        servo, intra, noise = residual_terms(loop, f, inputs, noise_var, residual, aliasing)
        total = servo + intra + noise + drift_term(loop, drift_m_s, lead)
        return total.reshape(c_grid.size, -1).mean(axis=1)

    loops = [build(float(g)) for g in g_grid]
    ok = np.array([lp.admissible(gm_min, pm_min) for lp in loops])
    if not ok.any():
        low = loops[0]
        state = (f"GM {low.gain_margin:.3g}, PM {low.phase_margin_deg:.3g} deg" if low.stable
                 else "closed-loop unstable")
        raise NoAdmissibleDesignError(
            f"no admissible woofer design: none of the {g_grid.size} gains in [{g_grid[0]:g}, {g_grid[-1]:g}] "
            f"is closed-loop stable with gain margin >= {gm_min:g} and phase margin >= {pm_min:g} deg "
            f"(the smallest gain, {low.gain:g}, gives: {state}); lower the gains or the latency, "
            f"or relax the margins")
    grid_var = np.full((g_grid.size, c_grid.size), np.nan)
    for i in np.flatnonzero(ok):
        grid_var[i] = variances(loops[i])
    i_best, j_best = np.unravel_index(np.nanargmin(grid_var), grid_var.shape)
    best_loop, best_var, best_j = loops[i_best], grid_var[i_best, j_best], int(j_best)

    if refine and g_grid.size > 1:
        def admissible_at(g: float) -> bool:
            return build(g).admissible(gm_min, pm_min)

        def boundary(good: float, bad: float) -> float:
            for _ in range(30):
                mid = math.sqrt(good * bad)
                if abs(bad - good) <= 1e-4 * good:
                    break
                if admissible_at(mid):
                    good = mid
                else:
                    bad = mid
            return good

        lo = float(g_grid[i_best - 1]) if i_best > 0 else float(g_grid[i_best])
        hi = float(g_grid[i_best + 1]) if i_best < g_grid.size - 1 else float(g_grid[i_best])
        if i_best < g_grid.size - 1 and not ok[i_best + 1]:
            hi = boundary(float(g_grid[i_best]), hi)
        if i_best > 0 and not ok[i_best - 1]:
            lo = boundary(float(g_grid[i_best]), lo)
        if hi > lo:
            cache: dict[float, tuple[LoopModel, NDArray[np.float64]]] = {}

            def objective(g: float) -> float:
                lp = build(g)
                if not lp.admissible(gm_min, pm_min):
                    return math.inf
                v = variances(lp)
                cache[g] = (lp, v)
                return float(v[best_j])

            res = optimize.minimize_scalar(objective, bounds=(lo, hi), method="bounded",
                                           options={"xatol": 1e-4 * lo})
            for g in (float(res.x), hi, lo):
                if g not in cache:
                    objective(g)
            for lp, v in cache.values():
                j = int(np.argmin(v))
                if v[j] < best_var:
                    best_loop, best_var, best_j = lp, float(v[j]), j

    fc = float(c_grid[best_j])
    budget = residual_budget(best_loop, f, inputs[best_j], sigma, residual=residual, aliasing=aliasing,
                             drift_m_s=drift_m_s)
    return TuningResult(
        gain=best_loop.gain,
        crossover_hz=fc if use_prex else None,
        predicted_rms_m=budget.rms_m,
        gain_margin=best_loop.gain_margin,
        phase_margin_deg=best_loop.phase_margin_deg,
        loop=best_loop,
        budget=budget,
        gains=g_grid,
        crossovers_hz=c_grid,
        grid_rms_m=np.sqrt(grid_var),
    )
