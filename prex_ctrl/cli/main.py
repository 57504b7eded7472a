"""``prex``: entry point and sub-command dispatch.

Building the parser imports only the command modules' ``register`` side (argparse and the
standard library): ``prex --help`` and ``prex --version`` load no numba, scipy or matplotlib;
each command imports its numerical code when it runs.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from prex_ctrl import __version__
from prex_ctrl.cli import hil_command, wind_command
from prex_ctrl.cli import run_command
from prex_ctrl.cli import layers_command, replay_command, tune_command
from prex_ctrl.cli import survey_command
from prex_ctrl.cli import emulate_command, interrupts, monitor_command

DESCRIPTION = """\
prex-ctrl: P-REx fringe stabilisation for long-baseline interferometers.

P-REx measures the ground-layer wind from each telescope's AO telemetry and
predicts the atmospheric piston drift dP = -(tip vx + tilt vy) dt.
"""

EPILOG = """\
examples:
  prex hil                        the closed loop on the simulated VLTI, bright and faint FT
  prex hil --config three_layer --seconds 10
  prex wind run_U1.npz            wind of the dominant layer, as a table
  prex wind run_U1_aot.fits --json   the same as one JSON object
  prex run --config site.toml     the production loop on the [links] endpoints of site.toml
  prex layers run_U1.npz --report layers   covariance-map montage, layer table, verdict
  prex replay run_U1.npz run_U2.npz --report figs   P-REx offline vs the FT and the truth
  prex tune --config fringe_tracker_faint --report tuning   woofer gain and P-REx crossover
  prex survey nights/ --report survey   wind, layers, usable? for every file and ESO folder
  prex emulate rtc --config site.toml    the emulated telescope (AO telemetry, static data, FT) alone
  prex emulate delay-lines --config site.toml   the emulated delay-line node alone
  prex monitor --config site.toml   a live page of the running controller on http://127.0.0.1:5006/

the same flags everywhere: --report DIR (all files written), --json (one JSON object on
stdout), --quiet (no progress on stderr), --start-s/--duration-s (the window of the data)
"""


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every sub-command."""
    parser = argparse.ArgumentParser(
        prog="prex", description=DESCRIPTION, epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"prex-ctrl {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    hil_command.register(commands)
    wind_command.register(commands)
    run_command.register(commands)
    layers_command.register(commands)
    replay_command.register(commands)
    tune_command.register(commands)
    survey_command.register(commands)
    emulate_command.register(commands)
    monitor_command.register(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``prex``; returns the process exit code (0 ok, 2 bad input, 130/143 interrupted by SIGINT/SIGTERM)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a bad flag (argparse has printed why)
        return exc.code if isinstance(exc.code, int) else 2
    if args.command is None:
        parser.print_help()
        return 2
    try:
        with interrupts.interrupts_raise():
            return int(args.run(args) or 0)
    except (interrupts.Interrupted, KeyboardInterrupt) as exc:  # Ctrl-C, kill: one line, 130 or 143
        return interrupts.report(args.command, exc)
    except (ValueError, OSError) as exc:  # bad files and configs: say which, no traceback
        print(f"prex {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
