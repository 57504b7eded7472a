"""The plant side of the link benchmarks, run in a spawned process.

``plant_process`` is the spawn target: the real-time `PlantNode` (``source="plant"``) or a
replay of the plant's recorded AO and FT output (`ReplayRTC`, ``source="replay"``), both
with the arrival stamps of `links_harness`; the figures go to an NPZ file for
`links_latency` to analyse.
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import zmq

from links_harness import ArrivalStamps, BusyPeriods, drain
from hil_sim.config import PlantConfig

__all__ = ["ReplayRTC", "plant_process"]


def plant_source(config: PlantConfig, seconds: float, out_path: str) -> None:
    """Child process: the real-time :class:`PlantNode`, instrumented; results to ``out_path``."""
    from hil_sim.nodes.plant_node import PlantNode

    n_frames = round(seconds * config.ao.frame_rate_hz) + 2
    n_ticks = round(seconds * config.simulation.clock_rate_hz)
    with PlantNode(config, pacing="realtime", start_timeout_s=120.0) as pn:
        stamps = ArrivalStamps(pn.node, n_frames)
        lateness = np.full(n_ticks, np.nan)
        ticks = [0]
        # The plant receives commands only while it idles between ticks: keep those periods.
        idle_periods = BusyPeriods(n_ticks)
        idle = idle_periods.wrap(pn._idle_until)

        def idle_until(t_perf: float, t_sim: float) -> None:
            # How far behind its wall-clock schedule the plant reaches each tick, s.
            if ticks[0] < n_ticks:
                lateness[ticks[0]] = time.perf_counter() - t_perf
            ticks[0] += 1
            idle(t_perf, t_sim)

        pn._idle_until = idle_until
        run = pn.run(seconds)
        drain(pn.node, lambda: pn.node.poll(pn.plant.time_s, timeout_s=0.01))
        np.savez(out_path, publish_ns=run.publish_ns, node_arrival_ns=run.setpoint_arrival_ns,
                 receive_ns=stamps.receive_ns, command_ns=stamps.command_ns, lateness_s=lateness,
                 idle_start_ns=idle_periods.start_ns[:idle_periods.n],
                 idle_end_ns=idle_periods.end_ns[:idle_periods.n],
                 wall_s=run.wall_s, overflow=stamps.overflow,
                 counters=json.dumps(pn.counters(), default=str))



class ReplayRTC:
    """The plant's recorded AO and FT output, cycled on the links at the AO rate in real time.

    ``record_s`` of the plant (open loop, delay lines at rest) are stepped first; then frame
    set ``n`` is the recorded set ``n mod n_recorded`` with counter ``n`` and time ``n / rate``,
    published by this thread on the wall clock, the FT measurements of that recorded frame
    with counters and times shifted by whole cycles. The emulated delay-line node runs in its
    own thread (it owns its sockets), as a real node is its own device. Not modelled: the
    plant's response to the commands (the node's targets go nowhere) and any continuity of
    the telemetry across a cycle boundary.
    """

    def __init__(self, config: PlantConfig, record_s: float, seed: int | None = None) -> None:
        from hil_sim.nodes.plant_node import link_security, open_delay_line_node
        from hil_sim.plant import HILPlant
        from hil_sim.nodes.rtc_emulator import EmulatedRTC

        self.config = config
        plant = HILPlant(config, seed=seed)
        n_ticks = round(record_s * config.simulation.clock_rate_hz)
        res: list[list[np.ndarray]] = []
        cmd: list[list[np.ndarray]] = []
        ft: list[list[tuple[float, np.ndarray]]] = []
        for _ in range(n_ticks):
            step = plant.step()
            if step.ao_frames:
                res.append([f.residual_slopes for f in step.ao_frames])
                cmd.append([f.commands for f in step.ao_frames])
                ft.append([])
            if ft:  # FT measurements go out with the next frame set published
                ft[-1].extend((m.available_s, np.asarray(m.opd_m)) for m in step.fringe_measurements)
        if not res:
            raise ValueError(f"record_s={record_s} s holds no AO frame at {config.ao.frame_rate_hz} Hz")
        self.names = list(plant.names)
        self.residual = np.array(res)
        self.commands = np.array(cmd)
        self.fringe = ft
        self.n_recorded = len(res)
        self.n_ft_recorded = sum(len(f) for f in ft)
        self.record_s = self.n_recorded / config.ao.frame_rate_hz
        security = link_security(config)
        links = config.links
        self.context = zmq.Context()
        self.rtc = EmulatedRTC.from_plant(
            plant, telemetry_endpoint=links.telemetry_endpoint, static_endpoint=links.static_endpoint,
            security=security, context=self.context, dtype=np.float64, fringe_endpoint=links.fringe_endpoint)
        self.node = open_delay_line_node(config, security, self.context)

    def wait_for_controller(self, timeout_s: float) -> None:
        """Serve static data until the controller subscribed and reached every delay line."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.rtc.serve_static(timeout_s=0.0)
            self.node.poll(0.0, timeout_s=0.005)
            if self.rtc.has_subscriber() and self.node.all_lines_heard():
                return
        raise TimeoutError(f"no controller within {timeout_s} s (lines heard: {self.node.lines_heard()})")

    def run(self, seconds: float) -> tuple[np.ndarray, np.ndarray, float]:
        """Publish ``seconds`` of frames; (publish_ns, lateness_s, wall_s) per frame set."""
        rate = self.config.ao.frame_rate_hz
        n_frames = round(seconds * rate)
        publish_ns = np.zeros(n_frames, dtype=np.int64)
        lateness = np.empty(n_frames)
        stop = threading.Event()
        t0_s = time.monotonic()

        def node_loop() -> None:
            while not stop.is_set():
                self.node.poll(time.monotonic() - t0_s, timeout_s=0.001)

        worker = threading.Thread(target=node_loop, name="delay-line-node", daemon=True)
        worker.start()
        t0 = time.perf_counter()
        ft_per_cycle = self.n_ft_recorded
        # FT counter of the first measurement published with recorded frame j.
        ft_offset = np.concatenate([[0], np.cumsum([len(f) for f in self.fringe])])
        try:
            for n in range(n_frames):
                due = t0 + n / rate
                wait = due - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
                lateness[n] = time.perf_counter() - due
                cycle, j = divmod(n, self.n_recorded)
                t_ns = round(n / rate * 1e9)
                for i, name in enumerate(self.names):
                    self.rtc.publish_frame(name, n, t_ns, self.residual[j, i], self.commands[j, i])
                publish_ns[n] = time.time_ns()
                for k, (available_s, opd) in enumerate(self.fringe[j]):
                    index = cycle * ft_per_cycle + int(ft_offset[j]) + k
                    self.rtc.publish_fringe(index, round((available_s + cycle * self.record_s) * 1e9), opd)
                self.rtc.serve_static(timeout_s=0.0)
            wall = time.perf_counter() - t0
            drain(self.node, lambda: time.sleep(0.01))  # the node thread receives meanwhile
        finally:
            stop.set()
            worker.join(timeout=5.0)
        return publish_ns, lateness, wall

    def close(self) -> None:
        """Close the sockets."""
        try:
            self.node.close()
            self.rtc.close()
        finally:
            self.context.term()


