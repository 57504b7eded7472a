r"""The state-space woofer: a Kalman filter over the turbulence remainder and N vibration resonators.

GRAVITY's fringe tracker controls the OPD with a Kalman filter whose model holds the
atmosphere and the telescopes' vibration modes (Menu et al. 2012, A&A 541, A81; Lacour et
al. 2019, A&A 624, A99). This woofer does the same, per baseline, on the
**pseudo-open-loop** OPD: the FT measures the exposure mean of the residual
:math:`r = x - c`, and the woofer knows the correction :math:`c` it applied (its own commands,
delayed by ``command_delay_s``), so

.. math:: y_n = m_n + \bar c_n = \bar x_n + w_n

is the disturbance ``x`` (everything the woofer has to remove: the atmosphere, or what P-REx
and the feed-forward leave, plus the vibrations) seen through the exposure, with the FT noise
``w_n`` (white, ``noise_rms_m``). Its model, state :math:`s = (t, a_1, b_1, \dots, a_N, b_N)`:

- the turbulence remainder ``t``, a random walk, :math:`t_{n+1} = t_n + v_n`,
  :math:`\mathrm{var}\,v = q_t`;
- N vibration modes, each a damped oscillator in modal form (frequency :math:`f_l`, damping
  :math:`\zeta_l`, rms :math:`\sigma_l`), over a time :math:`\Delta`

  .. math:: \begin{pmatrix} a \\ b \end{pmatrix}_{t+\Delta} = e^{-\zeta_l\omega_l\Delta}
            R(\omega_{d,l}\Delta) \begin{pmatrix} a \\ b \end{pmatrix}_t + \epsilon,
            \qquad \mathrm{var}\,\epsilon = \sigma_l^2 (1 - e^{-2\zeta_l\omega_l T})\,I

  whose output ``a`` sampled every ``T`` is exactly the AR(2) process of
  :mod:`prex_ctrl.estimation.vibration_modes`; its stationary rms is :math:`\sigma_l`;
- the measurement :math:`y_n = t + \sum_l \mathrm{sinc}(f_l T)\,a_l + w_n` at the exposure's
  centroid (the exposure mean of a sinusoid is its centroid value times the sinc).

The turbulence's process noise follows from the woofer gain ``g`` the tuner chose: the
steady-state Kalman gain of a random walk in white noise :math:`r` is ``g`` when
:math:`q_t = r g^2 / (1 - g)`, so with no line the woofer is the POL form of the tuned
integrator.

**Command** (predictive, the LQG solution when the plant is a pure delay and the cost the
residual's variance: the certainty-equivalent command is the minimum-variance prediction of
the disturbance, by the separation principle). A command computed at ``now`` reaches the
delay line ``command_delay_s`` later and is held ``hold_s`` (one AO frame); the constant
that minimises the residual over the hold is the disturbance's mean over it:

.. math:: u = \hat t + \sum_l \mathrm{sinc}(f_l T_h)\,\hat a_l(t^\ast),
          \qquad t^\ast = now + \tau_c + T_h / 2,

with :math:`\hat a_l(t^\ast)` the filtered state propagated from the last measurement's
centroid to :math:`t^\ast`, so the prediction crosses the FT latency, the exposure and
the actuator's latency and is refreshed at every AO frame, between FT measurements.

**Identification.** The woofer keeps the last ``identify_window_s`` of POL samples per
baseline and every ``identify_every_s`` identifies their lines
(:func:`prex_ctrl.estimation.vibration_modes.identify_modes`); when they changed (a line
appeared, vanished or drifted by more than ``drift_tolerance_hz``) that baseline's filter is
rebuilt on the new set, keeping the turbulence state and the states of the lines that stayed.
Kalman filters: ``filterpy.kalman.KalmanFilter``.

**Accelerometers** (optional, ``accelerometer=``): the mirrors' OPD-equivalent acceleration
per telescope, differenced into baselines, is a second measurement of the modes. Over an
exposure its sample mean is, for mode l in modal form,

.. math:: \bar s_n = \mathrm{sinc}(f_l T)\,(-\omega_l^2)\,\mathrm{Re}\bigl(G(f_l)\,(a_l + i b_l)\bigr) + \nu_n,

with :math:`G` the sensors' band (the documented 2nd-order Butterworth band-pass, the same
design as the instrument's) and :math:`\nu_n` their white noise averaged over the exposure's
samples. Lines are then also identified on the accelerometers' series, at their own rate:
lines above the FT's Nyquist frequency, which the FT alone cannot observe, become modes.
"""
from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import KalmanFilter
from numpy.typing import ArrayLike, NDArray

