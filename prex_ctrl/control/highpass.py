r"""The crossover high-pass of the P-REx tweeter: its pole, its coefficients and its response.

P-REx's command is high-passed at the crossover :math:`f_c`, at the AO rate
(``dt = 1/ao_rate_hz``), and the fringe-tracker woofer owns what is below, so the two
stages never integrate against each other:

.. math:: H_{hp}(z) = a\,\frac{1 - z^{-1}}{1 - a z^{-1}}, \qquad a = e^{-2\pi f_c / f_{AO}},

i.e. ``y[n] = a (y[n-1] + p[n] - p[n-1])``. Its complement
:math:`1 - H_{hp} = (1 - a)/(1 - a z^{-1})` is the unit-DC-gain one-pole low-pass the woofer
is tuned to own. The tweeter (:class:`prex_ctrl.control.tweeter.Tweeter`) runs this
recursion and the loop design (:mod:`prex_ctrl.design`) models it; both take the pole and
the coefficients from here, so the tuned split is the one applied.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from prex_ctrl.validation import positive_finite

if TYPE_CHECKING:
    import control

__all__ = ["crossover_pole", "highpass_coefficients", "crossover_highpass", "highpass_response"]


def crossover_pole(crossover_hz: float, ao_rate_hz: float) -> float:
    r"""Pole :math:`a = e^{-2\pi f_c / f_{AO}}` of the crossover high-pass (dimensionless).

    The pole of the analogue :math:`s/(s + 2\pi f_c)` mapped by :math:`z = e^{sT}`; ``f_c = 0``
    gives ``a = 1`` (no high-pass).

    Parameters
    ----------
    crossover_hz : float
        Crossover ``f_c`` >= 0, Hz.
    ao_rate_hz : float
        AO frame rate ``f_AO`` > 0, Hz.
    """
    return math.exp(-2.0 * math.pi * crossover_hz / ao_rate_hz)


def highpass_coefficients(crossover_hz: float, ao_rate_hz: float
                          ) -> tuple[tuple[float, float], tuple[float, float]]:
    r"""Coefficients ``(b, a)`` of :math:`H_{hp}` in powers of :math:`z^{-1}` (``scipy.signal.lfilter`` order).

    ``b = (a, -a)``, ``a = (1, -a)`` with ``a`` the :func:`crossover_pole`:
    ``y[n] = a y[n-1] + a p[n] - a p[n-1]``.

    Parameters
    ----------
    crossover_hz : float
        Crossover ``f_c`` >= 0, Hz.
    ao_rate_hz : float
        AO frame rate, Hz.
    """
    pole = crossover_pole(crossover_hz, ao_rate_hz)
    return (pole, -pole), (1.0, -pole)


def crossover_highpass(crossover_hz: float, ao_rate_hz: float) -> control.TransferFunction:
    r"""First-order high-pass applied to P-REx's command at the AO rate, ``dt = 1/ao_rate_hz``.

    .. math:: H_{hp}(z) = a\,\frac{1 - z^{-1}}{1 - a z^{-1}}, \qquad a = e^{-2\pi f_c / f_{AO}},

    (:func:`highpass_coefficients`): zero DC gain, gain ``2a/(1+a)`` ~ 1 at the AO Nyquist
    frequency, -3 dB close to ``f_c`` for ``f_c << f_AO`` (pole matched to the analogue
    :math:`s/(s + 2\pi f_c)`). Its complement :math:`1 - H_{hp} = (1 - a)/(1 - a z^{-1})` is
    a unit-DC-gain one-pole low-pass: what the woofer owns.

    Parameters
    ----------
    crossover_hz : float
        Crossover ``f_c`` > 0, Hz.
    ao_rate_hz : float
        AO frame rate (the tweeter's rate), Hz.
    """
    fc = positive_finite(crossover_hz, "crossover_hz", "Hz")
    rate = positive_finite(ao_rate_hz, "ao_rate_hz", "Hz")
    num, den = highpass_coefficients(fc, rate)
    import control  # python-control loads matplotlib: only the loop design needs it, not the tweeter

    # Same length in z^-1 and z: (a - a z^-1)/(1 - a z^-1) = (a z - a)/(z - a).
    return control.tf(list(num), list(den), 1.0 / rate, inputs="prex_opd", outputs="tweeter_opd",
                      name="crossover_highpass")


def highpass_response(f_hz: ArrayLike, crossover_hz: float, ao_rate_hz: float) -> NDArray[np.complex128]:
    r"""Frequency response of :func:`crossover_highpass` at ``f_hz`` (Hz), complex, dimensionless.

    .. math:: H_{hp}(f) = \frac{b_0 + b_1 z^{-1}}{1 + a_1 z^{-1}}, \qquad z = e^{2\pi i f / f_{AO}},

    with the :func:`highpass_coefficients`. ``crossover_hz = 0`` gives 1 (P-REx not
    filtered) and ``crossover_hz = inf`` gives 0 (P-REx off); both limits are accepted here.
    """
    f = np.asarray(f_hz, dtype=float)
    rate = positive_finite(ao_rate_hz, "ao_rate_hz", "Hz")
    fc = float(crossover_hz)
    if math.isnan(fc) or fc < 0.0:
        raise ValueError(f"crossover_hz must be >= 0 Hz (0: no high-pass, inf: P-REx off), got {crossover_hz!r}")
    if fc == 0.0:
        return np.ones(f.shape, dtype=complex)
    if math.isinf(fc):
        return np.zeros(f.shape, dtype=complex)
    (b0, b1), (_, a1) = highpass_coefficients(fc, rate)
    zi = np.exp(-2j * np.pi * f / rate)
    return (b0 + b1 * zi) / (1.0 + a1 * zi)
