"""The two-stage fringe controller: P-REx tweeter at the AO rate + fringe-tracker woofer.

Per delay line (all in m)::

    every FT measurement e (per baseline):
        u      = woofer.step(e)                      # total correction per baseline
        d_w    = M u                                 # least squares to delay lines, held

    every AO frame (P-REx pistons P, gate verdict):
        w      = gate.update(trusted)                # smooth weight in [0, 1]
        P      = calibration.correct(P)              # optional: P-REx's gain, learnt from the FT
        d_t    = tweeter.step(P, w)                  # high-passed, gated P-REx
        d      = limiter.apply(d_0 + d_w + d_t)      # stroke and slew limits
        if the limiter cut:  woofer.clamp(B (d - d_0 - d_t))   # anti-windup

The optional gain calibration (:mod:`prex_ctrl.control.prex_calibration`, ``gain_calibration``)
is fed every FT measurement and every frame's raw pistons and setpoints, in ``"prex+woofer"`` only.
``d_0`` is the position the controller was started from (:meth:`TwoStageController.start`),
``B`` the baseline incidence matrix and ``M`` its least-squares inverse
(:class:`prex_ctrl.control.woofer.BaselineToDelayLines`, reference telescope or minimum norm). The
high-pass of the tweeter and the woofer's low-frequency ownership make the complementary
split (:mod:`prex_ctrl.control.tweeter`, :mod:`prex_ctrl.control.highpass`).

Timing: setpoints leave once per AO frame; a woofer correction computed at an FT
measurement enters at the next AO frame (it waits up to one AO frame, which belongs in the
woofer's latency when tuning it). The limiter's slew step is ``slew_m_s / ao_rate_hz``.

With ``woofer_model="state_space"`` (:class:`prex_ctrl.control.woofer_state_space.StateSpaceWoofer`)
the FT measurement only updates the woofer's Kalman filter, and the woofer's command is
predicted afresh at every AO frame (``d_w = M woofer.command_at(now)``). A feed-forward
correction per delay line (:meth:`TwoStageController.set_feedforward`, e.g. the accelerometers')
is added to the request before the limits.
"""
from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from prex_ctrl.validation import positive_finite
from prex_ctrl.control.limits import CommandLimiter
from prex_ctrl.control.modes import (CONTROLLER_MODES, ControllerMode, MODE_OPEN, MODE_PREX_WOOFER, MODE_WOOFER,
                                     WOOFER_MODELS)
from prex_ctrl.control.prex_calibration import PrexGainCalibration
from prex_ctrl.control.tweeter import Tweeter
from prex_ctrl.control.gate import TweeterGate
from prex_ctrl.estimation.wind_fit import WindEstimate
from prex_ctrl.estimation.wind_kalman import WindState
from prex_ctrl.control.woofer import BaselineToDelayLines, WooferController
from prex_ctrl.control.woofer_state_space import StateSpaceWoofer

__all__ = ["TwoStageController"]


