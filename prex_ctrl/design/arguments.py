"""Checks of the loop-design functions' choice and spectrum arguments, with messages that name them.

The scalar checks are :mod:`prex_ctrl.validation`'s; these are the ones particular to the
design code: a keyword that takes one of a few strings, a frequency grid and a one-sided
PSD sampled on it.
"""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["check_choice", "check_frequency_grid", "check_psd"]


def check_choice(value: str, name: str, allowed: tuple[str, ...]) -> str:
    """``value`` if it is one of ``allowed``, else ValueError naming ``name`` and the choices."""
    if value not in allowed:
        raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
    return value


def check_frequency_grid(f_hz: ArrayLike) -> NDArray[np.float64]:
    """``f_hz`` as a float array: 1-D, at least 2 frequencies, finite, >= 0 Hz, strictly increasing."""
    f = np.asarray(f_hz, dtype=float)
    if f.ndim != 1 or f.size < 2:
        raise ValueError(f"f_hz must be a 1-D array of at least 2 frequencies (Hz), got shape {f.shape}")
    if not np.isfinite(f).all() or f[0] < 0.0 or not (np.diff(f) > 0.0).all():
        raise ValueError("f_hz must be finite, >= 0 Hz and strictly increasing")
    return f


def check_psd(psd: ArrayLike, n_f: int, name: str) -> NDArray[np.float64]:
    """``psd`` as a float array of shape ``(..., n_f)``, finite and >= 0 (one-sided PSD, m^2/Hz)."""
    p = np.asarray(psd, dtype=float)
    if p.ndim < 1 or p.shape[-1] != n_f:
        raise ValueError(f"{name} must have shape (..., {n_f}) (one value per frequency of f_hz), "
                         f"got shape {p.shape}")
    if not np.isfinite(p).all() or (p < 0.0).any():
        raise ValueError(f"{name} must be finite and >= 0 (one-sided PSD, m^2/Hz)")
    return p
