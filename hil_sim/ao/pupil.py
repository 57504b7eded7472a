"""Telescope pupil sampled on the simulation grid, and its subaperture tiling.

The pupil of diameter D is tiled by N x N square subapertures of pitch
D / N, each sampled by p x p pixels of size dx = D / (N p). The wavefront is
sampled at the pixel *corners*, an (N p + 1) x (N p + 1) grid, so that the
gradient over a pixel is that of the bilinear patch through its four corners
and the subaperture slopes cover the subaperture's full width.

Axes (docs/conventions.md): pixel (i, j) sits at x = j dx, y = i dx relative to the
pupil's lower-left corner; rows are y, columns x.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Pupil:
    """Annular pupil with its subaperture grid.

    Parameters
    ----------
    diameter_m : float
        Outer diameter D, m.
    obstruction_m : float
        Central obstruction diameter d, m.
    subapertures : int
        N, subapertures across the pupil.
    pixels_per_subaperture : int
        p, simulation pixels across one subaperture.
    min_illumination : float
        A subaperture is valid when at least this fraction of its pixels is
        illuminated (0.5 gives VLT/CIAO's 68 valid subapertures of 9 x 9).
    """

    diameter_m: float
    obstruction_m: float
    subapertures: int
    pixels_per_subaperture: int
    min_illumination: float = 0.5
    pixel_mask: np.ndarray = field(init=False, repr=False)
    subap_mask: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not 0 <= self.obstruction_m < self.diameter_m:
            raise ValueError(
                f"obstruction_m must be in [0, diameter_m={self.diameter_m}), got {self.obstruction_m}"
            )
        if self.subapertures < 1 or self.pixels_per_subaperture < 2:
            raise ValueError("subapertures must be >= 1 and pixels_per_subaperture >= 2")
        n, p = self.subapertures, self.pixels_per_subaperture
        centres = (np.arange(n * p) + 0.5) * self.pixel_m - self.diameter_m / 2
        radius = np.hypot(*np.meshgrid(centres, centres))
        pixel_mask = (radius <= self.diameter_m / 2) & (radius >= self.obstruction_m / 2)
        illumination = pixel_mask.reshape(n, p, n, p).mean(axis=(1, 3))
        subap_mask = illumination >= self.min_illumination
        if not subap_mask.any():
            raise ValueError("no valid subaperture: lower min_illumination")
        # Pixels of invalid subapertures are not seen by the WFS; the pupil
        # (for piston) keeps every illuminated pixel.
        object.__setattr__(self, "pixel_mask", pixel_mask)
        object.__setattr__(self, "subap_mask", subap_mask)

    @property
    def pitch_m(self) -> float:
        """Subaperture size on the pupil, m."""
        return self.diameter_m / self.subapertures

    @property
    def pixel_m(self) -> float:
        """Simulation pixel size dx, m."""
        return self.diameter_m / (self.subapertures * self.pixels_per_subaperture)

    @property
    def n_pixels(self) -> int:
        """Pixels across the pupil, N p."""
        return self.subapertures * self.pixels_per_subaperture

    @property
    def n_valid(self) -> int:
        """Number of valid subapertures."""
        return int(self.subap_mask.sum())

    def corner_coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        """Pupil-centred coordinates of the corner grid, m.

        Returns
        -------
        x_m, y_m : ndarray, shape (N p + 1, N p + 1)
            x along columns, y along rows, origin at the pupil centre.
        """
        edges = np.arange(self.n_pixels + 1) * self.pixel_m - self.diameter_m / 2
        return np.meshgrid(edges, edges)

    def corner_area_weights(self, supersampling: int = 8) -> np.ndarray:
        """Weights of the corner samples for the pupil average (piston), summing to 1.

        Each corner sample stands for the dx x dx cell centred on it, weighted by
        the fraction of that cell inside the annulus (by ``supersampling``^2 sub-
        samples). This is a point-sampled pupil integral with an anti-aliased edge:
        unlike averaging the bilinear patches of the lit pixels, it does not
        low-pass the wavefront by a pixel-sized tent (a loss of ~40 % of the
        piston PSD at 15 Hz for 0.15 m pixels at 10 m/s), and its edge is the
        real circle, not a staircase.

        Returns
        -------
        ndarray, shape ((N p + 1)^2,)
        """
        x, y = self.corner_coordinates()
        offsets = ((np.arange(supersampling) + 0.5) / supersampling - 0.5) * self.pixel_m
        inside = np.zeros(x.shape)
        for ox in offsets:
            for oy in offsets:
                radius = np.hypot(x + ox, y + oy)
                inside += (radius <= self.diameter_m / 2) & (radius >= self.obstruction_m / 2)
        return (inside / inside.sum()).ravel()

