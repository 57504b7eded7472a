"""The tweeter's gate: a weight in [0, 1] that fades P-REx in and out, never with a step.

P-REx is only as good as its wind (Perera et al. 2021, sec. 2: a single dominant layer in
frozen flow). When the estimator cannot vouch for the wind (several strong layers, no
covariance peak, no estimate for too long, a layer change still being learnt by the Kalman
filter) the tweeter must leave the correction to the woofer, and come back when the wind is
good again. :class:`TweeterGate` turns a per-frame verdict ``trusted`` into a
weight ``w`` that moves smoothly toward 1 (trusted) or 0 (not trusted).

Ramp (raised cosine, the default): a phase ``s`` in [0, 1] moves linearly toward the target
at ``dt / fade_time_s`` per frame and the weight is

.. math:: w = \\tfrac12\\,(1 - \\cos \\pi s),

so a full fade takes ``fade_time_s``, starts and ends with zero slope, and
``|dw/dt| <= pi / (2 fade_time_s)`` (per frame ``|dw| <= (pi/2) dt / fade_time_s``). With
``ramp="linear"``, ``w = s`` and ``|dw/dt| <= 1 / fade_time_s``. Either way ``w`` never
steps: a verdict that flips mid-fade reverses the ramp from where it is.

The rule that decides ``trusted`` from the estimator's outputs is :meth:`TweeterGate.assess`.
"""
from __future__ import annotations

import math
from typing import Literal

from prex_ctrl.estimation.layer_prediction import QUALITY_LAYERS_RESOLVED
from prex_ctrl.estimation.wind_fit import QUALITY_OK, WindEstimate
from prex_ctrl.estimation.wind_kalman import WindState
from prex_ctrl.validation import integer_at_least, positive_finite

__all__ = [
    "TweeterGate",
    "RAMPS",
    "REASON_OK",
    "REASON_NO_ESTIMATE",
    "REASON_NOT_INITIALISED",
    "REASON_STALE",
    "REASON_REJECTED",
    "REASON_LAYER_CHANGE",
    "REASON_UNCERTAIN",
    "REASON_FORCED",
]

#: Ramp shapes of :class:`TweeterGate`.
RAMPS: tuple[str, ...] = ("raised_cosine", "linear")

#: Verdicts of :meth:`TweeterGate.assess` (a failed wind fit gives its quality string instead,
#: e.g. :data:`prex_ctrl.estimation.wind_fit.QUALITY_MULTIPLE_LAYERS`).
REASON_OK = "ok"
REASON_NO_ESTIMATE = "no wind estimate"
REASON_NOT_INITIALISED = "kalman not initialised"
REASON_STALE = "stale"
REASON_REJECTED = "measurements rejected"
REASON_LAYER_CHANGE = "layer change"
REASON_UNCERTAIN = "wind uncertain"
#: Set by :meth:`TweeterGate.update` when the caller decides (``trusted`` given directly).
REASON_FORCED = "set by caller"


