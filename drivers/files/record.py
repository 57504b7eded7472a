"""One telescope's AO telemetry recording, in SI units, as the file readers hand it over.

A `TelemetryRecord` is what `drivers.files.npz`, `drivers.files.aot_read` and
`drivers.files.aot_write` read and write. It holds arrays only and checks them once, on construction, against the conventions
of docs/conventions.md:

- slopes are OPD gradients in m/m (= radians of wavefront tilt), shaped ``(T, 2, N, N)``,
  ``[:, 0]`` the x-slope (along columns j), ``[:, 1]`` the y-slope (along rows i), NaN
  outside ``subap_mask``;
- the interaction matrix has ``2 V`` rows: the x-slopes of the V valid subapertures in
  row-major order, then their y-slopes (`valid_vector` / `grid_from_vector` convert);
- POL slopes are either given (``pol_slopes``) or rebuilt downstream from the residual
  slopes, DM commands, interaction matrix and loop delay,
  ``S_pol[n] = S_res[n] + IM @ V[n - k]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["TelemetryRecord", "valid_vector", "grid_from_vector"]


def valid_vector(slopes: np.ndarray, subap_mask: np.ndarray) -> np.ndarray:
    """Flatten slope grids to the interaction-matrix row order.

    Parameters
    ----------
    slopes : ndarray, shape (..., 2, N, N)
        Slope grids, m/m.
    subap_mask : ndarray of bool, shape (N, N)
        Valid subapertures.

    Returns
    -------
    ndarray, shape (..., 2 V)
        x-slopes of the valid subapertures in row-major order, then the y-slopes.
    """
    slopes = np.asarray(slopes)
    mask = np.asarray(subap_mask, dtype=bool)
    if slopes.shape[-3:] != (2, *mask.shape):
        raise ValueError(f"slopes: expected shape (..., 2, {mask.shape[0]}, {mask.shape[1]}) "
                         f"matching subap_mask, got {slopes.shape}")
    # Boolean indexing of the last two axes walks them in row-major (C) order.
    picked = slopes[..., mask]  # (..., 2, V)
    return picked.reshape(*picked.shape[:-2], 2 * picked.shape[-1])


def grid_from_vector(vector: np.ndarray, subap_mask: np.ndarray) -> np.ndarray:
    """Inverse of `valid_vector`: scatter slope vectors onto the grid, NaN outside the mask.

    Parameters
    ----------
    vector : ndarray, shape (..., 2 V)
        x-slopes of the valid subapertures in row-major order, then the y-slopes, m/m.
    subap_mask : ndarray of bool, shape (N, N)
        Valid subapertures (V = ``subap_mask.sum()``).

    Returns
    -------
    ndarray, shape (..., 2, N, N)
        Slope grids; floating dtype of ``vector`` (float64 for integer input).
    """
    vector = np.asarray(vector)
    mask = np.asarray(subap_mask, dtype=bool)
    n_valid = int(mask.sum())
    if vector.shape[-1:] != (2 * n_valid,):
        raise ValueError(f"vector: expected last axis 2*V = {2 * n_valid} for subap_mask, "
                         f"got shape {vector.shape}")
    dtype = vector.dtype if np.issubdtype(vector.dtype, np.floating) else np.float64
    grid = np.full((*vector.shape[:-1], 2, *mask.shape), np.nan, dtype=dtype)
    grid[..., mask] = vector.reshape(*vector.shape[:-1], 2, n_valid)
    return grid


def _float_array(name: str, value, ndim: int | None = None) -> np.ndarray:
    """Return ``value`` as a real floating array (integers promoted to float64)."""
    arr = np.asarray(value)
    if np.issubdtype(arr.dtype, np.integer):
        arr = arr.astype(np.float64)
    elif not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(f"{name}: expected a real floating-point array, got dtype {arr.dtype}")
    if ndim is not None and arr.ndim != ndim:
        raise ValueError(f"{name}: expected {ndim} dimension(s), got shape {arr.shape}")
    return arr


def _positive(name: str, value, *, allow_zero: bool = False, allow_inf: bool = False) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {value!r}") from None
    ok = (out >= 0 if allow_zero else out > 0) and (np.isfinite(out) or (allow_inf and out == np.inf))
    if not ok:
        what = "non-negative" if allow_zero else "positive"
        raise ValueError(f"{name}: expected a {what}{'' if allow_inf else ' finite'} value, got {value!r}")
    return out


@dataclass(eq=False)  # arrays: element-wise == has no single truth value
class TelemetryRecord:
    """One telescope's AO telemetry recording, SI units.

    Either ``pol_slopes`` or the triple (``residual_slopes``, ``dm_commands``,
    ``interaction_matrix``, with ``loop_delay_frames``) must be given; both may be.

    Parameters
    ----------
    frame_rate_hz : float
        AO loop frame rate, Hz.
    subap_pitch_m : float
        Subaperture size on the pupil, m. Subaperture (i, j) sits at
        x = j * pitch, y = i * pitch.
    subap_mask : ndarray of bool, shape (N, N)
        Valid subapertures; V = ``subap_mask.sum()``.
    residual_slopes : ndarray, shape (T, 2, N, N), optional
        Closed-loop residual slopes, m/m, NaN outside the mask.
    dm_commands : ndarray, shape (T, A), optional
        Commands sent to all A actuators (DM and tip-tilt together), in the units the
        interaction matrix expects.
    interaction_matrix : ndarray, shape (2 V, A), optional
        Slopes (m/m) per unit command; rows: x-slopes of valid subapertures row-major,
        then y-slopes.
    loop_delay_frames : int, optional
        k in ``S_pol[n] = S_res[n] + IM @ V[n - k]``, frames; required with the triple.
    pol_slopes : ndarray, shape (T, 2, N, N), optional
        Pseudo-open-loop slopes, m/m, NaN outside the mask.
    frame_counter : ndarray of int64, shape (T,), optional
        RTC frame counters (authoritative time base).
    timestamp_s : ndarray, shape (T,), optional
        Frame times, s.
    true_piston_m : ndarray, shape (T,), optional
        Simulated atmospheric piston over the pupil, m (simulator truth).
    telescope : str
        Telescope name, e.g. ``"UT1"``.
    ft_opd_m, ft_time_s : ndarray, shape (K,), optional
        Fringe-tracker OPD samples (m) and their times (s), on the FT's own clock;
        given together.
    telescope_diameter_m, central_obstruction_m : float, optional
        Pupil outer diameter and central obstruction diameter, m.
    wfs_wavelength_m : float, optional
        WFS sensing wavelength, m.
    pixel_scale_arcsec : float, optional
        WFS detector pixel scale, arcsec per pixel.
    r0_m : float, optional
        Fried parameter at 500 nm, zenith, m.
    L0_m : float, optional
        Outer scale, m (``inf`` for Kolmogorov).
    layer_altitudes_m, layer_weights, layer_wind_speeds_m_s, layer_wind_directions_deg : \
