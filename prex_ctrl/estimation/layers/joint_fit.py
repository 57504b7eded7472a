"""Layers by one model fit of N moving peaks to the covariance maps of every offset at once.

Model
-----
Under frozen flow every layer k of velocity u_k (subapertures / s) and noise-free slope
variance a_k puts a copy of the single-layer slope covariance K at u_k dt on the map of offset
dt (:mod:`prex_ctrl.estimation.layers.detection`), so that, in expectation,

    M_dt(d) = sum_k a_k K(d - u_k dt) + c_dt,                                   (1)

with c_dt a constant per map (the per-subaperture temporal mean removed by the maps leaves a
small, offset-dependent negative floor).  K is the theory, not the data: the covariance of the
x and y slopes averaged over a square subaperture of side ``pitch`` for von Karman turbulence
of outer scale L0,

    K(d) = (C_xx(d) + C_yy(d)) / 2 / K(0),
    C_xx(d) = F^-1[ Phi(f) |H_x(f)|^2 ](d pitch),
    Phi(f) ~ (|f|^2 + L0^-2)^(-11/6),
    |H_x(f)|^2 = (2 sin(pi f_x pitch) / pitch)^2 sinc^2(f_y pitch),              (2)

(H_x: the difference of the wavefront across the subaperture over its width, averaged along y;
the map builder's x/y average, :mod:`prex_ctrl.estimation.covariance.batch`;
:mod:`prex_ctrl.estimation.layers.slope_covariance` computes it).  The
shape depends only on pitch / L0; r0 goes into the a_k.

Fit
---
The a_k and c_dt enter (1) linearly: for given velocities they are the weighted least-squares
solution with a_k >= 0 (variable projection), so the non-linear fit is over the 2N velocity
components only (:func:`scipy.optimize.least_squares`).  Every map pixel with at least
``min_pair_fraction`` of the most pairs enters with weight sqrt(pairs / most pairs) (its
sampling error goes as 1 / sqrt(pairs)); the zero-separation pixel of the dt = 0 map carries
the WFS noise and is left out.

N is chosen by a penalised likelihood (BIC).  Neighbouring pixels and neighbouring offsets
share data, so their residuals are not independent; the likelihood counts
n_eff = n_pixels / kappa independent samples, kappa from the residuals of the largest model
tried (:func:`_kappa`: their spatial correlation area times the square root of the number of
offsets per independent one):

    BIC(N) = n_eff ln(RSS_N / n_eff) + (3 N + n_dt) ln(n_eff).                   (3)

A criterion like (3) rests on that count, and the count is hard to get right: a map's sampling
error is the finite screen's own covariance carried along with the layer, so it is coherent
across offsets and a noise blob beside the peak moves like a weak layer.  Counted as
independent, such blobs pass (3) as spurious weak layers on single-layer data.  When the maps of
the two halves of the record are given (``halves``), N is therefore chosen by the error on
data the model was not fitted to, which needs no count at all (two-fold cross-validation):
each model is refitted on one half, from its full-data velocities, and scored on the other,

    E_B(N) = RSS_B(theta_N,A),   E_A(N) = RSS_A(theta_N,B),                       (4)

theta_N,A the velocities and amplitudes fitted on half A (the constants c_dt are re-solved on
the scored half: they carry its own mean removal).  A real layer predicts the other half; a
layer fitted to one half's sampling error does not, so the N-th layer is tried only when it
lowers both E_A and E_B (models grow while it does), and N is the least BIC (3) among the
models so grown.  (4) alone is not enough: a feature common to both halves that the model
does not describe (on the plant's closed-loop POL slopes of one ground layer, a weak second
"layer" ~70 deg off) lowers both errors, and the BIC, with its sample count taken from the
largest model that passed (4), still rejects it.  The sum E_A + E_B is reported.

Layers are added one at a time up to ``max_layers``: the next one starts at the velocities
where the residual maps sampled along r = u dt (a shift-and-add over every offset) are
largest, then all layers are refitted together; N is the model of least BIC among those whose
layers all carry at least ``min_strength`` of the reference variance (with the halves, among
those that pass (4)).  The shape's L0 is
fitted to the dt = 0 map first (:func:`fit_outer_scale`).

Refinement at longer offsets
----------------------------
Once N is chosen (N >= 2), the velocities are refitted on maps out to longer offsets when
they are given (``refine``; :func:`prex_ctrl.estimation.layers.detect_layers` gives 24 up to
0.96 s).  A velocity is measured by how far its peak moves: a 5 m/s layer moves only 2.6
subapertures of 0.91 m by 0.48 s, and its error (5 deg, 8 % on 10 s of figure-3 frozen flow)
is a position error of the order of the maps' sampling error over that short lever arm; by
0.96 s it moves 5.3 and its errors halve.  Fast layers leave the map there, but the model
simply has no peak of theirs on those maps.  N is still chosen at the shorter offsets, where
every layer of interest is on every map (the held-out halves (4) and the BIC (3) were
validated there).  On the exact expected maps of the figure-3 layers (temporal mean removal
and block smear included, ``benchmarks/bench_layer_model_bias.py``) the fit is unbiased
within 1.6 % / 0.7 deg: the errors on data are sampling errors, not the model's.

Errors: the covariance of the velocities is the Gauss-Newton one, (J^T J)^-1 RSS / (n - k),
times kappa for the correlated residuals (from the refined fit's maps when refined).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import map_coordinates

from prex_ctrl.estimation.layers.slope_covariance import DEFAULT_OUTER_SCALE_M, slope_covariance
from scipy.optimize import least_squares

__all__ = ["JointLayerFit", "fit_layers_jointly", "slope_covariance_shape"]

#: Outer scales tried for the shape, m (:func:`fit_outer_scale`).
OUTER_SCALES_M = (4.0, 6.0, 9.0, 13.0, 19.0, 27.0, 40.0, 60.0, 100.0)


def slope_covariance_shape(dx_subaps, dy_subaps, pitch_m: float,
                           outer_scale_m: float = DEFAULT_OUTER_SCALE_M) -> NDArray[np.float64]:
    """K(d) of eq. (2): the x/y-averaged single-layer slope covariance at (dx, dy) subapertures, K(0) = 1."""
    return slope_covariance("mean", dx_subaps, dy_subaps, pitch_m, outer_scale_m)


def fit_outer_scale(problem: "_Problem", scales=OUTER_SCALES_M) -> float:
    """The L0 of :data:`OUTER_SCALES_M` whose shape (2) best fits the dt = 0 map, m.

    At dt = 0 every layer sits at the centre, so the map is a K(d) + c whatever the profile;
    the outer scale is fitted there because the maps' per-subaperture temporal mean removal
    takes the largest scales out, and with them some of the wings of the theoretical K of the
    true L0: the fitted L0 is an effective one (shorter data, smaller L0).
    """
    zero = problem.dt == 0
    if not zero.any():
        return DEFAULT_OUTER_SCALE_M
    best, best_rss = DEFAULT_OUTER_SCALE_M, math.inf
    w, z = problem.w[zero], problem.z[zero]
    for scale in scales:
        k = slope_covariance_shape(problem.dx[zero], problem.dy[zero], problem.pitch, scale) * w
        a = np.column_stack([k, w])
        r = z - a @ np.linalg.lstsq(a, z, rcond=None)[0]
        if float(r @ r) < best_rss:
            best, best_rss = float(scale), float(r @ r)
    return best


@dataclass(frozen=True)
class JointLayerFit:
    """The joint model fit of :func:`fit_layers_jointly`.

    Attributes
    ----------
    layers : list of dict
        Per layer, strongest first: ``vx_m_s``, ``vy_m_s``, ``speed_m_s``, ``direction_deg``
        (CCW from +x), ``speed_err_m_s``, ``direction_err_deg``, ``vx_err_m_s``,
        ``vy_err_m_s``, ``strength`` (a_k over the reference variance), ``relative_strength``
        (a_k / sum a), ``travel_subaps`` (|u| times the longest offset of ``maps``).
    bic : list of float
        Criterion (3) for N = 0, 1, ... as far as the search went.
    explained : float
        1 - RSS_N / RSS_0 (weighted): the share of the maps' structure the layers explain.
    n_eff : float
        Independent samples the likelihood counts.
    outer_scale_m : float
        L0 of the shape.
    held_out : list of float
        E_A + E_B of (4) for N = 0, 1, ... (empty without the halves), in the fit's map units.
    """

    layers: list[dict]
    bic: list[float] = field(default_factory=list)
    explained: float = math.nan
    n_eff: float = math.nan
    outer_scale_m: float = DEFAULT_OUTER_SCALE_M
    held_out: list[float] = field(default_factory=list)

    @property
    def n_layers(self) -> int:
        """Number of layers the criterion kept."""
        return len(self.layers)


class _Problem:
    """Data of (1) flattened: the reliable pixels of every map, their weights and offsets."""

    def __init__(self, images, pairs, dts, min_pair_fraction, pitch_m, outer_scale_m, scale=None):
        n_lags, size, _ = images.shape
        centre = (size - 1) // 2
        most = np.nanmax(pairs, axis=(1, 2), keepdims=True)
        rel = np.where(most > 0, pairs / np.where(most > 0, most, 1.0), 0.0)
        take = (rel >= min_pair_fraction) & np.isfinite(images)
        take[dts == 0, centre, centre] = False  # WFS noise
        li, r, c = np.nonzero(take)
        self.lag = li
        self.dx = (c - centre).astype(float)
        self.dy = (r - centre).astype(float)
        self.dt = dts[li]
        self.w = np.sqrt(rel[li, r, c])
        # Maps in units of their largest value: the solver's tolerances are absolute.
        if scale is None:
            scale = float(np.nanmax(np.abs(images[li, r, c]))) if li.size else 1.0
        self.scale = scale if scale > 0 else 1.0
        self.z = images[li, r, c] * self.w / self.scale
        self.n_lags = n_lags
        self.pitch = pitch_m
        self.outer = outer_scale_m
        self.images = np.where(take, images, np.nan) / self.scale
        self.dts = dts
        self.size = size

    def columns(self, u: NDArray) -> NDArray:
        """Weighted layer columns of (1): K(d - u_k dt) w, shape (n_pixels, n_layers)."""
        cols = [slope_covariance_shape(self.dx - ux * self.dt, self.dy - uy * self.dt, self.pitch, self.outer)
                * self.w for ux, uy in u.reshape(-1, 2)]
        return np.column_stack(cols) if cols else np.zeros((self.z.size, 0))

    def _project(self, v: NDArray) -> NDArray:
        """``v`` (n_pixels, m) minus its weighted least-squares constant per map."""
        ww = np.bincount(self.lag, self.w * self.w, minlength=self.n_lags)
        ww = np.where(ww > 0, ww, 1.0)
        out = np.empty_like(v)
        for j in range(v.shape[1]):
            c = np.bincount(self.lag, self.w * v[:, j], minlength=self.n_lags) / ww
            out[:, j] = v[:, j] - self.w * c[self.lag]
        return out

    def solve(self, u: NDArray) -> tuple[NDArray, NDArray]:
        """(amplitudes a_k then constants c_dt, weighted residual) for the velocities ``u``.

        The constants are projected out, so the amplitudes solve k x k normal equations.
        """
        a = self.columns(u)
        k = a.shape[1]
        pa = self._project(np.column_stack([a, self.z]))
        pz = pa[:, k]
        pa = pa[:, :k]
        amps = np.linalg.lstsq(pa, pz, rcond=None)[0] if k else np.zeros(0)
        rest = self.z - a @ amps
        ww = np.bincount(self.lag, self.w * self.w, minlength=self.n_lags)
        consts = np.bincount(self.lag, self.w * rest, minlength=self.n_lags) / np.where(ww > 0, ww, 1.0)
        return np.r_[amps, consts], pz - pa @ amps


    def residual_of(self, u: NDArray, amps: NDArray) -> NDArray:
        """Weighted residual of the layers (``u``, ``amps``) fitted elsewhere, the constants c_dt re-solved here."""
        rest = self.z - self.columns(u) @ amps if amps.size else self.z
        return self._project(rest[:, None])[:, 0]


def _held_out_error(fit_on: "_Problem", test_on: "_Problem", u_start: NDArray) -> float:
    """RSS on ``test_on`` of the layers refitted on ``fit_on`` from ``u_start`` (subapertures / s).

    The constants c_dt are re-solved on the test data: they carry each half's own mean removal.
    """
    k = u_start.size // 2
    u = u_start
    if k:
        u = least_squares(lambda x: fit_on.solve(x)[1], u_start, method="trf", diff_step=1e-4,
                          x_scale=1.0).x
    amps = fit_on.solve(u)[0][:k]
    res = test_on.residual_of(u, amps)
    return float(res @ res)


def _folds(a: "_Problem", b: "_Problem", u: NDArray) -> tuple[float, float]:
    """(E_B, E_A) of (4) for the layers started at ``u``: fitted on each half, scored on the other."""
    return _held_out_error(a, b, u), _held_out_error(b, a, u)


def _kappa(problem: "_Problem", residual: NDArray, max_shift: int = 3) -> float:
    """Pixels per independent sample, from the residuals' own correlation.

    kappa = A sqrt(T): A the sum of the residuals' spatial correlation coefficients over pixel shifts
    up to ``max_shift`` (the correlation area), T = 1 + 2 sum_k rho_k over the correlation
    coefficients rho_k of maps k offsets apart (the usual effective-sample-size factor of a
    correlated series, summed while rho_k > 0.05).
    """
    grid = np.full((problem.n_lags, problem.size, problem.size), np.nan)
    centre = (problem.size - 1) // 2
    grid[problem.lag, (problem.dy + centre).astype(int), (problem.dx + centre).astype(int)] = residual
    var = float(np.nanmean(grid**2))
    if not var > 0:
        return 1.0
    area = 0.0
    s = problem.size
    for sy in range(-max_shift, max_shift + 1):
        for sx in range(-max_shift, max_shift + 1):
            a = grid[:, max(0, sy) : s + min(0, sy), max(0, sx) : s + min(0, sx)]
            b = grid[:, max(0, -sy) : s + min(0, -sy), max(0, -sx) : s + min(0, -sx)]
            prod = a * b
            if np.isfinite(prod).any():
                area += float(np.nanmean(prod)) / var
    order = np.argsort(problem.dts)
    t_factor = 1.0
    for k in range(1, problem.n_lags):
        prod = grid[order[k:]] * grid[order[:-k]]
        if not np.isfinite(prod).any():
            break
        rho = float(np.nanmean(prod)) / var
        if rho <= 0.05:
            break
        t_factor += 2.0 * rho
    # The offsets' factor enters as its square root: the residuals of even the largest model
    # keep some of the layers' own structure, which the full factor counts as noise (it then
    # misses a 0.4 layer at 16 m/s beside a 0.6 one at 8 m/s in 5 s).
    return max(area, 1.0) * math.sqrt(min(t_factor, float(problem.n_lags)))


def _seeds(problem: _Problem, residual_images, grid, existing, min_travel, n_starts):
    """Up to ``n_starts`` velocities, subapertures / s, where the residual maps sampled along
    r = u dt (a shift-and-add over every offset) are largest, best first, each at least one
    subaperture (over the longest offset) from the others and from ``existing``."""
    ux, uy = np.meshgrid(grid, grid)
    ux, uy = ux.ravel(), uy.ravel()
    centre = (problem.size - 1) // 2
    score = np.zeros(ux.size)
    count = np.zeros(ux.size)
    for li, dt in enumerate(problem.dts):
        if dt <= 0:
            continue
        img = residual_images[li]
        ok = np.isfinite(img)
        rows, cols = uy * dt + centre, ux * dt + centre
        val = map_coordinates(np.where(ok, img, 0.0), [rows, cols], order=1, mode="constant", cval=0.0)
        inside = map_coordinates(ok.astype(float), [rows, cols], order=1, mode="constant", cval=0.0) > 0.99
        score += np.where(inside, val, 0.0)
        count += inside
    longest = float(problem.dts.max())
    usable = (count >= 3) & (np.hypot(ux, uy) * longest >= min_travel)
    mean = np.where(usable, score / np.sqrt(np.maximum(count, 1)), -np.inf)  # signal-to-noise of the sum
    taken = [tuple(e) for e in existing]
    starts = []
    for best in np.argsort(mean)[::-1]:
        if len(starts) >= n_starts or not mean[best] > 0:
            break
        cand = (float(ux[best]), float(uy[best]))
        if all(math.hypot(cand[0] - ex, cand[1] - ey) * longest >= 1.0 for ex, ey in taken):
            starts.append(cand)
            taken.append(cand)
    return starts


def _jacobian(problem: _Problem, u: NDArray, step: float = 1e-3) -> NDArray:
    """Central-difference Jacobian of the projected residual at the velocities ``u`` (subapertures / s)."""
    cols = []
    for j in range(u.size):
        du = np.zeros_like(u)
        du[j] = step
        cols.append((problem.solve(u + du)[1] - problem.solve(u - du)[1]) / (2 * step))
    return np.column_stack(cols)


def _residual_images(problem: _Problem, u: NDArray, coef: NDArray) -> NDArray:
    """The maps minus the model (1) of velocities ``u``, NaN where not fitted."""
    size, centre = problem.size, (problem.size - 1) // 2
    g = np.arange(size) - centre
    gx, gy = np.meshgrid(g, g)
    out = problem.images.copy()
    k = u.size // 2
    for li, dt in enumerate(problem.dts):
        model = np.full((size, size), coef[k + li])
        for j, (vx, vy) in enumerate(u.reshape(-1, 2)):
            model += coef[j] * slope_covariance_shape(gx - vx * dt, gy - vy * dt, problem.pitch, problem.outer)
        out[li] -= model
    return out


def _refined(problem: _Problem, u: NDArray, refine, frame_rate_hz: float,
             min_pair_fraction: float) -> tuple[_Problem, NDArray]:
    """(the problem of the ``refine`` maps, the velocities ``u`` refitted on it), subapertures / s."""
    r_maps, r_counts, r_lags = refine() if callable(refine) else refine
    r_dts = np.asarray(r_lags, dtype=np.int64) / float(frame_rate_hz)
    longer = _Problem(np.asarray(r_maps, dtype=np.float64), np.asarray(r_counts, dtype=np.float64), r_dts,
                      min_pair_fraction, problem.pitch, problem.outer, problem.scale)
    fit = least_squares(lambda x: longer.solve(x)[1], u, method="trf", diff_step=1e-4, x_scale=1.0)
    return longer, fit.x


def fit_layers_jointly(
    maps,
    counts,
    lags_frames,
    frame_rate_hz: float,
    pitch_m: float,
    reference_variance: float,
    *,
    max_layers: int = 4,
    max_speed_m_s: float = 30.0,
    min_pair_fraction: float = 0.1,
    min_strength: float = 0.15,
    min_travel_subaps: float = 0.5,
    outer_scale_m: float | None = None,
    speed_step_m_s: float = 0.25,
    n_starts: int = 3,
    halves=None,
    refine=None,
) -> JointLayerFit:
    """Layers of covariance maps by the joint model fit (1)-(3) of the module docstring.

    Parameters
    ----------
    maps, counts : array_like, shape (n_lags, 2N - 1, 2N - 1)
        Covariance maps, (m/m)^2, and their pair counts
        (:func:`prex_ctrl.estimation.covariance.covariance_maps`); a dt = 0 map should be among them.
    lags_frames : array_like of int
        Offset of each map, frames.
    frame_rate_hz, pitch_m : float
        Frame rate, Hz, and subaperture pitch, m.
    reference_variance : float
        Noise-free slope variance the strengths refer to, (m/m)^2.
    max_layers : int
        Most layers tried.
    max_speed_m_s : float
        Fastest wind searched, m/s.
    min_pair_fraction : float
        Pixels with fewer pairs than this fraction of the most are left out.
    min_strength : float
        A layer weaker than this fraction of ``reference_variance`` is not added.
    min_travel_subaps : float
        A new layer must move at least this far over the longest offset (slower ones are the
        per-map constant's and the static layer's business).
    outer_scale_m : float, optional
        L0 of the shape (2), m; default: fitted to the dt = 0 map (:func:`fit_outer_scale`).
    speed_step_m_s : float
        Grid step of the shift-and-add search of a new layer's start, m/s.
    n_starts : int
        Starts tried for each new layer (the best maxima of the shift-and-add); the fit with the
        least residual is kept.
    halves : tuple of two (maps, counts) pairs, optional
        The same maps of the first and of the second half of the record.  Given, N is chosen by
        the held-out error (4) of the module docstring instead of the BIC (3).
    refine : tuple (maps, counts, lags_frames), or a function of no arguments returning one, optional
        Maps of the same data at longer offsets (a dt = 0 map among them): a chosen model of
        two or more layers has its velocities refitted on them (module docstring,
        "Refinement"); N is chosen on ``maps`` alone.  A function is called only then.  A
        refinement that leaves a layer without a positive amplitude is not taken.

    Returns
    -------
    JointLayerFit
    """
    images = np.asarray(maps, dtype=np.float64)
    pairs = np.asarray(counts, dtype=np.float64)
    lags = np.asarray(lags_frames, dtype=np.int64)
    dts = lags / float(frame_rate_hz)
    problem = _Problem(images, pairs, dts, min_pair_fraction, pitch_m, outer_scale_m or DEFAULT_OUTER_SCALE_M)
    if outer_scale_m is None:
        problem.outer = outer_scale_m = fit_outer_scale(problem)
    umax = max_speed_m_s / pitch_m
    n = problem.z.size
    step = speed_step_m_s / pitch_m
    grid = np.arange(-umax, umax + step / 2, step)

    coef0, res0 = problem.solve(np.zeros(0))
    halves_problems = None
    folds: list[tuple[float, float]] = []
    if halves is not None:
        halves_problems = tuple(_Problem(np.asarray(m, dtype=np.float64), np.asarray(c, dtype=np.float64), dts,
                                         min_pair_fraction, pitch_m, problem.outer, problem.scale)
                                for m, c in halves)
        folds.append(_folds(*halves_problems, np.zeros(0)))
    # Models of 0, 1, ... layers, each started from the last one plus the best new start.
    models = [(np.zeros(0), coef0, res0, None)]
    for k in range(1, max_layers + 1):
        u_prev, coef_prev = models[-1][0], models[-1][1]
        residual = _residual_images(problem, u_prev, coef_prev)
        starts = _seeds(problem, residual, grid, u_prev.reshape(-1, 2).tolist(), min_travel_subaps, n_starts)
        if not starts:
            break
        fits = [least_squares(lambda u: problem.solve(u)[1], np.r_[u_prev, start], method="trf",
                              diff_step=1e-4, x_scale=1.0) for start in starts]
        fit = min(fits, key=lambda f: f.cost)
        coef, res = problem.solve(fit.x)
        pos = fit.x.reshape(-1, 2) * float(dts.max())
        gap = np.hypot(pos[:, None, 0] - pos[None, :, 0], pos[:, None, 1] - pos[None, :, 1])
        np.fill_diagonal(gap, np.inf)
        if coef[:k].min() <= 0 or gap.min() < 0.5:  # no new layer, or two on one peak
            break
        if halves_problems is not None:
            # (4): kept only when it predicts both halves better (and carries min_strength).
            if coef[:k].min() * problem.scale < min_strength * reference_variance:
                break
            scores = _folds(*halves_problems, fit.x)
            if not all(new < old for new, old in zip(scores, folds[-1])):
                break
            folds.append(scores)
        models.append((fit.x, coef, res, fit.jac))
    # (3), the sample count from the residuals of the largest model (the least structured).
    kappa = _kappa(problem, models[-1][2])
    n_eff = max(n / kappa, 2.0)
    history = []
    for k, (_, _, res, _) in enumerate(models):
        rss = max(float(res @ res), 1e-300)
        history.append(n_eff * math.log(rss / n_eff) + (3 * k + problem.n_lags) * math.log(n_eff))
    held_out = [e_b + e_a for e_b, e_a in folds]
    # Least BIC among the models whose layers all carry min_strength (a weaker one ends the
    # list) and, with the halves, that predict both halves better at every step.
    chosen = 0
    for k in range(1, len(models)):
        if models[k][1][:k].min() * problem.scale < min_strength * reference_variance:
            break
        if history[k] < history[chosen]:
            chosen = k
    best_u, best_coef, res, best_jac = models[chosen]
    if refine is not None and best_u.size >= 4:
        longer, u = _refined(problem, best_u, refine, frame_rate_hz, min_pair_fraction)
        coef, longer_res = longer.solve(u)
        if coef[: u.size // 2].min() > 0:  # else a layer vanished there: keep the chosen fit
            problem, best_u, best_coef, res = longer, u, coef, longer_res
            res0 = problem.solve(np.zeros(0))[1]
            n = problem.z.size
            kappa = _kappa(problem, res)
    best_rss = float(res @ res)
    rss0 = float(res0 @ res0)
    best_coef = best_coef * problem.scale
    k = best_u.size // 2
    layers = []
    if k:
        dof = max(n - (3 * k + problem.n_lags), 1)
        try:
            jac = _jacobian(problem, best_u)
            cov_u = np.linalg.inv(jac.T @ jac) * best_rss / dof * kappa
        except np.linalg.LinAlgError:
            cov_u = np.full((2 * k, 2 * k), np.nan)
        total = float(best_coef[:k].sum())
        longest = float(dts.max())
        for j in range(k):
            ux, uy = best_u[2 * j], best_u[2 * j + 1]
            vx, vy = ux * pitch_m, uy * pitch_m
            ex = math.sqrt(max(cov_u[2 * j, 2 * j], 0.0)) * pitch_m
            ey = math.sqrt(max(cov_u[2 * j + 1, 2 * j + 1], 0.0)) * pitch_m
            speed = math.hypot(vx, vy)
            layers.append({
                "speed_m_s": speed,
                "direction_deg": math.degrees(math.atan2(vy, vx)) % 360.0,
                "vx_m_s": vx,
                "vy_m_s": vy,
                "speed_err_m_s": math.sqrt((vx * ex) ** 2 + (vy * ey) ** 2) / speed if speed > 0 else math.hypot(ex, ey),
                "direction_err_deg": math.degrees(math.sqrt((vy * ex) ** 2 + (vx * ey) ** 2) / speed**2)
                if speed > 0 else 180.0,
                "vx_err_m_s": ex,
                "vy_err_m_s": ey,
                "strength": float(best_coef[j]) / reference_variance,
                "relative_strength": float(best_coef[j]) / total if total > 0 else math.nan,
                "travel_subaps": math.hypot(ux, uy) * longest,
                "outer_scale_m": float(outer_scale_m),
            })
        layers.sort(key=lambda layer: -layer["strength"])
    explained = 1.0 - best_rss / rss0 if rss0 > 0 else math.nan
    return JointLayerFit(layers, history, explained, n_eff, outer_scale_m, held_out)
