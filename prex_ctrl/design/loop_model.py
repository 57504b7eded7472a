r"""The woofer (fringe-tracker) loop of one baseline at the FT rate: plant, transfer functions, margins.

The loop, one baseline, at the FT rate (``T = 1/rate_hz``)::

    x(t) ──(+)── r(t) ──[exposure mean]── r̄[n] ──(+ w[n])── e[n] ──[C(z)]── u[n]
            │-                                                                 │
            └──── c(t) ◄──[latency tau, zero-order hold]◄───────────────────────┘

``x`` is the OPD the woofer has to remove (the atmosphere, or with P-REx on, what P-REx
leaves: see :func:`prex_ctrl.design.residual_budget.woofer_input_psd`), ``c`` the
delay-line correction, ``r = x - c`` the residual OPD, ``w`` the FT noise (white,
``noise_rms_m`` per measurement) and ``C(z)`` the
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
the (exposure-mean) residual, up to the sign, and :math:`CS = C/(1 + L)` from the FT noise
to the correction. The rejection of the true, continuous residual is

.. math:: R(f) = e^{2\pi i f\alpha T} - z^{-(1+m)}\,C S, \qquad z = e^{2\pi i f T}

(:math:`R = S` for ``alpha = 0``; :mod:`prex_ctrl.design.residual_budget` integrates it).
Margins from ``control.stability_margins``.

References: Lacour et al. (2019, A&A 624, A99) for the GRAVITY fringe tracker; the loop
algebra is standard sampled-data control (e.g. Franklin, Powell & Workman, *Digital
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

from prex_ctrl.control.woofer import WOOFER_KINDS, WooferController
from prex_ctrl.design.arguments import check_choice
from prex_ctrl.validation import non_negative_finite, positive_finite

__all__ = [
    "LoopModel",
    "LoopResponse",
    "FRACTIONAL_LATENCIES",
    "exposure_plant",
    "second_order_actuator",
    "woofer_loop",
]

#: Models of the fractional part of the latency (:func:`exposure_plant`).
FRACTIONAL_LATENCIES: tuple[str, ...] = ("exact", "round_up")
# A latency within this fraction of a sample of a whole number of samples counts as whole.
_WHOLE_TOL = 1e-9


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
    lat = non_negative_finite(latency_s, "latency_s", "s")
    check_choice(fractional_latency, "fractional_latency", FRACTIONAL_LATENCIES)
    dt = 1.0 / rate
    m, alpha = _split_latency(rate, lat, fractional_latency)
    if actuator is not None:
        return _actuated_plant(actuator, dt, m, alpha)
    if alpha == 0.0:
        num, den = [1.0], [1.0] + [0.0] * (1 + m)
    else:
        num, den = [1.0 - alpha, alpha], [1.0] + [0.0] * (2 + m)
    return control.tf(num, den, dt, inputs="command", outputs="mean_correction", name="ft_plant")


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

    @property
    def ramp_error_s(self) -> float:
        r"""The loop's velocity-error constant, s: a steady OPD drift ``v`` (m/s) leaves a constant
        residual ``v * ramp_error_s`` (m).

        :math:`\lim_{f\to 0} |R(f)| / (2\pi f)` (:meth:`response`), evaluated at
        :math:`f = 10^{-7}` of the Nyquist frequency, where :math:`R \propto f` for a loop with
        integral action; for the integrator with a pure delay it is ``dt / gain``. A loop without
        integral action (leaky) has :math:`R(0) \ne 0` and no finite constant: inf.
        """
        f0 = 1e-7 * self.nyquist_hz
        r = np.abs(self.response(np.array([f0, 2.0 * f0])).true_rejection)
        if not self.stable or r[1] > 2.0 * r[0] * (1.0 + 1e-3) or r[1] < 2.0 * r[0] * (1.0 - 1e-3):
            return math.inf  # not proportional to f near 0: no integral action
        return float(r[0] / (2.0 * math.pi * f0))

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
    lat = non_negative_finite(latency_s, "latency_s", "s")
    check_choice(kind, "kind", WOOFER_KINDS)
    check_choice(fractional_latency, "fractional_latency", FRACTIONAL_LATENCIES)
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
