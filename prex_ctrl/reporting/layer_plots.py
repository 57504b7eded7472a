"""Covariance-map montage of the layer detection (Perera et al. 2021, figures 2-3), as PNG.

One panel per temporal offset dt: the POL-slope covariance map over the reference variance
(:attr:`prex_ctrl.estimation.layers.LayerReport.reference_variance`, so a layer's peak height
reads as its share of the turbulence), the significant peaks found at that offset (filled
markers, coloured by the layer whose track they joined; grey: none; white: the static layer)
and, for every detected layer, its track: the line from the centre to where its fitted
velocity puts it, r = v dt / pitch (frozen flow). A last panel draws the tracks as the
displacement |r| against dt, the fitted peaks on them.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from os import PathLike
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from numpy.typing import ArrayLike

from prex_ctrl.estimation.layers import LayerReport

__all__ = ["layer_montage_figure", "montage_lags", "plot_layer_montage"]

#: Verdict of each classification, as the montage's title says it.
VERDICTS = {
    "single": "a single dominant layer (P-REx's assumption holds)",
    "multiple": "multiple strong layers (P-REx's single-layer assumption fails)",
    "none": "no moving layer found",
}


def montage_lags(lags_frames: Sequence[int], max_maps: int = 12) -> list[int]:
    """Indices of at most ``max_maps`` offsets, evenly spread, the zero offset left out."""
    idx = [i for i, lag in enumerate(lags_frames) if lag > 0]
    if len(idx) <= max_maps:
        return idx
    pick = np.unique(np.round(np.linspace(0, len(idx) - 1, max_maps)).astype(int))
    return [idx[i] for i in pick]


def _layer_colour(k: int) -> str:
    return "0.6" if k == -1 else "white" if k == -2 else f"C{(k + 1) % 10}"


def plot_layer_montage(
    maps: ArrayLike,
    lags_frames: Sequence[int],
    report: LayerReport,
    path: str | PathLike[str],
    *,
    title: str = "",
    max_maps: int = 12,
) -> Path:
    """:func:`layer_montage_figure` written to ``path`` (``.png``); returns ``path``."""
    out = Path(path)
    if out.suffix.lower() != ".png":
        raise ValueError(f"path must name a .png file, got {str(path)!r}")
    fig = layer_montage_figure(maps, lags_frames, report, title=title, max_maps=max_maps)
    FigureCanvasAgg(fig)
    fig.savefig(out, dpi=110)
    return out


def layer_montage_figure(
    maps: ArrayLike,
    lags_frames: Sequence[int],
    report: LayerReport,
    *,
    title: str = "",
    max_maps: int = 12,
) -> Figure:
    """The covariance maps for increasing dt with the peaks and the layer tracks (module docstring).

    Parameters
    ----------
    maps : array_like, shape (n_lags, 2N - 1, 2N - 1)
        Covariance maps, (m/m)^2 (:func:`prex_ctrl.estimation.covariance.covariance_maps`), one per
        offset of ``lags_frames``; centre = zero separation.
    lags_frames : sequence of int
        Offsets, frames, as given to :func:`prex_ctrl.estimation.layers.detect_layers`
        (with the zero offset it adds, i.e. the offsets of ``report.lags``).
    report : LayerReport
        The detection on the same data.
    title : str
        First line of the figure title (e.g. the file).
    max_maps : int
        Most maps shown (6-12 read well).

    Returns
    -------
    matplotlib.figure.Figure
    """
    maps = np.asarray(maps, dtype=float)
    lags = [int(lag) for lag in lags_frames]
    if maps.ndim != 3 or maps.shape[0] != len(lags) or maps.shape[1] != maps.shape[2]:
        raise ValueError(f"maps: expected ({len(lags)}, M, M) for the {len(lags)} offsets, got {maps.shape}")
    by_lag = {lp.lag_frames: lp for lp in report.lags}
    missing = [lag for lag in lags if lag not in by_lag]
    if missing:
        raise ValueError(f"lags_frames: offsets {missing} are not in the report's lags {sorted(by_lag)}")
    shown = montage_lags(lags, max_maps)
    if not shown:
        raise ValueError("lags_frames: expected at least one offset > 0")
    half = (maps.shape[1] - 1) // 2
    reference = report.reference_variance if math.isfinite(report.reference_variance) and \
        report.reference_variance > 0 else np.nanmax(np.abs(maps))
    n_panels = len(shown) + 1
    cols = min(4, n_panels)
    rows = math.ceil(n_panels / cols)
    fig = Figure(figsize=(3.1 * cols + 0.8, 3.0 * rows + 1.2), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    extent = (-half - 0.5, half + 0.5, -half - 0.5, half + 0.5)
    image = None
    for ax, i in zip(axes, shown):
        lag = lags[i]
        lp = by_lag[lag]
        image = ax.imshow(maps[i] / reference, origin="lower", extent=extent, cmap="viridis",
                          vmin=-0.2, vmax=1.0, interpolation="nearest")
        for k, layer in enumerate(report.layers):
            rx = layer["vx_m_s"] * lp.dt_s / report.pitch_m
            ry = layer["vy_m_s"] * lp.dt_s / report.pitch_m
            ax.plot([0, rx], [0, ry], color=_layer_colour(k), lw=1.2, alpha=0.9)
            ax.plot(rx, ry, "+", color=_layer_colour(k), ms=9, mew=1.5)
        for x, y, k in zip(lp.x_subaps, lp.y_subaps, lp.layer):
            ax.plot(x, y, "o", mfc=_layer_colour(k), mec="k", ms=5, mew=0.6)
        ax.set_title(f"dt = {lp.dt_s * 1e3:.0f} ms ({lag} frames)", fontsize=8)
        ax.set_xlim(extent[:2])
        ax.set_ylim(extent[2:])
        ax.tick_params(labelsize=7)
        ax.set_xlabel("dx (subapertures)", fontsize=7)
        ax.set_ylabel("dy (subapertures)", fontsize=7)
    # the tracks: displacement against dt, the line of each fitted velocity
    ax = axes[len(shown)]
    dts = np.array([by_lag[lag].dt_s for lag in lags])
    for k, layer in enumerate(report.layers):
        speed_subaps = layer["speed_m_s"] / report.pitch_m
        ax.plot(dts * 1e3, speed_subaps * dts, color=_layer_colour(k), lw=1.2,
                label=f"{k + 1}: {layer['speed_m_s']:.1f} m/s, {layer['direction_deg']:.0f} deg, "
                      f"w {layer['strength']:.2f}")
        for lag in lags:
            for fitted in by_lag[lag].fitted:
                if fitted[0] == k:
                    ax.plot(by_lag[lag].dt_s * 1e3, math.hypot(fitted[1], fitted[2]), "o",
                            color=_layer_colour(k), ms=4)
    ax.axhline(1.0, color="0.5", ls=":", lw=0.9, label="1 subaperture (closer: too central)")
    ax.set_xlabel("dt (ms)", fontsize=7)
    ax.set_ylabel("peak distance (subapertures)", fontsize=7)
    ax.set_title("layer tracks |r| = |v| dt / pitch", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.22), borderaxespad=0.0)
    for extra in axes[n_panels:]:
        extra.set_visible(False)
    if image is not None:
        fig.colorbar(image, ax=list(axes[:len(shown)]), shrink=0.8,
                     label="covariance / noise-free slope variance")
    verdict = VERDICTS.get(report.classification, report.classification)
    head = f"{title}\n" if title else ""
    fig.suptitle(f"{head}Covariance maps of the POL slopes: {verdict}", fontsize=10)
    return fig
