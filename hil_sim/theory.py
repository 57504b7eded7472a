"""Analytic von Karman turbulence theory: spectra, structure functions, aperture averages.

Reference formulas for checking the simulated plant (``hil_sim``) and for the
controller's expectations. Everything here is pure numpy/scipy on arrays.

Conventions
-----------
- Spatial frequencies ``k`` are in **cycles per metre** (not rad/m).
- ``r0_m`` is the Fried parameter **at 500 nm**; the phase spectrum and every
  ``*_phase_*`` quantity are phases in rad at 500 nm.
- OPD = phase * lambda / (2 pi) with lambda = 500 nm (:func:`phase_to_opd_m`),
  which is achromatic; functions named ``*_opd_*`` return OPD quantities (m, m^2, m^2/Hz).
- Aperture averages are integrals over ``|k|`` on a dense logarithmic grid
  (1e-5 to 1e2 cycles/m, ~1e6 points, trapezoid rule): adaptive quadrature is
  unreliable on the oscillating Bessel terms.

References
----------
- von Karman spectrum with the 0.023 r0^(-5/3) constant: e.g. Sasiela, "Electromagnetic
  Wave Propagation in Turbulence" (1994); the same spectrum as aotools' ``ft_phase_screen``.
- von Karman structure function closed form: e.g. Conan, "Mean-square residual
  wave front error ... with a von Karman spectrum", JOSA A 25, 526 (2008).
- Single-aperture piston PSD: Conan, Rousset & Madec, JOSA A 12, 1559 (1995).
"""
from __future__ import annotations

from functools import lru_cache
from typing import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import special

__all__ = [
    "REFERENCE_WAVELENGTH_M",
    "von_karman_phase_psd",
    "structure_function_kolmogorov",
    "structure_function_von_karman",
    "structure_function_from_psd",
    "aperture_filter",
    "phase_to_opd_m",
    "opd_to_phase_rad",
    "piston_variance",
    "piston_opd_variance_m2",
    "differential_piston_variance",
    "differential_piston_opd_variance_m2",
    "gtilt_variance_one_axis",
    "frozen_flow_temporal_psd",
    "single_aperture_piston_psd_opd",
    "piston_psd_high_frequency_trend",
]

#: Wavelength at which r0 and all phases are given (m).
REFERENCE_WAVELENGTH_M = 500e-9

# The exact constant is (Gamma(11/6)^2 / (2 pi^(11/3))) (24/5 Gamma(6/5))^(5/6) = 0.022896;
# 0.023 is the customary rounding (and aotools'), so integrals of the PSD come out
# 0.46 % above the closed-form structure function, which uses the exact value.
_PSD_CONSTANT = 0.023

# Closed-form von Karman structure function constant (theory.md):
# c = 2^(1/6) Gamma(11/6) / pi^(8/3) * (24/5 Gamma(6/5))^(5/6)
_VK_SF_CONSTANT = (
    2.0 ** (1.0 / 6.0)
    * special.gamma(11.0 / 6.0)
    / np.pi ** (8.0 / 3.0)
    * (24.0 / 5.0 * special.gamma(6.0 / 5.0)) ** (5.0 / 6.0)
)
_VK_SF_ASYMPTOTE = special.gamma(5.0 / 6.0) / 2.0 ** (1.0 / 6.0)

_K_MIN = 1e-5  # cycles/m
_K_MAX = 1e2  # cycles/m
_N_GRID = 1_000_001


def _check_positive(name: str, value: float, allow_inf: bool = False) -> float:
    value = float(value)
    if not (value > 0.0) or (np.isinf(value) and not allow_inf) or np.isnan(value):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return value


@lru_cache(maxsize=1)
def _log_grid() -> NDArray[np.float64]:
    """Dense logarithmic |k| grid (cycles/m) for the aperture integrals."""
    grid = np.logspace(np.log10(_K_MIN), np.log10(_K_MAX), _N_GRID)
    grid.flags.writeable = False
    return grid


