"""P-REx piston prediction: per-telescope piston increments from tip/tilt and wind, and OPDs.

Derivation of the sign (frozen flow, ``docs/conventions.md``)
------------------------------------------------------------
Taylor's frozen flow moves the wavefront (OPD) ``W`` of a single layer rigidly with
the wind velocity ``v``::

    W(x, t + dt) = W(x - v dt, t)   =>   dW/dt = -v . grad W.

The telescope's piston is the pupil mean ``P(t) = <W(x, t)>_pupil``. Averaging the
advection equation over the (fixed) pupil, and since ``v`` does not depend on ``x``::

    dP/dt = <dW/dt> = -v . <grad W> = -(tip * vx + tilt * vy),

with ``tip = <dW/dx>`` and ``tilt = <dW/dy>`` the pupil-mean OPD gradients (m/m), i.e. the
mean of the pseudo-open-loop x- and y-slopes over the valid subapertures. Over one frame::

    dP[n] = -(tip[n] * vx + tilt[n] * vy) * dt.                           (1)

This is eq. 2 of Perera et al. (2021, MNRAS, "P-REx II") up to its sign: the paper writes
``+[tip vx + tilt vy] dt``, which is the same relation with the opposite convention for the
direction of ``v`` (or of the slopes). Inside prex-ctrl ``v`` is the velocity the pattern
moves with, in WFS axes, and eq. (1) holds; the frozen-flow test in
``tests/estimation/test_piston_prediction.py`` checks it against an exactly advected wavefront.

The relation assumes tip/tilt dominate, a single dominant (ground) layer and frozen flow on
time scales of seconds (paper, sec. 2). The tip/tilt used must be the mean gradient over the
same pupil whose piston is wanted.

OPD per baseline (paper eq. 3): the cumulative pistons ``P_i[n] = sum_{m<=n} dP_i[m]`` give
``OPD_ij = P_i - P_j``.
"""
from __future__ import annotations

import math
from itertools import combinations
from typing import Sequence

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from prex_ctrl.validation import integer_at_least, positive_finite

__all__ = [
    "piston_increments",
    "PistonPredictor",
    "baseline_pairs",
    "opd_from_pistons",
]


def _as_float_array(name: str, value: ArrayLike) -> NDArray[np.float64]:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a real numeric array, got {type(value).__name__}") from exc


def _check_dt(value: float) -> float:
    return positive_finite(value, "dt_s", "s")


def piston_increments(
    tip_tilt: ArrayLike, vx: ArrayLike, vy: ArrayLike, dt_s: float
) -> NDArray[np.float64]:
    """Piston increment of one telescope per frame, ``dP[n] = -(tip[n] vx + tilt[n] vy) dt``.

    Eq. 2 of Perera et al. (2021) with the frozen-flow sign of ``docs/conventions.md`` (derived in the
    module docstring): for ``W(x, t + dt) = W(x - v dt, t)`` the pupil-mean piston changes
    by ``-v . <grad W> dt``.

    Parameters
    ----------
    tip_tilt : array_like, shape (T, 2)
        Pupil-mean OPD gradients per frame, m/m: ``[:, 0]`` tip (d/dx), ``[:, 1]`` tilt (d/dy).
    vx, vy : float or array_like, shape (T,)
        Wind (pattern) velocity along x and y, m/s; arrays give a time-varying wind.
    dt_s : float
        Frame interval, s.

    Returns
    -------
    ndarray, shape (T,)
        Piston increments, m. Their cumulative sum is the predicted piston drift.

    Raises
    ------
    ValueError
        If ``tip_tilt`` is not (T, 2), a wind is neither scalar nor (T,), any input is
        not finite, or ``dt_s`` is not positive.
    """
    dt = _check_dt(dt_s)
    tt = _as_float_array("tip_tilt", tip_tilt)
    if tt.ndim != 2 or tt.shape[1] != 2:
        raise ValueError(f"tip_tilt must have shape (T, 2), got {tt.shape}")
    if not np.all(np.isfinite(tt)):
        raise ValueError("tip_tilt must be finite (no NaN/inf); mask invalid frames upstream")
    n_frames = tt.shape[0]
    winds = []
    for name, value in (("vx", vx), ("vy", vy)):
        v = _as_float_array(name, value)
        if v.ndim not in (0, 1) or (v.ndim == 1 and v.shape[0] != n_frames):
            raise ValueError(f"{name} must be a scalar or have shape ({n_frames},), got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name} must be finite (no NaN/inf) m/s")
        winds.append(v)
    return -(tt[:, 0] * winds[0] + tt[:, 1] * winds[1]) * dt