from scipy import signal

from prex_ctrl.estimation.vibration_modes import VibrationMode, background_psd, identify_modes, modes_changed
from prex_ctrl.validation import integer_at_least, non_negative_finite, positive_finite

__all__ = ["StateSpaceWoofer", "BaselineModel", "transition", "photon_noise_opd_m"]

# Measurement noise floor, m: a noise-free FT still has a finite Kalman gain.
_MIN_NOISE_M = 1e-10
# Accelerations enter the filter times this, s^2 (~1/omega^2 of a 50 Hz line), so that both rows
# of the measurement are OPD-sized and the 2 x 2 innovation covariance is well conditioned.
_ACC_SCALE = 1e-5
# Applied-command history kept for the pseudo-open-loop sum, entries (AO frames).
_HISTORY = 256


def photon_noise_opd_m(photons_per_exposure: float, visibility: float, wavelength_m: float) -> float:
    r"""Photon-noise OPD of one ABCD phase measurement, m rms: :math:`\sqrt2/(V\sqrt{N})\,\lambda/2\pi`.

    The small-noise limit of a four-bin estimator (Shao et al. 1988, A&A 193, 357).
    """
    return math.sqrt(2.0) / (visibility * math.sqrt(photons_per_exposure)) * wavelength_m / (2.0 * math.pi)


def transition(modes: list[VibrationMode], delta_s: float) -> NDArray[np.float64]:
    r"""State transition over ``delta_s`` of ``(t, a_1, b_1, ...)``: 1, then :math:`e^{-\zeta\omega\Delta} R(\omega_d\Delta)` per mode."""
    n = 1 + 2 * len(modes)
    f = np.zeros((n, n))
    f[0, 0] = 1.0
    for l, m in enumerate(modes):
        w0 = 2.0 * math.pi * m.frequency_hz
        wd = w0 * math.sqrt(max(1.0 - m.damping ** 2, 0.0))
        rho = math.exp(-m.damping * w0 * delta_s)
        c, s = math.cos(wd * delta_s), math.sin(wd * delta_s)
        i = 1 + 2 * l
        f[i:i + 2, i:i + 2] = rho * np.array([[c, -s], [s, c]])
    return f


