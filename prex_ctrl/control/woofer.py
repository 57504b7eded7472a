"""The woofer: the fringe-tracker (FT) feedback loop, per baseline, and its map to delay lines.

The fringe tracker measures the residual OPD of every baseline, averaged over its exposure
``1/rate_hz`` and delivered after a latency. The woofer integrates these measurements into
the slow correction that removes what P-REx accumulates wrongly (below ~1 Hz) and
everything it cannot see (Perera et al. 2021, MNRAS, P-REx II, sec. 6: the two-stage
split). It works in baseline space (one controller per baseline, all with the
same law) and its total correction is mapped to delay-line positions by least squares
(:class:`BaselineToDelayLines`).

Conventions (``docs/conventions.md``): baselines are all pairs ``(i, j), i < j`` of ``n`` telescopes in
order; ``OPD_ij = P_i - P_j``; a delay line at ``d_i`` removes ``d_i`` from telescope i's
path, so the residual of baseline ij is ``(P_i - d_i) - (P_j - d_j)`` and the delay lines
correct ``B d`` with the incidence matrix ``B`` (``+1`` at the first telescope, ``-1`` at
the second).

Wiring, one FT measurement ``e`` (residual OPD per baseline, m)::

    u = woofer.step(e)                 # total correction per baseline, m
    d = mapping.to_delay_lines(u)      # per delay line, m (+ tweeter, then limits)
    d_applied = limits(d + tweeter)    # what the actuators really receive
    woofer.clamp(mapping.to_baselines(d_applied - tweeter))   # anti-windup

Feeding back ``to_baselines`` of what was applied also keeps the baseline-space state on
the closure-consistent subspace ``range(B)``: with three or more telescopes the baselines
are redundant, and the part of the (noisy) measurements that no delay-line setting can
produce would otherwise be integrated for ever without being applied.
"""
from __future__ import annotations

from itertools import combinations
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from prex_ctrl.validation import integer_at_least, positive_finite

if TYPE_CHECKING:  # python-control imports matplotlib: only the loop model needs it, not the real-time loop
    import control

__all__ = ["BaselineToDelayLines", "WooferController", "WOOFER_KINDS"]

#: Control laws of :class:`WooferController`.
WOOFER_KINDS: tuple[str, ...] = ("integrator", "leaky_integrator", "pi")

#: Leak per FT sample of ``kind="leaky_integrator"`` when none is given (time constant 100 samples).
DEFAULT_LEAK = 0.01


def _last_axis(x: ArrayLike, size: int, name: str, what: str) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=float)
    if a.ndim < 1 or a.shape[-1] != size:
        raise ValueError(f"{name} must have shape (..., {size}) ({what}), got shape {a.shape}")
    return a


