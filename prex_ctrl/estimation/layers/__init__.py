"""Turbulent layers in covariance maps: detection, tracking, deblending and triage.

Perera et al. (2021), sec. 4.  :mod:`~prex_ctrl.estimation.layers.detection`
runs the steps (maps, :mod:`~prex_ctrl.estimation.layers.peaks` per offset,
:mod:`~prex_ctrl.estimation.layers.tracks` across offsets,
:mod:`~prex_ctrl.estimation.layers.deblend`,
:mod:`~prex_ctrl.estimation.layers.triage`) into a
:class:`~prex_ctrl.estimation.layers.report.LayerReport`.  The public names
are re-exported here.
"""

from prex_ctrl.estimation.layers.detection import default_layer_lags, detect_layers, detect_layers_from_maps
from prex_ctrl.estimation.layers.report import (
    CLASS_MULTIPLE,
    CLASS_NONE,
    CLASS_SINGLE,
    CLASSIFICATIONS,
    LagPeaks,
    LayerReport,
)
from prex_ctrl.estimation.layers.triage import classify_wind

__all__ = [
    "CLASSIFICATIONS",
    "CLASS_MULTIPLE",
    "CLASS_NONE",
    "CLASS_SINGLE",
    "LagPeaks",
    "LayerReport",
    "classify_wind",
    "default_layer_lags",
    "detect_layers",
    "detect_layers_from_maps",
]