class BaselineModel:
    """The Kalman filter of one baseline on one set of modes (:class:`StateSpaceWoofer` builds it).

    Parameters
    ----------
    modes : list of VibrationMode
        The vibration modes (may be empty).
    dt : float
        FT sample period T, s.
    hold_s : float
        Hold of one command, s.
    noise_var : float
        FT noise variance r, m^2.
    turbulence_q : float
        Random-walk variance per sample :math:`q_t`, m^2.
    """

    def __init__(self, modes: list[VibrationMode], dt: float, hold_s: float, noise_var: float,
                 turbulence_q: float, accelerometer_response=None, accelerometer_var: float = 0.0) -> None:
        self.modes = list(modes)
        self.dt = dt
        self.noise_var = noise_var
        n = 1 + 2 * len(self.modes)
        self._acc = accelerometer_response is not None
        kf = KalmanFilter(dim_x=n, dim_z=2 if self._acc else 1)
        kf.F = transition(self.modes, dt)
        h = np.zeros((1, n))
        h[0, 0] = 1.0
        self._h_hold = np.zeros(n)
        self._h_hold[0] = 1.0
        q = np.zeros(n)
        q[0] = turbulence_q
        p0 = np.zeros(n)
        p0[0] = noise_var
        for l, m in enumerate(self.modes):
            i = 1 + 2 * l
            h[0, i] = np.sinc(m.frequency_hz * dt)
            self._h_hold[i] = np.sinc(m.frequency_hz * hold_s)
            var = m.amplitude_rms_m ** 2
            q[i:i + 2] = var * (1.0 - math.exp(-4.0 * math.pi * m.damping * m.frequency_hz * dt))
            p0[i:i + 2] = var
        if self._acc:
            h_acc = np.zeros((1, n))
            for l, m in enumerate(self.modes):
                i = 1 + 2 * l
                w = 2.0 * math.pi * m.frequency_hz
                g = complex(accelerometer_response(m.frequency_hz))
                h_acc[0, i:i + 2] = (-w * w * _ACC_SCALE * np.sinc(m.frequency_hz * dt)
                                     * np.array([g.real, -g.imag]))
            h = np.vstack([h, h_acc])
            self._r = np.diag([noise_var, max(accelerometer_var, 1e-30) * _ACC_SCALE ** 2])
        else:
            self._r = np.array([[noise_var]])
        kf.H = h
        kf.Q = np.diag(q)
        kf.R = self._r.copy()
        kf.P = np.diag(p0)
        kf.x = np.zeros((n, 1))
        self.kf = kf
        self._rows: dict[int, NDArray[np.float64]] = {}

    def set_turbulence_q(self, q: float) -> None:
        """Random-walk variance per sample of the turbulence state, m^2."""
        self.kf.Q[0, 0] = q

    def measure(self, y: float, acc: float = math.nan) -> None:
        """One FT period: predict across T, then update with the POL measurement ``y`` (m) and, with
        accelerometers, the exposure's mean acceleration ``acc`` (m/s^2); NaN: that one is missing."""
        self.kf.predict()
        if not self._acc:
            if not math.isnan(y):
                self.kf.update(np.array([[y]]))
            return
        if math.isnan(y) and math.isnan(acc):
            return
        r = self._r.copy()
        z = np.array([[0.0 if math.isnan(y) else y], [0.0 if math.isnan(acc) else acc * _ACC_SCALE]])
        if math.isnan(y):
            r[0, 0] = 1e30 * r[0, 0]
        if math.isnan(acc):
            r[1, 1] = 1e30 * r[1, 1]
        self.kf.update(z, R=r)

    def command(self, horizon_s: float) -> float:
        """Predicted mean of the disturbance over the hold centred ``horizon_s`` after the last centroid, m."""
        key = int(round(horizon_s * 1e7))
        row = self._rows.get(key)
        if row is None:
            row = self._h_hold @ transition(self.modes, horizon_s)
            if len(self._rows) < 64:
                self._rows[key] = row
        return float(row @ self.kf.x[:, 0])

    def shift_turbulence(self, delta_m: float) -> None:
        """Move the turbulence state by ``delta_m`` (a correction handed over from elsewhere)."""
        self.kf.x[0, 0] += delta_m

    def carry_from(self, old: "BaselineModel", tolerance_hz: float) -> None:
        """Take the turbulence state and the states of lines within ``tolerance_hz`` from ``old``."""
        self.kf.x[0, 0] = old.kf.x[0, 0]
        self.kf.P[0, 0] = old.kf.P[0, 0]
        for l, m in enumerate(self.modes):
            best = None
            for k, o in enumerate(old.modes):
                if abs(o.frequency_hz - m.frequency_hz) <= tolerance_hz:
                    best = k
                    break
            if best is not None:
                i, j = 1 + 2 * l, 1 + 2 * best
                self.kf.x[i:i + 2, 0] = old.kf.x[j:j + 2, 0]
                self.kf.P[i:i + 2, i:i + 2] = old.kf.P[j:j + 2, j:j + 2]


