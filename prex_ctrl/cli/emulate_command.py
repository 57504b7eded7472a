"""``prex emulate rtc`` and ``prex emulate delay-lines``: the HIL plant's emulators as standalone processes.

Each binds what the real device binds (docs/protocol.md, "Who binds") on the config's
``[links]`` endpoints and runs on the wall clock, so that any controller (this one with
``prex run``, or one written from docs/protocol.md) can be pointed at them, and this
controller can be tried on one emulator and the real other device:

- ``rtc``: the simulated telescopes (atmosphere, AO loops, fringe tracker) and their
  emulated RTC: AO telemetry and FT measurements on ``links.telemetry_endpoint`` (FT on
  ``links.fringe_endpoint`` if set), with ``accelerometers.enabled`` the mirrors' accelerometer
  samples (on ``links.accelerometer_endpoint`` if set), static data on ``links.static_endpoint``. Timestamps are
  Unix-epoch ns (the start time plus simulated time). With ``links.actuator = "zmq"`` it
  also listens to the delay-line nodes' status (``links.actuator_status_endpoint``) and
  moves the simulated delay lines to their reported positions: the fringe tracker sees what
  the delay lines do.
- ``delay-lines``: the emulated delay-line node of ``links.actuator`` (ZeroMQ or CAN):
  commands in, status out at least every 100 ms, whether commands come or not.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from prex_ctrl.cli import options

EMULATORS = ("rtc", "delay-lines")


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``emulate`` sub-command."""
    parser = commands.add_parser(
        "emulate",
        help="run the emulated RTC or the emulated delay-line node alone, on a config's endpoints",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "Run one of the HIL plant's emulators as a standalone process, in real time, on the "
            "endpoints of the config's [links] table (it binds them, as the real device does):\n\n"
            "  rtc          the simulated telescopes and their RTC: AO telemetry, static data, FT\n"
            "  delay-lines  the delay-line node of links.actuator (zmq or can)\n\n"
            "Point `prex run --config F` (or any controller written from docs/protocol.md) at "
            "them in another terminal. Ctrl-C stops an emulator cleanly."
        ),
    )
    parser.add_argument("emulator", choices=EMULATORS, help="which device to emulate")
    parser.add_argument("--config", required=True, help="preset name or TOML file with [links]")
    parser.add_argument("--seconds", type=options.positive_float, default=None,
                        help="stop after this many seconds (default: rtc simulation.duration_s, "
                             "delay-lines until Ctrl-C)")
    parser.add_argument("--seed", type=options.int_at_least(0), default=None,
                        help="rtc: overrides simulation.seed (>= 0)")
    options.add_json(parser, "at the end, what the emulator served, as one JSON object")
    options.add_quiet(parser)
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from hil_sim.config import load_plant_config

    overrides = {}
    if args.emulator == "rtc" and args.seconds is not None:
        overrides["simulation.duration_s"] = args.seconds
    if args.seed is not None:
        overrides["simulation.seed"] = args.seed
    config = load_plant_config(args.config, overrides=overrides)
    def say(text: str) -> None:
        if not args.quiet:
            print(text, file=sys.stderr, flush=True)

    served = _emulate_rtc(config, say) if args.emulator == "rtc" else _emulate_delay_lines(config, args.seconds, say)
    if args.json:
        print(json.dumps({"emulator": args.emulator, **served}, indent=2))
    return 0