ndarray, shape (L,), optional
        Turbulence layers: altitude (m), fractional Cn2 weight, wind speed (m/s) and
        direction (deg counter-clockwise from the WFS +x axis, direction the layer moves
        towards). Those given must share L.

    Raises
    ------
    ValueError
        On any shape, dtype or consistency error, naming the array and what was expected.
    """

    frame_rate_hz: float
    subap_pitch_m: float
    subap_mask: np.ndarray
    residual_slopes: np.ndarray | None = None
    dm_commands: np.ndarray | None = None
    interaction_matrix: np.ndarray | None = None
    loop_delay_frames: int | None = None
    pol_slopes: np.ndarray | None = None
    frame_counter: np.ndarray | None = None
    timestamp_s: np.ndarray | None = None
    true_piston_m: np.ndarray | None = None
    telescope: str = ""
    ft_opd_m: np.ndarray | None = None
    ft_time_s: np.ndarray | None = None
    telescope_diameter_m: float | None = None
    central_obstruction_m: float | None = None
    wfs_wavelength_m: float | None = None
    pixel_scale_arcsec: float | None = None
    r0_m: float | None = None
    L0_m: float | None = None
    layer_altitudes_m: np.ndarray | None = None
    layer_weights: np.ndarray | None = None
    layer_wind_speeds_m_s: np.ndarray | None = None
    layer_wind_directions_deg: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.frame_rate_hz = _positive("frame_rate_hz", self.frame_rate_hz)
        self.subap_pitch_m = _positive("subap_pitch_m", self.subap_pitch_m)
        self._check_mask()
        self._check_slopes_and_loop()
        self._check_time_series()
        self._check_metadata()

    # -- validation ---------------------------------------------------------------------

    def _check_mask(self) -> None:
        mask = np.asarray(self.subap_mask)
        if mask.dtype != bool:
            raise ValueError(f"subap_mask: expected dtype bool, got {mask.dtype}")
        if mask.ndim != 2 or mask.shape[0] != mask.shape[1] or mask.shape[0] == 0:
            raise ValueError(f"subap_mask: expected a square (N, N) array, got shape {mask.shape}")
        if not mask.any():
            raise ValueError("subap_mask: expected at least one valid subaperture, got none")
        self.subap_mask = mask

    def _check_grid(self, name: str, value) -> np.ndarray:
        arr = _float_array(name, value)
        n = self.subap_mask.shape[0]
        if arr.ndim != 4 or arr.shape[1:] != (2, n, n):
            raise ValueError(f"{name}: expected shape (T, 2, {n}, {n}) matching subap_mask, "
                             f"got {arr.shape}")
        outside = arr[:, :, ~self.subap_mask]
        if not np.isnan(outside).all():
            raise ValueError(f"{name}: expected NaN outside subap_mask, found "
                             f"{int((~np.isnan(outside)).sum())} non-NaN values there "
                             f"(use grid_from_vector to build grids)")
        return arr

    def _check_slopes_and_loop(self) -> None:
        triple = {"residual_slopes": self.residual_slopes, "dm_commands": self.dm_commands,
                  "interaction_matrix": self.interaction_matrix}
        given = [k for k, v in triple.items() if v is not None]
        if given and len(given) < 3:
            missing = [k for k in triple if k not in given]
            raise ValueError(f"{', '.join(missing)}: required together with {', '.join(given)} "
                             f"(POL slopes are rebuilt from all three)")
        if not given and self.pol_slopes is None:
            raise ValueError("pol_slopes: required when residual_slopes, dm_commands and "
                             "interaction_matrix are not given")
        if self.pol_slopes is not None:
            self.pol_slopes = self._check_grid("pol_slopes", self.pol_slopes)
        if given:
            self.residual_slopes = self._check_grid("residual_slopes", self.residual_slopes)
            n_frames = self.residual_slopes.shape[0]
            if self.pol_slopes is not None and self.pol_slopes.shape[0] != n_frames:
                raise ValueError(f"pol_slopes: expected {n_frames} frames like residual_slopes, "
                                 f"got {self.pol_slopes.shape[0]}")
            self.dm_commands = _float_array("dm_commands", self.dm_commands, ndim=2)
            if self.dm_commands.shape[0] != n_frames:
                raise ValueError(f"dm_commands: expected shape ({n_frames}, A) matching "
                                 f"residual_slopes, got {self.dm_commands.shape}")
            n_act = self.dm_commands.shape[1]
            self.interaction_matrix = _float_array("interaction_matrix", self.interaction_matrix,
                                                   ndim=2)
            expected = (2 * self.n_valid, n_act)
            if self.interaction_matrix.shape != expected:
                raise ValueError(f"interaction_matrix: expected shape (2V, A) = {expected} "
                                 f"for {self.n_valid} valid subapertures and {n_act} actuators, "
                                 f"got {self.interaction_matrix.shape}")
            if self.loop_delay_frames is None:
                raise ValueError("loop_delay_frames: required with residual_slopes, "
                                 "dm_commands and interaction_matrix")
        if self.loop_delay_frames is not None:
            delay = self.loop_delay_frames
            if isinstance(delay, (bool, np.bool_)) or not isinstance(delay, (int, np.integer)) \
                    or delay < 0:
                raise ValueError(f"loop_delay_frames: expected a non-negative integer, got {delay!r}")
            self.loop_delay_frames = int(delay)

    def _check_time_series(self) -> None:
        n_frames = self.n_frames
        if self.frame_counter is not None:
            fc = np.asarray(self.frame_counter)
            if not np.issubdtype(fc.dtype, np.integer):
                raise ValueError(f"frame_counter: expected an integer array, got dtype {fc.dtype}")
            self.frame_counter = fc.astype(np.int64, copy=False)
        for name in ("frame_counter", "timestamp_s", "true_piston_m"):
            value = getattr(self, name)
            if value is None:
                continue
            arr = value if name == "frame_counter" else _float_array(name, value)
            if arr.shape != (n_frames,):
                raise ValueError(f"{name}: expected shape ({n_frames},) matching the slopes, "
                                 f"got {arr.shape}")
            setattr(self, name, arr)
        if (self.ft_opd_m is None) != (self.ft_time_s is None):
            raise ValueError("ft_opd_m, ft_time_s: expected both or neither")
        if self.ft_opd_m is not None:
            self.ft_opd_m = _float_array("ft_opd_m", self.ft_opd_m, ndim=1)
            self.ft_time_s = _float_array("ft_time_s", self.ft_time_s, ndim=1)
            if self.ft_opd_m.shape != self.ft_time_s.shape:
                raise ValueError(f"ft_time_s: expected shape {self.ft_opd_m.shape} like ft_opd_m, "
                                 f"got {self.ft_time_s.shape}")

    def _check_metadata(self) -> None:
        if not isinstance(self.telescope, str):
            raise ValueError(f"telescope: expected a str, got {type(self.telescope).__name__}")
        for name in ("telescope_diameter_m", "wfs_wavelength_m", "pixel_scale_arcsec", "r0_m"):
            if getattr(self, name) is not None:
                setattr(self, name, _positive(name, getattr(self, name)))
        if self.L0_m is not None:
            self.L0_m = _positive("L0_m", self.L0_m, allow_inf=True)
        if self.central_obstruction_m is not None:
            self.central_obstruction_m = _positive("central_obstruction_m",
                                                   self.central_obstruction_m, allow_zero=True)
            if self.telescope_diameter_m is not None and \
                    self.central_obstruction_m >= self.telescope_diameter_m:
                raise ValueError(f"central_obstruction_m: expected < telescope_diameter_m = "
                                 f"{self.telescope_diameter_m}, got {self.central_obstruction_m}")
        n_layers = None
        for name in ("layer_altitudes_m", "layer_weights", "layer_wind_speeds_m_s",
                     "layer_wind_directions_deg"):
            value = getattr(self, name)
            if value is None:
                continue
            arr = _float_array(name, value, ndim=1)
            if not np.isfinite(arr).all():
                raise ValueError(f"{name}: expected finite values")
            if n_layers is None:
                n_layers = arr.shape[0]
            elif arr.shape[0] != n_layers:
                raise ValueError(f"{name}: expected {n_layers} layers like the other layer "
                                 f"arrays, got {arr.shape[0]}")
            if name != "layer_wind_directions_deg" and (arr < 0).any():
                raise ValueError(f"{name}: expected non-negative values")
            setattr(self, name, arr)

    # -- derived quantities ----------------------------------------------------------

    @property
    def n_frames(self) -> int:
        """T, number of frames."""
        slopes = self.residual_slopes if self.residual_slopes is not None else self.pol_slopes
        return int(slopes.shape[0])

    @property
    def n_valid(self) -> int:
        """V, number of valid subapertures."""
        return int(self.subap_mask.sum())

    @property
    def n_actuators(self) -> int | None:
        """A, number of commanded actuators, or None without DM commands."""
        return None if self.dm_commands is None else int(self.dm_commands.shape[1])

    @property
    def has_loop_data(self) -> bool:
        """True when the residual slopes, DM commands and interaction matrix are present."""
        return self.residual_slopes is not None

    def valid_vector(self, slopes: np.ndarray) -> np.ndarray:
        """Slope grids (..., 2, N, N) -> vectors (..., 2 V) in interaction-matrix row order."""
        return valid_vector(slopes, self.subap_mask)

    def grid_from_vector(self, vector: np.ndarray) -> np.ndarray:
        """Vectors (..., 2 V) -> slope grids (..., 2, N, N), NaN outside the mask."""
        return grid_from_vector(vector, self.subap_mask)
