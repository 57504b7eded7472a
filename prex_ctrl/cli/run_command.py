"""``prex run``: the production loop against the endpoints and drivers of a config."""

from __future__ import annotations

import argparse
import json
import sys
import time

from prex_ctrl.cli import options
from prex_ctrl.control.modes import CONTROLLER_MODES


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``run`` sub-command."""
    parser = commands.add_parser(
        "run",
        help="the production loop: RTC telemetry in, P-REx + woofer, delay-line setpoints out",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "Connect to the AO real-time computer(s) and the delay-line actuators named in the "
            "config's [links] table and run the two-stage controller of its [controller] table "
            "until interrupted (Ctrl-C) or for --seconds. The same code drives the HIL plant "
            "(`prex hil`) and the telescope: only endpoints and driver names differ.\n\n"
            "Safety: telemetry silent for links.stall_timeout_s freezes P-REx and holds the delay "
            "lines; actuator faults (send failures beyond links.send_retries, bus-off, a silent or "
            "faulty line) put them in the safe state; on exit they are left holding.\n\n"
            "Status: a JSON object on links.status_endpoint (topic b'status', docs/protocol.md "
            "section 6) at links.status_rate_hz, and one summary line per second on stderr."
        ),
    )
    parser.add_argument("--config", required=True, help="preset name or TOML file with [links] and [controller]")
    parser.add_argument("--seconds", type=options.positive_float, default=None,
                        help="stop after this many seconds (default: run until Ctrl-C)")
    parser.add_argument("--mode", choices=CONTROLLER_MODES, default=None,
                        help="overrides controller.mode")
    options.add_json(parser, "the final status as one JSON object")
    options.add_quiet(parser)
    parser.set_defaults(run=run)


def _summary(status: dict) -> str:
    rtc = status["counters"]["rtc"]
    used = rtc.get("frame sets", {}).get("completed", 0)
    winds = ", ".join(f"{n} {w['speed_m_s']:.1f} m/s {w['direction_deg']:.0f} deg"
                      for n, w in status["wind"].items() if w.get("speed_m_s") is not None)
    return f"frame {status['frame_counter']:>8}  {status['verdict']:<28} frame sets {used:>8}  {winds}"


def run(args: argparse.Namespace) -> int:
    from prex_ctrl.runtime.node import ControllerNode
    from prex_ctrl.runtime.status import json_safe

    flags = {} if args.mode is None else {"--mode": ("controller.mode", args.mode)}
    # The node reads the controller's sections only; the whole file is checked all the same, so
    # that a misspelt section anywhere is an error here too, not a silent default.
    config = options.load_config_with_flags(args.config, flags)
    ctl = config.controller
    from prex_ctrl.cli.interrupts import Interrupted

    # SIGINT and SIGTERM raise Interrupted (prex_ctrl.cli.interrupts): leaving the `with`
    # leaves the lines holding, stops the wind-fit worker and closes the links.
    with ControllerNode(config, ctl.mode, ctl.woofer_gain, ctl.crossover_hz, record=False,
                        realtime=True) as node:
        if not args.quiet:
            print(f"prex run: {config.name}, mode {ctl.mode}, telemetry {config.links.telemetry_endpoint}, "
                  f"actuator {config.links.actuator}", file=sys.stderr)
        try:
            node.wait_ready(timeout_s=config.links.request_timeout_s * config.links.request_retries + 5.0)
            start = time.monotonic()
            next_line = start + 1.0
            while True:
                left = None if args.seconds is None else args.seconds - (time.monotonic() - start)
                if left is not None and left <= 0:
                    break
                node.run(duration_s=0.2 if left is None else min(0.2, left))
                now = time.monotonic()
                if now >= next_line:
                    if not args.quiet:
                        print(_summary(json_safe(node.status())), file=sys.stderr, flush=True)
                    next_line = now + 1.0
        except Interrupted:
            _print_final(json_safe(node.status()), args.json)
            raise
        final = json_safe(node.status())
    _print_final(final, args.json)
    return 0


def _print_final(final: dict, as_json: bool) -> None:
    """The last status: one JSON object, or the summary line."""
    if as_json:
        print(json.dumps(final, indent=2), flush=True)
    else:
        print(_summary(final), flush=True)
