"""Triage of a layer profile: "single" (P-REx usable) or "multiple", and the wind verdict it implies.

The paper (Perera et al. 2021, sec. 4.2) calls a profile usable when one
layer dominates and flags "multiple strong turbulent layers" when a second
peak of comparable strength crosses the map (figure 3: 0.4/0.3/0.3;
figure 7: a 17 and a 4.3 m/s layer, both plainly visible).  "single" needs
all of

- the strongest layer's strength >= ``min_dominant_strength`` = 0.6 of the
  variance: a lone frozen-flow layer peaks at ~0.9-1.0 of it (mean removal
  and finite data take the rest), so a strongest layer carrying less
  leaves most of the turbulence in layers that were not resolved - the
  single-layer assumption fails even when no rival was detected (with 2 s
  of one UT, figure 3's profile often shows one or two layers only);
- its share of everything found (moving and static) >= ``dominant_share``
  = 0.6: several weaker layers that together carry as much as the
  dominant one break the assumption too;
- the second strongest (or the static layer) < ``second_ratio`` = 0.5 of
  the strongest: the bar :func:`prex_ctrl.estimation.wind_fit.fit_wind` uses
  (``multi_layer_ratio``) for a "strong" second layer, so the verdicts
  agree; for two layers it is a share of 2/3.

Figure 3's profile (strongest 0.4, share 0.4, ratio 0.75) fails all three.
"none" means no moving layer was found.  For information the report gives
the fractional rms error of the piston rate of a single-velocity P-REx
(eq. 2) with the strongest layer's wind, for independent layers of
tip/tilt shares w_k (a static layer at v = 0):

    eps^2 = sum_{k>=2} w_k |v_k - v_1|^2 / sum_k w_k |v_k|^2.

Relative strengths are over everything found: a static or slow layer's
tip/tilt is in what P-REx multiplies by the wind too, so it counts against
the dominant one.
"""

from __future__ import annotations

import math

from prex_ctrl.estimation.layers.report import CLASS_MULTIPLE, CLASS_NONE, CLASS_SINGLE, LayerReport
from prex_ctrl.estimation.wind_fit import WindEstimate

__all__ = ["classify_wind", "relative_strengths", "triage"]


def relative_strengths(layers: list[dict], static: dict | None) -> float:
    """Set ``relative_strength`` of the layers and the static layer (in place); return the total strength."""
    total = sum(layer["strength"] for layer in layers) + (static["strength"] if static else 0.0)
    for layer in layers:
        layer["relative_strength"] = layer["strength"] / total if total > 0 else math.nan
    if static is not None:
        static["relative_strength"] = static["strength"] / total if total > 0 else math.nan
    return total


def triage(layers: list[dict], static: dict | None, total: float, dominant_share: float, second_ratio: float,
           min_dominant_strength: float) -> tuple[str, float, float, float]:
    """(classification, dominant share, second ratio, single-layer error) of a profile (module docstring).

    ``layers`` strongest first (``strength``, ``vx_m_s``, ``vy_m_s`` in m/s),
    ``static`` the static layer or None, ``total`` their summed strength.
    """
    if not layers:
        return CLASS_NONE, math.nan, math.nan, math.nan
    s = [layer["strength"] for layer in layers]
    share = s[0] / total if total > 0 else math.nan
    rival = max(s[1] if len(s) > 1 else 0.0, static["strength"] if static else 0.0)
    ratio = rival / s[0]
    single = s[0] >= min_dominant_strength and share >= dominant_share and ratio < second_ratio
    classification = CLASS_SINGLE if single else CLASS_MULTIPLE
    # A static layer moves at ~0 but its tip/tilt is in what P-REx multiplies by v_1 too.
    winds = [(l["strength"], l["vx_m_s"], l["vy_m_s"]) for l in layers]
    if static is not None:
        winds.append((static["strength"], 0.0, 0.0))
    v1x, v1y = winds[0][1], winds[0][2]
    num = sum(w * ((vx - v1x) ** 2 + (vy - v1y) ** 2) for w, vx, vy in winds[1:])
    den = sum(w * (vx * vx + vy * vy) for w, vx, vy in winds)
    error = math.sqrt(num / den) if den > 0 else math.nan
    return classification, share, ratio, error


def classify_wind(estimate: WindEstimate, report: LayerReport, agreement: float = 0.2) -> WindEstimate:
    """The wind with the shared verdict (:func:`prex_ctrl.estimation.layers.verdict.judge`).

    "ok" only when the profile is "single", the wind fit's peak behaves as one frozen layer's
    across the offsets and its velocity is the dominant layer's (within ``agreement`` of its
    speed or 3 sigma); a usable wind otherwise becomes "multiple strong layers".  Unusable
    verdicts (no velocity) stay as they are; the velocity itself is not changed.  ``layers``
    becomes the report's whenever it found any.

    Parameters
    ----------
    estimate : WindEstimate
        From :func:`prex_ctrl.estimation.wind_fit.estimate_wind` / ``fit_wind``.
    report : LayerReport
        From :func:`detect_layers` on the same data.
    agreement : float
        Relative speed difference within which the two velocities agree.

    Returns
    -------
    WindEstimate
        A new estimate (the inputs are frozen).
    """
    from prex_ctrl.estimation.layers.verdict import apply_verdict, judge

    return apply_verdict(estimate, report, judge(estimate, report, agreement))[0]
