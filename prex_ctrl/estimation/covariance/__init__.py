"""Spatio-temporal covariance maps of POL slopes (Perera et al. 2021, sec. 4, eq. 4).

:mod:`~prex_ctrl.estimation.covariance.geometry` holds the map layout of a
subaperture mask (separations, lag checks, the per-mask cache);
:mod:`~prex_ctrl.estimation.covariance.batch` the maps of a block of frames.
The public names of both are re-exported here.
"""

from prex_ctrl.estimation.covariance.batch import (
    CONSTANT_RELATIVE_VARIANCE,
    METHODS,
    batch_maps,
    covariance_maps,
    zero_lag_variance,
)
from prex_ctrl.estimation.covariance.geometry import check_lags, lag_grid, map_separations, separation_offsets

__all__ = [
    "CONSTANT_RELATIVE_VARIANCE",
    "METHODS",
    "batch_maps",
    "check_lags",
    "covariance_maps",
    "lag_grid",
    "map_separations",
    "separation_offsets",
    "zero_lag_variance",
]
