"""Interferometric array geometry: stations and baselines.

The OPD of baseline (i, j) is the difference of the two telescopes' optical
paths, OPD_ij = P_i - P_j, the sign of Perera et al. (2021, eq. 3). A delay
line at position d_i removes d_i from its telescope's path, so the residual
seen by the fringe tracker is (P_i - d_i) - (P_j - d_j).
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np


@dataclass(frozen=True)
class Baseline:
    """A pair of telescopes, by index and name, and its length in metres."""

    first: int
    second: int
    name: str
    length_m: float


class ArrayGeometry:
    """Telescope stations and every baseline between them.

    Parameters
    ----------
    names : sequence of str
        Telescope names, in the order of every per-telescope array.
    positions_m : array_like, shape (n, 2)
        Station (x, y) coordinates, m.
    """

    def __init__(self, names: list[str], positions_m: np.ndarray) -> None:
        positions_m = np.asarray(positions_m, dtype=float)
        if positions_m.shape != (len(names), 2):
            raise ValueError(
                f"positions_m: expected shape ({len(names)}, 2), got {positions_m.shape}"
            )
        self.names = list(names)
        self.positions_m = positions_m
        self.baselines = [
            Baseline(i, j, f"{names[i]}{names[j]}", float(np.hypot(*(positions_m[j] - positions_m[i]))))
            for i, j in combinations(range(len(names)), 2)
        ]
        self._first = np.array([b.first for b in self.baselines], dtype=int)
        self._second = np.array([b.second for b in self.baselines], dtype=int)

    @property
    def n_telescopes(self) -> int:
        """Number of telescopes."""
        return len(self.names)

    @property
    def n_baselines(self) -> int:
        """Number of baselines, n (n - 1) / 2."""
        return len(self.baselines)

    def opd_m(self, per_telescope_m: np.ndarray) -> np.ndarray:
        """Baseline differences P_i - P_j of per-telescope paths (..., n) -> (..., n_baselines)."""
        per_telescope_m = np.asarray(per_telescope_m)
        return per_telescope_m[..., self._first] - per_telescope_m[..., self._second]

    def incidence_matrix(self) -> np.ndarray:
        """Matrix B (n_baselines, n) with OPD = B @ P: +1 at the first telescope, -1 at the second."""
        matrix = np.zeros((self.n_baselines, self.n_telescopes))
        rows = np.arange(self.n_baselines)
        matrix[rows, self._first] = 1.0
        matrix[rows, self._second] = -1.0
        return matrix
