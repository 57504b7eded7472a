"""Multi-layer frozen-flow atmosphere sampled at arbitrary ground points.

Each layer is a von Karman screen (:mod:`hil_sim.atmosphere.phase_screen`) translated
rigidly by its wind (Taylor's frozen flow, DESIGN convention):

.. math:: W(\\mathbf{x}, t) = W_0(\\mathbf{x} - \\mathbf{v} t)

The screen of a layer is a strip in a wind-aligned frame, long enough that the
whole footprint (every point that will ever be sampled, e.g. the telescope
array) slides over fresh turbulence for the whole run: it never wraps, so the
OPD is not periodic over the run. Its width across the wind is at least the
footprint's plus a margin, and at least a few outer scales, so that the large
scales, which dominate piston, are right.

Layers are conjugated to the ground for an on-axis source (plane wave): the
altitude is carried as metadata and does not shift the footprint (no
anisoplanatism, no cone effect, no scintillation). The layer Fried parameters
follow :math:`r_{0,i} = r_0\\, f_i^{-3/5}` with Cn^2 fractions f_i summing to 1.

Interpolation runs in a numba kernel: cubic convolution (Keys 1981,
a = -1/2) along the wind, linear across it. For fixed pupil points use
:meth:`Atmosphere.make_sampler`, which rotates the points once and leaves one
scalar shift per layer and time step (a few ns per point and layer on one core).

Why cubic along the wind: interpolation is a low-pass, and along the wind it
filters the temporal spectrum. Bilinear interpolation passes power at spatial
frequency k as sinc(k dx)^4, which at the plant's 0.15 m pixels and 10 m/s
takes 45 % of the piston PSD at 20 Hz and steepens the f^-17/3 law; the cubic
kernel is flat to a few % there. Across the wind the pupil average (piston,
tip/tilt) keeps only |ky| <~ 1/D, where linear interpolation is harmless.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Sequence

import numba
import numpy as np
import scipy.fft
from numpy.typing import ArrayLike, NDArray

from hil_sim.atmosphere.phase_screen import von_karman_screen

__all__ = ["TurbulentLayer", "FrozenFlowLayer", "LayerSampler", "Atmosphere", "AtmosphereSampler"]

#: Wavelength at which r0 and the screens' phases are defined (m).
REFERENCE_WAVELENGTH_M = 500e-9
_PHASE_TO_OPD = REFERENCE_WAVELENGTH_M / (2.0 * np.pi)

# Pixels of screen kept beyond the footprint on every side: the cubic kernel
# needs two, the rest absorbs round-off at the run's ends.
_MARGIN_PX = 4
# Tolerance on the footprint and on the run's time span, for round-off only.
_TOL_M = 1e-9
_TOL_S = 1e-9


@dataclass(frozen=True)
class TurbulentLayer:
    """One turbulent layer of a frozen-flow atmosphere.

    Parameters
    ----------
    altitude_m : float
        Height above the telescope, m (metadata for an on-axis source).
    cn2_fraction : float
        Fraction of the integrated Cn^2 in this layer, in (0, 1].
    wind_speed_m_s : float
        Wind speed, m/s (>= 0).
    wind_direction_deg : float
        Direction the layer moves towards, degrees counter-clockwise from +x, in [0, 360).
    """

    altitude_m: float
    cn2_fraction: float
    wind_speed_m_s: float
    wind_direction_deg: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.altitude_m) and self.altitude_m >= 0):
            raise ValueError(f"altitude_m must be finite and >= 0, got {self.altitude_m!r}")
        if not (0 < self.cn2_fraction <= 1):
            raise ValueError(f"cn2_fraction must be in (0, 1], got {self.cn2_fraction!r}")
        if not (math.isfinite(self.wind_speed_m_s) and self.wind_speed_m_s >= 0):
            raise ValueError(f"wind_speed_m_s must be finite and >= 0, got {self.wind_speed_m_s!r}")
        if not (0 <= self.wind_direction_deg < 360):
            raise ValueError(f"wind_direction_deg must be in [0, 360), got {self.wind_direction_deg!r}")

    @property
    def velocity_m_s(self) -> tuple[float, float]:
        """Wind vector (vx, vy), m/s."""
        a = math.radians(self.wind_direction_deg)
        return self.wind_speed_m_s * math.cos(a), self.wind_speed_m_s * math.sin(a)


@numba.njit(cache=True, nogil=True, fastmath=True, inline="always")
def _along_wind(flat: NDArray, b: int, t: float) -> float:  # pragma: no cover - numba
    """Cubic convolution (Keys 1981, a = -1/2) through flat[b-1 .. b+2] at b + t."""
    t2 = t * t
    t3 = t2 * t
    return (
        flat[b - 1] * (-0.5 * t3 + t2 - 0.5 * t)
        + flat[b] * (1.5 * t3 - 2.5 * t2 + 1.0)
        + flat[b + 1] * (-1.5 * t3 + 2.0 * t2 + 0.5 * t)
        + flat[b + 2] * (0.5 * t3 - 0.5 * t2)
    )


@numba.njit(cache=True, nogil=True, fastmath=True)
def _interpolate(screen: NDArray, row: NDArray, col: NDArray, out: NDArray) -> None:  # pragma: no cover - numba
    """out[p] = screen at fractional (row[p], col[p]): cubic along the wind (columns), linear across."""
    nx = screen.shape[1]
    flat = screen.reshape(-1)
    for p in range(row.size):
        i = int(row[p])
        j = int(col[p])
        fy = row[p] - i
        fx = col[p] - j
        top = _along_wind(flat, i * nx + j, fx)
        bot = _along_wind(flat, (i + 1) * nx + j, fx)
        out[p] = top + fy * (bot - top)


@numba.njit(cache=True, nogil=True, fastmath=True)
def _interpolate_shifted(
    flat: NDArray, nx: int, row_offset: NDArray, wy: NDArray, col0: NDArray, shift: float, out: NDArray, accumulate: bool
) -> None:  # pragma: no cover - numba
    """:func:`_interpolate` of a flattened (ny, nx) screen at columns col0 - shift.

    The rows (across the wind) are fixed, so their flat offsets and weights are
    precomputed; only the column moves. The caller guarantees every index is in range.
    """
    for p in range(col0.size):
        c = col0[p] - shift
        j = int(c)
        fx = c - j
        b = row_offset[p] + j
        top = _along_wind(flat, b, fx)
        bot = _along_wind(flat, b + nx, fx)
        value = top + wy[p] * (bot - top)
        if accumulate:
            out[p] += value
        else:
            out[p] = value


def _check_positive(name: str, value: float) -> float:
    if not (isinstance(value, numbers.Real) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return float(value)


def _check_footprint(footprint: Sequence[float]) -> tuple[float, float, float, float]:
    try:
        fp = tuple(float(v) for v in footprint)
    except (TypeError, ValueError):
        raise ValueError(f"footprint must be (xmin, xmax, ymin, ymax) in metres, got {footprint!r}") from None
    if len(fp) != 4 or not all(math.isfinite(v) for v in fp) or fp[0] > fp[1] or fp[2] > fp[3]:
        raise ValueError(
            f"footprint must be finite (xmin, xmax, ymin, ymax) with xmin <= xmax and ymin <= ymax, got {footprint!r}"
        )
    return fp  # type: ignore[return-value]


class FrozenFlowLayer:
    """One layer's phase screen, moving rigidly with its wind.

    The screen lives in a wind-aligned frame: columns run along the wind
    (coordinate a = x cos(theta) + y sin(theta)), rows across it
    (c = -x sin(theta) + y cos(theta)). A ground point (x, y) at time t samples
    the screen at (a - v t, c), i.e. W(x, t) = W0(x - v t).

    Parameters
    ----------
    layer : TurbulentLayer
        Wind and strength of the layer.
    r0_m : float
        Fried parameter of this layer alone, at 500 nm, m (total r0 * fraction^(-3/5)).
    L0_m : float
        Outer scale, m.
    pixel_scale_m : float
        Screen pixel, m.
    footprint : (xmin, xmax, ymin, ymax)
        Ground box (m) holding every point that will ever be sampled.
    duration_s : float
        Length of the run, s; the screen covers t in [0, duration_s].
    rng : numpy.random.Generator
        Source of randomness for this layer's screen.
    subharmonic_levels : int
        Subharmonic levels of the screen (Lane et al. 1992).
    min_screen_size_m : float, optional
        Minimum screen size along and across the wind, m; default 4 * L0.
    max_pixels : int
        Refuse screens larger than this (memory: 4 bytes per pixel plus ~3x while building).

    Attributes
    ----------
    screen_shape : (int, int)
        (across, along) pixels.
    screen_size_m : (float, float)
        (across, along) extent, m.
    """

    def __init__(
        self,
        layer: TurbulentLayer,
        r0_m: float,
        L0_m: float,
        pixel_scale_m: float,
        footprint: Sequence[float],
        duration_s: float,
        rng: np.random.Generator,
        *,
        subharmonic_levels: int = 3,
        min_screen_size_m: float | None = None,
        max_pixels: int = 2**28,
    ) -> None:
        if not isinstance(layer, TurbulentLayer):
            raise TypeError(f"layer must be a TurbulentLayer, got {type(layer).__name__}")
        self.layer = layer
        self.r0_m = _check_positive("r0_m", r0_m)
        self.L0_m = _check_positive("L0_m", L0_m)
        self.pixel_scale_m = dx = _check_positive("pixel_scale_m", pixel_scale_m)
        self.footprint = fp = _check_footprint(footprint)
        if not (isinstance(duration_s, numbers.Real) and math.isfinite(duration_s) and duration_s >= 0):
            raise ValueError(f"duration_s must be finite and >= 0, got {duration_s!r}")
        self.duration_s = float(duration_s)
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        min_size = 4.0 * self.L0_m if min_screen_size_m is None else float(min_screen_size_m)
        if not (math.isfinite(min_size) and min_size >= 0):
            raise ValueError(f"min_screen_size_m must be finite and >= 0, got {min_screen_size_m!r}")

        theta = math.radians(layer.wind_direction_deg)
        self._cos, self._sin = math.cos(theta), math.sin(theta)
        self._speed = float(layer.wind_speed_m_s)
        corners_x = np.array([fp[0], fp[1], fp[0], fp[1]])
        corners_y = np.array([fp[2], fp[2], fp[3], fp[3]])
        along = corners_x * self._cos + corners_y * self._sin
        across = -corners_x * self._sin + corners_y * self._cos
        # Screen coordinate along the wind: s = a - v t, over t in [0, duration].
        s_lo = along.min() - self._speed * self.duration_s
        s_hi = along.max()
        c_lo, c_hi = across.min(), across.max()

        def n_pixels(lo: float, hi: float, real: bool) -> int:
            needed = math.ceil((hi - lo) / dx) + 1 + 2 * _MARGIN_PX
            return scipy.fft.next_fast_len(max(needed, math.ceil(min_size / dx)), real=real)

        nx = n_pixels(s_lo, s_hi, real=True)
        ny = n_pixels(c_lo, c_hi, real=False)
        if nx * ny > max_pixels:
            raise ValueError(
                f"layer screen would need {ny} x {nx} pixels (> max_pixels={max_pixels}): "
                f"shorten duration_s, shrink the footprint or coarsen pixel_scale_m"
            )
        # Centre the needed region in the (possibly larger) screen.
        self._s0 = 0.5 * (s_lo + s_hi) - 0.5 * (nx - 1) * dx
        self._c0 = 0.5 * (c_lo + c_hi) - 0.5 * (ny - 1) * dx
        phase = von_karman_screen(
            (ny, nx), dx, self.r0_m, self.L0_m, rng, subharmonic_levels, dtype=np.float32
        )
        phase *= np.float32(_PHASE_TO_OPD)
        self._screen: NDArray[np.float32] = phase  # OPD, m; rows across, columns along the wind
        self.screen_shape = (ny, nx)
        self.screen_size_m = (ny * dx, nx * dx)

    @property
    def velocity_m_s(self) -> tuple[float, float]:
        """Wind vector (vx, vy), m/s."""
        return self.layer.velocity_m_s

    @property
    def screen_opd_m(self) -> NDArray[np.float32]:
        """The layer's OPD screen (m), read-only view; rows across, columns along the wind."""
        view = self._screen.view()
        view.flags.writeable = False
        return view

    def _check_points(self, x: NDArray, y: NDArray) -> None:
        xmin, xmax, ymin, ymax = self.footprint
        if x.size and (
            x.min() < xmin - _TOL_M or x.max() > xmax + _TOL_M or y.min() < ymin - _TOL_M or y.max() > ymax + _TOL_M
        ):
            raise ValueError(
                f"points outside the footprint (xmin, xmax, ymin, ymax)={self.footprint}: "
                f"x_m spans [{x.min():.6g}, {x.max():.6g}], y_m spans [{y.min():.6g}, {y.max():.6g}]"
            )
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise ValueError("x_m and y_m must be finite")

    def _check_time(self, t: NDArray) -> None:
        if t.size and (not np.all(np.isfinite(t)) or t.min() < -_TOL_S or t.max() > self.duration_s + _TOL_S):
            raise ValueError(
                f"t_s outside the simulated run [0, duration_s={self.duration_s:g}]: "
                f"got t_s in [{np.min(t):.6g}, {np.max(t):.6g}]"
            )

    def _to_pixels(self, x: NDArray, y: NDArray) -> tuple[NDArray, NDArray]:
        """Fractional (row, column-at-t=0) of ground points."""
        dx = self.pixel_scale_m
        col0 = (x * self._cos + y * self._sin - self._s0) / dx
        row = (-x * self._sin + y * self._cos - self._c0) / dx
        return row, col0

    def opd_m(self, x_m: ArrayLike, y_m: ArrayLike, t_s: ArrayLike) -> NDArray[np.float64]:
        """OPD of this layer at ground points and times (broadcast together).

        Parameters
        ----------
        x_m, y_m : array_like
            Ground coordinates, m, inside the footprint.
        t_s : array_like
            Times, s, in [0, duration_s].

        Returns
        -------
        ndarray
            OPD, m, of the broadcast shape.
        """
        x, y, t = np.broadcast_arrays(
            np.asarray(x_m, dtype=np.float64), np.asarray(y_m, dtype=np.float64), np.asarray(t_s, dtype=np.float64)
        )
        self._check_points(x, y)
        self._check_time(t)
        row, col0 = self._to_pixels(x, y)
        col = col0 - t * (self._speed / self.pixel_scale_m)
        row = np.ascontiguousarray(row.ravel())
        col = np.ascontiguousarray(col.ravel())
        self._assert_in_screen(row, col)
        out = np.empty(row.size)
        _interpolate(self._screen, row, col, out)
        return out.reshape(x.shape)

    def _assert_in_screen(self, row: NDArray, col: NDArray) -> None:
        # Guaranteed by the footprint and time checks; kept because the kernel has no bounds checks.
        ny, nx = self.screen_shape
        if row.size and (row.min() < 0 or row.max() >= ny - 1 or col.min() < 1 or col.max() >= nx - 2):
            raise RuntimeError("internal error: sample outside the layer screen")

    def make_sampler(self, x_m: ArrayLike, y_m: ArrayLike) -> "LayerSampler":
        """Precompute fixed points for fast repeated sampling; see :class:`LayerSampler`."""
        return LayerSampler(self, x_m, y_m)


