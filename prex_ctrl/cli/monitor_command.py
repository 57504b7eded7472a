"""``prex monitor``: a live web page of a running controller (``prex run`` or ``prex hil``)."""

from __future__ import annotations

import argparse
import json
import sys

from hil_sim.config import load_plant_config

#: Default TCP port of the page (Bokeh's).
DEFAULT_PORT = 5006


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``monitor`` sub-command."""
    parser = commands.add_parser(
        "monitor",
        help="a live web page of a running controller: residual OPD and PSD, wind, gate, ledgers, delay lines, alarms",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "Subscribe to the controller's status stream (links.status_endpoint of the config, with "
            "its [links.security]: CURVE where it says so) and serve one page on "
            "http://127.0.0.1:PORT/, refreshed 2.5 times a second: the residual OPD per baseline "
            "and its PSD, the P-REx wind and its Kalman state, the gate weight, the ledgers, the "
            "delay lines against their stroke and the alarms. A controller silent for three "
            "status periods (at least 1 s) is shown greyed, with the age of its last message.\n\n"
            "Works against `prex run --config F` and `prex hil --config F` alike (over ipc, "
            "`prex hil` publishes its status on F's links.status_endpoint). Ctrl-C stops it."
        ),
    )
    parser.add_argument("--config", required=True, help="preset name or TOML file: its [links] name the status stream")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"TCP port of the page on 127.0.0.1 "
                        f"(default {DEFAULT_PORT})")
    parser.add_argument("--seconds", type=float, default=None, help="stop after this many seconds (default: until Ctrl-C)")
    parser.add_argument("--json", action="store_true",
                        help="print the page's address as one JSON object at start, and the message ledger at exit")
    parser.add_argument("--quiet", action="store_true", help="print nothing on stderr")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from prex_ctrl.monitor.server import Monitor

    if args.seconds is not None and not args.seconds > 0:
        raise ValueError(f"--seconds {args.seconds}: must be positive")
    from drivers.zmq_security import LinkSecurityError

    config = load_plant_config(args.config)
    links = config.links
    try:
        monitor = Monitor(links, args.port)
    except LinkSecurityError as exc:  # the config's keys or endpoint: say which, no traceback
        raise ValueError(f"links.security: {exc}") from None
    try:
        if args.json:
            print(json.dumps({"url": monitor.url, "status_endpoint": links.status_endpoint}), flush=True)
        if not args.quiet:
            print(f"prex monitor: {monitor.url} watching {links.status_endpoint} "
                  f"({'CURVE' if links.security.curve else 'plain'}); Ctrl-C stops", file=sys.stderr, flush=True)
        monitor.run(args.seconds)
        ledger = monitor.subscriber.ledger()
    finally:
        monitor.close()
    if args.json:
        print(json.dumps({"ledger": ledger}), flush=True)
    elif not args.quiet:
        print(f"prex monitor: {ledger['used']} status messages shown, {ledger['received'] - ledger['used']} "
              f"dropped {ledger['dropped'] or ''}".rstrip(), file=sys.stderr)
    return 0
