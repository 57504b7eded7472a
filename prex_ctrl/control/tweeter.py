"""The tweeter: P-REx feed-forward to the delay lines at the AO rate, high-passed and gated.

P-REx predicts each telescope's cumulative piston ``P_i[n]``
(:class:`prex_ctrl.estimation.piston.PistonPredictor`). Its error is a drift that grows at
low frequency (P-REx is cumulative; Perera et al. 2021, sec. 5), so the tweeter only keeps
what is above the crossover ``f_c`` and leaves the rest to the fringe-tracker woofer (the
complementary split). Per telescope and AO frame (``dt = 1/ao_rate_hz``)::

    h[n] = a (h[n-1] + P[n] - P[n-1]),       a = exp(-2 pi f_c dt)          (1)
    c[n] = c[n-1] + w[n] (h[n] - h[n-1])                                    (2)

(1) is the crossover high-pass of :mod:`prex_ctrl.control.highpass`,
``H_hp(z) = a (1 - z^-1) / (1 - a z^-1)`` with its pole
(:func:`~prex_ctrl.control.highpass.crossover_pole`), the filter the loop design models:
its complement ``1 - H_hp`` is the one-pole low-pass the woofer is tuned to own;
``f_c = 0`` gives ``a = 1``, no high-pass. (2) applies
the gate weight ``w`` in [0, 1] (:class:`prex_ctrl.control.gate.TweeterGate`) to the
*increments*: with ``w = 1`` the command is the high-passed piston, ``c = h``; a fade to
``w = 0`` freezes the command where it is, and a fade-in continues from there instead of
jumping to the current piston. A constant left in ``c`` by a fade is invisible to the loop
(the woofer owns DC and absorbs it). Nothing in (2) can step: ``|c[n] - c[n-1]| <=
|h[n] - h[n-1]|``.

The commands are then mapped to delay lines: a delay line at ``d_i`` removes ``d_i`` from
telescope i's path, so the delay lines follow the predicted pistons, up to a common offset
that the fringes cannot see. It is fixed by holding a ``reference`` telescope at 0
(``d_i = c_i - c_ref``) or, with ``reference=None``, by the minimum-norm split
(``d_i = c_i - mean(c)``), the same gauge as
:class:`prex_ctrl.control.woofer.BaselineToDelayLines`.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from prex_ctrl.control.highpass import crossover_pole
from prex_ctrl.validation import integer_at_least, non_negative_finite, positive_finite

__all__ = ["Tweeter"]


@njit(nogil=True, cache=True)
def _tweeter_step(p, w, a, first, ref, p_prev, hp, cmd, out):  # pragma: no cover - compiled
    # Validate first: a rejected frame must leave the state untouched.
    n = p.shape[0]
    for i in range(n):
        if not math.isfinite(p[i]):
            return i + 1
    for i in range(n):
        dp = 0.0 if first else p[i] - p_prev[i]
        p_prev[i] = p[i]
        h = a * (hp[i] + dp)                       # (1)
        cmd[i] += w * (h - hp[i])                  # (2)
        hp[i] = h
    if ref >= 0:
        off = cmd[ref]
    else:
        off = 0.0
        for i in range(n):
            off += cmd[i]
        off /= n
    for i in range(n):
        out[i] = cmd[i] - off
    if ref >= 0:
        out[ref] = 0.0  # exactly, not by cancellation
    return 0


class Tweeter:
    """P-REx tweeter for ``n_telescopes`` delay lines, stepped once per AO frame.

    Parameters
    ----------
    n_telescopes : int
        Number of telescopes (delay lines), >= 2.
    ao_rate_hz : float
        AO frame rate, Hz; ``dt = 1/ao_rate_hz`` s.
    crossover_hz : float
        Crossover ``f_c`` of the high-pass (1), Hz (>= 0; 0: no high-pass).
    reference : int or None, default 0
        Telescope whose delay line is held at 0, or None for the zero-mean split.

    Notes
    -----
    The first frame after construction or :meth:`reset` only records the pistons (its
    increment is taken as 0), so the command starts from 0 whatever P-REx has accumulated.
    :meth:`step` allocates one output array and runs a numba kernel (compiled in the
    constructor).
    """

    def __init__(self, n_telescopes: int, ao_rate_hz: float, crossover_hz: float,
                 reference: int | None = 0) -> None:
        n = integer_at_least(n_telescopes, "n_telescopes", 2)
        rate = positive_finite(ao_rate_hz, "ao_rate_hz", "Hz")
        fc = non_negative_finite(crossover_hz, "crossover_hz", "Hz (0: no high-pass)")
        if reference is not None:
            if isinstance(reference, bool) or not isinstance(reference, (int, np.integer)) \
                    or not 0 <= int(reference) < n:
                raise ValueError(f"reference must be a telescope index in [0, {n - 1}] or None, got {reference!r}")
            reference = int(reference)
        self._n = n
        self._rate = rate
        self._fc = fc
        self._a = crossover_pole(fc, rate)
        self._reference = reference
        self._ref = -1 if reference is None else reference
        self._p_prev = np.zeros(n)
        self._hp = np.zeros(n)
        self._cmd = np.zeros(n)
        self.reset()
        z = np.zeros(n)
        _tweeter_step(z, 1.0, self._a, True, self._ref, z.copy(), z.copy(), z.copy(), z.copy())

    # ------------------------------------------------------------------ properties
    @property
    def n_telescopes(self) -> int:
        """Number of telescopes."""
        return self._n

    @property
    def dt(self) -> float:
        """AO frame period ``1/ao_rate_hz``, s."""
        return 1.0 / self._rate

    @property
    def ao_rate_hz(self) -> float:
        """AO frame rate, Hz."""
        return self._rate

    @property
    def crossover_hz(self) -> float:
        """Crossover of the high-pass, Hz (0: none)."""
        return self._fc

    @property
    def pole(self) -> float:
        """``a = exp(-2 pi f_c dt)`` of the high-pass (1) (:func:`~prex_ctrl.control.highpass.crossover_pole`)."""
        return self._a

    @property
    def reference(self) -> int | None:
        """Reference telescope (held at 0), or None for the zero-mean split."""
        return self._reference

    @property
    def highpassed(self) -> NDArray[np.float64]:
        """High-passed piston ``h`` per telescope, m (a copy)."""
        return self._hp.copy()

    @property
    def command(self) -> NDArray[np.float64]:
        """Last delay-line command of the tweeter, m (a new array)."""
        off = self._cmd[self._ref] if self._ref >= 0 else self._cmd.mean()
        out = self._cmd - off
        if self._ref >= 0:
            out[self._ref] = 0.0
        return out

    @property
    def frames(self) -> int:
        """Frames processed since :meth:`reset`."""
        return self._frames

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Zero the command and the filter; the next frame re-references the pistons."""
        self._p_prev[:] = 0.0
        self._hp[:] = 0.0
        self._cmd[:] = 0.0
        self._first = True
        self._frames = 0

    def step(self, pistons: ArrayLike, weight: float = 1.0) -> NDArray[np.float64]:
        """One AO frame: the tweeter's delay-line command.

        Parameters
        ----------
        pistons : array_like, shape (n_telescopes,)
            Cumulative P-REx piston per telescope, m (finite).
        weight : float, default 1
            Gate weight ``w`` in [0, 1] (eq. 2).

        Returns
        -------
        ndarray, shape (n_telescopes,)
            Delay-line command, m (a new array; the reference's entry is exactly 0).

        Raises
        ------
        ValueError
            On a wrong shape, a NaN/inf piston or a weight outside [0, 1]; the state is
            then unchanged.
        """
        p = pistons
        if type(p) is not np.ndarray or p.dtype != np.float64:
            try:
                p = np.asarray(p, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"pistons must be a real array of shape ({self._n},)") from exc
        if p.shape != (self._n,):
            raise ValueError(f"pistons must have shape ({self._n},), got shape {p.shape}")
        w = float(weight)
        if not (0.0 <= w <= 1.0):
            raise ValueError(f"weight must be in [0, 1], got {weight!r}")
        out = np.empty(self._n)
        status = _tweeter_step(p, w, self._a, self._first, self._ref, self._p_prev, self._hp, self._cmd, out)
        if status:
            raise ValueError(f"pistons must be finite (no NaN/inf), got {p[status - 1]!r} for telescope "
                             f"{status - 1}; the tweeter state is unchanged")
        self._first = False
        self._frames += 1
        return out

    def __repr__(self) -> str:
        return (f"Tweeter(n_telescopes={self._n}, ao_rate_hz={self._rate:g}, crossover_hz={self._fc:g}, "
                f"reference={self._reference})")
