r"""The predicted residual OPD of the closed woofer loop, by term, and the woofer's input with P-REx.

**Residual** (:func:`residual_budget`): for a stationary ``x`` with one-sided PSD
:math:`X(f)` (m^2/Hz) and white FT noise of variance :math:`\sigma^2` (one-sided PSD
:math:`\sigma^2 / (f_s/2)` over ``0..f_s/2``), the time-averaged variance of the true
residual ``r(t)`` (what a plant on a fine clock measures) is, without approximation for the
default plant (:mod:`prex_ctrl.design.loop_model`),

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

**Drift** (``drift_m_s``): the PSD of a finite record holds its fluctuations, not its mean
rate :math:`v = (x_{\rm end} - x_{\rm start}) / T_{\rm rec}` (a ramp has no stationary
spectrum), yet a loop with integral action leaves a ramp a constant lag, which the residual's
rms over the record counts in full (its mean is not removed):

.. math:: \sigma_{\rm drift}^2 = (v\,K_v)^2, \qquad K_v = \lim_{f\to 0} |R(f)| / (2\pi f)

(:attr:`~prex_ctrl.design.loop_model.LoopModel.ramp_error_s`; ``T / g`` for the integrator).
Atmospheric piston drifts by ~1 um/s over a few seconds: at ``g = 0.17`` and 1 kHz that is
~6 nm of lag, and the record's spectrum must then also keep its lowest frequencies (see
``prex_ctrl.hil.in_process.tune_from_open_loop``).

**Complementary split with P-REx** (:func:`woofer_input_psd`): P-REx's command is
high-passed at the crossover :math:`f_c` at the AO rate
(:func:`prex_ctrl.control.highpass.crossover_highpass`) and the woofer owns what is below,
so the two stages never integrate against each other. The woofer then sees
``x - H_hp p`` with ``p`` the P-REx estimate of the OPD.

References: Perera et al. (2021, MNRAS, P-REx II) for the two-stage idea and the P-REx
error spectrum.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from prex_ctrl.control.highpass import highpass_response
from prex_ctrl.design.arguments import check_choice, check_frequency_grid, check_psd
from prex_ctrl.design.loop_model import LoopModel

__all__ = [
    "ResidualBudget",
    "RESIDUALS",
    "ALIASING_MODES",
    "residual_budget",
    "residual_terms",
    "drift_term",
    "predicted_residual_rms",
    "woofer_input_psd",
]

#: Residuals :func:`residual_budget` can predict: of the continuous OPD, or of its FT-exposure means.
RESIDUALS: tuple[str, ...] = ("true", "exposure_mean")
#: Treatments of the power above the FT Nyquist frequency: folded through the loop, or counted in full.
ALIASING_MODES: tuple[str, ...] = ("fold", "ignore")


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
    drift_m2 : float or ndarray
        The constant lag a steady drift leaves (module docstring, "Drift"); 0 without one.
    """

    servo_m2: float | NDArray[np.float64]
    intra_exposure_m2: float | NDArray[np.float64]
    noise_m2: float | NDArray[np.float64]
    drift_m2: float | NDArray[np.float64] = 0.0

    @property
    def total_m2(self) -> float | NDArray[np.float64]:
        """Total residual variance, m^2."""
        return self.servo_m2 + self.intra_exposure_m2 + self.noise_m2 + self.drift_m2

    @property
    def rms_m(self) -> float | NDArray[np.float64]:
        """Total residual rms, m."""
        return np.sqrt(self.total_m2)