def von_karman_phase_psd(k_cyc_per_m: ArrayLike, r0_m: float, L0_m: float) -> NDArray[np.float64]:
    """Two-dimensional von Karman phase power spectral density.

    .. math:: \\Phi(k) = 0.023\\, r_0^{-5/3} (k^2 + L_0^{-2})^{-11/6}

    Parameters
    ----------
    k_cyc_per_m : array_like
        Modulus of the spatial frequency, cycles/m.
    r0_m : float
        Fried parameter at 500 nm, m.
    L0_m : float
        Outer scale, m (``np.inf`` gives Kolmogorov).

    Returns
    -------
    ndarray
        Phase PSD in rad^2 m^2 (phase at 500 nm), per (cycle/m)^2.
    """
    r0_m = _check_positive("r0_m", r0_m)
    L0_m = _check_positive("L0_m", L0_m, allow_inf=True)
    k = np.asarray(k_cyc_per_m, dtype=np.float64)
    with np.errstate(divide="ignore"):
        return _PSD_CONSTANT * r0_m ** (-5.0 / 3.0) * (k * k + L0_m ** -2.0) ** (-11.0 / 6.0)


def structure_function_kolmogorov(r_m: ArrayLike, r0_m: float) -> NDArray[np.float64]:
    """Kolmogorov phase structure function :math:`D(r) = 6.88 (r/r_0)^{5/3}`.

    Parameters
    ----------
    r_m : array_like
        Separation, m.
    r0_m : float
        Fried parameter at 500 nm, m.

    Returns
    -------
    ndarray
        Phase structure function in rad^2 at 500 nm.
    """
    r0_m = _check_positive("r0_m", r0_m)
    r = np.abs(np.asarray(r_m, dtype=np.float64))
    return 6.88 * (r / r0_m) ** (5.0 / 3.0)


def structure_function_von_karman(r_m: ArrayLike, r0_m: float, L0_m: float) -> NDArray[np.float64]:
    """Von Karman phase structure function, closed form.

    .. math::
        D(r) = c \\left(\\frac{L_0}{r_0}\\right)^{5/3}
        \\left[\\frac{\\Gamma(5/6)}{2^{1/6}} - x^{5/6} K_{5/6}(x)\\right],
        \\quad x = 2\\pi r / L_0,

    with :math:`c = 2^{1/6}\\Gamma(11/6)/\\pi^{8/3}\\,(24/5\\,\\Gamma(6/5))^{5/6}`.
    It equals :math:`2\\int 2\\pi k\\,\\Phi(k)(1 - J_0(2\\pi k r))\\,dk`
    (see :func:`structure_function_from_psd`).

    Parameters
    ----------
    r_m : array_like
        Separation, m (``r = 0`` gives 0).
    r0_m : float
        Fried parameter at 500 nm, m.
    L0_m : float
        Outer scale, m; ``np.inf`` falls back to :func:`structure_function_kolmogorov`.

    Returns
    -------
    ndarray
        Phase structure function in rad^2 at 500 nm.
    """
    r0_m = _check_positive("r0_m", r0_m)
    L0_m = _check_positive("L0_m", L0_m, allow_inf=True)
    if np.isinf(L0_m):
        return structure_function_kolmogorov(r_m, r0_m)
    r = np.abs(np.asarray(r_m, dtype=np.float64))
    x = 2.0 * np.pi * r / L0_m
    # Below x ~ 1e-4 the bracket loses digits to cancellation; there the
    # Kolmogorov law is exact to better than 1e-6 relative.
    small = x < 1e-4
    x_safe = np.where(small, 1.0, x)
    bracket = _VK_SF_ASYMPTOTE - x_safe ** (5.0 / 6.0) * special.kv(5.0 / 6.0, x_safe)
    vk = _VK_SF_CONSTANT * (L0_m / r0_m) ** (5.0 / 3.0) * bracket
    return np.where(small, 6.88 * (r / r0_m) ** (5.0 / 3.0), vk)


def structure_function_from_psd(r_m: ArrayLike, r0_m: float, L0_m: float) -> NDArray[np.float64]:
    """Von Karman phase structure function by numerical integration of the PSD.

    .. math:: D(r) = 2 \\int_0^\\infty 2\\pi k\\,\\Phi(k)\\,(1 - J_0(2\\pi k r))\\,dk

    Trapezoid rule on the dense log grid (1e-5..1e2 cycles/m); the tail above
    1e2 cycles/m is added analytically (there ``1 - J0`` averages to 1 for r >~ 1 mm).
    Used to cross-check :func:`structure_function_von_karman`.

    Returns
    -------
    ndarray
        rad^2 at 500 nm, same shape as ``r_m``.
    """
    k = _log_grid()
    psd = von_karman_phase_psd(k, r0_m, L0_m)
    r = np.atleast_1d(np.abs(np.asarray(r_m, dtype=np.float64)))
    weight = 2.0 * 2.0 * np.pi * k * psd
    tail = 2.0 * 2.0 * np.pi * _PSD_CONSTANT * r0_m ** (-5.0 / 3.0) * 0.6 * _K_MAX ** (-5.0 / 3.0)
    out = np.empty(r.shape)
    for idx, ri in np.ndenumerate(r):
        out[idx] = np.trapezoid(weight * (1.0 - special.j0(2.0 * np.pi * k * ri)), k)
        out[idx] += tail if ri > 0 else 0.0
    return out.reshape(np.shape(r_m))


