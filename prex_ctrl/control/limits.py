"""Stroke and slew limits of the delay-line commands, applied once per command period.

Every setpoint that leaves the controller passes through :class:`CommandLimiter`, so that
whatever the tweeter and the woofer ask for (a wind jump, a fringe-tracker glitch, a wound-up
integrator), the actuators never receive a position outside their stroke or a step larger
than their slew rate allows in one command period. With ``c`` the centre, ``s`` the stroke
(half-range), ``r`` the slew rate and ``dt`` the command period, per line::

    target[n]  = clip(requested[n], c - s, c + s)
    applied[n] = applied[n-1] + clip(target[n] - applied[n-1], -r dt, +r dt)

so that ``|applied[n] - c| <= s`` and ``|applied[n] - applied[n-1]| <= r dt`` hold exactly,
in floating point too (the last rounding is nudged toward ``applied[n-1]`` when needed).
The caller feeds back what was applied to the woofer (anti-windup, see
:mod:`prex_ctrl.control.woofer`).

This is the one place the limits are applied and the clips counted (``stroke_hits``,
``slew_hits``, reported in the controller's counters): the actuator backend downstream only
checks that a setpoint lies inside the same envelope, refusing one outside as a fault, and
never clips (see ``drivers.actuators.base.ActuatorBackend``).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from prex_ctrl.validation import positive_finite

__all__ = ["CommandLimiter"]


@njit(nogil=True, cache=True)
def _limit(requested, previous, lo, hi, step, out, stroke_hits, slew_hits):  # pragma: no cover - compiled
    # Validate first: a rejected request must leave the state untouched.
    # Returns the number of lines clipped, or -(i + 1) for a non-finite request on line i.
    n = requested.shape[0]
    for i in range(n):
        if not math.isfinite(requested[i]):
            return -(i + 1)
    clipped = 0
    for i in range(n):
        cut = False
        r = requested[i]
        target = r
        if target > hi[i]:
            target = hi[i]
            stroke_hits[i] += 1
            cut = True
        elif target < lo[i]:
            target = lo[i]
            stroke_hits[i] += 1
            cut = True
        prev = previous[i]
        d = target - prev
        s = step[i]
        if d > s:
            a = prev + s
            # prev + s can round above the allowed step: move back toward prev.
            while a - prev > s:
                a = np.nextafter(a, prev)
            slew_hits[i] += 1
            cut = True
        elif d < -s:
            a = prev - s
            while prev - a > s:
                a = np.nextafter(a, prev)
            slew_hits[i] += 1
            cut = True
        else:
            a = target
        # Both prev and target lie in [lo, hi]; rounding cannot leave it, but be exact.
        if a > hi[i]:
            a = hi[i]
        elif a < lo[i]:
            a = lo[i]
        out[i] = a
        previous[i] = a
        if cut:
            clipped += 1
    return clipped


def _per_line(value: ArrayLike, n: int, name: str, unit: str, *, positive: bool,
              allow_inf: bool) -> NDArray[np.float64]:
    try:
        v = np.array(np.broadcast_to(np.asarray(value, dtype=np.float64), (n,)))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a number or an array of shape ({n},) in {unit}, got {value!r}") from exc
    bad = np.isnan(v) | (~allow_inf & np.isinf(v))
    if positive:
        bad |= ~(v > 0.0)
    if bad.any():
        what = "> 0" if positive else "finite"
        raise ValueError(f"{name} must be {what} {unit} (one value or one per line), got {value!r}")
    return v


class CommandLimiter:
    r"""Stroke and slew limits on ``n_lines`` delay-line commands, one call per command period.

    Per line ``i`` and call ``n`` (``c_i`` centre, ``s_i`` stroke, ``r_i`` slew rate,
    ``dt`` the command period):

    .. math::

        t_i[n] &= \mathrm{clip}(q_i[n],\ c_i - s_i,\ c_i + s_i) \\
        a_i[n] &= a_i[n-1] + \mathrm{clip}(t_i[n] - a_i[n-1],\ -r_i\,dt,\ r_i\,dt)

    with ``q`` the requested and ``a`` the applied position. Guarantees, exactly in
    floating point: ``|a_i[n] - c_i| <= s_i`` and ``|a_i[n] - a_i[n-1]| <= r_i dt``. A
    request beyond the stroke is clipped to it; a step beyond the slew is taken at the slew
    rate over as many calls as needed (a rate limiter, not a rejection).

    Parameters
    ----------
    n_lines : int
        Number of delay lines (>= 1).
    stroke_m : float or array_like, shape (n_lines,)
        Half-range around the centre, m (> 0; ``inf`` for no stroke limit).
    slew_m_s : float or array_like, shape (n_lines,)
        Maximum rate, m/s (> 0; ``inf`` for no slew limit).
    dt_s : float
        Command period (time between calls of :meth:`apply`), s.
    centre_m : float or array_like, shape (n_lines,), default 0
        Centre of the stroke, m. The limiter starts there (see :meth:`reset`).

    Attributes
    ----------
    stroke_hits, slew_hits : ndarray of int64, shape (n_lines,)
        Calls in which each line was clipped by the stroke, resp. the slew (read-only views).
    """

    def __init__(self, n_lines: int, stroke_m: float | ArrayLike, slew_m_s: float | ArrayLike,
                 dt_s: float, centre_m: float | ArrayLike = 0.0) -> None:
        if isinstance(n_lines, bool) or not isinstance(n_lines, (int, np.integer)) or n_lines < 1:
            raise ValueError(f"n_lines must be an integer >= 1, got {n_lines!r}")
        n = int(n_lines)
        dt = positive_finite(dt_s, "dt_s", "s")
        self._n = n
        self._dt = dt
        self._stroke = _per_line(stroke_m, n, "stroke_m", "m", positive=True, allow_inf=True)
        self._slew = _per_line(slew_m_s, n, "slew_m_s", "m/s", positive=True, allow_inf=True)
        self._centre = _per_line(centre_m, n, "centre_m", "m", positive=False, allow_inf=False)
        self._lo = self._centre - self._stroke
        self._hi = self._centre + self._stroke
        self._step = self._slew * dt
        for a in (self._stroke, self._slew, self._centre, self._lo, self._hi, self._step):
            a.setflags(write=False)
        self._previous = np.zeros(n)
        self._out = np.zeros(n)
        self._stroke_hits = np.zeros(n, dtype=np.int64)
        self._slew_hits = np.zeros(n, dtype=np.int64)
        self._calls = 0
        self.reset()
        # Compile now, not on the first real-time frame.
        _limit(np.zeros(n), np.zeros(n), self._lo, self._hi, self._step, np.zeros(n),
               np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64))

    # ------------------------------------------------------------------ properties
    @property
    def n_lines(self) -> int:
        """Number of delay lines."""
        return self._n

    @property
    def dt(self) -> float:
        """Command period, s."""
        return self._dt

    @property
    def stroke_m(self) -> NDArray[np.float64]:
        """Half-range per line, m (read-only)."""
        return self._stroke

    @property
    def slew_m_s(self) -> NDArray[np.float64]:
        """Slew rate per line, m/s (read-only)."""
        return self._slew

    @property
    def centre_m(self) -> NDArray[np.float64]:
        """Centre of the stroke per line, m (read-only)."""
        return self._centre

    @property
    def max_step_m(self) -> NDArray[np.float64]:
        """Largest change per call, ``slew_m_s * dt``, m (read-only)."""
        return self._step

    @property
    def position(self) -> NDArray[np.float64]:
        """Last applied position per line, m (a copy)."""
        return self._previous.copy()

    @property
    def stroke_hits(self) -> NDArray[np.int64]:
        """Calls in which each line was clipped by the stroke (read-only view)."""
        v = self._stroke_hits.view()
        v.flags.writeable = False
        return v

    @property
    def slew_hits(self) -> NDArray[np.int64]:
        """Calls in which each line was clipped by the slew (read-only view)."""
        v = self._slew_hits.view()
        v.flags.writeable = False
        return v

    @property
    def last_clipped(self) -> int:
        """Lines clipped (stroke or slew) by the last :meth:`apply` (0: passed unchanged)."""
        return self._last_clipped

    @property
    def calls(self) -> int:
        """Calls of :meth:`apply` since :meth:`reset`."""
        return self._calls

    # ------------------------------------------------------------------ state
    def reset(self, position: ArrayLike | None = None) -> None:
        """Set the last applied position (default: the centre) and zero the counters.

        This is a re-initialisation, not a command: it is not slew-limited. Use it with the
        actuators' actual position for a bumpless start.

        Parameters
        ----------
        position : array_like, shape (n_lines,), or None
            Current position per line, m, within the stroke.
        """
        if position is None:
            p = self._centre.copy()
        else:
            p = np.asarray(position, dtype=np.float64)
            if p.shape != (self._n,):
                raise ValueError(f"position must have shape ({self._n},), got shape {p.shape}")
            if not np.isfinite(p).all():
                raise ValueError(f"position must be finite, got {p!r}")
            if ((p < self._lo) | (p > self._hi)).any():
                raise ValueError(
                    f"position must lie within the stroke [centre - stroke, centre + stroke] = "
                    f"[{self._lo}, {self._hi}] m, got {p}")
        self._previous[:] = p
        self._stroke_hits[:] = 0
        self._slew_hits[:] = 0
        self._calls = 0
        self._last_clipped = 0

    def apply(self, requested: ArrayLike) -> NDArray[np.float64]:
        """Limit one requested command and return what may be applied.

        Parameters
        ----------
        requested : array_like, shape (n_lines,)
            Requested position per line, m (finite).

        Returns
        -------
        ndarray, shape (n_lines,)
            Applied position per line, m (a new array).

        Raises
        ------
        ValueError
            On a wrong shape or a NaN/inf entry; the state is then unchanged.
        """
        q = requested
        if type(q) is not np.ndarray or q.dtype != np.float64:
            try:
                q = np.asarray(q, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"requested must be a real array of shape ({self._n},)") from exc
        if q.shape != (self._n,):
            raise ValueError(f"requested must have shape ({self._n},), got shape {q.shape}")
        out = np.empty(self._n)
        status = _limit(q, self._previous, self._lo, self._hi, self._step, out,
                        self._stroke_hits, self._slew_hits)
        if status < 0:
            i = -status - 1
            raise ValueError(
                f"requested must be finite (no NaN/inf), got {q[i]!r} for line {i}; "
                "the limiter state is unchanged")
        self._last_clipped = status
        self._calls += 1
        return out

    def __repr__(self) -> str:
        return (f"CommandLimiter(n_lines={self._n}, stroke_m={self._stroke.tolist()}, "
                f"slew_m_s={self._slew.tolist()}, dt_s={self._dt:g}, centre_m={self._centre.tolist()})")