class LayerSampler:
    """Fast repeated sampling of one layer at fixed ground points.

    The rotation into the wind frame, the row offsets and across-wind weights
    are computed once; each call only shifts the columns by v t / pixel.

    Parameters
    ----------
    layer : FrozenFlowLayer
        The layer to sample.
    x_m, y_m : array_like
        Fixed ground points, m (any shape; flattened internally, output keeps the shape).
    """

    def __init__(self, layer: FrozenFlowLayer, x_m: ArrayLike, y_m: ArrayLike) -> None:
        x, y = np.broadcast_arrays(np.asarray(x_m, dtype=np.float64), np.asarray(y_m, dtype=np.float64))
        layer._check_points(x, y)
        self.layer = layer
        self.shape = x.shape
        row, col0 = layer._to_pixels(x.ravel(), y.ravel())
        ny, nx = layer.screen_shape
        i0 = np.floor(row).astype(np.int64)
        self._row_offset = np.ascontiguousarray(i0 * nx)
        self._wy = np.ascontiguousarray(row - i0)
        self._col0 = np.ascontiguousarray(col0)
        self._flat = layer._screen.reshape(-1)
        self._nx = nx
        self._rate_px_s = layer._speed / layer.pixel_scale_m
        # The whole run must stay inside the screen (also guaranteed by construction).
        layer._assert_in_screen(row, col0)
        layer._assert_in_screen(row, col0 - self._rate_px_s * layer.duration_s)

    def opd_m(self, t_s: float, out: NDArray[np.float64] | None = None, *, accumulate: bool = False) -> NDArray[np.float64]:
        """OPD (m) at the fixed points at time ``t_s`` (s, in [0, duration_s]).

        ``out`` (float64, C-contiguous, the points' shape) is filled, or added to
        with ``accumulate=True``, and returned.
        """
        t = float(t_s)
        # Scalar fast path of _check_time (this runs every tick).
        if not -_TOL_S <= t <= self.layer.duration_s + _TOL_S:
            self.layer._check_time(np.asarray(t))
        if out is None:
            out = np.zeros(self.shape) if accumulate else np.empty(self.shape)
        elif out.shape != self.shape or out.dtype != np.float64 or not out.flags.c_contiguous:
            raise ValueError(f"out must be a C-contiguous float64 array of shape {self.shape}")
        # Clamp the round-off tolerance so the kernel never leaves the screen.
        shift = min(max(t, 0.0), self.layer.duration_s) * self._rate_px_s
        _interpolate_shifted(self._flat, self._nx, self._row_offset, self._wy, self._col0, shift, out.reshape(-1), accumulate)
        return out