def replay_source(config: PlantConfig, seconds: float, out_path: str, record_s: float) -> None:
    """Child process: :class:`ReplayRTC` with the same instrumentation; results to ``out_path``."""
    replay = ReplayRTC(config, record_s)
    try:
        stamps = ArrivalStamps(replay.node, round(seconds * config.ao.frame_rate_hz) + 2)
        replay.wait_for_controller(120.0)
        publish_ns, lateness, wall = replay.run(seconds)
        counters = {"rtc": {"published": {k.decode(): v for k, v in replay.rtc.published.items()}},
                    "node": replay.node.counters(), "recorded_frames": replay.n_recorded}
    finally:
        replay.close()
    np.savez(out_path, publish_ns=publish_ns, node_arrival_ns=np.zeros((0, len(stamps.lines)), np.int64),
             receive_ns=stamps.receive_ns, command_ns=stamps.command_ns, lateness_s=lateness,
             idle_start_ns=np.zeros(0, np.int64), idle_end_ns=np.zeros(0, np.int64), wall_s=wall,
             overflow=stamps.overflow, counters=json.dumps(counters, default=str))


def plant_process(source: str, config: PlantConfig, seconds: float, out_path: str, record_s: float) -> None:
    """Spawn target of the plant side."""
    if source == "plant":
        plant_source(config, seconds, out_path)
    elif source == "replay":
        replay_source(config, seconds, out_path, record_s)
    else:
        raise ValueError(f"source must be 'plant' or 'replay', got {source!r}")