class BaselineToDelayLines:
    r"""Least-squares map between per-baseline OPD corrections and delay-line positions.

    With the incidence matrix :math:`B` (``n_baselines x n_telescopes``, row ``(i, j)``
    has ``+1`` in column ``i`` and ``-1`` in column ``j``), delay lines at ``d`` correct the
    baseline OPDs ``B d``. A wanted correction ``o`` per baseline gives

    .. math:: d = \arg\min_d \|B d - o\|^2 = M o,

    unique up to a common offset of all delay lines (the null space of :math:`B` is the
    all-ones vector: a common path change is invisible to the fringes). The offset is fixed
    either by holding a ``reference`` telescope's delay line at 0 or, with
    ``reference=None``, by the minimum-norm solution :math:`M = B^+` (zero mean across
    telescopes). For the complete graph :math:`B^+ = B^T / n`. Whenever ``o`` is consistent
    with telescope pistons (``o = B p`` for some ``p``, i.e. it closes around every triangle),
    the map is exact: ``B M o = o``.

    Parameters
    ----------
    n_telescopes : int
        Number of telescopes (delay lines), >= 2.
    reference : int or None, default 0
        Index of the telescope whose delay line is held at 0, or None for the zero-mean
        (minimum-norm) split.

    Attributes
    ----------
    baselines : tuple of (int, int)
        The pairs ``(i, j), i < j``, in the order of the baseline axis.
    incidence : ndarray, shape (n_baselines, n_telescopes)
        :math:`B` (read-only).
    matrix : ndarray, shape (n_telescopes, n_baselines)
        :math:`M` (read-only).
    """

    def __init__(self, n_telescopes: int, reference: int | None = 0) -> None:
        n = integer_at_least(n_telescopes, "n_telescopes", 2)
        if reference is not None:
            if isinstance(reference, bool) or not isinstance(reference, (int, np.integer)) \
                    or not 0 <= int(reference) < n:
                raise ValueError(
                    f"reference must be a telescope index in [0, {n - 1}] or None, got {reference!r}")
            reference = int(reference)
        self.n_telescopes = n
        self.reference = reference
        self.baselines: tuple[tuple[int, int], ...] = tuple(combinations(range(n), 2))
        self.n_baselines = len(self.baselines)
        b = np.zeros((self.n_baselines, n))
        rows = np.arange(self.n_baselines)
        b[rows, [i for i, _ in self.baselines]] = 1.0
        b[rows, [j for _, j in self.baselines]] = -1.0
        m = np.linalg.pinv(b)  # minimum-norm: rows sum to zero (orthogonal to the ones vector)
        if reference is not None:
            m = m - m[reference]  # shift every solution by a common offset: d_ref = 0
        b.setflags(write=False)
        m.setflags(write=False)
        self.incidence: NDArray[np.float64] = b
        self.matrix: NDArray[np.float64] = m

    def to_delay_lines(self, opd: ArrayLike) -> NDArray[np.float64]:
        """Delay-line positions ``d = M o`` for per-baseline corrections ``o``.

        Parameters
        ----------
        opd : array_like, shape (..., n_baselines)
            OPD correction per baseline, m.

        Returns
        -------
        ndarray, shape (..., n_telescopes)
            Delay-line positions, m (the reference's is exactly 0).
        """
        o = _last_axis(opd, self.n_baselines, "opd", "one value per baseline")
        return o @ self.matrix.T

    def to_baselines(self, delay_lines: ArrayLike) -> NDArray[np.float64]:
        """Per-baseline OPD corrections ``B d`` produced by delay-line positions ``d``.

        Parameters
        ----------
        delay_lines : array_like, shape (..., n_telescopes)
            Delay-line positions, m.

        Returns
        -------
        ndarray, shape (..., n_baselines)
            ``d_i - d_j`` for every baseline ``(i, j)``, m.
        """
        d = _last_axis(delay_lines, self.n_telescopes, "delay_lines", "one value per telescope")
        return d @ self.incidence.T

    def project(self, opd: ArrayLike) -> NDArray[np.float64]:
        """Closure-consistent part ``B M o`` of per-baseline values (the part delay lines can make), m."""
        return self.to_baselines(self.to_delay_lines(opd))

    @property
    def noise_variance_factor(self) -> float:
        """Share of independent per-baseline noise variance that survives :meth:`project`.

        The closure-consistent subspace has n - 1 dimensions out of n (n - 1) / 2, so the
        least-squares map averages white, independent baseline noise down by
        (n - 1) / n_baselines = 2 / n (1/2 for 4 telescopes, 1 for 2).
        """
        return (self.n_telescopes - 1) / self.n_baselines

    def __repr__(self) -> str:
        return f"BaselineToDelayLines(n_telescopes={self.n_telescopes}, reference={self.reference})"