class StateSpaceWoofer:
    r"""Per-baseline Kalman woofer with online vibration identification (module docstring).

    Driven by its owner (:class:`~prex_ctrl.control.two_stage.TwoStageController`):
    :meth:`step` at every FT measurement (with the exposure's centroid time), :meth:`command_at`
    at every AO frame, :meth:`clamp` with what was applied.

    Parameters
    ----------
    gain : float
        Woofer gain ``g`` in (0, 1): the turbulence state's steady-state Kalman gain.
    rate_hz : float
        FT rate, Hz (``T = 1/rate_hz``).
    n_baselines : int
        Number of baselines (>= 1).
    noise_rms_m : float
        FT noise per measurement, m rms (the Kalman filter's ``R``).
    command_delay_s : float
        From a command's computation to the delay line's response (link, the line's latency
        and its group delay), s.
    hold_s : float
        How long one command is held: the AO frame period, s.
    max_modes : int, default 8
        Most vibration modes per baseline (0: the turbulence alone).
    identify_window_s : float, default 4.0
        POL history the lines are identified on, s.
    identify_every_s : float, default 1.0
        Interval between identifications, s (the first after 1 s of data).
    drift_tolerance_hz : float or None
        A line that moved more than this is re-identified (default: the identification's
        frequency resolution, ``2 / identify_window_s``).
    f_min_hz : float, default 5.0
        Lowest line frequency sought, Hz.
    min_damping : float, default 2e-3
        Floor of the modes' damping ratio (robustness to a line's drift and to the
        identification's frequency error).
    measurement_age_s : float or None
        Age of a measurement's centroid when it arrives, s, used when :meth:`step` gets no
        time (default: the exposure's half plus one FT period).
    accelerometer : dict or None
        The accelerometers' ``rate_hz``, ``highpass_hz``, ``lowpass_hz`` (their band, Hz) and
        ``noise_m_s2_rthz`` (m/s^2/sqrt(Hz)); feed them with :meth:`on_acceleration`. None: none.
    """

    kind = "state_space"

    def __init__(
        self,
        gain: float,
        rate_hz: float,
        n_baselines: int,
        noise_rms_m: float,
        command_delay_s: float,
        hold_s: float,
        *,
        max_modes: int = 8,
        identify_window_s: float = 4.0,
        identify_every_s: float = 1.0,
        drift_tolerance_hz: float | None = None,
        f_min_hz: float = 5.0,
        min_damping: float = 2e-3,
        measurement_age_s: float | None = None,
        accelerometer: dict | None = None,
    ) -> None:
        self.rate_hz = positive_finite(rate_hz, "rate_hz", "Hz")
        self.n_baselines = integer_at_least(n_baselines, "n_baselines", 1)
        noise = non_negative_finite(noise_rms_m, "noise_rms_m", "m")
        self.noise_var = max(noise, _MIN_NOISE_M) ** 2
        self.command_delay_s = non_negative_finite(command_delay_s, "command_delay_s", "s")
        self.hold_s = non_negative_finite(hold_s, "hold_s", "s")
        self.max_modes = integer_at_least(max_modes, "max_modes", 0)
        self.identify_window_s = positive_finite(identify_window_s, "identify_window_s", "s")
        self.identify_every_s = positive_finite(identify_every_s, "identify_every_s", "s")
        self.drift_tolerance_hz = (2.0 / self.identify_window_s if drift_tolerance_hz is None
                                   else positive_finite(drift_tolerance_hz, "drift_tolerance_hz", "Hz"))
        self.f_min_hz = positive_finite(f_min_hz, "f_min_hz", "Hz")
        self.min_damping = positive_finite(min_damping, "min_damping", "(dimensionless)")
        self.measurement_age_s = (1.5 / self.rate_hz if measurement_age_s is None
                                  else non_negative_finite(measurement_age_s, "measurement_age_s", "s"))
        # Lines are sought below the FT's Nyquist frequency and below the commands' (one per hold).
        self.f_max_hz = min(0.49 * self.rate_hz, 0.45 / self.hold_s if self.hold_s > 0.0 else math.inf)
        self._gain = 0.0
        self.gain = gain
        self._window = max(64, int(round(self.identify_window_s * self.rate_hz)))
        self.accelerometer = None if accelerometer is None else dict(accelerometer)
        if self.accelerometer is not None:
            acc = self.accelerometer
            self._acc_rate = positive_finite(acc["rate_hz"], "accelerometer.rate_hz", "Hz")
            self._acc_sos = signal.butter(2, [acc["highpass_hz"], acc["lowpass_hz"]], btype="bandpass",
                                          fs=self._acc_rate, output="sos")
            self._acc_var = (non_negative_finite(acc["noise_m_s2_rthz"], "accelerometer.noise_m_s2_rthz",
                                                 "m/s^2/sqrt(Hz)") ** 2 * 0.5 * self._acc_rate)
            self._acc_window = max(64, int(round(self.identify_window_s * self._acc_rate)))
        self.reset()

    def accelerometer_response(self, f_hz: float) -> complex:
        """The accelerometers' complex response at ``f_hz`` (Hz), dimensionless."""
        _, h = signal.sosfreqz(self._acc_sos, worN=[f_hz], fs=self._acc_rate)
        return complex(h[0])

    def _new_model(self, modes: list[VibrationMode], noise_var: float) -> BaselineModel:
        if self.accelerometer is None:
            return BaselineModel(modes, self.dt, self.hold_s, noise_var, self._turbulence_q(noise_var))
        per_exposure = max(1.0, self._acc_rate * self.dt)
        return BaselineModel(modes, self.dt, self.hold_s, noise_var, self._turbulence_q(noise_var),
                             self.accelerometer_response, self._acc_var / per_exposure)

    # ------------------------------------------------------------------ properties
    @property
    def gain(self) -> float:
        """The turbulence state's steady-state Kalman gain ``g`` (setting it sets :math:`q_t`)."""
        return self._gain

    @gain.setter
    def gain(self, value: float) -> None:
        g = positive_finite(value, "gain", "(dimensionless)")
        if not g < 1.0:
            raise ValueError(f"gain must be in (0, 1) for woofer_model='state_space' (a Kalman gain), got {value!r}")
        if g == self._gain:
            return
        self._gain = g
        self._q_t = self._turbulence_q(self.noise_var)
        for model in getattr(self, "_models", ()):
            model.set_turbulence_q(self._turbulence_q(model.noise_var))

    def _turbulence_q(self, noise_var: float) -> float:
        """Random-walk variance per sample whose steady-state Kalman gain in noise ``noise_var`` is the gain, m^2."""
        g = self._gain
        return noise_var * g * g / (1.0 - g)

    @property
    def dt(self) -> float:
        """FT sample period ``1/rate_hz``, s."""
        return 1.0 / self.rate_hz

    @property
    def output(self) -> NDArray[np.float64]:
        """Last command per baseline, m (a copy)."""
        return self._u.copy()

    @property
    def held(self) -> bool:
        """Whether frozen by :meth:`hold`."""
        return self._held

    @property
    def n_steps(self) -> int:
        """Measurements processed since :meth:`reset`."""
        return self._n

    @property
    def modes(self) -> list[list[VibrationMode]]:
        """The vibration modes in use, per baseline."""
        return [list(m.modes) for m in self._models]

    @property
    def identifications(self) -> int:
        """Filters rebuilt on a new set of lines since :meth:`reset`."""
        return self._rebuilds

    # ------------------------------------------------------------------ state control
    def reset(self) -> None:
        """Back to rest: no modes, zero state, empty histories, not held."""
        self._models = [self._new_model([], self.noise_var) for _ in range(self.n_baselines)]
        if self.accelerometer is not None:
            self._acc_t = np.full(self._acc_window, -np.inf)
            self._acc_v = np.zeros((self._acc_window, self.n_baselines))
            self._acc_n = 0
        self._u = np.zeros(self.n_baselines)
        self._hist_t = np.full(_HISTORY, -np.inf)
        self._hist_u = np.zeros((_HISTORY, self.n_baselines))
        self._hist_i = 0
        self._pol = np.zeros((self._window, self.n_baselines))
        self._pol_n = 0
        self._t_last: float | None = None
        self._now = 0.0
        self._next_identify_s: float | None = None
        self._held = False
        self._n = 0
        self._rebuilds = 0

    def hold(self) -> None:
        """Freeze: measurements are ignored and the command stays as it is."""
        self._held = True

    def release(self) -> None:
        """Resume after :meth:`hold`."""
        self._held = False

    def set_output(self, u: ArrayLike, now_s: float | None = None) -> None:
        """Bumpless hand-over: make ``u`` the command (the turbulence state absorbs the difference), m."""
        v = self._vector(u, "u")
        for b, model in enumerate(self._models):
            model.shift_turbulence(float(v[b] - self._u[b]))
        self._u = v
        self._record(v, -np.inf if now_s is None else now_s)

    def clamp(self, u_allowed: ArrayLike) -> None:
        """What was really applied of the last command (after projection and limits), m."""
        v = self._vector(u_allowed, "u_allowed")
        self._u = v
        self._hist_u[(self._hist_i - 1) % _HISTORY] = v

    # ------------------------------------------------------------------ stepping
    def step(self, measured_residual_opd: ArrayLike, time_s: float | None = None) -> NDArray[np.float64]:
        """One FT measurement: rebuild the POL OPD, filter it, re-identify the lines when due.

        Parameters
        ----------
        measured_residual_opd : array_like, shape (n_baselines,)
            Measured residual OPD per baseline, m (NaN: missing).
        time_s : float or None
            Centroid of the exposure, s (the controller's clock); None: the last command's
            time less ``measurement_age_s``.

        Returns
        -------
        ndarray, shape (n_baselines,)
            The POL OPD per baseline, m.
        """
        e = np.asarray(measured_residual_opd, dtype=float)
        if e.shape != (self.n_baselines,):
            raise ValueError(f"measured_residual_opd must have shape ({self.n_baselines},), got shape {e.shape}")
        if np.isinf(e).any():
            raise ValueError("measured_residual_opd must be finite (NaN marks a missing baseline), got inf")
        self._n += 1
        if time_s is None:
            time_s = self._now - self.measurement_age_s
        y = e + self._mean_applied(time_s - 0.5 * self.dt, time_s + 0.5 * self.dt)
        if self._held:
            return y
        acc = np.full(self.n_baselines, math.nan)
        if self.accelerometer is not None:
            inside = np.abs(self._acc_t - time_s) <= 0.5 * self.dt + 1e-9
            if inside.any():
                acc = self._acc_v[inside].mean(axis=0)
        for b, model in enumerate(self._models):
            model.measure(float(y[b]), float(acc[b]))
        self._t_last = time_s
        self._pol[self._pol_n % self._window] = np.where(np.isnan(y), 0.0, y)
        self._pol_n += 1
        if self.max_modes:
            if self._next_identify_s is None:
                self._next_identify_s = time_s + 1.0
            elif time_s >= self._next_identify_s:
                self._next_identify_s = time_s + self.identify_every_s
                self._identify()
        return y

    def on_acceleration(self, acceleration_m_s2: ArrayLike, time_s: float) -> None:
        """One accelerometer sample per baseline (the telescopes' difference), m/s^2, taken at ``time_s`` (s)."""
        if self.accelerometer is None:
            raise ValueError("this woofer was built without accelerometer= (their band and noise)")
        a = self._vector(acceleration_m_s2, "acceleration_m_s2")
        i = self._acc_n % self._acc_window
        self._acc_t[i] = time_s
        self._acc_v[i] = a
        self._acc_n += 1

    def accelerometers_stalled(self) -> None:
        """The accelerometers' stream stopped: back to the FT alone until samples come again.

        The samples kept are forgotten (a series with a hole would identify false lines, and
        none of them can fall in a later exposure) and every baseline is re-identified now on
        the FT's series alone, so a line only the accelerometers saw (above the FT's Nyquist
        frequency) leaves the model instead of being predicted blind. The next sample
        (:meth:`on_acceleration`) starts a new series.
        """
        if self.accelerometer is None:
            raise ValueError("this woofer was built without accelerometer= (their band and noise)")
        self._acc_t.fill(-np.inf)
        self._acc_n = 0
        self._identify()

    def command_at(self, now_s: float) -> NDArray[np.float64]:
        """The command to send at ``now_s`` (s), per baseline, m; recorded as applied (see :meth:`clamp`)."""
        self._now = now_s
        if self._t_last is not None and not self._held:
            horizon = now_s + self.command_delay_s + 0.5 * self.hold_s - self._t_last
            self._u = np.array([model.command(horizon) for model in self._models])
        self._record(self._u, now_s)
        return self._u.copy()

    # ------------------------------------------------------------------ details
    def _record(self, u: NDArray[np.float64], now_s: float) -> None:
        self._hist_t[self._hist_i % _HISTORY] = now_s + self.command_delay_s
        self._hist_u[self._hist_i % _HISTORY] = u
        self._hist_i += 1

    def _mean_applied(self, t0: float, t1: float) -> NDArray[np.float64]:
        """Mean over [t0, t1] of the applied correction (piecewise constant from each entry's time), m."""
        order = np.argsort(self._hist_t)
        t = self._hist_t[order]
        u = self._hist_u[order]
        ends = np.append(t[1:], np.inf)
        overlap = np.clip(np.minimum(ends, t1) - np.maximum(t, t0), 0.0, None)
        span = t1 - t0
        if span <= 0.0:
            k = np.searchsorted(t, t0, side="right") - 1
            return u[k].copy() if k >= 0 else np.zeros(self.n_baselines)
        return overlap @ u / span

    def _identify(self) -> None:
        n = min(self._pol_n, self._window)
        if n < 64:
            return
        start = self._pol_n % self._window if self._pol_n >= self._window else 0
        series = np.roll(self._pol, -start, axis=0)[:n]
        acc_series = None
        if self.accelerometer is not None and self._acc_n >= 64:
            k = min(self._acc_n, self._acc_window)
            start = self._acc_n % self._acc_window if self._acc_n >= self._acc_window else 0
            acc_series = np.roll(self._acc_v, -start, axis=0)[:k]
        for b, model in enumerate(self._models):
            found = identify_modes(series[:, b], self.rate_hz, max_modes=self.max_modes, f_min_hz=self.f_min_hz,
                                   f_max_hz=self.f_max_hz)
            if acc_series is not None:
                found = self._with_accelerometer_lines(found, acc_series[:, b])
            found = [VibrationMode(m.frequency_hz, max(m.damping, self.min_damping), m.amplitude_rms_m,
                                   m.background_m2_hz) for m in found]
            if modes_changed(model.modes, found, self.drift_tolerance_hz):
                # The lines' filters must treat what lies under them (FT noise, broadband
                # vibration, the turbulence the random walk misses) as measurement noise, or
                # they absorb it: R is the background's white equivalent, and the turbulence's
                # q follows so that its Kalman gain stays the tuned gain.
                if found:
                    bg = background_psd(series[:, b], self.rate_hz, [m.frequency_hz for m in found])
                    r = max(self.noise_var, float(np.max(bg)) * 0.5 * self.rate_hz)
                else:
                    r = self.noise_var
                new = self._new_model(found, r)
                new.carry_from(model, self.drift_tolerance_hz)
                self._models[b] = new
                self._rebuilds += 1

    def _with_accelerometer_lines(self, from_ft: list[VibrationMode], acc: NDArray[np.float64]) -> list[VibrationMode]:
        """The lines of the accelerometers' series (in OPD: rms / (omega^2 |G|)), and the FT's lines they lack."""
        f_max = 0.45 / self.hold_s if self.hold_s > 0.0 else 0.49 * self._acc_rate
        found = []
        for m in identify_modes(acc, self._acc_rate, max_modes=self.max_modes, f_min_hz=self.f_min_hz, f_max_hz=f_max):
            w2 = (2.0 * math.pi * m.frequency_hz) ** 2
            found.append(VibrationMode(m.frequency_hz, m.damping,
                                       m.amplitude_rms_m / (w2 * abs(self.accelerometer_response(m.frequency_hz)))))
        for m in from_ft:
            if all(abs(m.frequency_hz - a.frequency_hz) > self.drift_tolerance_hz for a in found):
                found.append(m)
        found.sort(key=lambda m: -m.amplitude_rms_m)
        return found[:self.max_modes]

    def _vector(self, value: ArrayLike, name: str) -> NDArray[np.float64]:
        v = np.asarray(value, dtype=float)
        if v.shape != (self.n_baselines,):
            raise ValueError(f"{name} must have shape ({self.n_baselines},), got shape {v.shape}")
        if not np.isfinite(v).all():
            raise ValueError(f"{name} must be finite, got {v!r}")
        return v

    def __repr__(self) -> str:
        return (f"StateSpaceWoofer(gain={self._gain:g}, rate_hz={self.rate_hz:g}, n_baselines={self.n_baselines}, "
                f"max_modes={self.max_modes})")
