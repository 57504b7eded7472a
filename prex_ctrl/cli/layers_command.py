"""``prex layers FILE``: the turbulent layers of one telescope's telemetry and the P-REx verdict.

The covariance maps of the POL slopes at offsets up to 0.48 s, the layers tracked through
them (:func:`prex_ctrl.estimation.layers.detect_layers`: speed, direction and strength per
layer) and the verdict of Perera et al. (2021) sec. 4.2: a single dominant layer (P-REx
usable), multiple strong layers, or the single-layer wind fit's reason why not (e.g. a peak
too central: a too slow layer or dome seeing; :func:`prex_ctrl.estimation.layers.classify_wind`).
Where the recording carries the site monitor's wind (an ESO loop-data folder, or an AOT file
written from one: ``ESO TEL AMBI WINDSP/WINDDIR``), the P-REx wind is compared with it as in
the paper's figure 10 and as ``prex survey`` does (:func:`site_comparison`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from prex_ctrl.cli import options

if TYPE_CHECKING:  # the estimator (numba, scipy) is imported when the command runs, not for --help
    import numpy as np

    from prex_ctrl.estimation.layers import LayerReport
    from prex_ctrl.estimation.wind_fit import WindEstimate

__all__ = ["analyse_layers", "format_table", "layers_dict", "register", "run"]

#: Fastest wind the offsets and the binning are designed for, m/s (as ``prex wind``).
MAX_SPEED_M_S = 25.0


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``layers`` sub-command."""
    parser = commands.add_parser(
        "layers",
        help="turbulent layers from a telemetry file: covariance-map montage, layer table, verdict",
        description=(
            "Form the spatio-temporal covariance maps of one telescope's POL slopes (project "
            ".npz or AOT FITS) for increasing offsets dt (up to 0.48 s), find the peaks that move "
            "with the wind in every map, track them into layers (speed, direction, strength) and "
            "give the verdict of Perera et al. 2021 sec. 4.2: a single dominant layer (P-REx "
            "usable), multiple strong layers, or why the wind fit fails (e.g. peak too central: "
            "a slow layer or dome seeing). Where the data carry the site monitor's wind (ESO TEL "
            "AMBI WINDSP/WINDDIR: a raw ESO CIAO folder or an AOT file written from one) the P-REx "
            "wind is compared with it (the paper's figure 10), as prex survey does."
        ),
        epilog=(
            "examples:\n"
            "  prex layers run_U1.npz --report layers_U1\n"
            "  prex layers run_U1_aot.fits --json\n"
            "  prex layers CIAO_2018-06-27T03-00 --sky-rotation-deg 90   (an ESO loop-data folder)\n"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("file", help="telemetry file (.npz or AOT FITS) or ESO loop-data folder")
    options.add_json(parser)
    options.add_quiet(parser)
    options.add_report(parser, "the covariance-map montage (layers.png) and layers.json")
    parser.add_argument("--figure", metavar="PATH",
                        help="write the montage to this .png instead (older spelling; --report DIR is the same "
                             "for every command)")
    options.add_window(parser)
    options.add_subaperture_flags(parser, layers=True)
    parser.add_argument("--maps", type=options.int_at_least(2), default=12,
                        help="maps in the montage (default 12, at least 2)")
    options.add_write_aot(parser, "the layers")
    options.add_sky_rotation(parser, "the site comparison")
    parser.set_defaults(run=run)


def analyse_layers(record, all_subapertures: bool = False, *, window: slice = slice(None),
                   on_grid: bool = False, pol_slopes: np.ndarray | None = None,
                   ) -> tuple[LayerReport, WindEstimate, np.ndarray, np.ndarray]:
    """Layers, the classified wind estimate and the maps of one telemetry record.

    Parameters
    ----------
    record : TelemetryRecord
        One telescope's telemetry.
    all_subapertures : bool
        Track the layers with the partly illuminated subapertures too (default: the fully lit
        ones only).
    window : slice
        The frames analysed (``--start-s`` / ``--duration-s``; default all).
    on_grid : bool
        Wind fit with the subapertures at their grid positions (``--on-grid``).
    pol_slopes : ndarray, optional
        The record's POL slopes, m/m, when already rebuilt (default: rebuilt here).

    Returns
    -------
    report : LayerReport
    estimate : WindEstimate
        The single-layer wind with the verdict shared with ``prex wind``
        (:func:`prex_ctrl.estimation.layers.verdict.analyse_telemetry`), fitted as
        ``prex wind`` and ``prex survey`` fit it: every valid subaperture at the centroid of
        its lit part (:func:`prex_ctrl.estimation.subapertures.wind_fit_inputs`).
    maps : ndarray, shape (n_lags, 2N - 1, 2N - 1)
        Covariance maps, (m/m)^2, one per offset of ``lags``.
    lags : ndarray of int
        Offsets of the maps, frames (0 first).
    """
    from prex_ctrl.estimation.layers.verdict import analyse_telemetry

    report, estimate, maps, lags, _ = analyse_telemetry(record, all_subapertures, on_grid=on_grid,
                                                        max_speed_m_s=MAX_SPEED_M_S, frames=window,
                                                        pol_slopes=pol_slopes)
    return report, estimate, maps, lags


def verdict(report: LayerReport, estimate: WindEstimate) -> str:
    """One phrase: the layer classification, or the wind fit's reason when no layer was tracked."""
    if report.classification == "single":
        return "single dominant layer"
    if report.classification == "multiple":
        return "multiple strong layers"
    if estimate.quality != "ok":
        return f"no layer tracked ({estimate.quality})"
    return "no layer tracked"


def layers_dict(report: LayerReport, estimate: WindEstimate, file: str, figure: str | None = None,
                site: dict | None = None, reason: str | None = None) -> dict:
    """The ``--json`` object: verdict, its reason, layers (strongest first), static layer, triage
    numbers, per-offset peaks.

    ``reason`` says why no layer was tracked when the data explain it (None otherwise).

    ``site`` is :func:`site_comparison`'s dict; its keys are added at the top level (None
    values without one), named as in ``prex survey``'s rows.
    """
    from prex_ctrl.runtime.status import json_safe

    if site is None:
        site = {"site_speed_m_s": None, "site_from_deg": None, "sky_rotation_deg": None,
                "speed_minus_site_m_s": None, "direction_minus_site_deg": None}
    return json_safe({
        "file": file,
        "verdict": verdict(report, estimate),
        "classification": report.classification,
        "quality": estimate.quality,
        "reason": reason,
        "layers": report.layers,
        "static_layer": report.static_layer,
        "dominant_share": report.dominant_share,
        "second_ratio": report.second_ratio,
        "single_layer_error": report.single_layer_error,
        "wind": {"speed_m_s": estimate.speed_m_s, "direction_deg": estimate.direction_deg,
                 "speed_err_m_s": estimate.speed_err_m_s, "direction_err_deg": estimate.direction_err_deg},
        "lags": [lp.to_dict() for lp in report.lags],
        "figure": figure,
        **site,
    })


def format_table(report: LayerReport, estimate: WindEstimate, file: str, site: dict | None = None,
                 reason: str | None = None) -> str:
    """The layer table and the verdict (and its reason); with ``site`` (:func:`site_comparison`)
    the site-monitor line."""
    lines = [f"{file}: {verdict(report, estimate)} (wind fit quality: {estimate.quality})"]
    if reason:
        lines.append(f"  reason: {reason}")
    if report.layers:
        lines.append(f"  {'layer':<6}{'speed m/s':>14}{'direction deg':>16}{'strength':>10}{'relative':>10}{'offsets':>9}")
        for k, layer in enumerate(report.layers):
            lines.append(
                f"  {k + 1:<6}{layer['speed_m_s']:>8.2f} +-{layer['speed_err_m_s']:<4.2f}"
                f"{layer['direction_deg']:>10.1f} +-{layer['direction_err_deg']:<4.1f}"
                f"{layer['strength']:>10.2f}{layer['relative_strength']:>10.2f}{layer['n_lags_seen']:>9d}")
    static = report.static_layer
    if static is not None:
        kind = "dome seeing" if static.get("dome_seeing") else f"a layer slower than {static['max_speed_m_s']:.1f} m/s"
        lines.append(f"  static peak near the centre ({kind}): strength {static['strength']:.2f}")
    if math.isfinite(report.dominant_share):
        lines.append(f"  strongest layer's share {report.dominant_share:.2f}, second/strongest "
                     f"{report.second_ratio:.2f}, single-wind piston-rate error {report.single_layer_error * 100:.0f} %")
    if site is not None and site["site_speed_m_s"] is not None:
        lines.append(_site_line(estimate, site))
    return "\n".join(lines)


def _site_line(estimate: WindEstimate, site: dict) -> str:
    """Two lines: the site monitor's wind, then P-REx minus site (n/a where a difference is None)."""
    def signed(value, unit, digits):
        return "n/a" if value is None else f"{value:+.{digits}f} {unit}"

    origin = site["site_from_deg"]
    where = "" if origin is None else f" from {origin:.1f} deg N through E"
    return (f"  site monitor wind: {site['site_speed_m_s']:.2f} m/s{where} "
            f"(sky rotation {site['sky_rotation_deg']:g} deg)\n"
            f"  P-REx - site: speed {signed(site['speed_minus_site_m_s'], 'm/s', 2)}, direction "
            f"{signed(site['direction_minus_site_deg'], 'deg', 1)} (P-REx wind {estimate.speed_m_s:.2f} m/s "
            f"towards {estimate.direction_deg:.1f} deg, WFS axes)")


def run(args: argparse.Namespace) -> int:
    import warnings

    from drivers.files.reader import read_telemetry_source
    from prex_ctrl.cli.data_checks import telemetry_problems, verdict_reason
    from prex_ctrl.cli.wind_command import pol_slopes_of
    from prex_ctrl.estimation.site_wind import site_comparison

    if args.figure and not args.figure.lower().endswith(".png"):  # before minutes of work, not after
        raise ValueError(f"--figure {args.figure}: expected a .png file")
    if args.figure and args.report:
        raise ValueError("--figure and --report: give one (--report DIR writes DIR/layers.png)")
    report_dir = options.prepare_report_dir(args.report)
    options.prepare_report_dir(args.write_aot, "--write-aot")
    if args.figure:
        options.prepare_report_dir(str(Path(args.figure).parent), "--figure")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # aotpy's translation notes, as in prex survey
        source = read_telemetry_source(args.file)
    record = source.record
    window = options.data_window(record.n_frames, record.frame_rate_hz, args.start_s, args.duration_s)
    pol = pol_slopes_of(record)  # once: the data checks and the analysis both read it
    problems = telemetry_problems(record, window, pol)
    if not args.quiet:
        print("prex layers: covariance maps and layer tracking ...", file=sys.stderr, flush=True)
    try:
        report, estimate, maps, lags = analyse_layers(record, args.all_subapertures, window=window,
                                                      on_grid=args.on_grid, pol_slopes=pol)
    except ValueError as exc:  # too few frames for any offset: say why in the data's terms
        raise ValueError(f"{args.file}: {'; '.join(problems) or exc}") from None
    reason = verdict_reason(estimate.quality, problems) if report.classification == "none" else None
    site = site_comparison(estimate, source.site_wind_speed_m_s, source.site_wind_from_deg,
                           args.sky_rotation_deg)
    figure_path = report_dir / "layers.png" if report_dir is not None else args.figure
    figure = None
    if figure_path:
        from prex_ctrl.reporting.layer_plots import plot_layer_montage

        figure = str(plot_layer_montage(maps, lags, report, figure_path, title=args.file, max_maps=args.maps))
    if args.write_aot:
        from prex_ctrl.reporting.aot_estimates import write_estimate_aot
        out = write_estimate_aot(source, estimate, args.write_aot, args.sky_rotation_deg)
        if not args.quiet:
            print(f"AOT with the layers: {out}", file=sys.stderr)
    payload = layers_dict(report, estimate, args.file, figure, site, reason)
    if report_dir is not None:
        (report_dir / "layers.json").write_text(json.dumps(payload, indent=2))
    if args.json:
        print(json.dumps(payload, indent=2))
    else:
        print(format_table(report, estimate, args.file, site, reason))
        if figure:
            print(f"figure: {figure}")
    return 0