class WooferController:
    r"""Discrete-time fringe-tracker controller, one per baseline, stepped once per FT measurement.

    The output is the *total* OPD correction to apply (the accumulated correction, not an
    increment). With ``e[n]`` the measured residual OPD, ``T = dt = 1/rate_hz``:

    - ``"integrator"``: :math:`u[n] = u[n-1] + g\,e[n]`,
      :math:`C(z) = g / (1 - z^{-1})`;
    - ``"leaky_integrator"``: :math:`u[n] = (1 - \ell)\,u[n-1] + g\,e[n]`,
      :math:`C(z) = g / (1 - (1 - \ell) z^{-1})`: the correction forgets with time constant
      :math:`T/\ell`, so DC is no longer rejected (finite DC gain :math:`g/\ell`) but a
      bias in the measurement cannot run the correction away;
    - ``"pi"``: :math:`u[n] = u[n-1] + g\,(e[n] - e[n-1]) + g\,(T/T_i)\,e[n]`, the velocity
      form of :math:`C(s) = g\,(1 + 1/(T_i s))` with a backward-Euler integral,
      :math:`C(z) = g\,(1 + T/T_i - z^{-1}) / (1 - z^{-1})`.

    All three are written in incremental (velocity) form on the held output ``u[n-1]``,
    which makes the anti-windup and the bumpless transfer exact: :meth:`clamp` and
    :meth:`set_output` just overwrite ``u[n-1]``.

    Parameters
    ----------
    kind : {"integrator", "leaky_integrator", "pi"}
        Control law.
    gain : float
        Loop gain ``g`` (> 0), dimensionless (m of correction per m of measured residual).
        For ``"pi"`` it is the proportional gain.
    rate_hz : float
        FT measurement rate, Hz; ``dt = 1/rate_hz`` s.
    n_baselines : int
        Number of baselines controlled (>= 1), all with the same law.
    leak : float or None
        Leak per sample, in (0, 1), only for ``"leaky_integrator"`` (default
        :data:`DEFAULT_LEAK` = 0.01).
    integral_time_s : float or None
        Integral time :math:`T_i` > 0, s, required for ``"pi"`` and only for it.

    Notes
    -----
    Missing measurements: NaN entries of ``e`` (e.g. fringe loss on one
    baseline) leave that baseline's correction as it is for this step; infinities are
    errors. The gain is the same on every baseline.
    """

    def __init__(
        self,
        kind: Literal["integrator", "leaky_integrator", "pi"],
        gain: float,
        rate_hz: float,
        n_baselines: int,
        leak: float | None = None,
        integral_time_s: float | None = None,
    ) -> None:
        if kind not in WOOFER_KINDS:
            raise ValueError(f"kind must be one of {WOOFER_KINDS}, got {kind!r}")
        self.kind: str = kind
        self.gain = positive_finite(gain, "gain", "(dimensionless)")
        self.rate_hz = positive_finite(rate_hz, "rate_hz", "Hz")
        self.n_baselines = integer_at_least(n_baselines, "n_baselines", 1)
        if kind == "leaky_integrator":
            leak = DEFAULT_LEAK if leak is None else leak
            try:
                leak_v = float(leak)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"leak must be a number in (0, 1), got {leak!r}") from exc
            if not (0.0 < leak_v < 1.0):
                raise ValueError(f"leak must be in (0, 1) (fraction lost per sample), got {leak!r}")
            self.leak: float | None = leak_v
        elif leak is not None:
            raise ValueError(f"leak applies only to kind='leaky_integrator', got leak={leak!r} for {kind!r}")
        else:
            self.leak = None
        if kind == "pi":
            if integral_time_s is None:
                raise ValueError("integral_time_s (s) is required for kind='pi'")
            self.integral_time_s: float | None = positive_finite(integral_time_s, "integral_time_s", "s")
        elif integral_time_s is not None:
            raise ValueError(
                f"integral_time_s applies only to kind='pi', got integral_time_s={integral_time_s!r} for {kind!r}")
        else:
            self.integral_time_s = None
        self._u = np.zeros(self.n_baselines)
        self._e_prev = np.zeros(self.n_baselines)
        self._e_known = np.ones(self.n_baselines, dtype=bool)
        self.reset()

    # ------------------------------------------------------------------ properties
    @property
    def dt(self) -> float:
        """Sample period ``1/rate_hz``, s."""
        return 1.0 / self.rate_hz

    @property
    def output(self) -> NDArray[np.float64]:
        """Current total correction ``u[n]`` per baseline, m (a copy)."""
        return self._u.copy()

    @property
    def held(self) -> bool:
        """Whether the controller is frozen by :meth:`hold`."""
        return self._held

    @property
    def n_steps(self) -> int:
        """Measurements processed since :meth:`reset` (held or missing ones included)."""
        return self._n

    # ------------------------------------------------------------------ state control
    def reset(self) -> None:
        """Back to rest: zero correction, zero past error, not held."""
        self._u[:] = 0.0
        self._e_prev[:] = 0.0
        self._e_known[:] = True
        self._held = False
        self._n = 0

    def hold(self) -> None:
        """Freeze: :meth:`step` returns the current correction unchanged and ignores measurements."""
        self._held = True

    def release(self) -> None:
        """Resume after :meth:`hold`, bumplessly (the PI's proportional term restarts from the next error)."""
        self._held = False
        self._e_known[:] = False

    def set_output(self, u: ArrayLike) -> None:
        """Bumpless (re)start: make ``u`` the held correction, so that switching on does not step.

        The next :meth:`step` continues from ``u`` by one increment; the PI's proportional
        term ``g (e[n] - e[n-1])`` takes ``e[n-1] = e[n]`` for that step (no kick).

        Parameters
        ----------
        u : array_like, shape (n_baselines,)
            Correction currently applied per baseline, m.
        """
        self._u[:] = self._vector(u, "u")
        self._e_known[:] = False

    def clamp(self, u_allowed: ArrayLike) -> None:
        """Anti-windup: set the state back to the correction that was actually applied.

        Call it after :meth:`step` when downstream limits (stroke, slew) cut the command,
        with the correction that reached the actuators (expressed per baseline, e.g.
        ``BaselineToDelayLines.to_baselines(d_applied)``); the next increment then starts
        from there instead of from the unreachable command. Harmless when nothing was cut.

        Parameters
        ----------
        u_allowed : array_like, shape (n_baselines,)
            Applied correction per baseline, m.
        """
        self._u[:] = self._vector(u_allowed, "u_allowed")

    # ------------------------------------------------------------------ stepping
    def step(self, measured_residual_opd: ArrayLike) -> NDArray[np.float64]:
        """Process one FT measurement and return the total correction to apply.

        Parameters
        ----------
        measured_residual_opd : array_like, shape (n_baselines,)
            Measured residual OPD ``e[n]`` per baseline, m (NaN: no measurement on that baseline).

        Returns
        -------
        ndarray, shape (n_baselines,)
            Total OPD correction ``u[n]`` per baseline, m (a new array).
        """
        e = np.asarray(measured_residual_opd, dtype=float)
        if e.shape != (self.n_baselines,):
            raise ValueError(
                f"measured_residual_opd must have shape ({self.n_baselines},), got shape {e.shape}")
        if np.isinf(e).any():
            raise ValueError("measured_residual_opd must be finite (NaN marks a missing baseline), got inf")
        self._n += 1
        if self._held:
            return self._u.copy()
        valid = ~np.isnan(e)
        e0 = np.where(valid, e, 0.0)
        g = self.gain
        if self.kind == "integrator":
            u = self._u + g * e0
        elif self.kind == "leaky_integrator":
            u = (1.0 - self.leak) * self._u + g * e0  # type: ignore[operator]
        else:  # pi
            e_prev = np.where(self._e_known, self._e_prev, e0)
            u = self._u + g * (e0 - e_prev) + g * (self.dt / self.integral_time_s) * e0  # type: ignore[operator]
        self._u = np.where(valid, u, self._u)
        self._e_prev = np.where(valid, e0, self._e_prev)
        self._e_known |= valid
        return self._u.copy()

    # ------------------------------------------------------------------ model
    def transfer_function(self) -> control.TransferFunction:
        """The control law as a discrete-time ``control.TransferFunction`` with ``dt = 1/rate_hz``.

        From the measured residual OPD (input ``"residual_opd"``) to the correction (output
        ``"correction"``), for one baseline; see the class docstring for :math:`C(z)`.
        """
        import control

        g = self.gain
        if self.kind == "integrator":
            num, den = [g, 0.0], [1.0, -1.0]
        elif self.kind == "leaky_integrator":
            num, den = [g, 0.0], [1.0, -(1.0 - self.leak)]  # type: ignore[operator]
        else:
            num, den = [g * (1.0 + self.dt / self.integral_time_s), -g], [1.0, -1.0]  # type: ignore[operator]
        return control.tf(num, den, self.dt, inputs="residual_opd", outputs="correction",
                          name=f"woofer_{self.kind}")

    def _vector(self, value: ArrayLike, name: str) -> NDArray[np.float64]:
        v = np.asarray(value, dtype=float)
        if v.shape != (self.n_baselines,):
            raise ValueError(f"{name} must have shape ({self.n_baselines},), got shape {v.shape}")
        if not np.isfinite(v).all():
            raise ValueError(f"{name} must be finite, got {v!r}")
        return v

    def __repr__(self) -> str:
        extra = ""
        if self.leak is not None:
            extra = f", leak={self.leak:g}"
        if self.integral_time_s is not None:
            extra = f", integral_time_s={self.integral_time_s:g}"
        return (f"WooferController(kind={self.kind!r}, gain={self.gain:g}, rate_hz={self.rate_hz:g}, "
                f"n_baselines={self.n_baselines}{extra})")
