"""Von Karman phase screens by FFT with subharmonics, on rectangular grids.

The screen is a sum of Fourier modes with random complex amplitudes whose
variance follows the von Karman phase spectrum (McGlamery 1976):

.. math::
    \\phi(x, y) = \\sum_{k} c_k \\sqrt{\\Phi(k)\\,\\Delta k_x \\Delta k_y}\\; e^{2\\pi i (k_x x + k_y y)},
    \\qquad \\Phi(k) = 0.023\\, r_0^{-5/3} (k^2 + L_0^{-2})^{-11/6},

on the FFT grid :math:`\\Delta k_x = 1/(n_x \\Delta x)`, :math:`\\Delta k_y = 1/(n_y \\Delta x)`
(k in cycles/m, the k = 0 mode left out). The FFT grid under-samples the
spectrum near k = 0, where most of the power sits, so the central cell is
refilled with subharmonics (Lane, Glindemann & Dainty 1992, Waves in Random Media 2, 209;
Johansson & Gavel 1994, Proc. SPIE 2200, 372): at level p = 1..P the central
cell is split into 3 x 3 cells of size :math:`\\Delta k_x/3^p \\times \\Delta k_y/3^p`,
the eight outer ones get a mode each and the centre is split again. The
subharmonic sum has its mean over the screen removed (a global piston is meaningless).

Grids may be rectangular (ny, nx), e.g. a long strip along the wind: the
cells are then rectangles, which the method handles without change.

The screen is periodic over its own size (an FFT property): use it over at most
one period and make it several outer scales wide.
"""
from __future__ import annotations

import numbers

import numpy as np
import scipy.fft
from numpy.typing import DTypeLike, NDArray

__all__ = ["von_karman_screen", "von_karman_screen_pair", "VON_KARMAN_PSD_CONSTANT"]

#: Constant of the von Karman phase PSD, 0.023 r0^(-5/3) (k^2 + 1/L0^2)^(-11/6).
VON_KARMAN_PSD_CONSTANT = 0.023

# Rows per block when applying the spectrum / adding subharmonics: bounds temporary memory.
_BLOCK_ROWS = 512


