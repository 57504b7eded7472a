"""``prex wind FILE``: the wind of the dominant turbulent layer from AO telemetry."""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from prex_ctrl.estimation.pol import pol_slopes_batch
from prex_ctrl.estimation.layers.verdict import analyse_telemetry
from prex_ctrl.estimation.wind_fit import WindEstimate
from prex_ctrl.runtime.status import json_safe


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
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--start-s", type=float, default=0.0, help="start of the analysed data, s (default 0)"
    )
    parser.add_argument(
        "--duration-s", type=float, default=None,
        help="length of the analysed data, s (default: to the end)",
    )
    parser.add_argument(
        "--on-grid", action="store_true",
        help="locate the subapertures at their grid positions (the paper's method), not at the centroids "
             "of their lit parts: CIAO's partly lit edge subapertures then bias the speed by ~+1.3 %%",
    )
    parser.add_argument("--write-aot", metavar="OUTDIR", default=None,
                        help="also write the telemetry as AOT FITS with the wind as AtmosphericParameters")
    parser.add_argument("--sky-rotation-deg", type=float, default=0.0,
                        help="WFS +x axis to North through East, deg, for the AOT directions (default 0)")
    parser.set_defaults(run=run)


def pol_slopes_of(record) -> np.ndarray:
    """POL slopes of a telemetry record (given, or rebuilt from the loop data)."""
    if record.pol_slopes is not None:
        return record.pol_slopes
    return pol_slopes_batch(
        record.residual_slopes, record.dm_commands, record.interaction_matrix,
        record.subap_mask, record.loop_delay_frames,
    )


def wind_json(estimate: WindEstimate, file: str) -> str:
    """The ``--json`` object (the contract keys of docs/conventions.md first)."""
    payload = {"file": file, **estimate.to_dict()}
    return json.dumps(json_safe(payload), indent=2)


def format_table(estimate: WindEstimate, file: str) -> str:
    """Human-readable summary."""
    lines = [f"{file}: quality {estimate.quality}"]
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

    source = read_telemetry_source(args.file)
    record = source.record
    n_frames = (record.pol_slopes if record.pol_slopes is not None else record.residual_slopes).shape[0]
    first = int(round(args.start_s * record.frame_rate_hz))
    if not 0 <= first < n_frames:
        raise ValueError(f"--start-s {args.start_s}: outside the {n_frames / record.frame_rate_hz:.3g} s recorded")
    last = n_frames if args.duration_s is None else first + int(round(args.duration_s * record.frame_rate_hz))
    # The verdict prex layers gives the same data: the wind fit judged with the layer profile.
    _, estimate, _, _, _ = analyse_telemetry(record, on_grid=args.on_grid, frames=slice(first, last),
                                             keep_wind_layers=True)
    print(wind_json(estimate, args.file) if args.json else format_table(estimate, args.file))
    if args.write_aot:
        from prex_ctrl.reporting.aot_estimates import write_estimate_aot
        out = write_estimate_aot(source, estimate, args.write_aot, args.sky_rotation_deg)
        print(f"AOT with the estimate: {out}", file=sys.stderr)
    return 0
