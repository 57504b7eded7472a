"""``prex wind FILE``: the wind of the dominant turbulent layer from AO telemetry."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import TYPE_CHECKING

from prex_ctrl.cli import options

if TYPE_CHECKING:  # the estimator (numba, scipy) is imported when a command runs, not for --help
    import numpy as np

    from prex_ctrl.estimation.wind_fit import WindEstimate


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``wind`` sub-command."""
    parser = commands.add_parser(
        "wind",
        help="wind of the dominant layer from a telemetry file",
        description=(
            "Rebuild the pseudo-open-loop slopes S_pol = S_res + IM V[n-k] of one telescope's "
            "telemetry (project .npz or AOT FITS), form their spatio-temporal covariance maps "
            "and fit the wind of the strongest moving peak (Perera et al. 2021, sec. 4)."
        ),
    )
    parser.add_argument("file", help="telemetry file (.npz or AOT FITS) or ESO loop-data folder")
    options.add_json(parser)
    options.add_quiet(parser)
    options.add_window(parser)
    options.add_subaperture_flags(parser, layers=False)
    options.add_write_aot(parser, "the wind")
    options.add_sky_rotation(parser, "the AOT directions")
    parser.set_defaults(run=run)


def pol_slopes_of(record) -> np.ndarray:
    """POL slopes of a telemetry record (given, or rebuilt from the loop data)."""
    from prex_ctrl.estimation.pol import record_pol_slopes

    return record_pol_slopes(record)


def wind_json(estimate: WindEstimate, file: str, reason: str | None = None) -> str:
    """The ``--json`` object (the contract keys of docs/conventions.md first, then ``reason``:
    why the quality is not "ok", None when it is)."""
    from prex_ctrl.runtime.status import json_safe

    payload = {"file": file, **estimate.to_dict(), "reason": reason}
    return json.dumps(json_safe(payload), indent=2)


def format_table(estimate: WindEstimate, file: str, reason: str | None = None) -> str:
    """Human-readable summary (with the reason of a quality other than "ok")."""
    lines = [f"{file}: quality {estimate.quality}"]
    if reason:
        lines.append(f"  reason: {reason}")
    if math.isfinite(estimate.speed_m_s):
        lines.append(
            f"  wind {estimate.speed_m_s:.2f} +- {estimate.speed_err_m_s:.2f} m/s "
            f"towards {estimate.direction_deg:.1f} +- {estimate.direction_err_deg:.1f} deg "
            f"(vx {estimate.vx_m_s:.2f}, vy {estimate.vy_m_s:.2f} m/s)"
        )
    for i, layer in enumerate(estimate.layers):
        lines.append(
            f"  layer {i + 1}: {layer['speed_m_s']:.2f} m/s at {layer['direction_deg']:.1f} deg, "
            f"strength {layer['strength']:.2f}"
        )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from drivers.files.reader import read_telemetry_source
    from prex_ctrl.cli.data_checks import telemetry_problems, verdict_reason
    from prex_ctrl.estimation.layers.verdict import analyse_telemetry

    options.prepare_report_dir(args.write_aot, "--write-aot")
    source = read_telemetry_source(args.file)
    record = source.record
    pol = pol_slopes_of(record)
    window = options.data_window(pol.shape[0], record.frame_rate_hz, args.start_s, args.duration_s)
    problems = telemetry_problems(record, window, pol)
    try:
        # The verdict prex layers gives the same data: the wind fit judged with the layer profile.
        _, estimate, _, _, _ = analyse_telemetry(record, on_grid=args.on_grid, frames=window,
                                                 keep_wind_layers=True, pol_slopes=pol)
    except ValueError as exc:  # too few frames for any offset: say why in the data's terms
        raise ValueError(f"{args.file}: {'; '.join(problems) or exc}") from None
    reason = verdict_reason(estimate.quality, problems)
    print(wind_json(estimate, args.file, reason) if args.json else format_table(estimate, args.file, reason))
    if args.write_aot:
        from prex_ctrl.reporting.aot_estimates import write_estimate_aot
        out = write_estimate_aot(source, estimate, args.write_aot, args.sky_rotation_deg)
        if not args.quiet:
            print(f"AOT with the estimate: {out}", file=sys.stderr)
    return 0
