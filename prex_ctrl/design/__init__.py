"""Design of the two-stage loop: the woofer's loop model, its residual budget and its tuner.

:mod:`~prex_ctrl.design.loop_model` holds the FT loop (plant, transfer functions,
margins), :mod:`~prex_ctrl.design.residual_budget` the residual OPD it predicts (and the
woofer's input with P-REx high-passed), :mod:`~prex_ctrl.design.tuning` the search for the
gain and crossover. The crossover high-pass itself is the tweeter's,
:mod:`prex_ctrl.control.highpass`, re-exported here for the design API.
"""
from prex_ctrl.control.highpass import crossover_highpass, highpass_response
from prex_ctrl.design.loop_model import (
    FRACTIONAL_LATENCIES,
    LoopModel,
    LoopResponse,
    exposure_plant,
    second_order_actuator,
    woofer_loop,
)
from prex_ctrl.design.residual_budget import (
    ALIASING_MODES,
    RESIDUALS,
    ResidualBudget,
    predicted_residual_rms,
    residual_budget,
    woofer_input_psd,
)
from prex_ctrl.design.tuning import (
    DEFAULT_CROSSOVERS_HZ,
    DEFAULT_GAINS,
    NoAdmissibleDesignError,
    TuningResult,
    tune,
)

__all__ = [
    "ALIASING_MODES",
    "DEFAULT_CROSSOVERS_HZ",
    "DEFAULT_GAINS",
    "FRACTIONAL_LATENCIES",
    "LoopModel",
    "LoopResponse",
    "NoAdmissibleDesignError",
    "RESIDUALS",
    "ResidualBudget",
    "TuningResult",
    "crossover_highpass",
    "exposure_plant",
    "highpass_response",
    "predicted_residual_rms",
    "residual_budget",
    "second_order_actuator",
    "tune",
    "woofer_input_psd",
    "woofer_loop",
]
