"""Latency and throughput over the links: AO frame published -> delay-line command received.

`run_links` runs the production `ControllerNode` (``record=False``) in this process against
the plant process of `links_plant_side`; they meet only on ZeroMQ (loopback TCP with CURVE
keys made for the run, or ipc), as in ``prex hil --links``. `analyse` books every command to
the frame set it answers (see `bench_links.py`, "How arrival is measured") and returns the
figures as a JSON-ready dict.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from links_harness import ControllerProbe, quantiles_us, rss_bytes
from links_plant_side import plant_process
from hil_sim.config import PlantConfig

__all__ = ["run_links", "analyse", "fit_figures"]


def run_links(config: PlantConfig, seconds: float, *, transport: str = "tcp", source: str = "plant",
              record_s: float = 2.0, start_timeout_s: float = 120.0) -> dict[str, Any]:
    """One real-time run over the links; the measured figures as a JSON-ready dict.

    Parameters
    ----------
    config : PlantConfig
        The run (telescopes, rates); endpoints and keys are replaced by private ones.
    seconds : float
        Length of the run (simulated = wall clock), s.
    transport : {"tcp", "ipc"}
        ZeroMQ transport of every link (tcp: loopback with CURVE).
    source : {"plant", "replay"}
        The real-time plant, or a replay of ``record_s`` of its frames.
    record_s : float
        Replay: plant output recorded before the run, s.
    start_timeout_s : float
        Longest wait for the plant process to serve, s.
    """
    from drivers.rtc_client import RTCLinkError
    from prex_ctrl.hil.over_links import private_links
    from prex_ctrl.runtime.node import ControllerNode

    load_before = os.getloadavg()
    ctl = config.controller
    n_frames = round(seconds * config.ao.frame_rate_hz)
    with tempfile.TemporaryDirectory(prefix="prex-bench-links-") as tmp:
        run_config = private_links(config, Path(tmp), transport, "zmq")
        out_path = str(Path(tmp) / "plant.npz")
        ctx = multiprocessing.get_context("spawn")
        plant = ctx.Process(target=plant_process, name="bench-links-plant",
                            args=(source, run_config, seconds, out_path, record_s), daemon=True)
        plant.start()
        node = None
        rss_t: list[float] = []
        rss_ctrl: list[int] = []
        rss_plant: list[int] = []
        try:
            deadline = time.monotonic() + start_timeout_s
            while node is None:
                try:
                    node = ControllerNode(run_config, ctl.mode, ctl.woofer_gain, ctl.crossover_hz,
                                          record=False)
                except RTCLinkError:
                    if not plant.is_alive():
                        raise RuntimeError(f"the plant process exited (code {plant.exitcode}) "
                                           "before serving") from None
                    if time.monotonic() > deadline:
                        raise
            node.wait_ready(timeout_s=max(1.0, deadline - time.monotonic()))
            probe = ControllerProbe(node, n_frames + 2)
            t_start = time.monotonic()
            next_sample = [t_start]

            def should_stop() -> bool:
                now = time.monotonic()
                if now < next_sample[0]:
                    return False
                next_sample[0] = now + 1.0
                alive = plant.is_alive()
                if alive and probe.n:  # sample from the first frame set on
                    try:
                        rss_p = rss_bytes(plant.pid)
                    except (OSError, RuntimeError):
                        return not plant.is_alive()
                    rss_t.append(now - t_start)
                    rss_ctrl.append(rss_bytes())
                    rss_plant.append(rss_p)
                return not alive

            node.run(should_stop=should_stop)
            rtc_counters = node.rtc.counters()
            actuator_counters = node.actuator.counters()
            fits = {"durations_s": node.pipeline.fit_durations_s, "count": node.pipeline.fit_count,
                    "wait_max_s": node.pipeline.longest_fit_wait_s,
                    "runner": node.pipeline.fit_runner.kind, "fallbacks": node.pipeline.fit_runner.fallbacks}
        finally:
            if node is not None:
                node.close()
            plant.join(timeout=60.0)
            if plant.is_alive():
                plant.terminate()
        if plant.exitcode != 0 or not Path(out_path).is_file():
            raise RuntimeError(f"the plant process failed (exit code {plant.exitcode}); see its traceback above")
        with np.load(out_path, allow_pickle=False) as data:
            side = {k: data[k] for k in data.files}
    result = analyse(config, seconds, side, probe, rtc_counters, actuator_counters, fits,
                      np.array(rss_t), np.array(rss_ctrl), np.array(rss_plant))
    result["setup"] = {"telescopes": len(config.array.telescopes), "frame_rate_hz": config.ao.frame_rate_hz,
                       "clock_rate_hz": config.simulation.clock_rate_hz, "seconds": seconds,
                       "transport": transport + (" + CURVE" if transport == "tcp" else ""),
                       "source": source, "mode": ctl.mode, "busy_poll": config.links.busy_poll,
                       "wind_fit_runner": ctl.wind_fit_runner}
    result["load_average"] = {"before": list(load_before), "after": list(os.getloadavg())}
    return result


def analyse(config: PlantConfig, seconds: float, side: dict, probe: ControllerProbe, rtc_counters: dict,
             actuator_counters: dict, fits: dict, rss_t: np.ndarray, rss_ctrl: np.ndarray,
             rss_plant: np.ndarray) -> dict[str, Any]:
    publish = side["publish_ns"]
    n_pub = publish.size
    receive, command = side["receive_ns"], side["command_ns"]
    n_acted = min(probe.n, probe.counter.size)
    counter = probe.counter[:n_acted]
    enter, leave = probe.enter_ns[:n_acted], probe.exit_ns[:n_acted]
    # Frame set of publish index n -> the controller's k (its n-th published set has counter n).
    k_of = np.full(n_pub, -1, dtype=np.int64)
    ok = (counter >= 0) & (counter < n_pub)
    k_of[counter[ok]] = np.flatnonzero(ok)
    answered = np.zeros(n_pub, dtype=bool)
    e2e = np.full((receive.shape[0], n_pub), -1, dtype=np.int64)
    booked_wrong = 0
    has_k = k_of >= 0
    kk = k_of[has_k]
    kk_in = kk < receive.shape[1]
    idx = np.flatnonzero(has_k)[kk_in]
    kk = kk[kk_in]
    rcv = receive[:, kk]
    cmd = command[:, kk]
    got = np.all(rcv > 0, axis=0)
    # Booking check: the command was computed while the controller handled that set.
    inside = np.all((cmd >= enter[kk]) & (cmd <= leave[kk]), axis=0)
    booked_wrong = int(np.sum(got & ~inside))
    good = got & inside
    answered[idx[good]] = True
    e2e[:, idx[good]] = rcv[:, good] - publish[idx[good]]
    sel = idx[good]
    ks = kk[good]
    first, last = e2e[0, sel], e2e[-1, sel]
    to_controller = enter[ks] - publish[sel]
    compute = command[0, ks] - enter[ks]
    send_first = receive[0, ks] - command[0, ks]
    send_last = receive[-1, ks] - command[-1, ks]
    handling = leave[ks] - enter[ks]
    first_message = probe.first_message_ns[:n_acted][ks]
    # FT messages are handled by the same hook: a set's first message may be an FT one.
    parts = {f"{name}": quantiles_us(probe.part_ns[name][:n_acted][ks]) for name in probe.PARTS}
    # A stamp is the link's only if the plant was already idling (polling the node) when the
    # command was computed and still idling when it came out: otherwise it was held by the plant.
    held = np.zeros(sel.size, dtype=bool)
    i_start, i_end = side["idle_start_ns"], side["idle_end_ns"]
    if i_start.size:
        for row in (0, -1):
            j = np.searchsorted(i_start, command[row, ks], side="right") - 1
            inside_idle = (j >= 0) & (receive[row, ks] <= i_end[np.maximum(j, 0)])
            held |= ~inside_idle
    # Frames published while the controller was idle (its previous set handled): no queueing
    # behind its own work (a wind fit, a burst from a late plant); the link's own figure.
    prev_exit = np.where(ks > 0, leave[np.maximum(ks - 1, 0)], 0)
    idle = publish[sel] >= prev_exit
    node_mark = side["node_arrival_ns"]
    hil_node = {}
    if node_mark.size:
        marked = np.all(node_mark > 0, axis=1)
        hil_node = {"first": quantiles_us(node_mark[marked, 0] - publish[marked]),
                    "last": quantiles_us(node_mark[marked, -1] - publish[marked]),
                    "unmarked": int(n_pub - marked.sum())}
    # Frames set apart: those whose handling ran a wind fit and those queued behind it.
    slow = handling > 2_000_000
    lateness = side["lateness_s"]
    lateness = lateness[np.isfinite(lateness)]
    # The plant source paces ticks of the plant clock, the replay frame sets.
    tick_rate = config.simulation.clock_rate_hz if i_start.size else config.ao.frame_rate_hz
    ledgers = {}
    exact = True
    for name in [t.name for t in config.array.telescopes]:
        c = rtc_counters[name]
        dropped = sum(c["dropped"].values())
        ledgers[name] = {"received": c["received"], "used": c["used"], "dropped": c["dropped"], "gaps": c["gaps"]}
        exact &= c["received"] == c["used"] + dropped
    growth = {}
    after5 = rss_t >= 5.0
    if np.sum(after5) >= 2:  # growth from second 5: the start-up (JIT, first wind fit) left out
        base = int(np.argmax(after5))
        growth = {"controller_mb": float(rss_ctrl[-1] - rss_ctrl[base]) / 2**20,
                  "plant_mb": float(rss_plant[-1] - rss_plant[base]) / 2**20,
                  "from_s": float(rss_t[base]), "to_s": float(rss_t[-1]),
                  "controller_rss_mb": [float(x) / 2**20 for x in rss_ctrl],
                  "plant_rss_mb": [float(x) / 2**20 for x in rss_plant]}
    held_n = int(held.sum())
    per_frame = {"frame": sel, "publish_ns": publish[sel], "first_ns": first, "last_ns": last,
                 "to_controller_ns": to_controller, "compute_ns": compute, "send_last_ns": send_last,
                 "handling_ns": handling, "held": held, "idle": idle, "lateness_s": side["lateness_s"],
                 "hil_node_mark_first_ns": (node_mark[sel, 0] - publish[sel]) if node_mark.size else np.zeros(0)}
    return {
        "per_frame": per_frame,
        "latency_us": {
            "first_line": quantiles_us(first), "last_line": quantiles_us(last),
            "first_line_not_held": quantiles_us(first[~held]), "last_line_not_held": quantiles_us(last[~held]),
            "first_line_controller_idle": quantiles_us(first[idle]),
            "last_line_controller_idle": quantiles_us(last[idle]),
            "publish_to_controller": quantiles_us(to_controller), "controller_compute": quantiles_us(compute),
            "send_to_node_first": quantiles_us(send_first), "send_to_node_last": quantiles_us(send_last),
            "controller_handling": quantiles_us(handling),
            "publish_to_first_message": quantiles_us((first_message - publish[sel])[idle]),
            "first_message_to_set": quantiles_us((enter[ks] - first_message)[idle]),
            "parts": parts,
        },
        "hil_node_marks_us": hil_node,
        "frames": {"published": int(n_pub), "sets_completed": rtc_counters["frame sets"]["completed"],
                   "sets_incomplete": rtc_counters["frame sets"]["incomplete"], "acted_on": int(probe.n),
                   "answered": int(answered.sum()), "without_answer": int(n_pub - answered.sum()),
                   "booked_wrong": booked_wrong, "held_by_plant": held_n,
                   "handled_over_2ms": int(slow.sum()), "stamp_overflow": int(side["overflow"])},
        "ledgers": {"exact": bool(exact), "per_telescope": ledgers, "actuator": actuator_counters},
        "plant": {"wall_s": float(side["wall_s"]), "seconds": seconds,
                  "achieved_rate_x_realtime": seconds / float(side["wall_s"]) if side["wall_s"] > 0 else None,
                  "ticks": int(lateness.size),
                  "ticks_behind_half_period": int(np.sum(lateness > 0.5 / tick_rate)),
                  "ticks_behind_1ms": int(np.sum(lateness > 1e-3)),
                  "lateness_us": quantiles_us(np.maximum(lateness, 0.0) * 1e9)},
        "wind_fits": fit_figures(fits),
        "memory": growth,
        "counters": json.loads(str(side["counters"])),
    }


def fit_figures(fits: dict) -> dict[str, Any]:
    """Wind fits: where they ran, how long they took, how long the frame path waited for them.

    The durations are those the production node keeps (its last ``FIT_HISTORY_UNRECORDED``);
    the count and the longest wait cover the whole run.
    """
    durations = np.asarray(fits["durations_s"])
    return {"runner": fits["runner"], "n": int(fits["count"]), "fallbacks": int(fits["fallbacks"]),
            "median_ms": float(np.median(durations) * 1e3) if durations.size else None,
            "max_ms": float(durations.max() * 1e3) if durations.size else None,
            "wait_max_ms": float(fits["wait_max_s"] * 1e3)}