def aperture_filter(k: ArrayLike, diameter_m: float, obstruction_m: float = 0.0) -> NDArray[np.float64]:
    """Amplitude filter of the pupil average over an annulus (Fourier transform of its mean).

    .. math::
        A(k) = \\frac{D^2\\,\\mathrm{Airy}(D k) - d^2\\,\\mathrm{Airy}(d k)}{D^2 - d^2},
        \\quad \\mathrm{Airy}(a k) = \\frac{2 J_1(\\pi a k)}{\\pi a k}

    Parameters
    ----------
    k : array_like
        Spatial frequency, cycles/m.
    diameter_m : float
        Outer diameter D, m.
    obstruction_m : float
        Central obstruction diameter d, m (0 <= d < D).

    Returns
    -------
    ndarray
        Dimensionless filter, A(0) = 1.
    """
    diameter_m = _check_positive("diameter_m", diameter_m)
    obstruction_m = float(obstruction_m)
    if not (0.0 <= obstruction_m < diameter_m):
        raise ValueError(
            f"obstruction_m must satisfy 0 <= obstruction_m < diameter_m={diameter_m}, got {obstruction_m!r}"
        )
    k = np.asarray(k, dtype=np.float64)

    def airy(a: float) -> NDArray[np.float64]:
        z = np.pi * a * k
        z_safe = np.where(z == 0.0, 1.0, z)
        return np.where(z == 0.0, 1.0, 2.0 * special.j1(z_safe) / z_safe)

    if obstruction_m == 0.0:
        return airy(diameter_m)
    D2, d2 = diameter_m**2, obstruction_m**2
    return (D2 * airy(diameter_m) - d2 * airy(obstruction_m)) / (D2 - d2)


def phase_to_opd_m(phase_rad: ArrayLike, wavelength_m: float = REFERENCE_WAVELENGTH_M) -> NDArray[np.float64]:
    """OPD (m) from phase (rad) at ``wavelength_m``: OPD = phase * lambda / (2 pi).

    For variances, apply it twice or square the factor: var_OPD = var_phase * (lambda/2pi)^2.
    """
    return np.asarray(phase_rad, dtype=np.float64) * (float(wavelength_m) / (2.0 * np.pi))


def opd_to_phase_rad(opd_m: ArrayLike, wavelength_m: float = REFERENCE_WAVELENGTH_M) -> NDArray[np.float64]:
    """Phase (rad) at ``wavelength_m`` from OPD (m): phase = 2 pi OPD / lambda."""
    return np.asarray(opd_m, dtype=np.float64) * (2.0 * np.pi / float(wavelength_m))


def _opd_per_phase2() -> float:
    return (REFERENCE_WAVELENGTH_M / (2.0 * np.pi)) ** 2


def piston_opd_variance_m2(r0_m: float, L0_m: float, diameter_m: float, obstruction_m: float = 0.0) -> float:
    """Piston (pupil-mean OPD) variance of one annular aperture.

    .. math:: \\sigma^2 = (\\lambda/2\\pi)^2 \\int 2\\pi k\\,\\Phi(k)\\,A(k)^2\\,dk,\\ \\lambda = 500\\,nm

    Finite only for finite ``L0_m``.

    Returns
    -------
    float
        OPD variance, m^2.
    """
    L0_m = _check_positive("L0_m", L0_m)
    k = _log_grid()
    integrand = 2.0 * np.pi * k * von_karman_phase_psd(k, r0_m, L0_m) * aperture_filter(k, diameter_m, obstruction_m) ** 2
    return float(np.trapezoid(integrand, k)) * _opd_per_phase2()