@njit(nogil=True, cache=True)
def _predictor_step(tt, wind, dt, a, piston, increment):  # pragma: no cover - compiled
    # Validate everything before touching the state, so a bad frame leaves it unchanged.
    n = piston.shape[0]
    for i in range(n):
        if not (math.isfinite(wind[i, 0]) and math.isfinite(wind[i, 1])):
            return 1
        if not (math.isfinite(tt[i, 0]) and math.isfinite(tt[i, 1])):
            return 2
    for i in range(n):
        d = -(tt[i, 0] * wind[i, 0] + tt[i, 1] * wind[i, 1]) * dt
        increment[i] = d
        piston[i] = a * piston[i] + d
    return 0


class PistonPredictor:
    """Streaming P-REx piston predictor for ``n_telescopes`` at once, one call per AO frame.

    Each frame, per telescope ``i`` (eq. 2 of Perera et al. 2021, frozen-flow sign)::

        dP_i[n] = -(tip_i[n] vx_i[n] + tilt_i[n] vy_i[n]) dt
        P_i[n]  = a P_i[n-1] + dP_i[n],      a = exp(-dt / tau_s)  (a = 1 without leak)

    Without leak ``P`` is the cumulative sum of eq. 3 of the paper. With a leak the map
    from increments to output is the leaky integrator ``H(z) = 1 / (1 - a z^-1)``, i.e. the
    pure integrator ``1 / (1 - z^-1)`` followed by the first-order high-pass
    ``(1 - z^-1) / (1 - a z^-1)``: unit gain at high frequency, corner
    ``f_c = -ln(a) / (2 pi dt) = 1 / (2 pi tau_s)``, and zero gain at DC. A drift that the
    wind error makes grow without bound (P-REx is cumulative) stays bounded: increments of
    white variance ``s^2`` give a stationary piston variance ``s^2 / (1 - a^2) ~ s^2 tau / (2 dt)``.
    The slow fringe-tracker loop (the woofer) supplies what the high-pass removes.

    Parameters
    ----------
    n_telescopes : int
        Number of telescopes.
    dt_s : float
        Frame interval, s (the AO frame period).
    tau_s : float or None
        Leak time constant, s; ``None`` (default) or ``inf`` for a pure integrator.

    Notes
    -----
    :meth:`update` allocates no arrays: the state lives in preallocated buffers and the
    step is a numba kernel, compiled (or fetched) in the constructor so the first frame is
    not slow. Inputs that are already C-contiguous float64 arrays of the right shape pass
    without a copy.
    """

    def __init__(self, n_telescopes: int, dt_s: float, tau_s: float | None = None) -> None:
        self._n = integer_at_least(n_telescopes, "n_telescopes", 1)
        self._dt = _check_dt(dt_s)
        if tau_s is None:
            self._tau = math.inf
        else:
            try:
                self._tau = float(tau_s)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"tau_s must be a positive number of seconds or None, got {tau_s!r}") from exc
            if not (self._tau > 0.0):  # also rejects NaN
                raise ValueError(f"tau_s must be a positive number of seconds or None, got {tau_s!r}")
        self._a = math.exp(-self._dt / self._tau)
        self._shape = (self._n, 2)
        self._piston = np.zeros(self._n)
        self._increment = np.zeros(self._n)
        self._frames = 0
        # Read-only views handed out by update(): callers cannot corrupt the state.
        self._piston_out = self._piston.view()
        self._piston_out.flags.writeable = False
        self._increment_out = self._increment.view()
        self._increment_out.flags.writeable = False
        # Compile now rather than on the first real-time frame.
        dummy = np.zeros(self._shape)
        _predictor_step(dummy, dummy, self._dt, self._a, np.zeros(self._n), np.zeros(self._n))

    @property
    def n_telescopes(self) -> int:
        """Number of telescopes."""
        return self._n

    @property
    def dt_s(self) -> float:
        """Frame interval, s."""
        return self._dt

    @property
    def tau_s(self) -> float:
        """Leak time constant, s (``inf`` for a pure integrator)."""
        return self._tau

    @property
    def leak_factor(self) -> float:
        """Per-frame retention ``a = exp(-dt / tau)`` (1 for a pure integrator)."""
        return self._a

    @property
    def corner_frequency_hz(self) -> float:
        """Corner of the leak's high-pass, ``-ln(a) / (2 pi dt)``, Hz (0 without leak)."""
        return -math.log(self._a) / (2.0 * math.pi * self._dt)

    @property
    def piston(self) -> NDArray[np.float64]:
        """Current cumulative piston per telescope, m (read-only view, updated in place)."""
        return self._piston_out

    @property
    def last_increment(self) -> NDArray[np.float64]:
        """Last frame's increments ``dP`` per telescope, m (read-only view)."""
        return self._increment_out

    @property
    def frames(self) -> int:
        """Number of frames processed since construction or :meth:`reset`."""
        return self._frames

    def _coerce(self, name: str, value: ArrayLike) -> NDArray[np.float64]:
        if (
            type(value) is not np.ndarray
            or value.dtype != np.float64
            or not value.flags.c_contiguous
        ):
            try:
                value = np.ascontiguousarray(value, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{name} must be a real array of shape {self._shape}") from exc
        if value.shape != self._shape:
            raise ValueError(f"{name} must have shape {self._shape} (n_telescopes, 2), got {value.shape}")
        return value

    def update(self, tt: ArrayLike, wind: ArrayLike) -> NDArray[np.float64]:
        """Advance one frame and return the cumulative piston per telescope.

        Parameters
        ----------
        tt : array_like, shape (n_telescopes, 2)
            Pupil-mean OPD gradients (tip, tilt) per telescope, m/m.
        wind : array_like, shape (n_telescopes, 2)
            Wind (pattern) velocity (vx, vy) per telescope, m/s.

        Returns
        -------
        ndarray, shape (n_telescopes,)
            Cumulative (leaky) piston, m. A read-only view of the internal state that the
            next call overwrites: copy it to keep it.

        Raises
        ------
        ValueError
            On a wrong shape or a non-finite value; the state is then left unchanged.
        """
        tt = self._coerce("tt", tt)
        wind = self._coerce("wind", wind)
        status = _predictor_step(tt, wind, self._dt, self._a, self._piston, self._increment)
        if status:
            name = "wind" if status == 1 else "tt"
            raise ValueError(f"{name} must be finite (no NaN/inf); the predictor state is unchanged")
        self._frames += 1
        return self._piston_out

    def update_rates(self, rates: ArrayLike) -> NDArray[np.float64]:
        """Advance one frame from piston rates ``dP/dt`` per telescope, m/s, instead of tip/tilt and wind.

        ``P_i[n] = a P_i[n-1] + rate_i dt``: the multi-layer predictor
        (:mod:`prex_ctrl.estimation.layer_prediction`) gives the rate through all layers at once.
        Returns what :meth:`update` returns; a non-finite rate raises ValueError and leaves the state.
        """
        r = np.asarray(rates, dtype=np.float64)
        if r.shape != (self._n,) or not np.all(np.isfinite(r)):
            raise ValueError(f"rates must be finite with shape ({self._n},) m/s; the predictor state is unchanged")
        self._increment[:] = r * self._dt
        self._piston[:] = self._a * self._piston + self._increment
        self._frames += 1
        return self._piston_out

    def reset(self, piston: ArrayLike | None = None) -> None:
        """Zero the cumulative pistons (or set them to ``piston``, shape (n_telescopes,), m)."""
        if piston is None:
            self._piston[:] = 0.0
        else:
            p = _as_float_array("piston", piston)
            if p.shape != (self._n,) or not np.all(np.isfinite(p)):
                raise ValueError(f"piston must be finite with shape ({self._n},), got {p.shape}")
            self._piston[:] = p
        self._increment[:] = 0.0
        self._frames = 0


def baseline_pairs(n_telescopes: int) -> list[tuple[int, int]]:
    """All telescope pairs ``(i, j)`` with ``i < j`` in lexicographic order.

    For 4 telescopes: (0,1), (0,2), (0,3), (1,2), (1,3), (2,3), i.e. U1U2, U1U3, U1U4, U2U3,
    U2U4, U3U4 at the VLTI.
    """
    return list(combinations(range(integer_at_least(n_telescopes, "n_telescopes", 1)), 2))


def opd_from_pistons(
    pistons: ArrayLike, baselines: Sequence[tuple[int, int]] | None = None
) -> NDArray[np.float64]:
    """OPD per baseline from per-telescope pistons, ``OPD_ij = P_i - P_j`` (Perera et al. 2021 eq. 3).

    Parameters
    ----------
    pistons : array_like, shape (..., n_telescopes)
        (Cumulative) pistons, m; the last axis indexes telescopes.
    baselines : sequence of (i, j) or None
        Telescope index pairs; ``None`` gives :func:`baseline_pairs` (all ``i < j`` in order).

    Returns
    -------
    ndarray, shape (..., n_baselines)
        OPD, m.
    """
    p = _as_float_array("pistons", pistons)
    if p.ndim < 1 or p.shape[-1] < 1:
        raise ValueError(f"pistons must have shape (..., n_telescopes), got {p.shape}")
    n_tel = p.shape[-1]
    if baselines is None:
        pairs = np.array(baseline_pairs(n_tel), dtype=np.intp).reshape(-1, 2)
    else:
        try:
            pairs = np.asarray(baselines)
        except (TypeError, ValueError) as exc:
            raise ValueError("baselines must be a sequence of (i, j) telescope index pairs") from exc
        if pairs.ndim != 2 or pairs.shape[1] != 2 or (pairs.size and not np.issubdtype(pairs.dtype, np.integer)):
            raise ValueError(f"baselines must be a sequence of (i, j) integer pairs, got shape {pairs.shape}")
        pairs = pairs.astype(np.intp).reshape(-1, 2)
        if pairs.size and (pairs.min() < 0 or pairs.max() >= n_tel):
            raise ValueError(f"baselines index telescopes 0..{n_tel - 1}, got {pairs.tolist()}")
    return p[..., pairs[:, 0]] - p[..., pairs[:, 1]]
