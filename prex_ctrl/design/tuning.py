r"""Tuning of the woofer (fringe-tracker loop) and of its crossover with P-REx, with python-control.

The loop, one baseline, at the FT rate (``T = 1/rate_hz``)::

    x(t) ──(+)── r(t) ──[exposure mean]── r̄[n] ──(+ w[n])── e[n] ──[C(z)]── u[n]
            │-                                                                 │
            └──── c(t) ◄──[latency tau, zero-order hold]◄───────────────────────┘

``x`` is the OPD the woofer has to remove (the atmosphere, or with P-REx on, what P-REx
leaves: see :func:`woofer_input_psd`), ``c`` the delay-line correction, ``r = x - c`` the
residual OPD, ``w`` the FT noise (white, ``noise_rms_m`` per measurement) and ``C(z)`` the
:class:`~prex_ctrl.control.woofer.WooferController` law.

**Plant** (command ``u`` to measured mean correction ``c̄``). The FT measures the mean
of the residual over its exposure ``[nT, (n+1)T)``; the measurement of exposure ``n`` is
available ``tau`` after the exposure ends, the controller's ``u[n]`` is applied at once and
held. Writing ``tau = (m + alpha) T`` with ``m`` whole and ``0 <= alpha < 1``, exposure
``j`` sees ``u[j-2-m]`` for its first ``alpha T`` and ``u[j-1-m]`` for the rest, so exactly

.. math:: P(z) = z^{-(1+m)}\,\bigl((1 - \alpha) + \alpha z^{-1}\bigr),

the zero-order-hold equivalent of the continuous plant seen through the integrating
sensor. A latency of half a sample gives the familiar :math:`z^{-1}(1 + z^{-1})/2`; a whole
number of samples ``k`` gives the pure delay :math:`z^{-(1+k)}` (the exposure itself costs
one sample). The fractional part is therefore modelled exactly (a linear-interpolation
fractional delay, which for a held command and an averaging sensor is not an
approximation); ``fractional_latency="round_up"`` instead rounds ``tau`` up to the next
whole sample (conservative: more delay, smaller margins). The delay-line response is
ignored by default (it follows its command at once); ``actuator=`` takes a continuous-time
model of it (e.g. :func:`second_order_actuator`) and discretises it exactly with the
exposure averaging. Add every latency of the chain (FT read-out and processing,
controller, delay-line command latency) into ``latency_s``.

**Transfer functions**: open loop :math:`L = P C`, rejection (sensitivity)
:math:`S = 1/(1 + L)`, noise transfer :math:`N = L/(1 + L) = 1 - S`, from the FT noise to
the (exposure-mean) residual, up to the sign. Margins from ``control.stability_margins``.

**Residual** (:func:`residual_budget`): for a stationary ``x`` with one-sided PSD
:math:`X(f)` (m^2/Hz) and white FT noise of variance :math:`\sigma^2` (one-sided PSD
:math:`\sigma^2 / (f_s/2)` over ``0..f_s/2``), the time-averaged variance of the true
residual ``r(t)`` (what a plant on a fine clock measures) is, without approximation for the
default plant,

.. math::
   \sigma_r^2 = \int_0^\infty X(f)\,\mathrm{sinc}^2(fT)\,|R(f)|^2\,df
              + \int_0^\infty X(f)\,\bigl(1 - \mathrm{sinc}^2(fT)\bigr)\,df
              + \sigma^2 \sum_n h_{CS}[n]^2,

with :math:`R(f) = e^{2\pi i f\alpha T} - z^{-(1+m)} C S`, :math:`z = e^{2\pi i f T}`:
the variance of the residual averaged over windows on which the correction is constant,
plus the variance within them (which no FT-rate correction can touch). For
``alpha = 0``, :math:`R = S`. ``residual="exposure_mean"`` gives instead the residual
averaged over the FT exposures, :math:`\int X\,\mathrm{sinc}^2 |S|^2 + \sigma^2 \|N\|_2^2`
(the textbook :math:`|S|^2 X + |N|^2 W`). **Aliasing**: since :math:`z` is periodic in
:math:`f`, power above the FT Nyquist frequency enters through :math:`S` at its alias
frequency, i.e. it is *folded* (``aliasing="fold"``, default, exact). With
``aliasing="ignore"`` power above the Nyquist frequency counts in full in the residual, as
if the loop neither saw nor corrected it (not a bound either way: folded power can land
where :math:`|S| > 1`). With an ``actuator`` the true residual is
approximated by the exposure-mean one plus the within-exposure term of ``x``.

**Complementary split with P-REx** (:func:`crossover_highpass`): P-REx's command is
high-passed at the crossover :math:`f_c` at the AO rate and the woofer owns what is below,
so the two stages never integrate against each other. The woofer then sees
``x - H_hp p`` with ``p`` the P-REx estimate of the OPD.

**Tuner** (:func:`tune`): grid search over the gain (and the crossover when a P-REx error
model is given), refined by a bounded 1-D search over the gain, minimising the predicted
residual among the designs that are closed-loop stable with gain margin >= 2 and phase
margin >= 45 deg.

References: Perera et al. (2021, MNRAS, P-REx II) for the two-stage idea and the P-REx
error spectrum; Lacour et al. (2019, A&A 624, A99) for the GRAVITY fringe tracker; the
loop algebra is standard sampled-data control (e.g. Franklin, Powell & Workman, *Digital
Control of Dynamic Systems*, ch. 4 and 6).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import control
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import linalg, optimize

from prex_ctrl.validation import positive_finite
from prex_ctrl.control.woofer import WOOFER_KINDS, WooferController

__all__ = [
    "LoopModel",
    "LoopResponse",
    "ResidualBudget",
    "TuningResult",
    "NoAdmissibleDesignError",
    "exposure_plant",
    "second_order_actuator",
    "woofer_loop",
    "residual_budget",
    "predicted_residual_rms",
    "crossover_highpass",
    "highpass_response",
    "woofer_input_psd",
    "tune",
    "DEFAULT_GAINS",
    "DEFAULT_CROSSOVERS_HZ",
]

#: Gain grid of :func:`tune` when none is given (geometric, 1e-3 to 2).
DEFAULT_GAINS: NDArray[np.float64] = np.geomspace(1e-3, 2.0, 48)
#: Crossover grid of :func:`tune` when a P-REx error model is given, Hz (geometric, 0.02 to 20 Hz).
DEFAULT_CROSSOVERS_HZ: NDArray[np.float64] = np.geomspace(0.02, 20.0, 31)

_RESIDUALS = ("true", "exposure_mean")
_ALIASING = ("fold", "ignore")
_FRACTIONAL = ("exact", "round_up")
# A latency within this fraction of a sample of a whole number of samples counts as whole.
_WHOLE_TOL = 1e-9


class NoAdmissibleDesignError(ValueError):
    """No design on the search grid is stable with the required gain and phase margins."""


# ---------------------------------------------------------------------------------- checks


def _non_negative(value: object, name: str, unit: str) -> float:
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a finite number >= 0 {unit}, got {value!r}") from exc
    if not (math.isfinite(v) and v >= 0.0):
        raise ValueError(f"{name} must be a finite number >= 0 {unit}, got {value!r}")
    return v


def _choice(value: str, name: str, allowed: tuple[str, ...]) -> str:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
    return value


def _frequency_grid(f_hz: ArrayLike) -> NDArray[np.float64]:
    f = np.asarray(f_hz, dtype=float)
    if f.ndim != 1 or f.size < 2:
        raise ValueError(f"f_hz must be a 1-D array of at least 2 frequencies (Hz), got shape {f.shape}")
    if not np.isfinite(f).all() or f[0] < 0.0 or not (np.diff(f) > 0.0).all():
        raise ValueError("f_hz must be finite, >= 0 Hz and strictly increasing")
    return f


def _psd(psd: ArrayLike, n_f: int, name: str) -> NDArray[np.float64]:
    p = np.asarray(psd, dtype=float)
    if p.ndim < 1 or p.shape[-1] != n_f:
        raise ValueError(f"{name} must have shape (..., {n_f}) (one value per frequency of f_hz), "
                         f"got shape {p.shape}")
    if not np.isfinite(p).all() or (p < 0.0).any():
        raise ValueError(f"{name} must be finite and >= 0 (one-sided PSD, m^2/Hz)")
    return p


def _eval_tf(tf: control.TransferFunction, z: NDArray[np.complex128]) -> NDArray[np.complex128]:
    """Frequency response of a SISO transfer function at the complex points ``z``."""
    num, den = control.tfdata(tf)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.polyval(num[0][0], z) / np.polyval(den[0][0], z)


def _h2_squared(tf: control.TransferFunction) -> float:
    """Sum of the squared impulse response, ``||H||_2^2`` (inf when unstable), via a Lyapunov equation."""
    num, den = control.tfdata(tf)
    num_c, den_c = np.atleast_1d(np.asarray(num[0][0], dtype=float)), np.atleast_1d(np.asarray(den[0][0], dtype=float))
    if np.any(np.abs(np.roots(den_c)) >= 1.0 - 1e-12):
        return math.inf
    sys = control.ss(control.tf(num_c, den_c, tf.dt))
    a, b, c, d = (np.asarray(m, dtype=float) for m in (sys.A, sys.B, sys.C, sys.D))
    h2 = float((d @ d.T)[0, 0])
    if a.size:
        p = linalg.solve_discrete_lyapunov(a, b @ b.T)
        h2 += float((c @ p @ c.T)[0, 0])
    return h2


# ---------------------------------------------------------------------------------- plant
def second_order_actuator(bandwidth_hz: float, damping: float = 1.0 / math.sqrt(2.0)) -> control.TransferFunction:
    r"""Continuous-time delay-line servo :math:`\omega_n^2 / (s^2 + 2\zeta\omega_n s + \omega_n^2)`.

    :math:`\omega_n` is set so that the -3 dB point of :math:`|H|` is ``bandwidth_hz``
    (for :math:`\zeta = 1/\sqrt{2}` the two coincide), the convention of the plant's
    delay-line model. Unit DC gain.

    Parameters
    ----------
    bandwidth_hz : float
        -3 dB bandwidth, Hz.
    damping : float, default 1/sqrt(2)
        Damping ratio :math:`\zeta` > 0.
    """
    bw = positive_finite(bandwidth_hz, "bandwidth_hz", "Hz")
    zeta = positive_finite(damping, "damping", "(dimensionless)")
    q = 1.0 - 2.0 * zeta * zeta
    wn = 2.0 * math.pi * bw / math.sqrt(q + math.sqrt(q * q + 1.0))
    return control.tf([wn * wn], [1.0, 2.0 * zeta * wn, wn * wn], inputs="command", outputs="position",
                      name="delay_line")


def _split_latency(rate_hz: float, latency_s: float, fractional_latency: str) -> tuple[int, float]:
    samples = latency_s * rate_hz
    m = math.floor(samples + _WHOLE_TOL)
    alpha = samples - m
    if alpha <= _WHOLE_TOL:
        alpha = 0.0
    if fractional_latency == "round_up" and alpha > 0.0:
        m, alpha = m + 1, 0.0
    return int(m), float(alpha)


def _actuated_plant(actuator: control.LTI, dt: float, m: int, alpha: float) -> control.TransferFunction:
    """Exact discretisation of actuator + exposure mean + latency (held command switching at alpha T)."""
    sys = control.ss(actuator)
    if not sys.isctime() or sys.ninputs != 1 or sys.noutputs != 1:
        raise ValueError("actuator must be a continuous-time SISO system (command -> position, m/m)")
    a, b, c, d = (np.asarray(x, dtype=float) for x in (sys.A, sys.B, sys.C, sys.D))
    na = a.shape[0]
    if na and np.any(np.linalg.eigvals(a).real >= 0.0):
        raise ValueError("actuator must be asymptotically stable (all poles in the left half-plane)")
    # Augmented state [x; q] with q' = y: q over one exposure is the integral of the position.
    abar = np.zeros((na + 1, na + 1))
    abar[:na, :na] = a
    abar[na:, :na] = c
    bbar = np.vstack([b, d])

    def phi_gamma(h: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        big = np.zeros((na + 2, na + 2))
        big[:na + 1, :na + 1] = abar
        big[:na + 1, na + 1:] = bbar
        e = linalg.expm(big * h)
        return e[:na + 1, :na + 1], e[:na + 1, na + 1:]

    phi1, gam1 = phi_gamma(alpha * dt)          # first alpha T: previous command
    phi2, gam2 = phi_gamma((1.0 - alpha) * dt)  # rest of the exposure: new command
    embed = np.vstack([np.eye(na), np.zeros((1, na))])
    f = phi2 @ phi1 @ embed
    g_old = phi2 @ gam1
    g_new = gam2
    ad, cd = f[:na], f[na:] / dt
    bo, do = g_old[:na], g_old[na:] / dt
    bn, dn = g_new[:na], g_new[na:] / dt
    # State [x; v_old] with v_old[n+1] = v_new[n].
    a2 = np.block([[ad, bo], [np.zeros((1, na)), np.zeros((1, 1))]])
    b2 = np.vstack([bn, np.ones((1, 1))])
    c2 = np.hstack([cd, do])
    p = control.tf(control.ss(a2, b2, c2, dn, dt))
    p = control.minreal(p, tol=1e-10, verbose=False)
    return p * control.tf([1.0], [1.0] + [0.0] * (1 + m), dt)


def exposure_plant(
    rate_hz: float,
    latency_s: float,
    fractional_latency: Literal["exact", "round_up"] = "exact",
    actuator: control.LTI | None = None,
) -> control.TransferFunction:
    r"""Discrete plant of the FT loop: command ``u[n]`` to the exposure-mean correction, ``dt = 1/rate_hz``.

    .. math:: P(z) = z^{-(1+m)}\,\bigl((1 - \alpha) + \alpha z^{-1}\bigr),
              \qquad \tau = (m + \alpha)\,T

    (module docstring), or with ``actuator`` the exact discretisation of the actuator's
    response to the held, delayed command, averaged over each exposure.

    Parameters
    ----------
    rate_hz : float
        FT rate, Hz.
    latency_s : float
        Total latency from the end of an exposure to the correction being applied, s.
    fractional_latency : {"exact", "round_up"}
        Model the fractional part of ``latency_s * rate_hz`` exactly, or round up to whole samples.
    actuator : control.LTI or None
        Continuous-time SISO delay-line response (unit DC gain), or None for an ideal one.
    """
    rate = positive_finite(rate_hz, "rate_hz", "Hz")
    lat = _non_negative(latency_s, "latency_s", "s")
    _choice(fractional_latency, "fractional_latency", _FRACTIONAL)
    dt = 1.0 / rate
    m, alpha = _split_latency(rate, lat, fractional_latency)
    if actuator is not None:
        return _actuated_plant(actuator, dt, m, alpha)
    if alpha == 0.0:
        num, den = [1.0], [1.0] + [0.0] * (1 + m)
    else:
        num, den = [1.0 - alpha, alpha], [1.0] + [0.0] * (2 + m)
    return control.tf(num, den, dt, inputs="command", outputs="mean_correction", name="ft_plant")


# ---------------------------------------------------------------------------------- loop model
class LoopResponse(NamedTuple):
    """Frequency responses of a :class:`LoopModel` on a grid ``f_hz`` (Hz), complex, dimensionless.

    ``open_loop`` L, ``sensitivity`` S, ``noise_transfer`` N, ``true_rejection`` R (the
    rejection of the true, continuous residual; see :meth:`LoopModel.response`) and
    ``correction_transfer`` CS (FT noise to correction).
    """

    f_hz: NDArray[np.float64]
    open_loop: NDArray[np.complex128]
    sensitivity: NDArray[np.complex128]
    noise_transfer: NDArray[np.complex128]
    true_rejection: NDArray[np.complex128]
    correction_transfer: NDArray[np.complex128]


@dataclass(frozen=True)
class LoopModel:
    r"""The discrete-time woofer loop at the FT rate, ``dt = 1/rate_hz`` (build with :func:`woofer_loop`).

    Attributes
    ----------
    kind, gain, leak, integral_time_s
        The control law (:class:`~prex_ctrl.control.woofer.WooferController`).
    rate_hz, dt : float
        FT rate, Hz, and sample period, s.
    latency_s : float
        Latency from exposure end to applied correction, s.
    delay_whole, delay_fraction : int, float
        ``m`` and ``alpha`` of the modelled latency ``(m + alpha) T`` (after any rounding).
    has_actuator : bool
        Whether a delay-line response is modelled.
    controller, plant, open_loop, sensitivity, noise_transfer, correction_transfer : control.TransferFunction
        :math:`C`, :math:`P`, :math:`L = PC`, :math:`S = 1/(1+L)`, :math:`N = L/(1+L)`,
        :math:`CS = C/(1+L)` (FT noise to command), all with ``dt``.
    stable : bool
        All closed-loop poles strictly inside the unit circle.
    gain_margin : float
        Factor by which the gain can grow before instability (inf if the phase never
        reaches -180 deg; the smallest over all -180 deg crossings, the Nyquist frequency
        included). For an unstable loop, the smallest over the crossings.
    phase_margin_deg : float
        Smallest phase margin over the gain crossovers, deg.
    phase_crossover_hz, gain_crossover_hz : float
        Frequencies of those crossings, Hz (NaN when absent).
    rejection_bandwidth_hz : float
        First frequency where :math:`|S| = 1`: below it disturbances are attenuated, Hz.
    closed_loop_bandwidth_hz : float
        First frequency where :math:`|N|` falls below :math:`1/\sqrt 2` (-3 dB), Hz.
    noise_gain : float
        :math:`\|N\|_2^2`: fraction of the FT noise variance left in the exposure-mean residual.
    command_noise_gain : float
        :math:`\|CS\|_2^2`: fraction of the FT noise variance in the correction (and the
        true residual).
    """

    kind: str
    gain: float
    rate_hz: float
    latency_s: float
    delay_whole: int
    delay_fraction: float
    has_actuator: bool
    controller: control.TransferFunction = field(repr=False)
    plant: control.TransferFunction = field(repr=False)
    open_loop: control.TransferFunction = field(repr=False)
    sensitivity: control.TransferFunction = field(repr=False)
    noise_transfer: control.TransferFunction = field(repr=False)
    correction_transfer: control.TransferFunction = field(repr=False)
    stable: bool
    gain_margin: float
    phase_margin_deg: float
    phase_crossover_hz: float
    gain_crossover_hz: float
    rejection_bandwidth_hz: float
    closed_loop_bandwidth_hz: float
    noise_gain: float
    command_noise_gain: float
    leak: float | None = None
    integral_time_s: float | None = None

    @property
    def dt(self) -> float:
        """Sample period ``1/rate_hz``, s."""
        return 1.0 / self.rate_hz

    @property
    def nyquist_hz(self) -> float:
        """FT Nyquist frequency ``rate_hz / 2``, Hz."""
        return 0.5 * self.rate_hz

    def admissible(self, min_gain_margin: float = 2.0, min_phase_margin_deg: float = 45.0) -> bool:
        """Stable, with gain margin >= ``min_gain_margin`` and phase margin >= ``min_phase_margin_deg``."""
        return bool(self.stable and self.gain_margin >= min_gain_margin
                    and self.phase_margin_deg >= min_phase_margin_deg)

    def frequency_grid(self, n: int = 2000, f_min_hz: float | None = None) -> NDArray[np.float64]:
        """Log-spaced grid of ``n`` frequencies, Hz, from ``f_min_hz`` (default Nyquist / 1e4) to Nyquist."""
        if isinstance(n, bool) or int(n) != n or n < 2:
            raise ValueError(f"n must be an integer >= 2, got {n!r}")
        f_min = self.nyquist_hz * 1e-4 if f_min_hz is None else positive_finite(f_min_hz, "f_min_hz", "Hz")
        if f_min >= self.nyquist_hz:
            raise ValueError(f"f_min_hz must be below the Nyquist frequency {self.nyquist_hz:g} Hz, got {f_min_hz!r}")
        return np.geomspace(f_min, self.nyquist_hz, int(n))

    def response(self, f_hz: ArrayLike | None = None) -> LoopResponse:
        r"""Frequency responses at ``f_hz`` (Hz; default :meth:`frequency_grid`), ``z = exp(2 pi i f dt)``.

        ``true_rejection`` is :math:`R(f)` of the module docstring (the rejection of the
        true residual, including the fractional-latency phase; equal to :math:`S` when
        ``delay_fraction == 0`` or with an actuator).
        """
        f = self.frequency_grid() if f_hz is None else np.asarray(f_hz, dtype=float)
        z = np.exp(2j * np.pi * f * self.dt)
        s = _eval_tf(self.sensitivity, z)
        n = _eval_tf(self.noise_transfer, z)
        with np.errstate(divide="ignore", invalid="ignore"):
            ol = _eval_tf(self.open_loop, z)
        cs = _eval_tf(self.correction_transfer, z)
        if self.has_actuator or self.delay_fraction == 0.0:
            rej = s
        else:
            rej = np.exp(2j * np.pi * f * self.delay_fraction * self.dt) - z ** (-(1 + self.delay_whole)) * cs
        return LoopResponse(f, ol, s, n, rej, cs)


def _margins(open_loop: control.TransferFunction, dt: float, stable: bool) -> tuple[float, float, float, float]:
    """(gain margin, phase margin deg, phase-crossover Hz, gain-crossover Hz) with the Nyquist point checked.

    Uses ``control.stability_margins(method="poly")``, which misses a -180 deg crossing that falls exactly on the
    Nyquist frequency (e.g. ``g z^-1 / (1 - z^-1)``, whose phase is -180 deg only there);
    the response at ``z = -1`` is real, so it is added when negative.
    """
    with np.errstate(all="ignore"), warnings.catch_warnings():
        # It evaluates the response at every root it finds, z = 1 (the integrator's pole) included.
        warnings.simplefilter("ignore", RuntimeWarning)
        # The polynomial method is exact for these low-order loops; the 'best' default falls
        # back to a sampled-frequency estimate for small gains (|num| << |den|).
        gms, pms, _, w180, wc, _ = control.stability_margins(open_loop, returnall=True, method="poly")
    gms, pms = np.atleast_1d(np.asarray(gms, dtype=float)), np.atleast_1d(np.asarray(pms, dtype=float))
    w180, wc = np.atleast_1d(np.asarray(w180, dtype=float)), np.atleast_1d(np.asarray(wc, dtype=float))
    dc = w180 <= 0.0  # z = 1: an integrator's infinite DC gain, not a -180 deg crossing
    gms, w180 = gms[~dc], w180[~dc]
    l_nyq = complex(_eval_tf(open_loop, np.array([-1.0 + 0j]))[0])
    if math.isfinite(l_nyq.real) and l_nyq.real < 0.0:
        gms = np.append(gms, 1.0 / abs(l_nyq.real))
        w180 = np.append(w180, math.pi / dt)
    gm, w_gm = math.inf, math.nan
    candidates = np.flatnonzero(gms > 1.0) if stable else np.arange(gms.size)
    if candidates.size:
        i = candidates[np.argmin(gms[candidates])]
        gm, w_gm = float(gms[i]), float(w180[i])
    pm, w_pm = math.inf, math.nan
    if pms.size:
        i = int(np.argmin(pms))
        pm, w_pm = float(pms[i]), float(wc[i])
    return gm, pm, w_gm / (2.0 * math.pi), w_pm / (2.0 * math.pi)


def _first_crossing(f: NDArray[np.float64], values: NDArray[np.float64], level: float,
                    func, upward: bool) -> float:
    """First frequency where ``values`` crosses ``level`` (upward or downward), refined with brentq."""
    above = values >= level if upward else values < level
    if above[0]:
        return 0.0
    idx = np.flatnonzero(above)
    if not idx.size:
        return math.nan
    i = int(idx[0])
    try:
        return float(optimize.brentq(lambda x: func(x) - level, f[i - 1], f[i], xtol=1e-9 * f[i]))
    except ValueError:
        return float(f[i])


def woofer_loop(
    kind: Literal["integrator", "leaky_integrator", "pi"],
    gain: float,
    rate_hz: float,
    latency_s: float,
    *,
    leak: float | None = None,
    integral_time_s: float | None = None,
    fractional_latency: Literal["exact", "round_up"] = "exact",
    actuator: control.LTI | None = None,
) -> LoopModel:
    r"""The discrete FT loop of one baseline: plant, controller, transfer functions, margins, bandwidths.

    Parameters
    ----------
    kind : {"integrator", "leaky_integrator", "pi"}
        Control law (:class:`~prex_ctrl.control.woofer.WooferController`).
    gain : float
        Loop gain ``g`` > 0.
    rate_hz : float
        FT rate, Hz (``dt = 1/rate_hz``).
    latency_s : float
        Latency from the end of an exposure to the correction being applied, s (FT
        read-out and processing + controller + delay-line command latency).
    leak, integral_time_s : float or None
        Law parameters (leaky integrator, PI).
    fractional_latency : {"exact", "round_up"}, default "exact"
        See :func:`exposure_plant`.
    actuator : control.LTI or None
        Continuous-time delay-line response, or None for an ideal (instantaneous) one.

    Returns
    -------
    LoopModel
    """
    rate = positive_finite(rate_hz, "rate_hz", "Hz")
    lat = _non_negative(latency_s, "latency_s", "s")
    _choice(kind, "kind", WOOFER_KINDS)
    _choice(fractional_latency, "fractional_latency", _FRACTIONAL)
    ctrl = WooferController(kind, gain, rate, 1, leak=leak, integral_time_s=integral_time_s)
    c = ctrl.transfer_function()
    p = exposure_plant(rate, lat, fractional_latency, actuator)
    m, alpha = _split_latency(rate, lat, fractional_latency)
    dt = 1.0 / rate
    ol = control.series(c, p)
    s = control.feedback(control.tf([1.0], [1.0], dt), ol)
    n = control.feedback(ol, control.tf([1.0], [1.0], dt))
    cs = control.feedback(c, p)
    den = np.asarray(control.tfdata(s)[1][0][0], dtype=float)
    poles = np.roots(den)
    stable = bool(np.all(np.abs(poles) < 1.0 - 1e-12))
    gm, pm, f_gm, f_pm = _margins(ol, dt, stable)

    nyq = 0.5 * rate
    f = np.geomspace(nyq * 1e-6, nyq, 1200)
    z = np.exp(2j * np.pi * f * dt)

    def abs_s(x: float) -> float:
        return float(np.abs(_eval_tf(s, np.exp(2j * np.pi * np.array([x]) * dt)))[0])

    def abs_n(x: float) -> float:
        return float(np.abs(_eval_tf(n, np.exp(2j * np.pi * np.array([x]) * dt)))[0])

    f_rej = _first_crossing(f, np.abs(_eval_tf(s, z)), 1.0, abs_s, upward=True)
    f_cl = _first_crossing(f, np.abs(_eval_tf(n, z)), 1.0 / math.sqrt(2.0), abs_n, upward=False)
    return LoopModel(
        kind=kind, gain=ctrl.gain, rate_hz=rate, latency_s=lat, delay_whole=m,
        delay_fraction=alpha, has_actuator=actuator is not None,
        controller=c, plant=p, open_loop=ol, sensitivity=s, noise_transfer=n, correction_transfer=cs,
        stable=stable, gain_margin=gm, phase_margin_deg=pm, phase_crossover_hz=f_gm,
        gain_crossover_hz=f_pm, rejection_bandwidth_hz=f_rej, closed_loop_bandwidth_hz=f_cl,
        noise_gain=_h2_squared(n) if stable else math.inf,
        command_noise_gain=_h2_squared(cs) if stable else math.inf,
        leak=ctrl.leak, integral_time_s=ctrl.integral_time_s,
    )


# ---------------------------------------------------------------------------------- residual
@dataclass(frozen=True)
class ResidualBudget:
    """Predicted residual OPD variance by term, m^2 (arrays over any leading axes of the PSD).

    Attributes
    ----------
    servo_m2 : float or ndarray
        Disturbance left by the loop at the FT rate (temporal error, aliasing included).
    intra_exposure_m2 : float or ndarray
        Variation within one FT sample, which no FT-rate correction removes (0 for
        ``residual="exposure_mean"``).
    noise_m2 : float or ndarray
        FT noise propagated to the residual.
    """

    servo_m2: float | NDArray[np.float64]
    intra_exposure_m2: float | NDArray[np.float64]
    noise_m2: float | NDArray[np.float64]

    @property
    def total_m2(self) -> float | NDArray[np.float64]:
        """Total residual variance, m^2."""
        return self.servo_m2 + self.intra_exposure_m2 + self.noise_m2

    @property
    def rms_m(self) -> float | NDArray[np.float64]:
        """Total residual rms, m."""
        return np.sqrt(self.total_m2)


def _trapezoid(y: NDArray[np.float64], x: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.trapezoid(y, x, axis=-1)


def _budget_arrays(loop: LoopModel, f: NDArray[np.float64], psd: NDArray[np.float64],
                   noise_var: NDArray[np.float64] | float, residual: str, aliasing: str
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    resp = loop.response(f)
    sinc2 = np.sinc(f * loop.dt) ** 2
    if residual == "exposure_mean":
        rej2 = np.abs(resp.sensitivity) ** 2
        intra = np.zeros(psd.shape[:-1])
        noise_gain = loop.noise_gain
    else:
        rej2 = np.abs(resp.true_rejection) ** 2
        intra = _trapezoid(psd * (1.0 - sinc2), f)
        noise_gain = loop.noise_gain if loop.has_actuator else loop.command_noise_gain
    if aliasing == "ignore":
        rej2 = np.where(f > loop.nyquist_hz, 1.0, rej2)
    servo = _trapezoid(psd * (sinc2 * rej2), f)
    return servo, intra, np.broadcast_to(noise_var * noise_gain, servo.shape).astype(float)


def residual_budget(
    loop: LoopModel,
    f_hz: ArrayLike,
    opd_psd: ArrayLike,
    noise_rms_m: float | ArrayLike,
    *,
    residual: Literal["true", "exposure_mean"] = "true",
    aliasing: Literal["fold", "ignore"] = "fold",
) -> ResidualBudget:
    r"""Predicted residual OPD variance of the closed woofer loop, by term (module docstring).

    Parameters
    ----------
    loop : LoopModel
        The loop (:func:`woofer_loop`).
    f_hz : array_like, shape (n_f,)
        Frequency grid of the PSD, Hz, ascending from >= 0; it may extend above the FT
        Nyquist frequency (that power is folded or not, see ``aliasing``); the PSD is taken
        as 0 outside it. Integrals are trapezoidal on this grid.
    opd_psd : array_like, shape (..., n_f)
        One-sided PSD of the OPD the woofer must remove, m^2/Hz (e.g. per baseline).
    noise_rms_m : float or array_like
        FT noise per measurement, m rms (white; broadcast against the leading axes).
    residual : {"true", "exposure_mean"}, default "true"
        Time-averaged variance of the continuous residual, or of its FT-exposure means.
    aliasing : {"fold", "ignore"}, default "fold"
        Power above the FT Nyquist frequency folded through the loop (exact), or counted
        in full (unrejected; not conservative where the alias falls on :math:`|S| > 1`).

    Returns
    -------
    ResidualBudget
        Floats for a 1-D PSD, arrays over the leading axes otherwise.
    """
    if not isinstance(loop, LoopModel):
        raise ValueError(f"loop must be a LoopModel (see woofer_loop), got {type(loop).__name__}")
    f = _frequency_grid(f_hz)
    psd = _psd(opd_psd, f.size, "opd_psd")
    sigma = np.asarray(noise_rms_m, dtype=float)
    if not np.isfinite(sigma).all() or (sigma < 0.0).any():
        raise ValueError(f"noise_rms_m must be finite and >= 0 m, got {noise_rms_m!r}")
    try:
        np.broadcast_shapes(sigma.shape, psd.shape[:-1])
    except ValueError as exc:
        raise ValueError(f"noise_rms_m of shape {sigma.shape} does not broadcast against the PSD's "
                         f"leading shape {psd.shape[:-1]}") from exc
    _choice(residual, "residual", _RESIDUALS)
    _choice(aliasing, "aliasing", _ALIASING)
    servo, intra, noise = _budget_arrays(loop, f, psd, sigma**2, residual, aliasing)
    shape = np.broadcast_shapes(sigma.shape, psd.shape[:-1])
    out = [np.broadcast_to(x, shape) for x in (servo, intra, noise)]
    if not shape:
        return ResidualBudget(*(float(x) for x in out))
    return ResidualBudget(*(np.array(x) for x in out))


def predicted_residual_rms(
    loop: LoopModel,
    f_hz: ArrayLike,
    opd_psd: ArrayLike,
    noise_rms_m: float | ArrayLike,
    *,
    residual: Literal["true", "exposure_mean"] = "true",
    aliasing: Literal["fold", "ignore"] = "fold",
) -> float | NDArray[np.float64]:
    r"""Predicted residual OPD rms of the closed woofer loop, m.

    .. math:: \sigma_r^2 = \int X\,\mathrm{sinc}^2(fT)\,|R|^2\,df
              + \int X\,(1 - \mathrm{sinc}^2(fT))\,df + \sigma^2\,\|CS\|_2^2

    for ``residual="true"`` and :math:`\int X\,\mathrm{sinc}^2 |S|^2 + \sigma^2 \|N\|_2^2`
    for ``"exposure_mean"``, where :math:`\sigma^2 \|N\|_2^2 = \int_0^{f_s/2} |N|^2
    \sigma^2/(f_s/2)\,df` is the white FT noise through the noise transfer. Same
    parameters as :func:`residual_budget`; the PSD above the FT Nyquist frequency is
    folded by default (``aliasing``).
    """
    return residual_budget(loop, f_hz, opd_psd, noise_rms_m, residual=residual, aliasing=aliasing).rms_m


# ---------------------------------------------------------------------------------- split with P-REx
def _crossover_pole(crossover_hz: float, ao_rate_hz: float) -> float:
    return math.exp(-2.0 * math.pi * crossover_hz / ao_rate_hz)


def crossover_highpass(crossover_hz: float, ao_rate_hz: float) -> control.TransferFunction:
    r"""First-order high-pass applied to P-REx's command at the AO rate, ``dt = 1/ao_rate_hz``.

    .. math:: H_{hp}(z) = a\,\frac{1 - z^{-1}}{1 - a z^{-1}}, \qquad a = e^{-2\pi f_c / f_{AO}},

    i.e. ``y[n] = a (y[n-1] + p[n] - p[n-1])``: zero DC gain, gain ``2a/(1+a)`` ~ 1 at the
    AO Nyquist frequency, -3 dB close to ``f_c`` for ``f_c << f_AO`` (pole matched to the
    analogue :math:`s/(s + 2\pi f_c)`). Its complement :math:`1 - H_{hp} = (1 - a)/(1 - a
    z^{-1})` is a unit-DC-gain one-pole low-pass: what the woofer owns. The tweeter must
    implement exactly this recursion for the tuning to hold.

    Parameters
    ----------
    crossover_hz : float
        Crossover ``f_c`` > 0, Hz.
    ao_rate_hz : float
        AO frame rate (the tweeter's rate), Hz.
    """
    fc = positive_finite(crossover_hz, "crossover_hz", "Hz")
    rate = positive_finite(ao_rate_hz, "ao_rate_hz", "Hz")
    a = _crossover_pole(fc, rate)
    return control.tf([a, -a], [1.0, -a], 1.0 / rate, inputs="prex_opd", outputs="tweeter_opd",
                      name="crossover_highpass")


def highpass_response(f_hz: ArrayLike, crossover_hz: float, ao_rate_hz: float) -> NDArray[np.complex128]:
    """Frequency response of :func:`crossover_highpass` at ``f_hz`` (Hz).

    ``crossover_hz = 0`` gives 1 (P-REx not filtered) and ``crossover_hz = inf`` gives 0
    (P-REx off); both limits are accepted here.
    """
    f = np.asarray(f_hz, dtype=float)
    fc = float(crossover_hz)
    rate = positive_finite(ao_rate_hz, "ao_rate_hz", "Hz")
    if math.isnan(fc) or fc < 0.0:
        raise ValueError(f"crossover_hz must be >= 0 Hz (0: no high-pass, inf: P-REx off), got {crossover_hz!r}")
    if fc == 0.0:
        return np.ones(f.shape, dtype=complex)
    if math.isinf(fc):
        return np.zeros(f.shape, dtype=complex)
    a = _crossover_pole(fc, rate)
    zi = np.exp(-2j * np.pi * f / rate)
    return a * (1.0 - zi) / (1.0 - a * zi)


def woofer_input_psd(
    f_hz: ArrayLike,
    opd_psd: ArrayLike,
    prex_error_psd: ArrayLike | None = None,
    crossover_hz: float = 0.0,
    ao_rate_hz: float = 500.0,
    *,
    prex_psd: ArrayLike | None = None,
    cross_psd: ArrayLike | None = None,
) -> NDArray[np.float64]:
    r"""PSD of what the woofer sees with P-REx high-passed at ``crossover_hz``: ``x - H_hp p``, m^2/Hz.

    With ``p = x - eps`` the P-REx estimate (``eps`` its error, the PSD ``prex_error_psd``
    of true OPD minus P-REx OPD: a drift at low frequency and excess power above its
    turnover, ~3 Hz in the paper),

    .. math:: \Phi = |1 - H_{hp}|^2\,\Phi_x + |H_{hp}|^2\,\Phi_\epsilon

    assuming the error uncorrelated with the OPD (an approximation: a wind-speed error,
    for one, gives an error proportional to the OPD). Given the P-REx estimate's PSD
    ``prex_psd`` and the cross-spectrum ``cross_psd`` = ``scipy.signal.csd(opd, prex)``
    (:math:`E[X^* P]`), the exact form is used instead:

    .. math:: \Phi = \Phi_x + |H_{hp}|^2\,\Phi_p - 2\,\mathrm{Re}(H_{hp}\,\Phi_{xp}).

    The spectra must be those of the command P-REx really applies (its latency included).

    Parameters
    ----------
    f_hz : array_like, shape (n_f,)
        Frequencies, Hz.
    opd_psd : array_like, shape (..., n_f)
        One-sided PSD of the OPD, m^2/Hz.
    prex_error_psd : array_like or None, shape (..., n_f)
        One-sided PSD of OPD minus P-REx OPD, m^2/Hz.
    crossover_hz : float, default 0
        Crossover ``f_c``, Hz (0: P-REx unfiltered; inf: P-REx off).
    ao_rate_hz : float, default 500
        AO frame rate at which the high-pass runs, Hz.
    prex_psd, cross_psd : array_like or None, shape (..., n_f)
        PSD of the P-REx estimate (m^2/Hz) and its complex cross-spectrum with the OPD.
    """
    f = _frequency_grid(f_hz)
    x = _psd(opd_psd, f.size, "opd_psd")
    h = highpass_response(f, crossover_hz, ao_rate_hz)
    if cross_psd is not None or prex_psd is not None:
        if cross_psd is None or prex_psd is None:
            raise ValueError("prex_psd and cross_psd must be given together")
        pp = _psd(prex_psd, f.size, "prex_psd")
        xp = np.asarray(cross_psd, dtype=complex)
        if xp.shape[-1:] != (f.size,) or not np.isfinite(xp).all():
            raise ValueError(f"cross_psd must be finite with shape (..., {f.size}), got shape {xp.shape}")
        out = x + np.abs(h) ** 2 * pp - 2.0 * np.real(h * xp)
        return np.maximum(out, 0.0)
    if prex_error_psd is None:
        if float(crossover_hz) == math.inf:
            return x.copy()
        raise ValueError("prex_error_psd (or prex_psd and cross_psd) is required unless crossover_hz is inf")
    e = _psd(prex_error_psd, f.size, "prex_error_psd")
    return np.abs(1.0 - h) ** 2 * x + np.abs(h) ** 2 * e


# ---------------------------------------------------------------------------------- tuner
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

    Returns
    -------
    TuningResult

    Raises
    ------
    NoAdmissibleDesignError
        (a ValueError) when no gain of the grid is admissible.
    """
    f = _frequency_grid(f_hz)
    x = _psd(opd_psd, f.size, "opd_psd")
    sigma = np.asarray(noise_rms_m, dtype=float)
    if not np.isfinite(sigma).all() or (sigma < 0.0).any():
        raise ValueError(f"noise_rms_m must be finite and >= 0 m, got {noise_rms_m!r}")
    try:
        lead = np.broadcast_shapes(sigma.shape, x.shape[:-1])
    except ValueError as exc:
        raise ValueError(f"noise_rms_m of shape {sigma.shape} does not broadcast against the PSD's "
                         f"leading shape {x.shape[:-1]}") from exc
    positive_finite(rate_hz, "rate_hz", "Hz")
    _non_negative(latency_s, "latency_s", "s")
    _choice(kind, "kind", WOOFER_KINDS)
    _choice(residual, "residual", _RESIDUALS)
    _choice(aliasing, "aliasing", _ALIASING)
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
        servo, intra, noise = _budget_arrays(loop, f, inputs, noise_var, residual, aliasing)
        total = servo + intra + noise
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
    budget = residual_budget(best_loop, f, inputs[best_j], sigma, residual=residual, aliasing=aliasing)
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
