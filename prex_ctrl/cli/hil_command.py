"""``prex hil``: the closed loop on the simulated VLTI, open loop vs FT only vs P-REx + FT.

By default the plant (with its emulated RTC and delay-line node) and the controller run in
separate processes and meet only on the real-time links (ZeroMQ ipc, the actuator on
ZeroMQ): :func:`prex_ctrl.hil.over_links.run_over_links`. ``--links tcp`` uses loopback TCP with
CURVE keys made for the run, ``--actuator can`` a python-can bus between the processes, and
``--links in-process`` the single-process loop (:func:`run_closed_loop`); lock-stepped, all
give the same figures for the same seed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from hil_sim.config import load_plant_config
from prex_ctrl.control.modes import MODE_OPEN

#: How plant and controller meet (``--links``).
LINKS = ("ipc", "tcp", "in-process")
#: Fringe-tracker settings the default run compares (the packaged presets).
SETTINGS = {"bright": "vlti_gravity", "faint": "fringe_tracker_faint"}


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``hil`` sub-command."""
    parser = commands.add_parser(
        "hil",
        help="closed loop on the simulated VLTI: open loop, FT only, P-REx + FT",
        description=(
            "Simulate the interferometer (atmosphere, 4 UTs with AO, delay lines, fringe tracker) "
            "and close the loop three ways on the same seed: delay lines held (open), the "
            "fringe-tracker woofer alone, and P-REx feed-forward plus the woofer. The woofer is tuned "
            "with python-control on the open-loop spectra. Prints the residual OPD rms per baseline "
            "and the time within lambda/4 at 2.2 um. Without --config it runs the embedded "
            "vlti_gravity preset with the bright (1 kHz) and the faint (100 Hz) fringe tracker. "
            "The plant (with an emulated AO RTC and delay-line node) runs in its own process and "
            "meets the production controller only on the real-time links, lock-stepped, so the "
            "figures are those of the in-process loop of the same seed (--links in-process)."
        ),
    )
    parser.add_argument("--config", help="preset name or TOML file (default: bright and faint vlti_gravity)")
    parser.add_argument("--seconds", type=float, default=15.0, help="simulated seconds per mode (default 15)")
    parser.add_argument("--seed", type=int, default=None, help="overrides simulation.seed")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of tables")
    parser.add_argument("--links", choices=LINKS, default="ipc",
                        help="how plant and controller meet: ipc (default; separate processes over ZeroMQ ipc), "
                             "tcp (loopback TCP with CURVE), in-process (one process, no sockets)")
    parser.add_argument("--actuator", choices=("zmq", "can"), default="zmq",
                        help="delay-line link with --links ipc/tcp: zmq (default) or can (python-can bus "
                             "between the processes)")
    parser.add_argument("--report", metavar="DIR", default=None,
                        help="write figures, a summary JSON and the open-loop telemetry (for prex replay) to DIR")
    parser.set_defaults(run=run)


def _progress(label: str, seconds: float):
    """Progress on stderr: the mode and the simulated seconds done (one line, rewritten)."""

    def report(mode: str, simulated_s: float) -> None:
        print(f"\r{label}: {mode:<12} {simulated_s:5.1f} / {seconds:g} s of sky", end="",
              file=sys.stderr, flush=True)

    return report


def run(args: argparse.Namespace) -> int:
    from prex_ctrl.hil.in_process import compare_modes, format_table

    if args.seconds < 5.0:
        raise ValueError(f"--seconds {args.seconds}: at least 5 s (the wind needs 2 s, the fade-in 0.5 s)")
    settings = {args.config: args.config} if args.config else SETTINGS
    summary = {}
    report: dict[str, list] = {}
    configs: dict[str, object] = {}
    for label, source in settings.items():
        config = load_plant_config(source, overrides={"simulation.duration_s": args.seconds})
        record_dir = None
        if args.report:
            record_dir = Path(args.report) / _slug(label) / "telemetry"
        runner = _runner(args.links, args.actuator, record_dir)
        results = compare_modes(config, args.seconds, seed=args.seed, progress=_progress(label, args.seconds),
                                runner=runner)
        report[_slug(label)] = results
        configs[_slug(label)] = config
        print(file=sys.stderr)
        summary[label] = {
            "config": config.name,
            "baselines": list(results[0].baselines),
            "modes": {
                r.mode: {
                    "rms_nm": [float(v) for v in np.asarray(r.rms_m) * 1e9],
                    "within_quarter_wave": [float(v) for v in r.within_quarter_wave],
                }
                for r in results
            },
        }
        if not args.json:
            print(f"\n{label} ({config.name}), residual OPD per baseline:")
            print(format_table(results))
    if args.report:
        from prex_ctrl.reporting.hil_report import write_hil_report
        path = write_hil_report(args.report, report, configs=configs)
        if not args.json:
            print(f"\nreport: {path}")
    if args.json:
        print(json.dumps(summary, indent=2))
    return 0


def _slug(label: str) -> str:
    """A folder name for a setting label (a preset name or a file path)."""
    return Path(label).stem if label.endswith(".toml") else label


def _watched(links: str, config) -> dict:
    """Over ipc, the controller's status goes to the config's ``links.status_endpoint`` (if an
    ipc one), where ``prex monitor --config`` of the same file subscribes."""
    endpoint = config.links.status_endpoint
    return {"status_endpoint": endpoint} if links == "ipc" and endpoint.startswith("ipc://") else {}


def _runner(links: str, actuator: str, record_dir: Path | None):
    """One mode's run for ``--links``; the open-loop run records its telemetry to ``record_dir``."""
    if links == "in-process":
        from prex_ctrl.hil.in_process import run_closed_loop as run
        transport = {}
    else:
        from prex_ctrl.hil.over_links import run_over_links as run
        transport = {"transport": links, "actuator": actuator}

    def one_mode(config, mode, *args, step_observer=None, **kwargs):
        record = str(record_dir) if (record_dir is not None and mode == MODE_OPEN) else None
        return run(config, mode, *args, record_dir=record, **transport, **_watched(links, config), **kwargs)

    return one_mode