class Atmosphere:
    """Multi-layer frozen-flow atmosphere: OPD at ground points and times.

    Parameters
    ----------
    r0_m : float
        Total Fried parameter at 500 nm, m.
    L0_m : float
        Outer scale (all layers), m.
    layers : sequence of TurbulentLayer
        Cn^2 fractions must sum to 1 (within 1e-6).
    pixel_scale_m : float
        Screen pixel, m.
    footprint : (xmin, xmax, ymin, ymax)
        Ground box (m) holding every point that will ever be sampled.
    duration_s : float
        Length of the run, s.
    rng : numpy.random.Generator, optional
        Parent generator; one child per layer is spawned from it.
    seed : int or numpy.random.SeedSequence, optional
        Used instead of ``rng`` (exactly one of the two must be given).
    subharmonic_levels : int
        Subharmonic levels of every screen.
    min_screen_size_m : float, optional
        Minimum screen size along and across the wind, default 4 * L0.

    Notes
    -----
    Layer i has :math:`r_{0,i} = r_0 f_i^{-3/5}`, so that
    :math:`\\sum r_{0,i}^{-5/3} = r_0^{-5/3}`. Reproducible: the same seed and
    arguments give the same OPD.
    """

    def __init__(
        self,
        r0_m: float,
        L0_m: float,
        layers: Sequence[TurbulentLayer],
        pixel_scale_m: float,
        footprint: Sequence[float],
        duration_s: float,
        *,
        rng: np.random.Generator | None = None,
        seed: int | np.random.SeedSequence | None = None,
        subharmonic_levels: int = 3,
        min_screen_size_m: float | None = None,
    ) -> None:
        self.r0_m = _check_positive("r0_m", r0_m)
        self.L0_m = _check_positive("L0_m", L0_m)
        layers = tuple(layers)
        if not layers:
            raise ValueError("layers must hold at least one TurbulentLayer")
        for i, lay in enumerate(layers):
            if not isinstance(lay, TurbulentLayer):
                raise TypeError(f"layers[{i}] must be a TurbulentLayer, got {type(lay).__name__}")
        total = sum(lay.cn2_fraction for lay in layers)
        if abs(total - 1.0) > 1e-6:
            raise ValueError(f"cn2_fraction of the layers must sum to 1 (within 1e-6), got {total!r}")
        if (rng is None) == (seed is None):
            raise ValueError("give exactly one of rng (numpy.random.Generator) or seed")
        if rng is None:
            rng = np.random.default_rng(seed)
        elif not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        children = rng.spawn(len(layers))
        self._layers = layers
        self._frozen = tuple(
            FrozenFlowLayer(
                lay,
                self.r0_m * lay.cn2_fraction ** (-3.0 / 5.0),
                self.L0_m,
                pixel_scale_m,
                footprint,
                duration_s,
                child,
                subharmonic_levels=subharmonic_levels,
                min_screen_size_m=min_screen_size_m,
            )
            for lay, child in zip(layers, children)
        )
        self.pixel_scale_m = float(pixel_scale_m)
        self.footprint = self._frozen[0].footprint
        self.duration_s = float(duration_s)

    @property
    def layers(self) -> tuple[TurbulentLayer, ...]:
        """The layers' descriptions."""
        return self._layers

    @property
    def frozen_flow_layers(self) -> tuple[FrozenFlowLayer, ...]:
        """The layers with their screens."""
        return self._frozen

    def r0_at(self, wavelength_m: float) -> float:
        """Total Fried parameter at ``wavelength_m`` (m): r0 (lambda / 500 nm)^(6/5)."""
        return self.r0_m * (_check_positive("wavelength_m", wavelength_m) / REFERENCE_WAVELENGTH_M) ** 1.2

    def opd_m(self, x_m: ArrayLike, y_m: ArrayLike, t_s: ArrayLike) -> NDArray[np.float64]:
        """Total OPD (m), summed over layers, at ground points and times (broadcast together).

        See :meth:`FrozenFlowLayer.opd_m`.
        """
        out = self._frozen[0].opd_m(x_m, y_m, t_s)
        for lay in self._frozen[1:]:
            out += lay.opd_m(x_m, y_m, t_s)
        return out

    def make_sampler(self, x_m: ArrayLike, y_m: ArrayLike) -> "AtmosphereSampler":
        """Precompute fixed points (e.g. all pupils' samples) for fast sampling every frame."""
        return AtmosphereSampler(self, x_m, y_m)


class AtmosphereSampler:
    """Total OPD of an :class:`Atmosphere` at fixed ground points, fast per time step.

    Parameters
    ----------
    atmosphere : Atmosphere
    x_m, y_m : array_like
        Fixed ground points, m.
    """

    def __init__(self, atmosphere: Atmosphere, x_m: ArrayLike, y_m: ArrayLike) -> None:
        self._samplers = tuple(lay.make_sampler(x_m, y_m) for lay in atmosphere.frozen_flow_layers)
        self.shape = self._samplers[0].shape

    def opd_m(self, t_s: float, out: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """Total OPD (m) at the fixed points at time ``t_s`` (s); fills ``out`` if given."""
        out = self._samplers[0].opd_m(t_s, out)
        for s in self._samplers[1:]:
            s.opd_m(t_s, out, accumulate=True)
        return out