def _emulate_rtc(config, say) -> dict:
    import numpy as np
    import zmq

    from drivers.wire.actuator import decode_status_fields
    from drivers.wire.errors import WireError
    from hil_sim.nodes.accelerometer_stream import AccelerometerStream
    from hil_sim.nodes.plant_node import link_security
    from hil_sim.nodes.rtc_emulator import EmulatedRTC
    from hil_sim.plant import HILPlant

    links = config.links
    plant = HILPlant(config)
    context = zmq.Context()
    lines = config.delay_line_indices
    positions = None
    status_sub = None
    try:
        with EmulatedRTC.from_plant(plant, telemetry_endpoint=links.telemetry_endpoint,
                                    static_endpoint=links.static_endpoint, security=link_security(config),
                                    context=context, dtype=np.float64,
                                    fringe_endpoint=links.fringe_endpoint,
                                    accelerometer_endpoint=links.accelerometer_endpoint) as rtc:
            rtc.start_static_server()
            accelerometers = AccelerometerStream.for_plant(config, plant.seed, rtc)
            if links.actuator == "zmq":
                # The delay lines' metrology, as the fringe tracker sees it.
                from drivers.zmq_security import secure_client

                status_sub = context.socket(zmq.SUB)
                status_sub.setsockopt(zmq.LINGER, 0)
                status_sub.setsockopt(zmq.SUBSCRIBE, b"dls/")
                secure_client(status_sub, links.actuator_status_endpoint, link_security(config))
                status_sub.connect(links.actuator_status_endpoint)
                positions = np.zeros(len(lines))
            say(f"prex emulate rtc: {config.name}, {', '.join(plant.names)} at {config.ao.frame_rate_hz:g} Hz, "
                f"telemetry {rtc.endpoints[0]}, static {rtc.endpoints[1]}"
                + (f", delay-line status from {links.actuator_status_endpoint}" if status_sub else ""))
            epoch_ns = time.time_ns()
            start = time.perf_counter()
            next_line = start + 1.0
            frames = 0
            for tick in range(plant.n_ticks):
                lag = start + tick * plant.dt_s - time.perf_counter()
                if lag > 0:
                    time.sleep(lag)
                setpoints = None
                if status_sub is not None:
                    while status_sub.poll(0):
                        try:
                            line, _seq, _ts, position_nm, _faults = decode_status_fields(
                                status_sub.recv_multipart(zmq.NOBLOCK))
                        except (WireError, zmq.Again):
                            continue
                        if line in lines:
                            positions[lines.index(line)] = position_nm * 1e-9
                    setpoints = positions
                step = plant.step(setpoints)
                if accelerometers is not None:
                    accelerometers.publish_due(tick, epoch_ns)
                rtc.publish_step(step, epoch_ns=epoch_ns)
                frames += len(step.ao_frames) > 0
                now = time.perf_counter()
                if now >= next_line:
                    behind = now - (start + (tick + 1) * plant.dt_s)
                    where = ("" if positions is None else
                             ", delay lines at " + " ".join(f"{x * 1e6:+.3f}" for x in positions) + " um")
                    say(f"prex emulate rtc: {step.time_s:7.1f} s, {frames} AO frames, "
                        f"{max(0.0, behind) * 1e3:.0f} ms behind real time{where}")
                    next_line = now + 1.0
    finally:
        if status_sub is not None:
            status_sub.close(0)
        context.term()
    say(f"prex emulate rtc: done, {frames} AO frames")
    return {"ao_frames": frames}


def _emulate_delay_lines(config, seconds: float | None, say) -> dict:
    import zmq

    from hil_sim.nodes.plant_node import link_security, open_delay_line_node

    context = zmq.Context()
    try:
        with open_delay_line_node(config, link_security(config), context) as node:
            where = (f"commands {config.links.actuator_command_endpoint}, status {config.links.actuator_status_endpoint}"
                     if config.links.actuator == "zmq" else f"CAN {config.links.can.interface}:{config.links.can.channel}")
            say(f"prex emulate delay-lines: lines {list(node.lines)}, {where}")
            start = time.monotonic()
            next_line = start + 1.0
            while seconds is None or time.monotonic() - start < seconds:
                # The node's clock is the wall clock: statuses every 100 ms, commands or not.
                node.poll(time.monotonic() - start, timeout_s=0.005)
                now = time.monotonic()
                if now >= next_line:
                    modes = [node.nodes[line].mode for line in node.lines]
                    say("prex emulate delay-lines: " + "  ".join(
                        f"{line}: {mode} {x * 1e6:+.3f} um" for line, mode, x in zip(node.lines, modes, node.positions_m))
                        + f"  (messages {node.ledger.received}, statuses {node.status_sent})")
                    next_line = now + 1.0
            served = {"messages": node.ledger.received, "statuses": node.status_sent}
    finally:
        context.term()
    return served
