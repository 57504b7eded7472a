"""A closed-loop HIL run over the real-time links: plant and controller in separate processes.

The plant process (:func:`hil_sim.nodes.plant_node.plant_process_main`, started with
``multiprocessing``'s *spawn*) runs the simulated VLTI, its emulated RTC and an emulated
delay-line node; this process runs the production :class:`ControllerNode`. They meet only
on ZeroMQ (ipc, or loopback TCP with CURVE keys made for the run) and, for
``actuator="can"``, on a python-can bus shared between processes. Lock-stepped, a run
reproduces the in-process :func:`run_closed_loop` of the same seed; the result is the same
:class:`ClosedLoopResult`, so :func:`compare_modes` and :func:`format_table` work unchanged
(``compare_modes(..., runner=run_over_links)``).
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import os
import socket
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import numpy as np

from prex_ctrl.child_processes import die_with_parent, sigint_ignored_in_children
from prex_ctrl.control.modes import CONTROLLER_MODES, ControllerMode, MODE_OPEN, MODE_PREX_WOOFER
from prex_ctrl.hil.in_process import (
    ClosedLoopResult,
    _settle_default,
    chain_latency_s,
    residual_statistics,
    resolve_settings,
)
from prex_ctrl.runtime.node import ControllerNode
from hil_sim.config import PlantConfig
from hil_sim.stream.store import StreamStore
from prex_ctrl.design import woofer_loop

Transport = Literal["ipc", "tcp"]
#: python-can interface that reaches another process on this host and nothing beyond it.
CROSS_PROCESS_CAN_INTERFACE = "zmq_ipc"


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def private_links(config: PlantConfig, directory: Path, transport: Transport = "ipc",
                  actuator: str = "zmq", status_endpoint: str | None = None) -> PlantConfig:
    """``config`` with endpoints of its own under ``directory`` (ipc) or on free loopback ports (tcp).

    TCP endpoints get CURVE keys made for the run (server, client; the client authorised);
    ipc endpoints are plain, which the security policy allows only there. ``status_endpoint``
    (an ``ipc://`` one, with ``transport="ipc"``) replaces the private status endpoint: a
    display watches the run there.
    """
    names = ("telemetry", "static", "status", "dl-command", "dl-status", "accelerometers")
    if transport == "ipc":
        ep = {n: f"ipc://{directory / n}" for n in names}
        security = dataclasses.replace(config.links.security, curve=False, allow_plain=True)
    elif transport == "tcp":
        from drivers.zmq_security import create_keys

        ep = {n: f"tcp://127.0.0.1:{_free_tcp_port()}" for n in names}
        keys = create_keys(directory / "keys", ["server", "client"])
        clients = directory / "authorized"
        clients.mkdir(mode=0o700)
        authorised = clients / Path(keys["client"][0]).name
        authorised.write_bytes(Path(keys["client"][0]).read_bytes())
        authorised.chmod(0o600)
        security = dataclasses.replace(
            config.links.security, curve=True, allow_plain=False,
            server_public_key_file=str(keys["server"][0]), server_secret_key_file=str(keys["server"][1]),
            client_public_key_file=str(keys["client"][0]), client_secret_key_file=str(keys["client"][1]),
            authorized_clients_dir=str(clients))
    else:
        raise ValueError(f"transport must be 'ipc' or 'tcp', got {transport!r}")
    if status_endpoint is not None:
        if transport != "ipc" or not status_endpoint.startswith("ipc://"):
            raise ValueError(f"status_endpoint {status_endpoint!r}: a run's status is plain, on ipc only")
        ep["status"] = status_endpoint
    can = config.links.can
    if actuator == "can" and can.interface == "virtual":
        # python-can's virtual bus does not leave its process; a bus of the run's own, in its
        # private folder, does not leave the host.
        can = dataclasses.replace(can, interface=CROSS_PROCESS_CAN_INTERFACE,
                                  channel=str(directory / "can"), port=None)
    # Accelerometer samples share the telemetry socket unless the config gives them one.
    acc_ep = None if config.links.accelerometer_endpoint is None else ep["accelerometers"]
    links = dataclasses.replace(
        config.links, telemetry_endpoint=ep["telemetry"], static_endpoint=ep["static"],
        accelerometer_endpoint=acc_ep,
        status_endpoint=ep["status"], actuator_command_endpoint=ep["dl-command"],
        actuator_status_endpoint=ep["dl-status"], actuator=actuator, can=can, security=security)
    return dataclasses.replace(config, links=links)


def run_over_links(
    config: PlantConfig,
    mode: ControllerMode,
    seconds: float | None = None,
    woofer_gain: float | None = None,
    crossover_hz: float | None = None,
    progress: Callable[[float], None] | None = None,
    *,
    settle_s: float | None = None,
    seed: int | None = None,
    open_result: ClosedLoopResult | None = None,
    pipeline_options: dict | None = None,
    controller_options: dict | None = None,
    step_observer: None = None,
    transport: Transport = "ipc",
    actuator: str = "zmq",
    pacing: Literal["lockstep", "realtime"] = "lockstep",
    start_timeout_s: float | None = None,
    record_dir: str | None = None,
    plant_options: dict | None = None,
    stream: StreamStore | None = None,
    status_endpoint: str | None = None,
) -> ClosedLoopResult:
    """One closed-loop mode with the plant in a child process and the controller here.

    Parameters are those of :func:`run_closed_loop`, plus:

    transport : {"ipc", "tcp"}
        ZeroMQ transport of every link (tcp: loopback with CURVE).
    actuator : {"zmq", "can"}
        Actuator backend (the plant runs the matching emulated delay-line node).
    pacing : {"lockstep", "realtime"}
        Plant pacing (:mod:`hil_sim.nodes.plant_node`).
    start_timeout_s : float, optional
        Longest wait of each side for the other at start-up, s. Default: a handshake, each
        side waits for the other as long as the other's process lives (a controller
        compiling its kernels on a loaded machine is waited for, a dead plant is not).
    record_dir : str, optional
        Write the run's telemetry there (NPZ per telescope, from the plant process).
    plant_options : dict, optional
        Further arguments of :class:`hil_sim.nodes.plant_node.PlantNode` (picklable), e.g.
        ``answer_timeout_s`` or ``rtc_options={"faults": MessageFaults(...)}`` for fault injection.
    stream : StreamStore, optional
        The open-loop stream of ``config`` and the seed: the plant process then runs only the
        closed part on it (:class:`hil_sim.stream.closed_plant.StreamPlant`), bit-identical.
    status_endpoint : str, optional
        Publish the controller's status there (an ``ipc://`` endpoint, ``transport="ipc"``)
        rather than on a private one, for ``prex monitor`` (:func:`private_links`).

    Returns
    -------
    ClosedLoopResult
        As the in-process run; ``counters`` adds the links' (``"links"``).
    """
    if step_observer is not None:
        raise ValueError("step_observer: the plant runs in another process; record with run_closed_loop")
    if mode not in CONTROLLER_MODES:
        raise ValueError(f"mode must be one of {CONTROLLER_MODES}, got {mode!r}")
    seconds = float(config.simulation.duration_s if seconds is None else seconds)
    if mode != MODE_OPEN and woofer_gain is None and open_result is None:
        open_result = run_over_links(config, MODE_OPEN, seconds, seed=seed, settle_s=settle_s,
                                     pipeline_options=pipeline_options, transport=transport,
                                     actuator=actuator, pacing=pacing, plant_options=plant_options,
                                     start_timeout_s=start_timeout_s, stream=stream)
    woofer_gain, crossover_hz, tuning = resolve_settings(config, mode, woofer_gain, crossover_hz, open_result, seed)
    controller_options = dict(controller_options or {})
    fade = float(controller_options.get("fade_time_s", 0.5))

    from hil_sim.nodes.plant_node import PlantRun

    plant_side = {"pacing": pacing, **(plant_options or {})}
    if start_timeout_s is not None:
        plant_side["start_timeout_s"] = float(start_timeout_s)
    if stream is not None:
        plant_side["stream_path"] = str(stream.path)
    wait_s = math.inf if start_timeout_s is None else float(start_timeout_s)
    with tempfile.TemporaryDirectory(prefix="prex-hil-") as tmp:
        run_config = private_links(config, Path(tmp), transport, actuator, status_endpoint)
        result_path = str(Path(tmp) / "plant.npz")
        ctx = multiprocessing.get_context("spawn")
        plant = ctx.Process(target=_plant_child, name="prex-hil-plant",
                            args=(os.getpid(), run_config, seconds, result_path, seed, record_dir, plant_side),
                            daemon=True)
        with sigint_ignored_in_children():
            plant.start()
        node = None
        t_wall = time.perf_counter()
        try:
            node = _connect(run_config, mode, woofer_gain, crossover_hz, pipeline_options,
                            controller_options, plant, wait_s)
            n_frames = int(round(seconds * config.ao.frame_rate_hz))
            last = -1

            def stop() -> bool:
                nonlocal last
                if progress is not None and node.last_frame_index is not None:
                    second = int(node.last_frame_index / config.ao.frame_rate_hz)
                    if second > last:
                        last = second
                        progress(float(second))
                return not plant.is_alive()

            node.run(until_counter=n_frames - 1, should_stop=stop, idle_timeout_s=30.0)
            plant.join(timeout=60.0)
            node.drain()  # what the plant sent after the last frame (FT, faults held back)
        except BaseException:  # an interrupt or a failure here: the plant goes at once, not after 60 s
            _stop_child(plant)
            raise
        finally:
            if node is not None:
                node.close()
            plant.join(timeout=60.0)
            if plant.is_alive():
                plant.terminate()
        wall = time.perf_counter() - t_wall
        if plant.exitcode != 0 or not Path(result_path).is_file():
            state = "" if node is None else (
                f"; the controller: {node.verdict()}, actuator {node.actuator.state}, "
                f"alarms {node.actuator.alarms[:3]}, counters {node.actuator.counters()}")
            raise RuntimeError(f"the plant process failed (exit code {plant.exitcode}); "
                               f"see its traceback above{state}")
        truth = PlantRun.load(result_path)

    settle = _settle_default(node.pipeline, fade) if settle_s is None else float(settle_s)
    rms, within = residual_statistics(truth.tick_time_s, truth.residual_opd_m, settle, mode)
    from hil_sim.interferometer.array import ArrayGeometry

    names = [t.name for t in config.array.telescopes]
    geometry = ArrayGeometry(names, np.array([(t.x_m, t.y_m) for t in config.array.telescopes]))
    incidence = geometry.incidence_matrix()
    setpoints, pistons, gate = _per_frame(node.log, len(truth.frame_time_s), len(names))
    loop = woofer_loop("integrator", woofer_gain, config.fringe_tracker.rate_hz, chain_latency_s(config))
    counters = dict(node.controller.counters)
    status = node.status()
    counters["links"] = {"controller": status["counters"], "verdict": status["verdict"],
                         "accelerometers": status["accelerometers"], "plant": truth.counters,
                         "late_frames": truth.late_frames}
    return ClosedLoopResult(
        mode=mode, baselines=[b.name for b in geometry.baselines], rms_m=rms, within_quarter_wave=within,
        woofer_gain=float(woofer_gain), crossover_hz=float(crossover_hz if mode == MODE_PREX_WOOFER else np.nan),
        margins=(loop.gain_margin, loop.phase_margin_deg), settle_s=settle, seconds=seconds,
        tick_time_s=truth.tick_time_s, residual_opd_m=truth.residual_opd_m, true_opd_m=truth.true_opd_m,
        setpoints_m=setpoints, frame_time_s=truth.frame_time_s, prex_opd_m=pistons @ incidence.T,
        frame_true_opd_m=truth.frame_true_opd_m, gate_weight=gate, ft_time_s=truth.ft_time_s,
        ft_opd_m=truth.ft_opd_m, stroke_m=node.controller.limiter.stroke_m.copy(),
        max_step_m=node.controller.limiter.max_step_m.copy(), counters=counters,
        wind_fits=node.pipeline.fit_history, fit_durations_s=node.pipeline.fit_durations_s,
        step_durations_s=np.array(node.log.step_s), wall_s=wall, tuning=tuning,
        calibration=(node.controller.calibration.status()
                     if node.controller.calibration is not None and mode == MODE_PREX_WOOFER else None),
    )


def _plant_child(parent_pid: int, *args) -> None:
    """The plant process: dies with its parent, leaves Ctrl-C to it, then runs the plant.

    ``PR_SET_PDEATHSIG`` (Linux) sends it SIGKILL when the parent dies however it dies (a
    kill -9 included), so a plant never outlives its controller; the parent-pid check
    closes the race of a parent that died before the call. A terminal's Ctrl-C reaches the
    whole process group: the parent decides and stops the plant (no second traceback).
    """
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent(parent_pid)
    from hil_sim.nodes.plant_node import plant_process_main

    plant_process_main(*args)


def _stop_child(process: multiprocessing.Process) -> None:
    """Terminate a child process, then kill it if it does not end within 1 s."""
    if process.is_alive():
        process.terminate()
        process.join(timeout=1.0)
    if process.is_alive():
        process.kill()
        process.join(timeout=1.0)


def _connect(config: PlantConfig, mode: str, woofer_gain: float, crossover_hz: float, pipeline_options,
             controller_options, plant: multiprocessing.Process, timeout_s: float) -> ControllerNode:
    """The controller node, once the plant process serves its static data and delay lines."""
    from drivers.rtc_client import RTCLinkError

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            node = ControllerNode(config, mode, woofer_gain, crossover_hz, pipeline_options=pipeline_options,
                                  controller_options=controller_options)
            break
        except RTCLinkError:
            # The spawned plant is still importing numba and building its screens.
            if not plant.is_alive():
                raise RuntimeError(f"the plant process exited (code {plant.exitcode}) before serving") from None
            if time.monotonic() > deadline:
                raise
    try:
        node.wait_ready(timeout_s=max(1.0, deadline - time.monotonic()), should_stop=lambda: not plant.is_alive())
    except BaseException:
        node.close()
        raise
    if not plant.is_alive():
        node.close()
        raise RuntimeError(f"the plant process exited (code {plant.exitcode}) before the controller reached its "
                           "delay lines (see its traceback above)")
    return node


def _per_frame(log, n_frames: int, n_tel: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The controller's log on the plant's frame index (NaN where a frame never reached it)."""
    setpoints = np.full((n_frames, n_tel), np.nan)
    pistons = np.full((n_frames, n_tel), np.nan)
    gate = np.zeros(n_frames)
    idx = np.asarray(log.frame_counter, dtype=np.int64)
    ok = (idx >= 0) & (idx < n_frames)
    if log.setpoints_m:
        setpoints[idx[ok]] = np.asarray(log.setpoints_m)[ok]
        pistons[idx[ok]] = np.asarray(log.pistons_m)[ok]
        gate[idx[ok]] = np.asarray(log.gate_weight)[ok]
    return setpoints, pistons, gate
