"""Geometric Shack-Hartmann wavefront sensor with photon and read noise.

Each slope is the mean OPD gradient over the illuminated pixels of a
subaperture (a geometric, i.e. infinitely fine, centroid): for pixel (i, j)
with corner samples W,

    dW/dx = [(W[i, j+1] + W[i+1, j+1]) - (W[i, j] + W[i+1, j])] / (2 dx)

and likewise along y, averaged over the subaperture. Slopes are OPD
gradients in m/m, which equal the wavefront tilt angle in radians.

Noise (Rousset 1999, "Wave-front sensors", in Roddier (ed.), Adaptive
Optics in Astronomy, eqs. 5.30-5.31) for a centre-of-gravity centroid, as
phase variance over the subaperture in rad^2 at the WFS wavelength:

    photon:  sigma_phi^2 = pi^2 / (2 N_ph) (N_T / N_D)^2
    read:    sigma_phi^2 = pi^2 / 3 (sigma_e / N_ph)^2 (N_s^2 / N_D)^2

with N_T the spot FWHM and N_D the diffraction FWHM lambda / d (both in
pixels) and N_s the pixels across the subaperture's field. The tilt noise is
sigma_theta = lambda / (2 pi d) sigma_phi.

Not modelled: the spot image itself (no truncation by the field stop, no
nonlinearity of a quad cell, no cross-talk), scintillation and the WFS's
exposure averaging (slopes are instantaneous at the frame time).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from hil_sim.ao.pupil import Pupil

ARCSEC = np.pi / 180 / 3600


def centroid_noise_rms_rad(
    photons: float,
    wavelength_m: float,
    subaperture_m: float,
    spot_fwhm_arcsec: float,
    pixel_scale_arcsec: float,
    field_pixels: int,
    read_noise_electrons: float = 0.0,
) -> float:
    """Tilt noise of one slope axis, rad (= m/m), after Rousset (1999).

    Parameters
    ----------
    photons : float
        Detected photons per subaperture per frame; 0 or inf means noiseless.
    wavelength_m : float
        WFS wavelength, m.
    subaperture_m : float
        Subaperture size d on the pupil, m.
    spot_fwhm_arcsec : float
        Spot FWHM, arcsec (seeing lambda / r0 or diffraction, whichever larger).
    pixel_scale_arcsec : float
        Detector pixel scale, arcsec.
    field_pixels : int
        Pixels across the subaperture field, N_s.
    read_noise_electrons : float
        Read noise per pixel, e- rms.

    Returns
    -------
    float
        sigma_theta, rad rms per axis.
    """
    if photons == 0 or not np.isfinite(photons):
        return 0.0
    diffraction_arcsec = wavelength_m / subaperture_m / ARCSEC
    n_d = diffraction_arcsec / pixel_scale_arcsec
    n_t = max(spot_fwhm_arcsec, diffraction_arcsec) / pixel_scale_arcsec
    var_phi = np.pi**2 / (2 * photons) * (n_t / n_d) ** 2
    var_phi += np.pi**2 / 3 * (read_noise_electrons / photons) ** 2 * (field_pixels**2 / n_d) ** 2
    return float(wavelength_m / (2 * np.pi * subaperture_m) * np.sqrt(var_phi))


class ShackHartmann:
    """Geometric Shack-Hartmann on a :class:`~hil_sim.ao.pupil.Pupil`.

    Parameters
    ----------
    pupil : Pupil
        Pupil and subaperture grid.
    noise_rms_rad : float
        Slope noise per axis and subaperture, m/m rms (see
        :func:`centroid_noise_rms_rad`); 0 for noiseless.

    Notes
    -----
    The slope operator is a sparse matrix ``G`` of shape (2 V, (Np+1)^2)
    acting on the corner samples; its rows follow the order of docs/conventions.md: the
    x-slopes of the valid subapertures in row-major order, then the y-slopes.
    """

    def __init__(self, pupil: Pupil, noise_rms_rad: float = 0.0) -> None:
        if noise_rms_rad < 0:
            raise ValueError(f"noise_rms_rad must be >= 0, got {noise_rms_rad}")
        self.pupil = pupil
        self.noise_rms_rad = float(noise_rms_rad)
        self.slope_operator = self._build_slope_operator()
        # The pupil average (piston), which the WFS cannot see; kept here beside
        # the slope operator since both act on the same corner samples.
        self.piston_weights = pupil.corner_area_weights()
        flat = np.flatnonzero(pupil.subap_mask.ravel())
        self._flat_valid = np.concatenate([flat, flat + pupil.subap_mask.size])

    @property
    def n_valid(self) -> int:
        """Number of valid subapertures V."""
        return self.pupil.n_valid

    def _pixel_corners(self) -> tuple[np.ndarray, ...]:
        n = self.pupil.n_pixels
        i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        stride = n + 1
        c00 = i * stride + j
        return c00, c00 + 1, c00 + stride, c00 + stride + 1

    def _build_slope_operator(self) -> sp.csr_matrix:
        pupil = self.pupil
        n, p = pupil.subapertures, pupil.pixels_per_subaperture
        c00, c01, c10, c11 = self._pixel_corners()
        # Index of each pixel's valid subaperture, -1 where not used.
        valid_index = -np.ones((n, n), dtype=np.int64)
        valid_index[pupil.subap_mask] = np.arange(pupil.n_valid)
        pixel_subap = np.repeat(np.repeat(valid_index, p, axis=0), p, axis=1)
        used = pupil.pixel_mask & (pixel_subap >= 0)
        row = pixel_subap[used]
        counts = np.bincount(row, minlength=pupil.n_valid).astype(float)
        weight = 1.0 / (2 * pupil.pixel_m * counts[row])
        rows, cols, vals = [], [], []
        for axis, (plus, minus) in enumerate((((c01, c11), (c00, c10)), ((c10, c11), (c00, c01)))):
            offset = axis * pupil.n_valid
            for corners, sign in ((plus, 1.0), (minus, -1.0)):
                for corner in corners:
                    rows.append(row + offset)
                    cols.append(corner[used])
                    vals.append(sign * weight)
        size = (pupil.n_pixels + 1) ** 2
        return sp.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
            shape=(2 * pupil.n_valid, size),
        )

    def measure(
        self, opd_corners_m: np.ndarray, rng: np.random.Generator | None = None
    ) -> np.ndarray:
        """Slopes of a wavefront, m/m.

        Parameters
        ----------
        opd_corners_m : ndarray, shape ((Np+1)^2,)
            OPD at the corner grid (row-major), m.
        rng : numpy.random.Generator, optional
            Noise source; required when ``noise_rms_rad > 0``.

        Returns
        -------
        ndarray, shape (2 V,)
            x-slopes of the valid subapertures then y-slopes.
        """
        slopes = self.slope_operator @ opd_corners_m
        if self.noise_rms_rad > 0:
            if rng is None:
                raise ValueError("rng is required for a noisy Shack-Hartmann")
            slopes += rng.normal(0.0, self.noise_rms_rad, slopes.shape)
        return slopes

    def to_grid(self, slopes: np.ndarray) -> np.ndarray:
        """Slope vector(s) (..., 2 V) onto the (..., 2, N, N) grid, NaN outside the mask."""
        n = self.pupil.subapertures
        lead = slopes.shape[:-1]
        if not lead:  # the per-frame path: a flat fancy-index assignment is fastest
            grid = np.full(2 * n * n, np.nan)
            grid[self._flat_valid] = slopes
            return grid.reshape(2, n, n)
        grid = np.full(lead + (2, n, n), np.nan)
        grid[..., self.pupil.subap_mask] = slopes.reshape(lead + (2, self.n_valid))
        return grid
