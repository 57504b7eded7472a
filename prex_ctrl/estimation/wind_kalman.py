"""Kalman filter on the P-REx wind estimates, with innovation gating and layer-change detection.

P-REx is cumulative (Perera et al. 2021, sec. 2): the piston increment
``dP = -(tip vx + tilt vy) dt`` integrates every error of the wind, so noise in the
estimates becomes drift in the OPD. The covariance-map fit (paper sec. 3) gives a wind every
~0.1-1 s with an uncertainty; this filter smooths those estimates, rejects isolated
outliers (e.g. a secondary layer's peak winning one fit) and follows genuine changes of the
dominant layer, which the paper's CIAO data show happen during a night (sec. 3.2).

Model (filterpy ``KalmanFilter``), with time in seconds and variable update intervals ``dt``:

- ``drift=False``: state ``(vx, vy)`` in m/s, a random walk,
  ``x[k+1] = x[k] + w``, ``Q = q dt I``, with ``q`` in (m/s)^2 per second.
- ``drift=True``: state ``(vx, vy, ax, ay)``, the wind with a linear trend (m/s^2),
  ``F = [[I, dt I], [0, I]]``, and white noise of density ``q`` on the wind and ``q_a``
  ((m/s^2)^2 per second) on its trend:
  ``Q = [[q dt + q_a dt^3/3, q_a dt^2/2], [q_a dt^2/2, q_a dt]]`` per axis.

Measurement: ``z = (vx, vy)``, ``H = [I, 0]``, ``R`` the fit's 2x2 covariance.

Gating: the squared Mahalanobis distance of the innovation, ``d2 = y^T S^-1 y`` with
``y = z - H x``, ``S = H P H^T + R``, is chi-square with 2 degrees of freedom for a
consistent measurement; measurements with ``d2`` above the ``gate_probability`` quantile
(default 99.7 %, ``d2 > 11.6``) are rejected and leave the state as predicted. When
``n_consecutive`` measurements in a row are rejected and are consistent with one another
(a fresh filter started on the first passes the others through the same gate), they are
taken as a new layer: the filter is re-initialised on them and ``layer_change`` is set.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import KalmanFilter
from numpy.typing import ArrayLike, NDArray
from scipy.stats import chi2

from prex_ctrl.validation import integer_at_least, non_negative_finite, positive_finite

__all__ = ["WindState", "WindKalman", "process_noise_from_variability", "wind_direction_deg"]


def process_noise_from_variability(rms_change_m_s: float, over_s: float) -> float:
    """Random-walk process noise ``q = sigma^2 / tau``, (m/s)^2 per second.

    A random walk of density ``q`` changes by ``sqrt(q tau)`` rms over ``tau`` seconds, so an
    expected wind variability of ``rms_change_m_s`` over ``over_s`` gives ``q``. For instance
    0.5 m/s over 60 s gives q = 4.2e-3 (m/s)^2/s.
    """
    s = non_negative_finite(rms_change_m_s, "rms_change_m_s", "m/s")
    t = positive_finite(over_s, "over_s", "s")
    return s * s / t


def wind_direction_deg(vx: float, vy: float) -> float:
    """Direction of ``(vx, vy)`` in degrees counter-clockwise from +x, in [0, 360) (``docs/conventions.md``)."""
    d = math.degrees(math.atan2(vy, vx)) % 360.0
    return 0.0 if d >= 360.0 else d  # -tiny % 360 rounds to 360.0


@dataclass(frozen=True)
class WindState:
    """Filtered wind after one update (WFS axes).

    Attributes
    ----------
    vx, vy : float
        Wind velocity, m/s.
    speed : float
        ``hypot(vx, vy)``, m/s.
    direction_deg : float
        Degrees counter-clockwise from +x, in [0, 360).
    covariance : ndarray, shape (2, 2)
        Covariance of ``(vx, vy)``, (m/s)^2.
    accepted : bool
        Whether this measurement entered the state (initialisation, gate passed, or the
        re-initialisation of a layer change).
    rejected_count : int
        Measurements that failed the gate since the last :meth:`WindKalman.reset`
        (including those later used for a layer change).
    layer_change : bool
        The filter re-initialised on this and the previous rejected measurements.
    time_s : float
        Time of the state, s.
    mahalanobis : float
        Mahalanobis distance ``sqrt(d2)`` of this measurement's innovation (NaN at
        initialisation or when no measurement was made).
    consecutive_rejected : int
        Rejections in a row, up to and including this measurement (0 once accepted).
    """

    vx: float
    vy: float
    speed: float
    direction_deg: float
    covariance: NDArray[np.float64] = field(repr=False)
    accepted: bool
    rejected_count: int
    layer_change: bool
    time_s: float
    mahalanobis: float = math.nan
    consecutive_rejected: int = 0

    @property
    def speed_err(self) -> float:
        """1-sigma speed uncertainty (linearised along the wind), m/s."""
        if self.speed == 0.0:
            return math.sqrt(0.5 * float(np.trace(self.covariance)))
        u = np.array([self.vx, self.vy]) / self.speed
        return math.sqrt(max(float(u @ self.covariance @ u), 0.0))

    @property
    def direction_err_deg(self) -> float:
        """1-sigma direction uncertainty (linearised across the wind), degrees."""
        if self.speed == 0.0:
            return 180.0
        n = np.array([-self.vy, self.vx]) / self.speed
        return math.degrees(math.sqrt(max(float(n @ self.covariance @ n), 0.0)) / self.speed)


class WindKalman:
    """Kalman filter on wind estimates with chi-square gating and layer-change re-initialisation.

    Parameters
    ----------
    process_noise : float
        Random-walk density ``q`` of the wind, (m/s)^2 per second (see
        :func:`process_noise_from_variability`). Default 4e-3: ~0.5 m/s rms over a minute.
    drift : bool
        Also estimate a linear trend ``(ax, ay)`` of the wind, m/s^2.
    drift_process_noise : float
        Density ``q_a`` of the trend's random walk, (m/s^2)^2 per second (``drift=True``).
    initial_drift_sigma : float
        Prior 1-sigma of the trend at (re-)initialisation, m/s^2 (``drift=True``).
    gate_probability : float
        Chi-square (2 dof) quantile of the innovation gate, in (0, 1); default 0.997.
    n_consecutive : int
        Consecutive, mutually consistent rejections that make a layer change (>= 1).

    Notes
    -----
    Time must not go backwards between updates; equal times are allowed (``dt = 0``).
    """

    def __init__(
        self,
        process_noise: float = 4e-3,
        *,
        drift: bool = False,
        drift_process_noise: float = 1e-6,
        initial_drift_sigma: float = 0.01,
        gate_probability: float = 0.997,
        n_consecutive: int = 3,
    ) -> None:
        for name, value in (
            ("process_noise", process_noise),
            ("drift_process_noise", drift_process_noise),
            ("initial_drift_sigma", initial_drift_sigma),
        ):
            if not (isinstance(value, (int, float, np.floating, np.integer)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite non-negative number, got {value!r}")
        if not (0.0 < float(gate_probability) < 1.0):
            raise ValueError(f"gate_probability must be in (0, 1), got {gate_probability!r}")
        integer_at_least(n_consecutive, "n_consecutive", 1)
        self._q = float(process_noise)
        self._drift = bool(drift)
        self._qa = float(drift_process_noise)
        self._sigma_a0 = float(initial_drift_sigma)
        self._gate_probability = float(gate_probability)
        self._gate_d2 = float(chi2.ppf(self._gate_probability, df=2))
        self._n_consecutive = int(n_consecutive)
        self._dim = 4 if self._drift else 2
        self._H = np.zeros((2, self._dim))
        self._H[:, :2] = np.eye(2)
        self.reset()

    # ------------------------------------------------------------------ properties
    @property
    def is_initialised(self) -> bool:
        """Whether a first measurement has set the state."""
        return self._kf is not None

    @property
    def drift(self) -> bool:
        """Whether the state includes the wind's linear trend."""
        return self._drift

    @property
    def gate_d2(self) -> float:
        """Squared Mahalanobis threshold of the gate (chi-square 2 dof quantile)."""
        return self._gate_d2

    @property
    def n_consecutive(self) -> int:
        """Consecutive consistent rejections that make a layer change."""
        return self._n_consecutive

    @property
    def rejected_count(self) -> int:
        """Measurements rejected by the gate since :meth:`reset`."""
        return self._rejected

    @property
    def layer_changes(self) -> int:
        """Layer changes (re-initialisations) since :meth:`reset`."""
        return self._layer_changes

    @property
    def state(self) -> WindState | None:
        """The state returned by the last :meth:`update` (None before the first)."""
        return self._last

    @property
    def time_s(self) -> float:
        """Time of the filter's state, s (NaN before the first update)."""
        return self._t

    def age_s(self, now_s: float) -> float:
        """Seconds since the last accepted measurement (staleness); inf before the first."""
        now = float(now_s)
        if not math.isfinite(now):
            raise ValueError(f"now_s must be a finite time in s, got {now_s!r}")
        if self._kf is None:
            return math.inf
        return now - self._t_accepted

    def reset(self) -> None:
        """Forget the state, the rejection buffer and the counters."""
        self._kf: KalmanFilter | None = None
        self._t = math.nan
        self._t_accepted = math.nan
        self._pending: deque[tuple[NDArray[np.float64], NDArray[np.float64], float]] = deque(
            maxlen=self._n_consecutive
        )
        self._rejected = 0
        self._layer_changes = 0
        self._last: WindState | None = None

    # ------------------------------------------------------------------ model
    def _transition(self, dt: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        i2 = np.eye(2)
        if not self._drift:
            return i2.copy(), self._q * dt * i2
        f = np.eye(4)
        f[:2, 2:] = dt * i2
        qa = self._qa
        q = np.block(
            [
                [(self._q * dt + qa * dt**3 / 3.0) * i2, (qa * dt**2 / 2.0) * i2],
                [(qa * dt**2 / 2.0) * i2, (qa * dt) * i2],
            ]
        )
        return f, q

    def _new_filter(self, z: NDArray[np.float64], r: NDArray[np.float64]) -> KalmanFilter:
        kf = KalmanFilter(dim_x=self._dim, dim_z=2)
        kf.H = self._H.copy()
        kf.x = np.zeros((self._dim, 1))
        kf.x[:2, 0] = z
        kf.P = np.zeros((self._dim, self._dim))
        kf.P[:2, :2] = r
        if self._drift:
            kf.P[2:, 2:] = self._sigma_a0**2 * np.eye(2)
        kf.R = r.copy()
        return kf

    def _predict(self, kf: KalmanFilter, dt: float) -> None:
        if dt > 0.0:
            f, q = self._transition(dt)
            kf.predict(F=f, Q=q)

    def _innovation_d2(self, kf: KalmanFilter, z: NDArray[np.float64], r: NDArray[np.float64]) -> float:
        y = z - (self._H @ kf.x)[:, 0]
        s = self._H @ kf.P @ self._H.T + r
        return float(y @ np.linalg.solve(s, y))

    def _consistent_restart(self) -> KalmanFilter | None:
        # A fresh filter on the oldest pending measurement must pass all the others through
        # the same gate: a new layer, not scattered outliers.
        (z0, r0, t0), *rest = self._pending
        kf = self._new_filter(z0, r0)
        t = t0
        for z, r, tk in rest:
            self._predict(kf, tk - t)
            t = tk
            if self._innovation_d2(kf, z, r) > self._gate_d2:
                return None
            kf.update(z, R=r)
        return kf

    # ------------------------------------------------------------------ validation
    @staticmethod
    def _measurement_cov(cov: ArrayLike) -> NDArray[np.float64]:
        try:
            c = np.asarray(cov, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError("cov must be a 2x2 covariance ((m/s)^2) or (sigma_vx, sigma_vy) (m/s)") from exc
        if c.shape == (2,) or c.shape == ():
            sig = np.broadcast_to(c, (2,))
            if not (np.all(np.isfinite(sig)) and np.all(sig > 0)):
                raise ValueError(f"cov as (sigma_vx, sigma_vy) must be positive and finite (m/s), got {sig.tolist()}")
            return np.diag(sig**2)
        if c.shape != (2, 2):
            raise ValueError(
                f"cov must be a 2x2 covariance ((m/s)^2) or (sigma_vx, sigma_vy) (m/s), got shape {c.shape}"
            )
        if not np.all(np.isfinite(c)):
            raise ValueError("cov must be finite")
        c = 0.5 * (c + c.T)
        if not (c[0, 0] > 0 and c[1, 1] > 0 and np.linalg.det(c) > 0):
            raise ValueError(f"cov must be symmetric positive definite, got {c.tolist()}")
        return c

    def _make_state(
        self, accepted: bool, layer_change: bool, d2: float, consecutive: int, kf: KalmanFilter | None = None,
        time_s: float | None = None,
    ) -> WindState:
        kf = self._kf if kf is None else kf
        vx, vy = float(kf.x[0, 0]), float(kf.x[1, 0])
        return WindState(
            vx=vx,
            vy=vy,
            speed=math.hypot(vx, vy),
            direction_deg=wind_direction_deg(vx, vy),
            covariance=np.array(kf.P[:2, :2], dtype=np.float64, copy=True),
            accepted=accepted,
            rejected_count=self._rejected,
            layer_change=layer_change,
            time_s=self._t if time_s is None else time_s,
            mahalanobis=math.sqrt(d2) if math.isfinite(d2) else math.nan,
            consecutive_rejected=consecutive,
        )

    # ------------------------------------------------------------------ public
    def update(self, vx: float, vy: float, cov: ArrayLike, time_s: float) -> WindState:
        """Predict to ``time_s``, gate the measurement ``(vx, vy)`` and update.

        Parameters
        ----------
        vx, vy : float
            Measured wind velocity (the covariance-map fit), m/s.
        cov : array_like, shape (2, 2) or (2,) or ()
            The fit's uncertainty: a covariance in (m/s)^2, or (sigma_vx, sigma_vy) in m/s
            (a scalar for both).
        time_s : float
            Time of the measurement, s; not earlier than the previous update.

        Returns
        -------
        WindState
            The state at ``time_s``. A rejected measurement leaves it as predicted from the
            previous one (``accepted=False``).

        Raises
        ------
        ValueError
            On non-finite ``vx``/``vy``/``time_s``, a bad ``cov``, or time going backwards.
        """
        try:
            z = np.array([float(vx), float(vy)])
        except (TypeError, ValueError) as exc:
            raise ValueError(f"vx and vy must be real numbers (m/s), got {vx!r}, {vy!r}") from exc
        if not math.isfinite(z[0]):
            raise ValueError(f"vx must be a finite wind velocity in m/s, got {vx!r}")
        if not math.isfinite(z[1]):
            raise ValueError(f"vy must be a finite wind velocity in m/s, got {vy!r}")
        r = self._measurement_cov(cov)
        try:
            t = float(time_s)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"time_s must be a finite time in s, got {time_s!r}") from exc
        if not math.isfinite(t):
            raise ValueError(f"time_s must be a finite time in s, got {time_s!r}")

        if self._kf is None:
            self._kf = self._new_filter(z, r)
            self._t = self._t_accepted = t
            self._last = self._make_state(True, False, math.nan, 0)
            return self._last
        if t < self._t:
            raise ValueError(f"time_s must not go backwards: {t!r} < previous {self._t!r} s")

        self._predict(self._kf, t - self._t)
        self._t = t
        d2 = self._innovation_d2(self._kf, z, r)
        if d2 <= self._gate_d2:
            self._kf.update(z, R=r)
            self._pending.clear()
            self._t_accepted = t
            self._last = self._make_state(True, False, d2, 0)
            return self._last

        self._rejected += 1
        self._pending.append((z, r, t))
        consecutive = len(self._pending)
        if consecutive == self._n_consecutive:
            restarted = self._consistent_restart()
            if restarted is not None:
                self._kf = restarted
                self._pending.clear()
                self._t_accepted = t
                self._layer_changes += 1
                self._last = self._make_state(True, True, d2, 0)
                return self._last
        self._last = self._make_state(False, False, d2, consecutive)
        return self._last

    def predict_state(self, time_s: float) -> WindState:
        """The state extrapolated to ``time_s`` without a measurement (the filter is unchanged).

        With ``drift=True`` this follows the estimated trend; otherwise only the covariance
        grows. Useful to command the wind between fits.
        """
        if self._kf is None:
            raise ValueError("the filter is not initialised: call update() first")
        t = float(time_s)
        if not math.isfinite(t) or t < self._t:
            raise ValueError(f"time_s must be finite and not before the state's time {self._t!r} s, got {time_s!r}")
        kf = KalmanFilter(dim_x=self._dim, dim_z=2)
        kf.x = self._kf.x.copy()
        kf.P = self._kf.P.copy()
        self._predict(kf, t - self._t)
        return self._make_state(False, False, math.nan, len(self._pending), kf=kf, time_s=t)
