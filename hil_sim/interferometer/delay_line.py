"""Two-stage optical delay line: a long-stroke carriage carrying a short-stroke piezo.

The ESO VLTI delay lines are cat's-eye carriages on 66 m rails, driven by linear
motors over a 60 m stroke, with a piezo translator under the cat's-eye tertiary
mirror for the fine optical path, positioned under laser metrology (ESO, "VLTI
Delay Lines", Paranal subsystem pages; ESO press release 11/98). This module models
both stages as sampled second-order servos on the simulation clock, with a pure
command latency, stroke stops and a slew limit.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import signal

from hil_sim.clocked_model import ClockedModel
from hil_sim.random_streams import child_rng
from hil_sim.validation import positive_finite

__all__ = ["DelayLine"]

# Readback noise is drawn in blocks: one standard_normal call per _NOISE_BLOCK ticks.
_NOISE_BLOCK = 1024


def _whole_ticks(value_s: float, dt_s: float, name: str) -> int:
    """Number of ticks in ``value_s``; ValueError unless it is a whole number (>= 0)."""
    if not math.isfinite(value_s) or value_s < 0.0:
        raise ValueError(f"{name} must be finite and >= 0 s, got {value_s!r}")
    ticks = value_s / dt_s
    n = round(ticks)
    if abs(ticks - n) > 1e-6:
        raise ValueError(
            f"{name} must be a whole number of clock ticks (dt_s = {dt_s!r} s), got {value_s!r} s "
            f"= {ticks:.6g} ticks"
        )
    return int(n)


def _natural_frequency_rad_s(bandwidth_hz: float, damping: float) -> float:
    """Natural frequency of wn^2/(s^2 + 2 zeta wn s + wn^2) whose -3 dB point is ``bandwidth_hz``.

    |H(j w)|^2 = 1/2 at w = wn sqrt(1 - 2 zeta^2 + sqrt((1 - 2 zeta^2)^2 + 1)); for
    zeta = 1/sqrt(2) (Butterworth) the bandwidth is the natural frequency.
    """
    q = 1.0 - 2.0 * damping * damping
    return 2.0 * math.pi * bandwidth_hz / math.sqrt(q + math.sqrt(q * q + 1.0))


def _zoh_second_order(wn_rad_s: float, damping: float, dt_s: float) -> tuple[float, ...]:
    """Exact (zero-order-hold) discretisation of the position servo wn^2/(s^2 + 2 zeta wn s + wn^2).

    State x = [position, velocity]; returns (a11, a12, a21, a22, b1, b2) of
    x[k+1] = A x[k] + B u[k], as plain floats for fast scalar stepping.
    """
    a = np.array([[0.0, 1.0], [-wn_rad_s**2, -2.0 * damping * wn_rad_s]])
    b = np.array([[0.0], [wn_rad_s**2]])
    ad, bd, _, _, _ = signal.cont2discrete((a, b, np.array([[1.0, 0.0]]), np.zeros((1, 1))), dt_s, "zoh")
    return (float(ad[0, 0]), float(ad[0, 1]), float(ad[1, 0]), float(ad[1, 1]),
            float(bd[0, 0]), float(bd[1, 0]))


class DelayLine(ClockedModel):
    r"""One delay line: latency, carriage (long stroke, slow) + piezo (short stroke, fast).

    Positions are optical path delay (OPD) in metres, zero at mid-stroke. The commanded
    setpoint ``u`` is held between ``command`` calls and reaches the servos after a pure
    latency of ``L = latency_s / dt_s`` ticks. Each tick then

    1. the carriage follows ``u`` through :math:`H_c(s) = \omega_c^2/(s^2 + 2\zeta_c\omega_c s + \omega_c^2)`,
       its displacement per tick limited to ``slew_rate_m_s * dt_s`` and its position to
       ``+-carriage_stroke_m``;
    2. the piezo follows the remaining error ``u - c`` through the same form with
       :math:`\omega_p, \zeta_p`, its position limited to ``+-piezo_stroke_m`` and to whatever
       keeps the *total* within the slew limit;
    3. the actual position is ``x = c + p``.

    In steady state ``c = u`` and ``p = 0``: the carriage offloads the piezo back to
    mid-stroke, at the carriage's bandwidth. For small signals the transfer from command
    to position is :math:`z^{-L}[1 - (1 - H_p)(1 - H_c)] \approx z^{-L} H_p` well above
    the carriage band. Both servos are discretised exactly (zero-order hold on the input,
    ``scipy.signal.cont2discrete``), so a command issued at ``t`` leaves the position
    untouched up to ``t + latency_s`` and first moves it at ``t + latency_s + dt_s``.

    Limits, enforced after the dynamics on every tick and for any command sequence:

    - ``|position_m| <= carriage_stroke_m + piezo_stroke_m`` (``stroke_m``);
    - ``|position_m[k+1] - position_m[k]| <= slew_rate_m_s * dt_s`` (total OPD rate);
    - ``|carriage| <= carriage_stroke_m``, ``|piezo| <= piezo_stroke_m``.

    Setpoints beyond ``stroke_m`` are accepted and clipped to it (a software end stop);
    non-finite setpoints raise ValueError. When a limit clips a stage, that stage's
    velocity state is reset to the motion actually made (anti-windup), so the servo
    resumes from a consistent state when the limit releases.

    Parameters
    ----------
    dt_s : float
        Clock tick, s.
    latency_s : float, default 1e-3
        Pure delay from ``command`` to the servo input, s; a whole number of ticks.
        Assumed: command transport plus one local-control-unit cycle, ~1 ms.
    piezo_bandwidth_hz : float, default 200.0
        -3 dB bandwidth of the piezo servo (continuous model), Hz. Assumed: typical of a
        loaded piezo-mirror stage; fast enough for fringe tracking at 1 kHz.
    piezo_damping : float, default 1/sqrt(2)
        Damping ratio of the piezo servo, in (0, 10]; 1/sqrt(2) makes the bandwidth equal
        the natural frequency (maximally flat).
    piezo_stroke_m : float, default 30e-6
        Half-range of the piezo, m of OPD (travel +-30 um). Assumed: a few tens of um is
        the usual range of a piezo translator, i.e. ~10^2 fringes at 2.2 um, ample for
        atmospheric piston (a few um rms) while the carriage handles sidereal motion.
    carriage_bandwidth_hz : float, default 5.0
        -3 dB bandwidth of the carriage servo, Hz. Assumed (5-10 Hz for a linear-motor
        carriage of tens of kg).
    carriage_damping : float, default 1/sqrt(2)
        Damping ratio of the carriage servo, in (0, 10].
    carriage_stroke_m : float, default 30.0
        Half-range of the carriage, m of OPD: +-30 m, the 60 m stroke of the VLTI delay
        lines (ESO) counted as OPD. The cat's eye is double-pass, so the real 60 m of
        travel gives up to 120 m of OPD; +-30 m is the conservative reading.
    slew_rate_m_s : float, default 0.5
        Limit on the OPD rate of the whole line, m/s. Assumed: order of the carriage's
        maximum speed; the sidereal OPD rate is <= Omega_E * B ~ 1 cm/s at B = 130 m.
    readback_noise_m : float, default 0.0
        rms of the white metrology noise added by ``readback_m``, m; one draw per tick.
        The VLTI metrology positions the line to a few nm.
    rng : numpy.random.Generator or int or None
        Parent of this line's own random stream (only used for readback noise). None
        draws fresh OS entropy (not reproducible).

    Notes
    -----
    Not modelled: the linear motor's force/acceleration limit and current saturation,
    carriage and rail resonances, wheel and rail irregularities, piezo hysteresis and
    creep, the variable-curvature mirror and pupil re-imaging, metrology wavelength and
    refractive-index errors or fringe-counting glitches, tunnel seeing, thermal drift,
    quantisation, and latency jitter of the command link. The two servos are idealised
    as linear second-order responses to the setpoint, not the real nested controllers.
    """

    def __init__(
        self,
        dt_s: float,
        latency_s: float = 1e-3,
        piezo_bandwidth_hz: float = 200.0,
        piezo_damping: float = 1.0 / math.sqrt(2.0),
        piezo_stroke_m: float = 30e-6,
        carriage_bandwidth_hz: float = 5.0,
        carriage_damping: float = 1.0 / math.sqrt(2.0),
        carriage_stroke_m: float = 30.0,
        slew_rate_m_s: float = 0.5,
        readback_noise_m: float = 0.0,
        rng: np.random.Generator | int | None = None,
    ) -> None:
        self._dt = positive_finite(dt_s, "dt_s", "s")
        nyquist_hz = 0.5 / self._dt
        for name, bw in (("piezo_bandwidth_hz", piezo_bandwidth_hz),
                         ("carriage_bandwidth_hz", carriage_bandwidth_hz)):
            bw = float(bw)
            if not (math.isfinite(bw) and 0.0 < bw < nyquist_hz):
                raise ValueError(f"{name} must be in (0, {nyquist_hz:g}) Hz (below Nyquist), got {bw!r}")
        for name, zeta in (("piezo_damping", piezo_damping), ("carriage_damping", carriage_damping)):
            zeta = float(zeta)
            if not (math.isfinite(zeta) and 0.0 < zeta <= 10.0):
                raise ValueError(f"{name} must be in (0, 10], got {zeta!r}")
        if float(carriage_bandwidth_hz) > float(piezo_bandwidth_hz):
            raise ValueError(
                f"carriage_bandwidth_hz ({carriage_bandwidth_hz!r}) must not exceed "
                f"piezo_bandwidth_hz ({piezo_bandwidth_hz!r}): the piezo is the fast stage"
            )
        self._latency_ticks = _whole_ticks(float(latency_s), self._dt, "latency_s")
        self._piezo_stroke = positive_finite(piezo_stroke_m, "piezo_stroke_m", "m")
        self._carriage_stroke = positive_finite(carriage_stroke_m, "carriage_stroke_m", "m")
        self._slew = positive_finite(slew_rate_m_s, "slew_rate_m_s", "m/s")
        noise = float(readback_noise_m)
        if not (math.isfinite(noise) and noise >= 0.0):
            raise ValueError(f"readback_noise_m must be finite and >= 0 m, got {readback_noise_m!r}")
        self._noise_rms = noise

        self.piezo_bandwidth_hz = float(piezo_bandwidth_hz)
        self.piezo_damping = float(piezo_damping)
        self.carriage_bandwidth_hz = float(carriage_bandwidth_hz)
        self.carriage_damping = float(carriage_damping)
        self._stroke = self._carriage_stroke + self._piezo_stroke
        self._slew_tick = self._slew * self._dt
        self._inv_dt = 1.0 / self._dt
        self._piezo_ss = _zoh_second_order(
            _natural_frequency_rad_s(self.piezo_bandwidth_hz, self.piezo_damping), self.piezo_damping, self._dt)
        self._carriage_ss = _zoh_second_order(
            _natural_frequency_rad_s(self.carriage_bandwidth_hz, self.carriage_damping),
            self.carriage_damping, self._dt)

        self._rng = child_rng(rng)
        self._rng_state0 = self._rng.bit_generator.state
        self.reset()

    # ----------------------------------------------------------------- contract
    def reset(self) -> None:
        """Back to t = 0: both stages at rest at mid-stroke, setpoint 0, latency line
        filled with 0, readback-noise stream rewound."""
        self._tick = 0
        self._cmd = 0.0
        self._line = [0.0] * self._latency_ticks
        self._head = 0
        self._c = self._cv = 0.0  # carriage position, velocity
        self._p = self._pv = 0.0  # piezo position, velocity
        self._x = 0.0
        self._rng.bit_generator.state = self._rng_state0
        self._noise_block = self._draw_noise()
        self._noise_index = 0



    def command(self, setpoint_m: float) -> None:
        """Set the commanded absolute OPD position, m (held until the next call).

        It enters the latency line at the next ``step``. Values beyond ``+-stroke_m`` are
        clipped to the travel; NaN or infinite values raise ValueError.
        """
        u = float(setpoint_m)
        if not math.isfinite(u):
            raise ValueError(f"setpoint_m must be finite, got {setpoint_m!r}")
        s = self._stroke
        self._cmd = s if u > s else (-s if u < -s else u)

    def step(self) -> None:
        """Advance one tick: latency line, carriage, piezo, then the hard limits."""
        # Latency: the setpoint commanded L ticks ago drives this tick.
        if self._latency_ticks:
            i = self._head
            u = self._line[i]
            self._line[i] = self._cmd
            i += 1
            self._head = 0 if i == self._latency_ticks else i
        else:
            u = self._cmd
        inv_dt = self._inv_dt
        s = self._slew_tick
        x0 = self._x

        # Carriage: second-order servo on u, rate- then stroke-limited.
        a11, a12, a21, a22, b1, b2 = self._carriage_ss
        c0, v0 = self._c, self._cv
        c = a11 * c0 + a12 * v0 + b1 * u
        cv = a21 * c0 + a22 * v0 + b2 * u
        lim = self._carriage_stroke
        clipped = False
        if c > c0 + s:
            c, clipped = c0 + s, True
        elif c < c0 - s:
            c, clipped = c0 - s, True
        if c > lim:
            c, clipped = lim, True
        elif c < -lim:
            c, clipped = -lim, True
        if clipped:  # anti-windup: velocity = the motion actually made
            cv = (c - c0) * inv_dt

        # Piezo: second-order servo on the carriage's error, within its stroke and
        # within what keeps the total OPD rate under the slew limit.
        a11, a12, a21, a22, b1, b2 = self._piezo_ss
        p0, w0 = self._p, self._pv
        r = u - c
        p = a11 * p0 + a12 * w0 + b1 * r
        pv = a21 * p0 + a22 * w0 + b2 * r
        lim = self._piezo_stroke
        hi = x0 + s - c
        lo = x0 - s - c
        if lim < hi:
            hi = lim
        if -lim > lo:
            lo = -lim
        if p > hi:
            p = hi
            pv = (p - p0) * inv_dt
        elif p < lo:
            p = lo
            pv = (p - p0) * inv_dt

        # Hard limits on the actual output (guards against rounding only: the stage
        # limits above already imply them).
        x = c + p
        if x > x0 + s:
            x = x0 + s
        elif x < x0 - s:
            x = x0 - s
        if x > self._stroke:
            x = self._stroke
        elif x < -self._stroke:
            x = -self._stroke

        self._c, self._cv, self._p, self._pv, self._x = c, cv, p, pv, x
        self._tick += 1
        if self._noise_rms:
            self._noise_index += 1
            if self._noise_index == _NOISE_BLOCK:
                self._noise_block = self._draw_noise()
                self._noise_index = 0


    # ------------------------------------------------------------------ outputs
    @property
    def position_m(self) -> float:
        """True actual OPD of the line, carriage + piezo, m."""
        return self._x

    def readback_m(self) -> float:
        """Metrology readback, m: actual position + white noise of ``readback_noise_m`` rms.

        The noise sample is fixed within a tick, so repeated reads agree until ``step``.
        """
        if self._noise_rms:
            return self._x + self._noise_rms * float(self._noise_block[self._noise_index])
        return self._x

    @property
    def carriage_position_m(self) -> float:
        """Carriage contribution to the OPD, m."""
        return self._c

    @property
    def piezo_position_m(self) -> float:
        """Piezo contribution to the OPD, m (0 = mid-stroke)."""
        return self._p

    @property
    def setpoint_m(self) -> float:
        """Latest commanded setpoint after clipping to the travel, m."""
        return self._cmd

    # ------------------------------------------------------------- configuration

    @property
    def latency_s(self) -> float:
        """Command latency, s."""
        return self._latency_ticks * self._dt

    @property
    def latency_ticks(self) -> int:
        """Command latency, ticks."""
        return self._latency_ticks

    @property
    def stroke_m(self) -> float:
        """Half-range of the actual position, m: ``carriage_stroke_m + piezo_stroke_m``."""
        return self._stroke

    @property
    def piezo_stroke_m(self) -> float:
        """Half-range of the piezo, m."""
        return self._piezo_stroke

    @property
    def carriage_stroke_m(self) -> float:
        """Half-range of the carriage, m."""
        return self._carriage_stroke

    @property
    def slew_rate_m_s(self) -> float:
        """Limit on the OPD rate of the whole line, m/s."""
        return self._slew

    @property
    def readback_noise_m(self) -> float:
        """rms of the metrology readback noise, m."""
        return self._noise_rms

    def _draw_noise(self) -> np.ndarray:
        if not self._noise_rms:
            return np.zeros(1)
        return self._rng.standard_normal(_NOISE_BLOCK)