def _trapezoid(y: NDArray[np.float64], x: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.trapezoid(y, x, axis=-1)


def residual_terms(loop: LoopModel, f: NDArray[np.float64], psd: NDArray[np.float64],
                   noise_var: NDArray[np.float64] | float, residual: str, aliasing: str
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    r"""The three terms of :func:`residual_budget` (servo, intra-exposure, noise), m^2, unchecked.

    ``psd`` has shape ``(..., n_f)`` on the grid ``f`` (Hz) and ``noise_var`` (m^2) broadcasts
    against its leading axes; the arguments are taken as already checked (the tuner calls
    this once per candidate design on the same spectra).
    """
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


def drift_term(loop: LoopModel, drift_m_s: float | ArrayLike | None, shape: tuple[int, ...] = ()
               ) -> float | NDArray[np.float64]:
    """The drift's lag variance :math:`(v K_v)^2`, m^2 (module docstring, "Drift"); 0 for None.

    Raises
    ------
    ValueError
        If ``drift_m_s`` is not finite or does not broadcast against ``shape``.
    """
    if drift_m_s is None:
        return 0.0
    v = np.asarray(drift_m_s, dtype=float)
    if not np.isfinite(v).all():
        raise ValueError(f"drift_m_s must be finite (m/s), got {drift_m_s!r}")
    try:
        np.broadcast_shapes(v.shape, shape)
    except ValueError as exc:
        raise ValueError(f"drift_m_s of shape {v.shape} does not broadcast against the PSD's "
                         f"leading shape {shape}") from exc
    k = loop.ramp_error_s
    if not math.isfinite(k):
        return np.where(v == 0.0, 0.0, math.inf) if v.ndim else (0.0 if v == 0.0 else math.inf)
    return (v * k) ** 2


def residual_budget(
    loop: LoopModel,
    f_hz: ArrayLike,
    opd_psd: ArrayLike,
    noise_rms_m: float | ArrayLike,
    *,
    residual: Literal["true", "exposure_mean"] = "true",
    aliasing: Literal["fold", "ignore"] = "fold",
    drift_m_s: float | ArrayLike | None = None,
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
    drift_m_s : float or array_like, optional
        Mean OPD rate of the record the PSD was taken on, m/s (broadcast against the leading
        axes): adds the lag it leaves (``drift_m2``, module docstring). None: no drift term.

    Returns
    -------
    ResidualBudget
        Floats for a 1-D PSD, arrays over the leading axes otherwise.
    """
    if not isinstance(loop, LoopModel):
        raise ValueError(f"loop must be a LoopModel (see woofer_loop), got {type(loop).__name__}")
    f = check_frequency_grid(f_hz)
    psd = check_psd(opd_psd, f.size, "opd_psd")
    sigma = np.asarray(noise_rms_m, dtype=float)
    if not np.isfinite(sigma).all() or (sigma < 0.0).any():
        raise ValueError(f"noise_rms_m must be finite and >= 0 m, got {noise_rms_m!r}")
    try:
        np.broadcast_shapes(sigma.shape, psd.shape[:-1])
    except ValueError as exc:
        raise ValueError(f"noise_rms_m of shape {sigma.shape} does not broadcast against the PSD's "
                         f"leading shape {psd.shape[:-1]}") from exc
    check_choice(residual, "residual", RESIDUALS)
    check_choice(aliasing, "aliasing", ALIASING_MODES)
    servo, intra, noise = residual_terms(loop, f, psd, sigma**2, residual, aliasing)
    drift = drift_term(loop, drift_m_s, psd.shape[:-1])
    shape = np.broadcast_shapes(sigma.shape, psd.shape[:-1], np.shape(drift))
    out = [np.broadcast_to(x, shape) for x in (servo, intra, noise, drift)]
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
    f = check_frequency_grid(f_hz)
    x = check_psd(opd_psd, f.size, "opd_psd")
    h = highpass_response(f, crossover_hz, ao_rate_hz)
    if cross_psd is not None or prex_psd is not None:
        if cross_psd is None or prex_psd is None:
            raise ValueError("prex_psd and cross_psd must be given together")
        pp = check_psd(prex_psd, f.size, "prex_psd")
        xp = np.asarray(cross_psd, dtype=complex)
        if xp.shape[-1:] != (f.size,) or not np.isfinite(xp).all():
            raise ValueError(f"cross_psd must be finite with shape (..., {f.size}), got shape {xp.shape}")
        out = x + np.abs(h) ** 2 * pp - 2.0 * np.real(h * xp)
        return np.maximum(out, 0.0)
    if prex_error_psd is None:
        if float(crossover_hz) == math.inf:
            return x.copy()
        raise ValueError("prex_error_psd (or prex_psd and cross_psd) is required unless crossover_hz is inf")
    e = check_psd(prex_error_psd, f.size, "prex_error_psd")
    return np.abs(1.0 - h) ** 2 * x + np.abs(h) ** 2 * e
