"""Result records of the layer detection: the peaks of each offset and the layer report.

Written by :func:`prex_ctrl.estimation.layers.detect_layers_from_maps`, read by
the triage (:mod:`prex_ctrl.estimation.layers.triage`), the CLI and the plots
(:mod:`prex_ctrl.reporting.layer_plots`).  Steps and symbols are those of
:mod:`prex_ctrl.estimation.layers.detection`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = [
    "CLASSIFICATIONS",
    "CLASS_MULTIPLE",
    "CLASS_NONE",
    "CLASS_SINGLE",
    "LagPeaks",
    "LayerReport",
]

CLASS_SINGLE = "single"
CLASS_MULTIPLE = "multiple"
CLASS_NONE = "none"
#: Verdicts of :class:`LayerReport`: one dominant moving layer, several strong ones, none found.
CLASSIFICATIONS = (CLASS_SINGLE, CLASS_MULTIPLE, CLASS_NONE)



@dataclass(frozen=True)
class LagPeaks:
    """The significant peaks of one covariance map (for plots and diagnostics).

    Attributes
    ----------
    lag_frames : int
        Temporal offset, frames.
    dt_s : float
        Temporal offset, s.
    x_subaps, y_subaps : tuple of float
        Peak separations (dx, dy), subapertures (3-point parabola), strongest first.
    strength : tuple of float
        Map value at each peak over the reference variance.
    layer : tuple of int
        Index into :attr:`LayerReport.layers` of the layer whose track each
        peak joined, -1 for none, -2 for the static layer.
    noise_floor : float
        sigma_0 of :mod:`~prex_ctrl.estimation.layers.peaks`, over the reference variance: the
        noise of a separation with the most pairs.
    fitted : tuple of tuple
        Deblended positions used for the velocities, ((layer, dx, dy,
        strength), ...), subapertures; includes offsets where a layer is
        resolved by the fit but was no local maximum of its own.
    """

    lag_frames: int
    dt_s: float
    x_subaps: tuple[float, ...] = ()
    y_subaps: tuple[float, ...] = ()
    strength: tuple[float, ...] = ()
    layer: tuple[int, ...] = ()
    noise_floor: float = math.nan
    fitted: tuple[tuple[int, float, float, float], ...] = ()

    def to_dict(self) -> dict:
        """Plain dict of lists."""
        return {
            "lag_frames": self.lag_frames,
            "dt_s": self.dt_s,
            "x_subaps": list(self.x_subaps),
            "y_subaps": list(self.y_subaps),
            "strength": list(self.strength),
            "layer": list(self.layer),
            "noise_floor": self.noise_floor,
            "fitted": [list(f) for f in self.fitted],
        }


@dataclass(frozen=True)
class LayerReport:
    """Turbulent layers found in covariance maps (Perera et al. 2021, sec. 4).

    Attributes
    ----------
    layers : list of dict
        Moving layers, strongest first, each ``{"speed_m_s", "direction_deg",
        "vx_m_s", "vy_m_s", "strength", "relative_strength", "n_lags_seen",
        "speed_err_m_s", "direction_err_deg"}``: m/s, degrees
        counter-clockwise from +x (WFS axes) in [0, 360); ``strength`` is
        the mean fitted peak height over the reference variance (~ the
        layer's share of the slope variance), ``relative_strength`` sums to
        1 over the layers and ``static_layer``; ``n_lags_seen`` counts the
        offsets in its velocity fit; the errors are formal 1-sigma
        (:mod:`~prex_ctrl.estimation.layers.detection`, step 4).
    classification : str
        One of :data:`CLASSIFICATIONS` (:mod:`~prex_ctrl.estimation.layers.triage`).
    static_layer : dict or None
        ``{"strength", "relative_strength", "x_subaps", "y_subaps",
        "dome_seeing", "max_speed_m_s"}`` of a peak that stays near the
        centre at the longest offsets (step 6): ``dome_seeing`` when within
        ``min_distance_subaps``, else a layer too slow to track;
        ``max_speed_m_s`` is the fastest wind that stays that close.  None
        when there is none.
    dominant_share : float
        Strongest layer's relative strength (NaN without layers).
    second_ratio : float
        The second strongest (moving or static) over the strongest (0 alone).
    single_layer_error : float
        Fractional rms error of the piston rate with the strongest layer's
        wind only (:func:`~prex_ctrl.estimation.layers.triage.triage`); 0 with one layer.
    lags : tuple of LagPeaks
        Per-offset peaks, in the order of the offsets given.
    zero_lag_variance : float
        Slope variance (noise included), (m/m)^2.
    reference_variance : float
        The variance the strengths refer to, (m/m)^2 (:mod:`~prex_ctrl.estimation.layers.detection`, step 5).
    frame_rate_hz, pitch_m : float
        The scales used.
    """

    layers: list[dict]
    classification: str
    static_layer: dict | None = None
    dominant_share: float = math.nan
    second_ratio: float = math.nan
    single_layer_error: float = math.nan
    lags: tuple[LagPeaks, ...] = ()
    zero_lag_variance: float = math.nan
    reference_variance: float = math.nan
    frame_rate_hz: float = math.nan
    pitch_m: float = math.nan

    @property
    def single(self) -> bool:
        """True when one moving layer dominates (P-REx's assumption holds)."""
        return self.classification == CLASS_SINGLE

    @property
    def multiple(self) -> bool:
        """True when several strong moving layers were found."""
        return self.classification == CLASS_MULTIPLE

    def to_dict(self) -> dict:
        """Plain, JSON-ready dict; NaN stays NaN."""
        return {
            "classification": self.classification,
            "layers": [dict(layer) for layer in self.layers],
            "static_layer": None if self.static_layer is None else dict(self.static_layer),
            "dominant_share": self.dominant_share,
            "second_ratio": self.second_ratio,
            "single_layer_error": self.single_layer_error,
            "zero_lag_variance": self.zero_lag_variance,
            "reference_variance": self.reference_variance,
            "frame_rate_hz": self.frame_rate_hz,
            "pitch_m": self.pitch_m,
            "lags": [lag.to_dict() for lag in self.lags],
        }