class TwoStageController:
    """P-REx tweeter + fringe-tracker woofer, with limits, anti-windup and a gate.

    All parameters are keyword-only; there is no config object (the caller maps its config).

    Parameters
    ----------
    n_telescopes : int
        Number of telescopes / delay lines (>= 2).
    ao_rate_hz : float
        AO frame rate, Hz: the rate of :meth:`on_ao_frame` and of the setpoints.
    ft_rate_hz : float
        Fringe-tracker rate, Hz: the rate of :meth:`on_fringe_measurement`.
    woofer_gain : float
        Woofer loop gain (> 0) with the tweeter in, see :class:`prex_ctrl.control.woofer.WooferController`.
    woofer_gain_alone : float, optional
        Woofer gain with the tweeter out (the FT-only design); the gain follows the gate
        weight w as g = g_alone + w (g - g_alone). Default: ``woofer_gain``.
    crossover_hz : float
        Tweeter high-pass crossover, Hz (>= 0; 0: no high-pass).
    stroke_m : float or array_like, shape (n_telescopes,)
        Half-range of the setpoints around ``centre_m``, m.
    slew_m_s : float or array_like, shape (n_telescopes,)
        Largest setpoint rate, m/s.
    woofer_kind : {"integrator", "leaky_integrator", "pi"}, default "integrator"
        Woofer control law; ``woofer_leak`` and ``woofer_integral_time_s`` (s) are passed on.
    fade_time_s : float, default 0.5
        Duration of a full tweeter fade, s (:class:`prex_ctrl.control.gate.TweeterGate`).
    stale_after_s : float, default 3.0
        A wind not updated for longer is not trusted, s.
    reference : int or None, default 0
        Delay line held at the start position (the others move relative to it), or None for
        the minimum-norm split (zero mean correction across delay lines).
    centre_m : float or array_like, default 0
        Centre of the stroke, m.
    mode : {"open", "woofer", "prex+woofer"}, default "prex+woofer"
        Initial mode (:meth:`set_mode`).
    gate_options : dict or None
        Further keyword arguments of :class:`~prex_ctrl.control.gate.TweeterGate`
        (``ramp``, ``reconverge_updates``, ``max_consecutive_rejected``,
        ``max_wind_sigma_m_s``).
    woofer_model : {"integrator", "state_space"}, default "integrator"
        ``"integrator"``: the law ``woofer_kind``; ``"state_space"``: the Kalman woofer with its
        vibration modes, ``woofer_gain`` being its turbulence gain (in (0, 1)).
    woofer_options : dict or None
        Keyword arguments of :class:`~prex_ctrl.control.woofer_state_space.StateSpaceWoofer`
        (``noise_rms_m`` and ``command_delay_s`` are required there).
    gain_calibration : dict or None
        Keyword arguments of :class:`~prex_ctrl.control.prex_calibration.PrexGainCalibration`
        (``window_s``, ``prex_lag_frames``, ``setpoint_lag_frames``, ...) to calibrate P-REx's
        gain online against the FT; None (default) applies P-REx as it comes.

    Attributes
    ----------
    mapping : BaselineToDelayLines
    woofer : WooferController
    tweeter : Tweeter
    gate : TweeterGate
    limiter : CommandLimiter
    calibration : PrexGainCalibration or None
        The parts, for inspection (drive the controller through its own methods).
    """

    def __init__(
        self,
        *,
        n_telescopes: int,
        ao_rate_hz: float,
        ft_rate_hz: float,
        woofer_gain: float,
        crossover_hz: float,
        stroke_m: float | ArrayLike,
        slew_m_s: float | ArrayLike,
        woofer_kind: Literal["integrator", "leaky_integrator", "pi"] = "integrator",
        woofer_leak: float | None = None,
        woofer_integral_time_s: float | None = None,
        fade_time_s: float = 0.5,
        stale_after_s: float = 3.0,
        reference: int | None = 0,
        centre_m: float | ArrayLike = 0.0,
        mode: ControllerMode = MODE_PREX_WOOFER,
        gate_options: dict | None = None,
        woofer_gain_alone: float | None = None,
        gain_calibration: dict | None = None,
        woofer_model: str = "integrator",
        woofer_options: dict | None = None,
    ) -> None:
        self.mapping = BaselineToDelayLines(n_telescopes, reference)
        # With the tweeter in, the woofer only mops up P-REx's slow errors and can run a
        # low, noise-rejecting gain; alone it must track the whole OPD. Its gain follows
        # the gate weight between the two (bumpless: the integrator state is kept).
        self.woofer_gain_prex = positive_finite(woofer_gain, "woofer_gain", "(dimensionless)")
        self.woofer_gain_alone = (
            self.woofer_gain_prex if woofer_gain_alone is None
            else positive_finite(woofer_gain_alone, "woofer_gain_alone", "(dimensionless)")
        )
        n = self.mapping.n_telescopes
        self.tweeter = Tweeter(n, ao_rate_hz, crossover_hz, reference)
        if woofer_model not in WOOFER_MODELS:
            raise ValueError(f"woofer_model must be one of {WOOFER_MODELS}, got {woofer_model!r}")
        self._predictive = woofer_model == "state_space"
        if self._predictive:
            self.woofer: WooferController | StateSpaceWoofer = StateSpaceWoofer(
                woofer_gain, ft_rate_hz, self.mapping.n_baselines, hold_s=1.0 / ao_rate_hz,
                **(woofer_options or {}))
        else:
            self.woofer = WooferController(woofer_kind, woofer_gain, ft_rate_hz, self.mapping.n_baselines,
                                           leak=woofer_leak, integral_time_s=woofer_integral_time_s)
        self.gate = TweeterGate(fade_time_s, self.tweeter.dt, stale_after_s, **(gate_options or {}))
        self.limiter = CommandLimiter(n, stroke_m, slew_m_s, self.tweeter.dt, centre_m)
        self.calibration = (None if gain_calibration is None else
                            PrexGainCalibration(self.mapping.incidence, ao_rate_hz, **gain_calibration))
        if mode not in CONTROLLER_MODES:
            raise ValueError(f"mode must be one of {CONTROLLER_MODES}, got {mode!r}")
        self._mode: str = mode
        self._n = n
        self._b = self.mapping.incidence
        self._m = self.mapping.matrix
        self._offset = np.zeros(n)
        self._woofer_d = np.zeros(n)
        self._base = np.zeros(n)      # offset + woofer_d: what is held between FT measurements
        self._tweeter_d = np.zeros(n)
        self._applied = np.zeros(n)
        self._feedforward_d = np.zeros(n)
        self._clock_s = 0.0
        self.start()

    # ------------------------------------------------------------------ properties
    @property
    def n_telescopes(self) -> int:
        """Number of telescopes / delay lines."""
        return self._n

    @property
    def dt(self) -> float:
        """Setpoint period ``1/ao_rate_hz``, s."""
        return self.tweeter.dt

    @property
    def ft_dt(self) -> float:
        """Fringe-tracker period ``1/ft_rate_hz``, s."""
        return self.woofer.dt

    @property
    def mode(self) -> str:
        """Current mode."""
        return self._mode

    @property
    def setpoints(self) -> NDArray[np.float64]:
        """Last applied delay-line setpoints, m (a copy)."""
        return self._applied.copy()

    @property
    def woofer_command(self) -> NDArray[np.float64]:
        """Woofer part of the setpoints (held between FT measurements), m, relative to the start."""
        return self._woofer_d.copy()

    @property
    def tweeter_command(self) -> NDArray[np.float64]:
        """Tweeter part of the last setpoints, m."""
        return self._tweeter_d.copy()

    @property
    def counters(self) -> dict:
        """Frames, FT measurements, limiter hits and the gate's state since :meth:`start`."""
        return {
            "ao_frames": self._frames,
            "ft_measurements": self._ft,
            "ft_ignored": self._ft_ignored,
            "ft_unlocked": self._ft_unlocked.copy(),
            "limited_frames": self._limited,
            "stroke_hits": self.limiter.stroke_hits.copy(),
            "slew_hits": self.limiter.slew_hits.copy(),
            "gate_weight": self.gate.weight,
            "gate_state": self.gate.state,
            "gate_reason": self.gate.reason,
            "gate_fade_outs": self.gate.fade_outs,
            "gate_fade_ins": self.gate.fade_ins,
            "gate_frames_in": self.gate.frames_in,
        }

    # ------------------------------------------------------------------ state
    def start(self, initial_setpoints: ArrayLike | None = None) -> None:
        """Bumpless start from the delay lines' current position.

        The setpoints stay at ``initial_setpoints`` until the loops move them: the woofer
        starts from zero correction (the PI without a proportional kick), the tweeter
        re-references the pistons at its next frame and the gate starts closed (w = 0) and
        fades in. Counters are zeroed; the mode is kept.

        Parameters
        ----------
        initial_setpoints : array_like, shape (n_telescopes,), or None
            Current delay-line positions, m, within the stroke (default: the centre).
        """
        self.limiter.reset(initial_setpoints)   # validates shape, finiteness and stroke
        self._offset[:] = self.limiter.position
        self._applied[:] = self._offset
        self._rebase_woofer(np.zeros(self.mapping.n_baselines))
        self.woofer.reset()
        self.woofer.set_output(np.zeros(self.mapping.n_baselines))
        self.tweeter.reset()
        self.gate.reset()
        if self.calibration is not None:
            self.calibration.restart()  # the data are void; the learnt gains are kept
        self._tweeter_d[:] = 0.0
        self._frames = 0
        self._ft = 0
        self._ft_ignored = 0
        self._ft_unlocked = np.zeros(self.mapping.n_baselines, dtype=np.int64)
        self._limited = 0

    def reset(self) -> None:
        """Back to rest at the centre of the stroke (:meth:`start` with no position)."""
        self.start(None)

    def set_mode(self, mode: ControllerMode) -> None:
        """Switch mode without a step in the setpoints.

        - ``"open"``: hold the last setpoints; FT measurements and pistons are ignored.
        - ``"woofer"``: the fringe tracker alone; P-REx is ignored. Entered from
          ``"prex+woofer"``, the tweeter's current command is handed to the woofer (its
          state absorbs it), so the setpoints continue from where they are.
        - ``"prex+woofer"``: both stages; the tweeter restarts from zero and the gate fades
          it in.

        Leaving ``"open"`` restarts the loops from the held setpoints (:meth:`start`
        semantics, counters kept).
        """
        if mode not in CONTROLLER_MODES:
            raise ValueError(f"mode must be one of {CONTROLLER_MODES}, got {mode!r}")
        old = self._mode
        if mode == old:
            return
        if old == MODE_OPEN:
            self._offset[:] = self._applied
            self._rebase_woofer(np.zeros(self.mapping.n_baselines))
            self.woofer.set_output(np.zeros(self.mapping.n_baselines))
        elif old == MODE_PREX_WOOFER:
            self._hand_tweeter_to_woofer()
        self._tweeter_d[:] = 0.0
        self.tweeter.reset()
        self.gate.reset()
        if self.calibration is not None:
            self.calibration.restart()
        self._mode = mode

    def restart_tweeter(self) -> None:
        """P-REx starts over (its telemetry history is void, e.g. after an RTC restart).

        The tweeter's current command is handed to the woofer, so the setpoints do not
        step; the tweeter re-references the pistons at its next frame and the gate starts
        closed and fades in on the new wind, as after :meth:`start`. The woofer runs on.
        Outside ``"prex+woofer"`` there is nothing to restart.
        """
        if self._mode != MODE_PREX_WOOFER:
            return
        self._hand_tweeter_to_woofer()
        self._tweeter_d[:] = 0.0
        self.tweeter.reset()
        self.gate.reset()
        if self.calibration is not None:
            self.calibration.restart()

    def _hand_tweeter_to_woofer(self) -> None:
        # The tweeter's command is in the mapping's gauge, so M B d_t = d_t exactly.
        u = self.woofer.output + self._tweeter_d @ self._b.T
        self.woofer.set_output(u)
        self._rebase_woofer(u)

    def _rebase_woofer(self, u: NDArray[np.float64]) -> None:
        self._woofer_d[:] = u @ self._m.T
        np.add(self._offset, self._woofer_d, out=self._base)

    # ------------------------------------------------------------------ stepping
    def on_fringe_measurement(self, residual_opd: ArrayLike, time_s: float | None = None,
                              locked: ArrayLike | None = None) -> NDArray[np.float64]:
        """One FT measurement: step the woofer; its correction enters at the next AO frame.

        Parameters
        ----------
        residual_opd : array_like, shape (n_baselines,)
            Measured residual OPD per baseline, m (NaN: no measurement on that baseline).
        time_s : float or None
            Centroid of the exposure on the clock of ``now_s`` (s), for the state-space
            woofer; None: its own estimate (the last frame's time less the measurement's age).
        locked : array_like of bool, shape (n_baselines,), optional
            The tracker's lock state per baseline; an unlocked baseline's OPD (a coarse group
            delay) is no measurement: its correction holds, the calibration skips it, and it
            is counted (``counters["ft_unlocked"]``). None: every baseline locked.

        Returns
        -------
        ndarray, shape (n_telescopes,)
            The woofer's delay-line correction relative to the start, m (held until the
            next measurement). In ``"open"`` mode the measurement is ignored.
        """
        if self._mode == MODE_OPEN:
            self._ft_ignored += 1
            return self._woofer_d.copy()
        if locked is not None:
            on_fringes = np.asarray(locked, dtype=bool)
            if on_fringes.shape != (self.mapping.n_baselines,):
                raise ValueError(f"locked: expected shape ({self.mapping.n_baselines},), got {on_fringes.shape}")
            if not on_fringes.all():
                self._ft_unlocked += ~on_fringes
                residual_opd = np.where(on_fringes, np.asarray(residual_opd, dtype=float), np.nan)
        if self.calibration is not None and self._mode == MODE_PREX_WOOFER:
            self.calibration.on_fringe_measurement(residual_opd)
        weight = self.gate.weight if self._mode == MODE_PREX_WOOFER else 0.0
        self.woofer.gain = self.woofer_gain_alone + weight * (self.woofer_gain_prex - self.woofer_gain_alone)
        if self._predictive:
            self.woofer.step(residual_opd, time_s)  # type: ignore[call-arg]
            self._ft += 1
            return self._woofer_d.copy()
        u = self.woofer.step(residual_opd)
        d = u @ self._m.T
        # Keep the baseline state on range(B): the part of noisy measurements that no
        # delay-line setting can make must not be integrated for ever.
        self.woofer.clamp(d @ self._b.T)
        self._woofer_d = d
        np.add(self._offset, d, out=self._base)
        self._ft += 1
        return d.copy()

    def on_ao_frame(
        self,
        prex_pistons: ArrayLike | None = None,
        trusted: bool | None = None,
        *,
        quality: str | WindEstimate | None = None,
        wind_state: WindState | None = None,
        now_s: float | None = None,
    ) -> NDArray[np.float64]:
        """One AO frame: the delay-line setpoints.

        The gate is driven either by ``trusted`` (the caller's verdict) or by the
        estimator's outputs ``quality``, ``wind_state`` and ``now_s``
        (:meth:`prex_ctrl.control.gate.TweeterGate.assess`).

        Parameters
        ----------
        prex_pistons : array_like, shape (n_telescopes,), or None
            Cumulative P-REx piston per telescope, m (``PistonPredictor.update``); required
            in ``"prex+woofer"``, ignored otherwise.
        trusted : bool or None
            Whether the wind is trustworthy this frame.
        quality, wind_state, now_s
            The latest wind fit's quality (or the estimate), the Kalman filter's latest
            state and the current time (s), used when ``trusted`` is None.

        Returns
        -------
        ndarray, shape (n_telescopes,)
            Setpoints, m, within stroke and slew (a new array).
        """
        self._frames += 1
        self._clock_s = (self._frames - 1) * self.dt if now_s is None else float(now_s)
        if self._mode == MODE_OPEN:
            return self._applied.copy()
        if self._predictive:
            d = self.woofer.command_at(self._clock_s) @ self._m.T  # type: ignore[union-attr]
            self.woofer.clamp(d @ self._b.T)  # what the delay lines can make of it
            self._woofer_d = d
            np.add(self._offset, d, out=self._base)
        if self._mode == MODE_WOOFER:
            request = self._base
            t = self._tweeter_d  # zeros
        else:
            if prex_pistons is None:
                raise ValueError(f"prex_pistons (n_telescopes,) m are required in mode {MODE_PREX_WOOFER!r}")
            if trusted is not None:
                w = self.gate.update(trusted)
            else:
                if now_s is None:
                    raise ValueError("now_s (s) is required when the gate is driven by quality and wind_state")
                w = self.gate.update_from_wind(quality, wind_state, now_s)
            pistons = prex_pistons if self.calibration is None else self.calibration.correct(prex_pistons)
            t = self.tweeter.step(pistons, w)
            self._tweeter_d = t
            request = self._base + t
        request = request + self._feedforward_d
        applied = self.limiter.apply(request)
        if self.limiter.last_clipped:
            # Anti-windup: the woofer keeps only what was applied, the tweeter having priority.
            self._limited += 1
            x = applied - self._offset - t - self._feedforward_d
            self.woofer.clamp(x @ self._b.T)
            self._rebase_woofer(self.woofer.output)
        self._applied = applied
        if self.calibration is not None and self._mode == MODE_PREX_WOOFER:
            self.calibration.on_ao_frame(prex_pistons, applied)
        return applied.copy()

    def on_accelerometers(self, acceleration_m_s2: ArrayLike, time_s: float) -> None:
        """One accelerometer sample per telescope (OPD-equivalent, m/s^2, taken at ``time_s`` s).

        The feed-forward path of the state-space woofer: differenced into baselines
        (``B a``), it is a second measurement of the vibration modes in the woofer's Kalman
        filter, whose prediction crosses the latency (a direct, unpredicted feed-forward would
        arrive ~3 ms late, 70 deg at 70 Hz). The integrator woofer has no use for it.
        """
        if not self._predictive:
            raise ValueError("accelerometers feed the state-space woofer only (woofer_model='state_space')")
        a = np.asarray(acceleration_m_s2, dtype=float)
        if a.shape != (self._n,) or not np.isfinite(a).all():
            raise ValueError(f"acceleration_m_s2 must be finite with shape ({self._n},), got {a!r}")
        self.woofer.on_acceleration(a @ self._b.T, time_s)  # type: ignore[union-attr]

    def accelerometers_stalled(self) -> None:
        """The accelerometers' stream stopped: the state-space woofer goes on with the FT alone
        (:meth:`~prex_ctrl.control.woofer_state_space.StateSpaceWoofer.accelerometers_stalled`);
        the next sample (:meth:`on_accelerometers`) brings them back."""
        if not self._predictive:
            raise ValueError("accelerometers feed the state-space woofer only (woofer_model='state_space')")
        self.woofer.accelerometers_stalled()  # type: ignore[union-attr]

    def set_feedforward(self, delay_lines_m: ArrayLike) -> None:
        """Feed-forward correction per delay line (m), added to every request until replaced.

        E.g. the vibration OPD the accelerometers measured
        (:class:`prex_ctrl.control.accelerometer_feedforward.AccelerometerFeedForward`).
        The woofer sees what it leaves, as part of its disturbance.
        """
        v = np.asarray(delay_lines_m, dtype=float)
        if v.shape != (self._n,) or not np.isfinite(v).all():
            raise ValueError(f"delay_lines_m must be finite with shape ({self._n},), got {v!r}")
        self._feedforward_d = v

    def __repr__(self) -> str:
        return (f"TwoStageController(n_telescopes={self._n}, ao_rate_hz={self.tweeter.ao_rate_hz:g}, "
                f"ft_rate_hz={self.woofer.rate_hz:g}, woofer={self.woofer!r}, "
                f"crossover_hz={self.tweeter.crossover_hz:g}, mode={self._mode!r})")