def piston_variance(
    r0_m: float, L0_m: float, diameter_m: float, obstruction_m: float = 0.0, wavelength_m: float | None = None
) -> float:
    """Piston phase variance of one aperture, rad^2 at ``wavelength_m`` (default 500 nm).

    The OPD variance (:func:`piston_opd_variance_m2`) converted to phase at the
    requested wavelength: var_phase = var_OPD (2 pi / lambda)^2.
    """
    lam = REFERENCE_WAVELENGTH_M if wavelength_m is None else _check_positive("wavelength_m", wavelength_m)
    return piston_opd_variance_m2(r0_m, L0_m, diameter_m, obstruction_m) * (2.0 * np.pi / lam) ** 2


def differential_piston_opd_variance_m2(
    baseline_m: float, r0_m: float, L0_m: float, diameter_m: float, obstruction_m: float = 0.0
) -> float:
    """Variance of the piston difference between two identical apertures at baseline B.

    .. math::
        \\sigma^2 = (\\lambda/2\\pi)^2 \\int 2\\pi k\\,\\Phi(k)\\,A(k)^2\\,2\\,(1 - J_0(2\\pi k B))\\,dk

    Returns
    -------
    float
        OPD variance, m^2 (e.g. r0 = 0.1 m, L0 = 25 m, D = 8.2 m, d = 1.1 m, B = 57 m: (2.52 um)^2).
    """
    baseline_m = _check_positive("baseline_m", baseline_m)
    k = _log_grid()
    integrand = (
        2.0 * np.pi * k * von_karman_phase_psd(k, r0_m, L0_m)
        * aperture_filter(k, diameter_m, obstruction_m) ** 2
        * 2.0 * (1.0 - special.j0(2.0 * np.pi * k * baseline_m))
    )
    return float(np.trapezoid(integrand, k)) * _opd_per_phase2()


def differential_piston_variance(
    baseline_m: float,
    r0_m: float,
    L0_m: float,
    diameter_m: float,
    obstruction_m: float = 0.0,
    wavelength_m: float | None = None,
) -> float:
    """Differential piston phase variance, rad^2 at ``wavelength_m`` (default 500 nm).

    See :func:`differential_piston_opd_variance_m2` for the equation.
    """
    lam = REFERENCE_WAVELENGTH_M if wavelength_m is None else _check_positive("wavelength_m", wavelength_m)
    return differential_piston_opd_variance_m2(baseline_m, r0_m, L0_m, diameter_m, obstruction_m) * (
        2.0 * np.pi / lam
    ) ** 2


def gtilt_variance_one_axis(r0_m: float, L0_m: float, diameter_m: float, obstruction_m: float = 0.0) -> float:
    """Variance of the G-tilt (pupil-mean OPD gradient) along one axis.

    .. math::
        \\sigma^2 = (\\lambda/2\\pi)^2 \\int 2\\pi k\\,\\Phi(k)\\,\\frac{(2\\pi k)^2}{2}\\,A(k)^2\\,dk

    This is what a Shack-Hartmann's mean slope (P-REx's tip/tilt) measures.

    Returns
    -------
    float
        (m/m)^2, i.e. rad^2 of wavefront tilt (r0 = 0.1 m, L0 = 25 m, 8.2 m / 1.1 m: (3.20e-7)^2).
    """
    k = _log_grid()
    integrand = (
        2.0 * np.pi * k * von_karman_phase_psd(k, r0_m, L0_m)
        * (2.0 * np.pi * k) ** 2 / 2.0
        * aperture_filter(k, diameter_m, obstruction_m) ** 2
    )
    return float(np.trapezoid(integrand, k)) * _opd_per_phase2()


def _ky_grid(n_per_side: int, ky_min: float, ky_max: float) -> NDArray[np.float64]:
    side = np.logspace(np.log10(ky_min), np.log10(ky_max), n_per_side)
    return np.concatenate([-side[::-1], [0.0], side])


