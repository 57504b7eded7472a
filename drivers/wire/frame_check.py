"""An AO frame checked against its telescope's static data (docs/protocol.md, "Receiver obligations").

A frame that decodes is well formed on the wire, but it may still not belong to the loop the
static data describes: another grid, another number of DM commands, values where the mask
says there is no subaperture, or numbers no wavefront sensor can produce. `StaticFrameCheck`
is that test for one telescope, made once from its static data and run on every frame; it
returns the drop reason (a ledger reason) or None. What the pipeline receives has:

- slopes of shape ``(2, N, N)`` with the static data's N, NaN outside the subaperture mask;
- inside the mask, finite slopes with ``|s| <= max_slope_rad`` (in m/m, after the unit
  conversion), or NaN: the documented "no measurement" of that subaperture in that frame;
- exactly ``A`` DM commands (the interaction matrix's columns), all finite, with
  ``|v| <= max_command`` when a bound is given.

The check costs one pass over the frame's values (a few microseconds for a 40x40 grid).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["DEFAULT_MAX_SLOPE_RAD", "StaticFrameCheck"]

#: Default bound on a slope, m/m (= rad): 10 x the 2 arcsec field of view of a CIAO-like
#: Shack-Hartmann subaperture (9.7e-5 rad), rounded up. No centroid can lie beyond its field.
DEFAULT_MAX_SLOPE_RAD = 1e-4


@dataclass(frozen=True)
class StaticFrameCheck:
    """The checks of one telescope's frames against its static data.

    Parameters
    ----------
    subap_mask : ndarray of bool, shape (N, N)
        Valid subapertures.
    n_commands : int
        DM commands per frame, ``A``.
    max_slope_rad : float
        Largest accepted ``|slope|`` in a valid subaperture, m/m.
    max_command : float or None
        Largest accepted ``|command|`` (units of the interaction matrix's columns); None:
        any finite value.
    """

    subap_mask: NDArray[np.bool_]
    n_commands: int
    max_slope_rad: float = DEFAULT_MAX_SLOPE_RAD
    max_command: float | None = None

    def __post_init__(self) -> None:
        if not self.max_slope_rad > 0:
            raise ValueError(f"max_slope_rad must be > 0 m/m, got {self.max_slope_rad!r}")
        if self.max_command is not None and not self.max_command > 0:
            raise ValueError(f"max_command must be > 0, got {self.max_command!r}")
        mask = np.asarray(self.subap_mask, dtype=bool)
        object.__setattr__(self, "subap_mask", mask)
        object.__setattr__(self, "_outside", ~mask)

    @classmethod
    def from_static(cls, static, max_slope_rad: float = DEFAULT_MAX_SLOPE_RAD,
                    max_command: float | None = None) -> StaticFrameCheck:
        """The check for the telescope whose :class:`drivers.wire.ao.StaticData` is ``static``."""
        return cls(np.asarray(static.subap_mask, dtype=bool), int(static.interaction_matrix.shape[1]),
                   max_slope_rad, max_command)

    def reason(self, slopes: NDArray[np.floating], commands: NDArray[np.floating]) -> str | None:
        """The drop reason of a decoded frame, or None if the pipeline can use it.

        Parameters
        ----------
        slopes : ndarray, shape (2, N', N')
            Residual slopes, m/m (already converted from the static data's units).
        commands : ndarray, shape (A',)
            DM commands.

        Returns
        -------
        str or None
            ``"grid mismatch"`` (N' != N), ``"command count mismatch"`` (A' != A),
            ``"mask mismatch"`` (a number outside the mask, where the protocol has NaN),
            ``"bad value"`` (an infinite slope, or a non-finite command) or ``"out of
            range"`` (a finite value beyond its bound).
        """
        n = self.subap_mask.shape[0]
        if slopes.shape != (2, n, n):
            return "grid mismatch"
        if commands.shape != (self.n_commands,):
            return "command count mismatch"
        if not np.isnan(slopes[:, self._outside]).all():
            return "mask mismatch"
        # fmax ignores NaN (no measurement) and keeps inf: one reduction gives both checks.
        largest = float(np.fmax.reduce(np.abs(slopes[:, self.subap_mask]), axis=None, initial=0.0))
        if largest == np.inf:
            return "bad value"
        if largest > self.max_slope_rad:
            return "out of range"
        if commands.size:
            largest = float(np.max(np.abs(commands)))
            if not np.isfinite(largest):
                return "bad value"
            if self.max_command is not None and largest > self.max_command:
                return "out of range"
        return None
