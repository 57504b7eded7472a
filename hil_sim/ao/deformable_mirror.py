"""Wavefront correctors: a tip-tilt mirror and a deformable mirror (DM).

The correction is linear in the commands V: the mirrors' OPD on the corner
grid is ``M @ V`` and it is *subtracted* from the incoming wavefront, so the
residual wavefront is W - M V. With this sign the slopes of the correction,
IM = G M, make the pseudo-open-loop slopes S_pol = S_res + IM V (Perera et
al. 2021, eq. 1).

Commands: the DM's actuator commands come first, in metres of OPD; when a
tip-tilt mirror is present, the last two, V[-2] and V[-1], are its tip and
tilt in m/m of OPD gradient (radians of wavefront tilt) along x and y. This is
the order CIAO records (HODM, then the tip-tilt mirror).

DM influence functions are Gaussians exp(ln(c) (r / s)^2) with coupling c at
the actuator spacing s, truncated where they fall below 1e-3 so the influence matrix
stays sparse. Not modelled: hysteresis, creep, actuator saturation and the
bimorph nature of CIAO's real HODM.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from hil_sim.ao.pupil import Pupil

_TRUNCATION = 1e-3


class Corrector:
    """Tip-tilt mirror plus deformable mirror acting on a pupil's corner grid.

    Parameters
    ----------
    pupil : Pupil
        The pupil sampled by the simulation.
    layout : {"fried", "rings"}
        ``"fried"``: one actuator at every corner of every valid subaperture,
        spacing = subaperture pitch (the usual Shack-Hartmann geometry).
        ``"rings"``: concentric rings of actuators, ``ring_actuators[k]`` on a
        ring of radius (k + 1/2) / n_rings * actuator_radius_frac * D, spacing
        = that radius step; a stand-in for a bimorph's electrode rings (CIAO's
        60-electrode HODM).
    coupling : float
        Influence at one actuator spacing, in (0, 1).
    tip_tilt_mirror : bool
        Whether a separate tip-tilt mirror provides V[-2], V[-1].
    ring_actuators : sequence of int, optional
        Actuators per ring, innermost first (``"rings"`` only).
    actuator_radius_frac : float
        Outer ring extent in pupil diameters (``"rings"`` only).
    expected_actuators : int, optional
        If given, the geometry must produce exactly this many DM actuators.
    """

    def __init__(
        self,
        pupil: Pupil,
        layout: str,
        coupling: float,
        tip_tilt_mirror: bool = True,
        ring_actuators: tuple[int, ...] = (),
        actuator_radius_frac: float = 0.5,
        expected_actuators: int | None = None,
    ) -> None:
        if not 0 < coupling < 1:
            raise ValueError(f"coupling must be in (0, 1), got {coupling}")
        self.pupil = pupil
        self.tip_tilt_mirror = tip_tilt_mirror
        if layout == "fried":
            self.actuator_x_m, self.actuator_y_m = self._fried_positions(pupil)
            self.actuator_pitch_m = pupil.pitch_m
        elif layout == "rings":
            if not ring_actuators or min(ring_actuators) < 1:
                raise ValueError("rings layout needs ring_actuators, each >= 1")
            step = actuator_radius_frac * pupil.diameter_m / len(ring_actuators)
            xs, ys = [], []
            for k, count in enumerate(ring_actuators):
                # Alternate rings are rotated by half a step so they interleave.
                angle = 2 * np.pi * (np.arange(count) + 0.5 * (k % 2)) / count
                xs.append((k + 0.5) * step * np.cos(angle))
                ys.append((k + 0.5) * step * np.sin(angle))
            self.actuator_x_m, self.actuator_y_m = np.concatenate(xs), np.concatenate(ys)
            self.actuator_pitch_m = step
        else:
            raise ValueError(f"layout must be 'fried' or 'rings', got {layout!r}")
        if expected_actuators is not None and self.n_dm != expected_actuators:
            raise ValueError(
                f"dm geometry: the {layout} layout gives {self.n_dm} actuators, "
                f"configured {expected_actuators}"
            )
        self.influence = self._build_influence(coupling)

    @staticmethod
    def _fried_positions(pupil: Pupil) -> tuple[np.ndarray, np.ndarray]:
        """Corners of the valid subapertures, pupil-centred, m."""
        n = pupil.subapertures
        corners = np.zeros((n + 1, n + 1), dtype=bool)
        for di in (0, 1):
            for dj in (0, 1):
                corners[di : di + n, dj : dj + n] |= pupil.subap_mask
        i, j = np.nonzero(corners)
        return j * pupil.pitch_m - pupil.diameter_m / 2, i * pupil.pitch_m - pupil.diameter_m / 2

    @property
    def n_dm(self) -> int:
        """Number of DM actuators."""
        return self.actuator_x_m.size

    @property
    def n_commands(self) -> int:
        """Length A of the command vector (DM first, then the tip-tilt mirror)."""
        return self.n_dm + (2 if self.tip_tilt_mirror else 0)

    @property
    def dm_slice(self) -> slice:
        """Slice of the DM actuators in the command vector."""
        return slice(0, self.n_dm)

    def _build_influence(self, coupling: float) -> sp.csc_matrix:
        x, y = self.pupil.corner_coordinates()
        x, y = x.ravel(), y.ravel()
        columns = []
        if self.tip_tilt_mirror:
            # A tilt of 1 m/m is an OPD ramp of slope 1 through the pupil centre.
            columns = [sp.csc_matrix(x[:, None]), sp.csc_matrix(y[:, None])]
        alpha = -np.log(coupling) / self.actuator_pitch_m**2
        reach = np.sqrt(-np.log(_TRUNCATION) / alpha)
        rows, cols, vals = [], [], []
        for a, (xa, ya) in enumerate(zip(self.actuator_x_m, self.actuator_y_m)):
            near = np.flatnonzero((np.abs(x - xa) <= reach) & (np.abs(y - ya) <= reach))
            r2 = (x[near] - xa) ** 2 + (y[near] - ya) ** 2
            value = np.exp(-alpha * r2)
            strong = value >= _TRUNCATION
            rows.append(near[strong])
            cols.append(np.full(strong.sum(), a))
            vals.append(value[strong])
        dm = sp.csc_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
            shape=(x.size, self.n_dm),
        )
        return sp.hstack([dm] + columns, format="csc")

    def opd_m(self, commands: np.ndarray) -> np.ndarray:
        """OPD of the correction on the corner grid, m (subtracted from the wavefront)."""
        return self.influence @ commands