class TweeterGate:
    """Smooth weight of the P-REx tweeter, stepped once per AO frame.

    Parameters
    ----------
    fade_time_s : float
        Duration of a full fade, 0 -> 1 or 1 -> 0, s (> 0).
    dt_s : float
        AO frame period (time between calls of :meth:`update`), s.
    stale_after_s : float
        A wind whose last accepted Kalman update is older than this is not trusted, s
        (> 0; ``inf`` disables the check).
    ramp : {"raised_cosine", "linear"}, default "raised_cosine"
        Shape of the fade (module docstring).
    reconverge_updates : int, default 2
        After a layer change, accepted Kalman updates needed (the re-initialisation itself
        not counted) before the wind is trusted again.
    max_consecutive_rejected : int, default 1
        More gate rejections in a row than this (a layer change may be under way) make the
        wind untrusted.
    max_wind_sigma_m_s : float, default 1.0
        Largest 1-sigma wind uncertainty (worst direction of the Kalman covariance) that is
        trusted, m/s (``inf`` disables the check).
    initial_weight : {0.0, 1.0}, default 0.0
        Weight at construction and after :meth:`reset`: 0 fades in once the wind is trusted.

    Notes
    -----
    The gate only shapes the weight; what the weight multiplies is up to the tweeter
    (:class:`prex_ctrl.control.tweeter.Tweeter` applies it to the command's increments, so a fade
    freezes the tweeter smoothly).
    """

    def __init__(
        self,
        fade_time_s: float,
        dt_s: float,
        stale_after_s: float,
        *,
        ramp: Literal["raised_cosine", "linear"] = "raised_cosine",
        reconverge_updates: int = 2,
        max_consecutive_rejected: int = 1,
        max_wind_sigma_m_s: float = 1.0,
        initial_weight: float = 0.0,
    ) -> None:
        self.fade_time_s = positive_finite(fade_time_s, "fade_time_s", "s")
        self.dt_s = positive_finite(dt_s, "dt_s", "s")
        self.stale_after_s = positive_finite(stale_after_s, "stale_after_s", "s", allow_inf=True)
        if ramp not in RAMPS:
            raise ValueError(f"ramp must be one of {RAMPS}, got {ramp!r}")
        self.ramp: str = ramp
        self.reconverge_updates = integer_at_least(reconverge_updates, "reconverge_updates", 0)
        self.max_consecutive_rejected = integer_at_least(max_consecutive_rejected, "max_consecutive_rejected", 0)
        self.max_wind_sigma_m_s = positive_finite(max_wind_sigma_m_s, "max_wind_sigma_m_s", "m/s", allow_inf=True)
        if initial_weight not in (0.0, 1.0):
            raise ValueError(f"initial_weight must be 0.0 or 1.0 (a settled gate), got {initial_weight!r}")
        self._initial = float(initial_weight)
        self._ds = min(self.dt_s / self.fade_time_s, 1.0)
        self.reset()

    # ------------------------------------------------------------------ properties
    @property
    def weight(self) -> float:
        """Current weight ``w`` in [0, 1]."""
        return self._w

    @property
    def trusted(self) -> bool:
        """The last verdict (the target of the ramp is 1 when True)."""
        return self._trusted

    @property
    def reason(self) -> str:
        """Why the last verdict was given: :data:`REASON_OK` or what failed."""
        return self._reason

    @property
    def state(self) -> str:
        """``"in"`` (w = 1), ``"out"`` (w = 0), ``"fading in"`` or ``"fading out"``."""
        if self._s >= 1.0:
            return "in"
        if self._s <= 0.0:
            return "out"
        return "fading in" if self._trusted else "fading out"

    @property
    def max_rate_per_s(self) -> float:
        """Bound on ``|dw/dt|``: ``pi / (2 fade_time_s)`` (raised cosine) or ``1 / fade_time_s``, 1/s."""
        k = 0.5 * math.pi if self.ramp == "raised_cosine" else 1.0
        return k / self.fade_time_s

    @property
    def frames(self) -> int:
        """Calls of :meth:`update` since :meth:`reset`."""
        return self._frames

    @property
    def fade_outs(self) -> int:
        """Times the verdict turned from trusted to not trusted since :meth:`reset`."""
        return self._fade_outs

    @property
    def fade_ins(self) -> int:
        """Times the verdict turned from not trusted to trusted since :meth:`reset`."""
        return self._fade_ins

    @property
    def frames_in(self) -> int:
        """Frames with ``w = 1`` since :meth:`reset`."""
        return self._frames_in

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to the initial weight; forget the wind bookkeeping and the counters."""
        self._s = self._initial
        self._w = self._initial
        self._trusted = self._initial == 1.0
        self._reason = REASON_OK if self._trusted else REASON_NO_ESTIMATE
        self._frames = 0
        self._fade_outs = 0
        self._fade_ins = 0
        self._frames_in = 0
        self._last_state: WindState | None = None
        self._t_accepted = -math.inf
        self._since_change = self.reconverge_updates  # not in a re-convergence
        self._sigma = math.inf

    # ------------------------------------------------------------------ stepping
    def update(self, trusted: bool, reason: str | None = None) -> float:
        """Advance one AO frame toward 1 (``trusted``) or 0 and return the new weight.

        Parameters
        ----------
        trusted : bool
            Whether the wind (hence P-REx) is trustworthy this frame.
        reason : str or None
            Recorded as :attr:`reason` (default: :data:`REASON_OK` or :data:`REASON_FORCED`).

        Returns
        -------
        float
            The weight ``w`` in [0, 1].
        """
        trusted = bool(trusted)
        if trusted != self._trusted:
            if trusted:
                self._fade_ins += 1
            else:
                self._fade_outs += 1
        self._trusted = trusted
        self._reason = reason if reason is not None else (REASON_OK if trusted else REASON_FORCED)
        s = self._s
        if trusted:
            s = s + self._ds
            if s > 1.0:
                s = 1.0
        else:
            s = s - self._ds
            if s < 0.0:
                s = 0.0
        self._s = s
        if s >= 1.0:
            self._w = 1.0
            self._frames_in += 1
        elif s <= 0.0:
            self._w = 0.0
        elif self.ramp == "raised_cosine":
            self._w = 0.5 * (1.0 - math.cos(math.pi * s))
        else:
            self._w = s
        self._frames += 1
        return self._w

    def assess(
        self,
        quality: str | WindEstimate | None,
        wind_state: WindState | None,
        now_s: float,
    ) -> tuple[bool, str]:
        """Decide whether the wind is trustworthy; the documented rule of the gate.

        The checks, in order; the first that fails gives the reason:

        1. a wind estimate exists (``quality`` not None), else :data:`REASON_NO_ESTIMATE`;
        2. its quality is ``"ok"`` (a single dominant layer with a clean peak) or
           ``"layers resolved"`` (several layers, and a layer model that predicts the piston
           through all of them, :mod:`prex_ctrl.estimation.layer_prediction`), else the
           quality string itself (``"multiple strong layers"``, ``"no peak"``, ...);
        3. the Kalman filter is initialised (``wind_state`` not None), else
           :data:`REASON_NOT_INITIALISED`;
        4. the last accepted Kalman update is at most ``stale_after_s`` old at ``now_s``,
           else :data:`REASON_STALE`;
        5. no more than ``max_consecutive_rejected`` gate rejections in a row (a layer
           change may be building up), else :data:`REASON_REJECTED`;
        6. since the last layer change (``wind_state.layer_change``) at least
           ``reconverge_updates`` accepted updates have come, else :data:`REASON_LAYER_CHANGE`;
        7. the wind's 1-sigma uncertainty (worst direction) is at most
           ``max_wind_sigma_m_s``, else :data:`REASON_UNCERTAIN`.

        Each distinct ``WindState`` object counts as one Kalman update: pass the filter's
        latest state (``WindKalman.state``) every frame; the gate remembers the time of the
        last accepted one it has seen (an update it never saw cannot count).

        Parameters
        ----------
        quality : str, WindEstimate or None
            The latest wind fit's quality (or the estimate itself); None before the first.
        wind_state : WindState or None
            The Kalman filter's latest state; None before its first update.
        now_s : float
            Current time, s, on the clock of ``WindState.time_s``.

        Returns
        -------
        (bool, str)
            The verdict and its reason.
        """
        if wind_state is not self._last_state and wind_state is not None:
            self._observe(wind_state)
        if quality is None:
            return False, REASON_NO_ESTIMATE
        q = quality.quality if isinstance(quality, WindEstimate) else quality
        if q not in (QUALITY_OK, QUALITY_LAYERS_RESOLVED):
            return False, str(q)
        if wind_state is None:
            return False, REASON_NOT_INITIALISED
        now = float(now_s)
        if not math.isfinite(now):
            raise ValueError(f"now_s must be a finite time in s, got {now_s!r}")
        if now - self._t_accepted > self.stale_after_s:
            return False, REASON_STALE
        if wind_state.consecutive_rejected > self.max_consecutive_rejected:
            return False, REASON_REJECTED
        if self._since_change < self.reconverge_updates:
            return False, REASON_LAYER_CHANGE
        if self._sigma > self.max_wind_sigma_m_s:
            return False, REASON_UNCERTAIN
        return True, REASON_OK

    def update_from_wind(
        self,
        quality: str | WindEstimate | None,
        wind_state: WindState | None,
        now_s: float,
    ) -> float:
        """:meth:`assess` then :meth:`update`: one AO frame from the estimator's outputs."""
        trusted, reason = self.assess(quality, wind_state, now_s)
        return self.update(trusted, reason)

    def _observe(self, state: WindState) -> None:
        """Book-keeping of a Kalman update not seen before."""
        self._last_state = state
        if state.layer_change:
            self._since_change = 0
        elif state.accepted and self._since_change < self.reconverge_updates:
            self._since_change += 1
        if state.accepted:
            self._t_accepted = float(state.time_s)
        # Largest eigenvalue of the 2x2 covariance: the worst-direction variance.
        c = state.covariance
        a, b, d = float(c[0, 0]), float(c[0, 1]), float(c[1, 1])
        half_tr, det = 0.5 * (a + d), a * d - b * b
        lam = half_tr + math.sqrt(max(half_tr * half_tr - det, 0.0))
        self._sigma = math.sqrt(lam) if lam > 0.0 else 0.0

    def __repr__(self) -> str:
        return (f"TweeterGate(fade_time_s={self.fade_time_s:g}, dt_s={self.dt_s:g}, "
                f"stale_after_s={self.stale_after_s:g}, ramp={self.ramp!r}, w={self._w:.3g}, "
                f"state={self.state!r})")