def frozen_flow_temporal_psd(
    f_hz: ArrayLike,
    speed_m_s: float,
    spatial_filter: Callable[[NDArray[np.float64], NDArray[np.float64]], ArrayLike],
    r0_m: float,
    L0_m: float,
    *,
    one_sided: bool = True,
    n_ky_per_side: int = 20_000,
    ky_max: float = 1e2,
) -> NDArray[np.float64]:
    """Temporal PSD of an aperture quantity carried past by one frozen-flow layer.

    With the wind along x at speed v (Taylor's hypothesis, kx = f / v):

    .. math:: P(f) = \\frac{1}{v} \\int \\Phi(f/v, k_y)\\,|F(f/v, k_y)|^2\\,dk_y

    which is the two-sided PSD (integral over -inf < f < inf gives the variance).
    ``one_sided=True`` (default) returns 2 P(f), the convention of
    ``scipy.signal.welch`` (integral over 0 <= f < inf gives the variance).

    Parameters
    ----------
    f_hz : array_like
        Temporal frequencies, Hz (>= 0).
    speed_m_s : float
        Layer speed, m/s (> 0).
    spatial_filter : callable
        ``F(kx, ky)`` in cycles/m (broadcast 2-D arrays), complex or real; the
        quantity is the integral of F times the phase spectrum, e.g.
        ``lambda kx, ky: aperture_filter(np.hypot(kx, ky), D, d)`` for piston.
    r0_m, L0_m : float
        Fried parameter at 500 nm and outer scale, m.
    one_sided : bool
        Return the one-sided PSD (default) or the two-sided formula above.
    n_ky_per_side, ky_max : int, float
        Logarithmic ky grid (1e-7 .. ky_max cycles/m per side, plus 0) for the trapezoid rule.

    Returns
    -------
    ndarray
        PSD in rad^2/Hz (phase at 500 nm) times the units of |F|^2.
    """
    speed_m_s = _check_positive("speed_m_s", speed_m_s)
    f = np.asarray(f_hz, dtype=np.float64)
    if np.any(f < 0):
        raise ValueError("f_hz must be >= 0")
    ky = _ky_grid(int(n_ky_per_side), 1e-7, float(ky_max))
    kx_all = f.ravel() / speed_m_s
    out = np.empty(kx_all.shape)
    chunk = max(1, 2_000_000 // ky.size)
    for start in range(0, kx_all.size, chunk):
        kx = kx_all[start : start + chunk, None]
        kk = np.hypot(kx, ky[None, :])
        filt = np.asarray(spatial_filter(np.broadcast_to(kx, kk.shape), np.broadcast_to(ky[None, :], kk.shape)))
        integrand = von_karman_phase_psd(kk, r0_m, L0_m) * np.abs(filt) ** 2
        out[start : start + chunk] = np.trapezoid(integrand, ky, axis=1) / speed_m_s
    if one_sided:
        out *= 2.0
    return out.reshape(f.shape)


def single_aperture_piston_psd_opd(
    f_hz: ArrayLike,
    speed_m_s: float,
    r0_m: float,
    L0_m: float,
    diameter_m: float,
    obstruction_m: float = 0.0,
    *,
    one_sided: bool = True,
) -> NDArray[np.float64]:
    """Temporal PSD of one aperture's piston OPD under a single frozen-flow layer.

    :func:`frozen_flow_temporal_psd` with F = A(|k|) (:func:`aperture_filter`),
    converted from phase at 500 nm to OPD. Goes as f^(-17/3) above ~0.3 v/D
    (Conan, Rousset & Madec 1995) and flattens at low frequency for finite L0.

    Returns
    -------
    ndarray
        OPD PSD in m^2/Hz, one-sided by default (integral over f >= 0 is the variance).
    """

    def piston_filter(kx: NDArray[np.float64], ky: NDArray[np.float64]) -> NDArray[np.float64]:
        return aperture_filter(np.hypot(kx, ky), diameter_m, obstruction_m)

    return frozen_flow_temporal_psd(f_hz, speed_m_s, piston_filter, r0_m, L0_m, one_sided=one_sided) * _opd_per_phase2()


def piston_psd_high_frequency_trend(f_hz: ArrayLike, amplitude_at_f0: float, f0_hz: float) -> NDArray[np.float64]:
    """High-frequency asymptote of the single-aperture piston PSD, P(f0) (f/f0)^(-17/3).

    Conan, Rousset & Madec (1995): the piston PSD falls as f^(-17/3) above ~0.3 v/D
    (the amplitude spectrum as f^(-17/6)).

    Parameters
    ----------
    f_hz : array_like
        Frequencies, Hz.
    amplitude_at_f0 : float
        PSD value at ``f0_hz`` (any units; the result has the same).
    f0_hz : float
        Anchor frequency, Hz.
    """
    f0_hz = _check_positive("f0_hz", f0_hz)
    return float(amplitude_at_f0) * (np.asarray(f_hz, dtype=np.float64) / f0_hz) ** (-17.0 / 3.0)
