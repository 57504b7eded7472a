"""A frozen-flow telemetry generator of the tests' own, using nothing of the plant.

Per layer a periodic von Karman OPD screen (FFT of filtered white noise) of 2048^2 samples of
pitch / 8 (233 m for CIAO), moved as W(x - v t) by sampling it at the moved pupil points
(cubic-spline interpolation, all frames of a block at once: linear interpolation leaves a
pattern tied to the screen's grid that shows as a spurious layer; the plant and
``benchmarks/independent_frozen_flow.py`` build and move their screens otherwise).  A subaperture's
slope is its mean OPD gradient, computed by Gauss' theorem as the mean OPD difference across
its opposite edges over the pitch (7 samples per edge); the piston is the mean OPD over the
annular pupil.  Slopes get white Gaussian noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import map_coordinates, spline_filter


@dataclass
class FrozenFlow:
    """Generated telemetry: POL slopes (T, 2, N, N) (NaN outside the mask), mask, rate, pitch,
    the true piston (T,), m, and the per-layer (T, 2) pupil-mean gradients, m/m."""

    slopes: np.ndarray
    mask: np.ndarray
    rate_hz: float
    pitch_m: float
    piston_m: np.ndarray
    layer_tip_tilt: np.ndarray


def _screen(n: int, dx: float, r0: float, outer: float, rng: np.random.Generator) -> np.ndarray:
    """Periodic OPD screen, m, of Fried parameter r0 (m, at 500 nm) and outer scale, m."""
    f = np.fft.fftfreq(n, dx)
    psd = 0.023 * r0 ** (-5.0 / 3.0) * (f[None, :] ** 2 + f[:, None] ** 2 + outer**-2) ** (-11.0 / 6.0)
    psd[0, 0] = 0.0
    noise = rng.standard_normal((n, n)) + 1j * rng.standard_normal((n, n))
    phase = np.real(np.fft.ifft2(noise * np.sqrt(psd))) * n / dx  # rad at 500 nm
    return phase * 500e-9 / (2 * np.pi)


def generate(layers, seconds: float, seed: int, rate_hz: float = 500.0, n_sub: int = 9, diameter_m: float = 8.2,
             obstruction_m: float = 1.1, noise_rad: float = 2e-8, outer_scale_m: float = 25.0,
             piston: bool = False) -> FrozenFlow:
    """Telemetry of ``layers`` [(Cn2 share, speed m/s, direction deg CCW from +x), ...], r0 0.1 m overall.

    ``piston``: also the true pupil-mean OPD (costs as much again); else zeros.
    """
    rng = np.random.default_rng(seed)
    pitch = diameter_m / n_sub
    per = 8
    dx = pitch / per
    n = 2048
    # Edge samples of every subaperture, in pupil metres (origin at the pupil's corner).
    e = (np.arange(per + 1) / per) * pitch
    centres = (np.arange(n_sub) + 0.5) * pitch
    r = np.hypot(centres[:, None] - diameter_m / 2, centres[None, :] - diameter_m / 2)
    mask = (r <= diameter_m / 2 - pitch / 2 + 1e-9) & (r >= obstruction_m)
    iy, ix = np.nonzero(mask)
    x0, y0 = ix * pitch, iy * pitch
    # x slope: right edge minus left edge (points along y); y slope: top minus bottom.
    ex_y = y0[:, None] + e[None, :]
    left_x, right_x = np.repeat(x0[:, None], per + 1, 1), np.repeat(x0[:, None] + pitch, per + 1, 1)
    ey_x = x0[:, None] + e[None, :]
    bottom_y, top_y = np.repeat(y0[:, None], per + 1, 1), np.repeat(y0[:, None] + pitch, per + 1, 1)
    px, py = np.meshgrid((np.arange(4 * n_sub) + 0.5) * pitch / 4, (np.arange(4 * n_sub) + 0.5) * pitch / 4)
    inside = np.hypot(px - diameter_m / 2, py - diameter_m / 2)
    inside = (inside <= diameter_m / 2) & (inside >= obstruction_m / 2)
    px, py = px[inside], py[inside]
    frames = int(round(seconds * rate_hz))
    slopes = np.full((frames, 2, n_sub, n_sub), np.nan)
    piston_m = np.zeros(frames)
    layer_tt = np.zeros((len(layers), frames, 2))
    total = sum(w for w, _, _ in layers)
    slopes[:, :, iy, ix] = 0.0
    block = 250
    for k, (w, speed, direction) in enumerate(layers):
        screen = spline_filter(_screen(n, dx, 0.1 * (w / total) ** (-3.0 / 5.0), outer_scale_m, rng), order=3,
                               mode="grid-wrap")
        vx, vy = speed * np.cos(np.radians(direction)), speed * np.sin(np.radians(direction))
        start = rng.uniform(0, n * dx, 2)

        def opd(xm, ym, t):
            """OPD at pupil points (P, ...) for frame times t (F,): shape (F, P, ...)."""
            cols = (xm[None] - vx * t.reshape((-1,) + (1,) * xm.ndim) + start[0]) / dx
            rows = (ym[None] - vy * t.reshape((-1,) + (1,) * xm.ndim) + start[1]) / dx
            return map_coordinates(screen, [rows.ravel(), cols.ravel()], order=3, mode="grid-wrap",
                                   prefilter=False).reshape(cols.shape)

        for f0 in range(0, frames, block):
            t = np.arange(f0, min(f0 + block, frames)) / rate_hz
            sx = (opd(right_x, ex_y, t) - opd(left_x, ex_y, t)).mean(axis=2) / pitch
            sy = (opd(ey_x, top_y, t) - opd(ey_x, bottom_y, t)).mean(axis=2) / pitch
            slopes[f0 : f0 + t.size, 0, iy, ix] += sx
            slopes[f0 : f0 + t.size, 1, iy, ix] += sy
            layer_tt[k, f0 : f0 + t.size] = np.stack([sx.mean(axis=1), sy.mean(axis=1)], axis=1)
            if piston:
                piston_m[f0 : f0 + t.size] += opd(px, py, t).mean(axis=1)
    slopes[:, :, iy, ix] += rng.normal(scale=noise_rad, size=(frames, 2, iy.size))
    return FrozenFlow(slopes, mask, rate_hz, pitch, piston_m, layer_tt)
