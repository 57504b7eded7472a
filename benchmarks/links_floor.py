"""The floor of the link benchmarks: a two-process echo over the run's sockets, no controller.

One round: the child publishes one AO-sized message per telescope; this process, on the
last one, sends one 29-byte message per delay line; the child times the round trip. No
encoding, no decoding: the wake-ups and the transport, the floor under any figure of
`links_latency`.
"""

from __future__ import annotations

import multiprocessing
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import zmq

from links_harness import quantiles_us
from hil_sim.config import PlantConfig

__all__ = ["run_floor", "floor_plant"]


def floor_plant(config: PlantConfig, rounds: int, out_path: str) -> None:
    """Child process of ``floor``: publish one AO-sized message per telescope, time the answer.

    The sockets are those of the run (XPUB telemetry and SUB command bound here, the same
    security); the other side answers with one 29-byte message per delay line. No encoding,
    no decoding, no controller: the wake-ups and the transport only.
    """
    from drivers.zmq_security import secure_server, start_authenticator
    from hil_sim.nodes.plant_node import link_security

    security = link_security(config)
    links = config.links
    ctx = zmq.Context()
    auth = start_authenticator(ctx, security) if security.curve else None
    pub, sub = ctx.socket(zmq.XPUB), ctx.socket(zmq.SUB)
    try:
        for sock, endpoint in ((pub, links.telemetry_endpoint), (sub, links.actuator_command_endpoint)):
            sock.setsockopt(zmq.LINGER, 0)
            secure_server(sock, endpoint, security)
            sock.bind(endpoint)
        sub.setsockopt(zmq.SUBSCRIBE, b"dl/")
        if not pub.poll(60_000):
            raise TimeoutError("floor: no subscriber within 60 s")
        pub.recv()
        n_tel, n_lines = len(config.array.telescopes), len(config.delay_line_indices)
        n = config.wfs.subapertures
        size = (2 * n * n + config.dm.actuators + 2) * 8  # float64 slopes and commands of one frame
        payload = [b"header" * 8, bytes(size)]
        rate = config.ao.frame_rate_hz
        rtt = np.full(rounds, -1, dtype=np.int64)
        time.sleep(0.5)  # the SUB's subscription to our XPUB has arrived; let the other side settle
        t0 = time.perf_counter()
        for i in range(rounds):
            wait = t0 + i / rate - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            start = time.time_ns()
            for k in range(n_tel):
                pub.send_multipart([b"ao/%d" % k, *payload])
            got = 0
            while got < n_lines and sub.poll(100):
                sub.recv_multipart()
                got += 1
            if got == n_lines:
                rtt[i] = time.time_ns() - start
        pub.send_multipart([b"ao/end", b""])
        np.save(out_path, rtt)
    finally:
        pub.close(0)
        sub.close(0)
        if auth is not None:
            auth.stop()
        ctx.term()


def run_floor(config: PlantConfig, seconds: float, transport: str = "tcp", busy_poll: bool = False) -> dict[str, Any]:
    """The wire's floor of publish -> command: a two-process echo over the run's sockets, s.

    One round: the child publishes one AO-sized message per telescope; this process, on
    the last one, sends one 29-byte message per delay line; the child times the round trip.
    Paced at the AO rate, as the real loop (every wake-up is a cold one). With ``busy_poll``
    this process spins on its socket instead of sleeping in poll, as the controller does with
    ``links.busy_poll``: the wake-up on this side is gone, the child's remains.
    """
    from drivers.zmq_security import secure_client
    from hil_sim.nodes.plant_node import link_security
    from prex_ctrl.hil.over_links import private_links

    load_before = os.getloadavg()
    rounds = round(seconds * config.ao.frame_rate_hz)
    with tempfile.TemporaryDirectory(prefix="prex-bench-floor-") as tmp:
        run_config = private_links(config, Path(tmp), transport, "zmq")
        out_path = str(Path(tmp) / "rtt.npy")
        proc = multiprocessing.get_context("spawn").Process(
            target=floor_plant, args=(run_config, rounds, out_path), daemon=True)
        proc.start()
        security = link_security(run_config)
        links = run_config.links
        ctx = zmq.Context()
        sub, pub = ctx.socket(zmq.SUB), ctx.socket(zmq.PUB)
        n_tel = len(config.array.telescopes)
        answer = [bytes(29)]
        try:
            for sock, endpoint in ((sub, links.telemetry_endpoint), (pub, links.actuator_command_endpoint)):
                sock.setsockopt(zmq.LINGER, 0)
                secure_client(sock, endpoint, security)
                sock.connect(endpoint)
            sub.setsockopt(zmq.SUBSCRIBE, b"ao/")
            seen = 0
            while proc.is_alive():
                if busy_poll:
                    try:
                        topic = sub.recv_multipart(zmq.NOBLOCK)[0]
                    except zmq.Again:
                        continue
                elif not sub.poll(100):
                    continue
                else:
                    topic = sub.recv_multipart()[0]
                if topic == b"ao/end":
                    break
                seen += 1
                if seen % n_tel == 0:
                    for line in config.delay_line_indices:
                        pub.send_multipart([b"dl/%d" % line, *answer])
        finally:
            sub.close(0)
            pub.close(0)
            ctx.term()
            proc.join(timeout=30.0)
        if proc.exitcode != 0:
            raise RuntimeError(f"the floor's child process failed (exit code {proc.exitcode})")
        rtt = np.load(out_path)
    return {"setup": {"telescopes": n_tel, "frame_rate_hz": config.ao.frame_rate_hz, "seconds": seconds,
                      "transport": transport + (" + CURVE" if transport == "tcp" else ""), "source": "echo",
                      "busy_poll": busy_poll},
            "round_trip_us": quantiles_us(rtt[rtt > 0]), "lost_rounds": int(np.sum(rtt < 0)),
            "load_average": {"before": list(load_before), "after": list(os.getloadavg())}}