def _validate(
    shape: tuple[int, int],
    pixel_scale_m: float,
    r0_m: float,
    L0_m: float,
    rng: np.random.Generator,
    subharmonic_levels: int,
    dtype: DTypeLike,
) -> tuple[int, int, float, float, float, int, np.dtype]:
    try:
        dims = tuple(shape)
    except TypeError:
        raise ValueError(f"shape must be a (ny, nx) pair of integers, got {shape!r}") from None
    if len(dims) != 2 or not all(isinstance(n, numbers.Integral) and not isinstance(n, bool) for n in dims):
        raise ValueError(f"shape must be a (ny, nx) pair of integers, got {shape!r}")
    ny, nx = int(dims[0]), int(dims[1])
    if ny < 2 or nx < 2:
        raise ValueError(f"shape must have at least 2 pixels along each axis, got {shape!r}")
    for name, value in (("pixel_scale_m", pixel_scale_m), ("r0_m", r0_m)):
        if not (np.isscalar(value) and np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    if not (np.isscalar(L0_m) and L0_m > 0 and not np.isnan(L0_m)):
        raise ValueError(f"L0_m must be a positive number (np.inf for Kolmogorov), got {L0_m!r}")
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if not isinstance(subharmonic_levels, numbers.Integral) or subharmonic_levels < 0:
        raise ValueError(f"subharmonic_levels must be an integer >= 0, got {subharmonic_levels!r}")
    out_dtype = np.dtype(dtype)
    if out_dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise ValueError(f"dtype must be float32 or float64, got {out_dtype}")
    return ny, nx, float(pixel_scale_m), float(r0_m), float(L0_m), int(subharmonic_levels), out_dtype


def _sqrt_psd_cell(kx: NDArray, ky: NDArray, r0_m: float, L0_m: float, cell_area: float) -> NDArray:
    """sqrt(Phi(k) dkx dky) for broadcast kx, ky (cycles/m)."""
    k2 = kx * kx + ky * ky + L0_m ** -2.0
    with np.errstate(divide="ignore"):
        return np.sqrt(VON_KARMAN_PSD_CONSTANT * cell_area) * r0_m ** (-5.0 / 6.0) * k2 ** (-11.0 / 12.0)


def _add_subharmonics(
    screens: list[NDArray],
    dx: float,
    r0_m: float,
    L0_m: float,
    rng: np.random.Generator,
    levels: int,
) -> None:
    """Add Lane et al. (1992) subharmonics in place: Re -> screens[0], Im -> screens[1] if given.

    The mode sum is separable, sum_{m,n} C[n, m] e^{2 pi i ky_n y} e^{2 pi i kx_m x}
    = Ey @ C @ Ex, so it costs one thin matrix product per block of rows.
    """
    if levels == 0:
        return
    ny, nx = screens[0].shape
    dkx, dky = 1.0 / (nx * dx), 1.0 / (ny * dx)
    x = np.arange(nx) * dx
    y = np.arange(ny) * dx
    idx = np.array([-1.0, 0.0, 1.0])
    ex_rows, ey_cols, blocks = [], [], []
    for p in range(1, levels + 1):
        sx, sy = dkx / 3.0**p, dky / 3.0**p
        kx, ky = idx * sx, idx * sy
        amp = _sqrt_psd_cell(kx[None, :], ky[:, None], r0_m, L0_m, sx * sy)
        amp[1, 1] = 0.0  # the centre cell is refined at the next level
        coef = (rng.standard_normal((3, 3)) + 1j * rng.standard_normal((3, 3))) * amp
        ex_rows.append(np.exp(2j * np.pi * kx[:, None] * x[None, :]))
        ey_cols.append(np.exp(2j * np.pi * ky[None, :] * y[:, None]))
        blocks.append(coef)
    ex = np.concatenate(ex_rows, axis=0)  # (3P, nx)
    ey = np.concatenate(ey_cols, axis=1)  # (ny, 3P)
    c = np.zeros((3 * levels, 3 * levels), dtype=np.complex128)
    for p, coef in enumerate(blocks):
        c[3 * p : 3 * p + 3, 3 * p : 3 * p + 3] = coef
    cex = c @ ex  # (3P, nx)
    # Mean over the screen, removed so the subharmonics add no global piston.
    mean = ey.mean(axis=0) @ cex.mean(axis=1)
    for start in range(0, ny, _BLOCK_ROWS):
        sub = ey[start : start + _BLOCK_ROWS] @ cex - mean
        screens[0][start : start + _BLOCK_ROWS] += sub.real
        if len(screens) > 1:
            screens[1][start : start + _BLOCK_ROWS] += sub.imag


def von_karman_screen(
    shape: tuple[int, int],
    pixel_scale_m: float,
    r0_m: float,
    L0_m: float,
    rng: np.random.Generator,
    subharmonic_levels: int = 3,
    *,
    dtype: DTypeLike = np.float64,
) -> NDArray[np.floating]:
    """One von Karman phase screen on a rectangular grid (FFT + subharmonics).

    Uses a Hermitian half-spectrum and a real inverse FFT (half the memory and
    time of a complex FFT). The FFT runs in single precision (complex64): its
    round-off, ~1e-6 of the screen rms, is far below anything the plant resolves.

    Parameters
    ----------
    shape : (int, int)
        (ny, nx) in pixels; pixel (i, j) sits at x = j * pixel_scale_m, y = i * pixel_scale_m.
        Sizes with small prime factors (``scipy.fft.next_fast_len``) are fastest.
    pixel_scale_m : float
        Pixel size, m.
    r0_m : float
        Fried parameter at 500 nm, m.
    L0_m : float
        Outer scale, m (``np.inf``: Kolmogorov, then the subharmonics carry the large scales).
    rng : numpy.random.Generator
        Source of randomness.
    subharmonic_levels : int
        Levels of 3 x 3 subharmonics (0 disables them).
    dtype : float32 or float64
        Output dtype.

    Returns
    -------
    ndarray, shape (ny, nx)
        Phase in rad at 500 nm (OPD = phase * 500e-9 / (2 pi)), zero-mean.
    """
    ny, nx, dx, r0_m, L0_m, levels, out_dtype = _validate(
        shape, pixel_scale_m, r0_m, L0_m, rng, subharmonic_levels, dtype
    )
    nxh = nx // 2 + 1
    spec = np.empty((ny, nxh), dtype=np.complex64)
    rng.standard_normal(out=spec.view(np.float32), dtype=np.float32)
    kx = (np.arange(nxh) / (nx * dx)).astype(np.float32)
    ky = scipy.fft.fftfreq(ny, d=dx).astype(np.float32)
    # Re(sum over the half plane) with the columns kx in (0, nx/2) standing for
    # +-kx: those get 1/sqrt(2) so that each full-plane cell carries Phi dkx dky;
    # kx = 0 and the Nyquist column are their own partners and keep weight 1.
    col_weight = np.full(nxh, np.float32(np.sqrt(0.5)), dtype=np.float32)
    col_weight[0] = 1.0
    if nx % 2 == 0:
        col_weight[-1] = 1.0
    cell_area = 1.0 / (nx * dx) / (ny * dx)
    for start in range(0, ny, _BLOCK_ROWS):
        amp = _sqrt_psd_cell(kx[None, :], ky[start : start + _BLOCK_ROWS, None], r0_m, L0_m, cell_area)
        spec[start : start + _BLOCK_ROWS] *= amp.astype(np.float32) * col_weight
    spec[0, 0] = 0.0  # no piston mode
    screen = scipy.fft.irfft2(spec, s=(ny, nx), norm="forward", overwrite_x=True)
    del spec
    if out_dtype != screen.dtype:
        screen = screen.astype(out_dtype)
    _add_subharmonics([screen], dx, r0_m, L0_m, rng, levels)
    return screen


def von_karman_screen_pair(
    shape: tuple[int, int],
    pixel_scale_m: float,
    r0_m: float,
    L0_m: float,
    rng: np.random.Generator,
    subharmonic_levels: int = 3,
    *,
    dtype: DTypeLike = np.float64,
) -> tuple[NDArray[np.floating], NDArray[np.floating]]:
    """Two independent von Karman screens from the real and imaginary parts of one complex FFT.

    With independent unit normal real and imaginary parts of every c_k and a
    spectrum even in k, Re(phi) and Im(phi) are uncorrelated Gaussian fields
    (their cross-covariance is sum_k Phi(k) sin(2 pi k.r) = 0), hence independent.
    Same parameters and units as :func:`von_karman_screen`.

    Returns
    -------
    (ndarray, ndarray), each of shape (ny, nx)
        Two phase screens in rad at 500 nm.
    """
    ny, nx, dx, r0_m, L0_m, levels, out_dtype = _validate(
        shape, pixel_scale_m, r0_m, L0_m, rng, subharmonic_levels, dtype
    )
    spec = np.empty((ny, nx), dtype=np.complex64)
    rng.standard_normal(out=spec.view(np.float32), dtype=np.float32)
    kx = scipy.fft.fftfreq(nx, d=dx).astype(np.float32)
    ky = scipy.fft.fftfreq(ny, d=dx).astype(np.float32)
    cell_area = 1.0 / (nx * dx) / (ny * dx)
    for start in range(0, ny, _BLOCK_ROWS):
        amp = _sqrt_psd_cell(kx[None, :], ky[start : start + _BLOCK_ROWS, None], r0_m, L0_m, cell_area)
        spec[start : start + _BLOCK_ROWS] *= amp.astype(np.float32)
    spec[0, 0] = 0.0
    field = scipy.fft.fft2(spec, norm="backward", overwrite_x=True)
    del spec
    first = field.real.astype(out_dtype)
    second = field.imag.astype(out_dtype)
    del field
    _add_subharmonics([first, second], dx, r0_m, L0_m, rng, levels)
    return first, second
