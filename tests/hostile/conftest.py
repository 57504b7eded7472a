"""One ``prex run`` subprocess among hostile peers, shared by the cases of the suite.

The peers: an RTC (telemetry PUB, static-data REP) and an engineering display on the status
PUB in this test process, two delay-line nodes behind one ZeroMQ link in a process of their
own, all written from docs/protocol.md (:mod:`tests.hostile.wire`), all on ipc endpoints of
a temporary folder.
A frame source thread publishes good frames of both telescopes at the AO rate; each case
breaks the stream for a while, then lets good frames flow again.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zmq

from tests.hostile import wire

RATE_HZ = 100.0
STALL_TIMEOUT_S = 0.3
STATUS_TIMEOUT_S = 0.5
N = 9
NAMES = ("U1", "U2")
LINES = (0, 1)
#: The controller's limits (actuator_limits of the embedded preset): stroke, slew.
STROKE_M = 60.00003
SLEW_M_S = 0.5


def pupil_mask(n: int = N) -> np.ndarray:
    """An annular 9x9 mask (as CIAO's): subapertures whose centre lies in 0.15 R < r < R."""
    c = (np.arange(n) - (n - 1) / 2) / (n / 2)
    r = np.hypot(*np.meshgrid(c, c, indexing="ij"))
    return ((r < 1.0) & (r > 0.15)).astype(np.uint8)


MASK = pupil_mask()
V = int(MASK.sum())
A = 20
IM = np.random.default_rng(1).normal(0.0, 1e-7, (2 * V, A))


def good_frame(counter: int) -> tuple[np.ndarray, np.ndarray]:
    """Slopes (NaN outside the mask, ~0.1 urad inside) and commands (~1) of frame ``counter``."""
    rng = np.random.default_rng(counter)
    slopes = rng.normal(0.0, 1e-7, (2, N, N))
    slopes[:, MASK == 0] = np.nan
    return slopes, rng.normal(0.0, 1.0, A)


class FrameSource:
    """Good frames of every telescope at ``RATE_HZ``; ``mutate`` replaces them while set.

    ``mutate(name, counter, parts)`` returns the messages to send instead (a list of
    multipart messages: empty to send nothing for that telescope, several to add some).
    """

    def __init__(self, rtc: wire.FakeRTC) -> None:
        self.rtc = rtc
        self.counter = 0
        self.sent = 0
        self.mutate: Callable | None = None
        self.last_good_ns = 0
        self._run = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        period = 1.0 / RATE_HZ
        next_t = time.monotonic()
        while not self._stop.is_set():
            if not self._run.wait(0.05):
                next_t = time.monotonic()
                continue
            now_ns = time.time_ns()
            slopes, commands = good_frame(self.counter)
            mutate = self.mutate
            for tid, name in enumerate(NAMES, start=1):
                parts = wire.ao_message(name, tid, self.counter, now_ns, slopes, commands)
                for message in ([parts] if mutate is None else mutate(name, self.counter, parts)):
                    self.rtc.send(message)
            if mutate is None:
                self.last_good_ns = now_ns
            self.counter += 1
            self.sent += 1
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.monotonic()

    def start(self) -> int:
        """Start (or resume) sending; the wall time, ns."""
        t = time.time_ns()
        self._run.set()
        return t

    def pause(self) -> int:
        """Stop sending (a stall); the time of the last good frame, ns."""
        self._run.clear()
        time.sleep(2 / RATE_HZ)  # the frame being sent goes out
        return self.last_good_ns

    def close(self) -> None:
        self._stop.set()
        self._run.set()
        self._thread.join(timeout=2)


def write_site(folder: Path) -> Path:
    ep = {n: f"ipc://{folder}/{n}" for n in ("telemetry", "static", "status", "dl-command", "dl-status")}
    text = "\n".join([
        "[ao]", f"frame_rate_hz = {RATE_HZ}",
        "[[array.telescopes]]", 'name = "U1"', "x_m = -9.925", "y_m = -20.335",
        "[[array.telescopes]]", 'name = "U2"', "x_m = 14.887", "y_m = 30.502",
        "[links]",
        f'telemetry_endpoint = "{ep["telemetry"]}"', f'static_endpoint = "{ep["static"]}"',
        f'status_endpoint = "{ep["status"]}"', f'actuator_command_endpoint = "{ep["dl-command"]}"',
        f'actuator_status_endpoint = "{ep["dl-status"]}"', 'actuator = "zmq"',
        f"stall_timeout_s = {STALL_TIMEOUT_S}", f"actuator_status_timeout_s = {STATUS_TIMEOUT_S}",
        "request_timeout_s = 1.0", "request_retries = 30",
        "[controller]", 'mode = "prex+woofer"', "woofer_gain = 0.2",
    ])
    path = folder / "site.toml"
    path.write_text(text + "\n")
    return path


class Session:
    """``prex run`` and its peers; the cases' shared state."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.site = write_site(folder)
        self.ctx = zmq.Context()
        statics = {name: wire.static_reply(tid, MASK, IM, 2, 8.2 / N, RATE_HZ)
                   for tid, name in enumerate(NAMES, start=1)}
        self.rtc = wire.FakeRTC(self.ctx, f"ipc://{folder}/telemetry", f"ipc://{folder}/static", statics)
        self.lines = wire.FakeDelayLines(f"ipc://{folder}/dl-command", f"ipc://{folder}/dl-status", list(LINES))
        self.lines.start()
        self.display = wire.StatusListener(self.ctx, f"ipc://{folder}/status")
        self.frames = FrameSource(self.rtc)
        self.stderr_path = folder / "prex-run.stderr"
        self._stderr = open(self.stderr_path, "w")
        env = dict(os.environ)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "prex_ctrl.cli", "run", "--config", str(self.site), "--seconds", "900",
             "--json"], stdout=subprocess.PIPE, stderr=self._stderr, text=True, env=env)

    # ------------------------------------------------------------------ waiting on the status

    def wait_status(self, predicate: Callable[[dict], bool], timeout_s: float = 30.0, after: int = 0) -> dict:
        """The first status (from index ``after``) meeting ``predicate``; a deadlock guard only."""
        deadline = time.monotonic() + timeout_s
        i = after
        while time.monotonic() < deadline:
            statuses = self.display.statuses
            while i < len(statuses):
                if predicate(statuses[i]):
                    return statuses[i]
                i += 1
            assert self.proc.poll() is None, f"prex run exited ({self.proc.returncode}): {self.stderr()}"
            time.sleep(0.02)
        raise AssertionError(f"no such status within {timeout_s} s; last: {self.display.latest()}")

    def settle(self, quiet_s: float = 0.3) -> dict:
        """The status once the controller has read everything sent (its counters stopped moving
        for ``quiet_s`` while no frames flow), or the next status when frames flow."""
        last, since = None, time.monotonic()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            s = self.display.latest()
            key = None if s is None else repr(s["counters"]["rtc"])
            if key != last:
                last, since = key, time.monotonic()
            elif time.monotonic() - since > quiet_s:
                return s
            time.sleep(0.05)
        raise AssertionError("the controller's counters never settled")

    def mark(self) -> int:
        """Index of the next status to arrive."""
        return len(self.display.statuses)

    def stderr(self) -> str:
        self._stderr.flush()
        return self.stderr_path.read_text()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self.frames.close()
        self.display.close()
        self.lines.kill()
        self.rtc.close()
        self.ctx.term()
        self._stderr.close()


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    s = Session(tmp_path_factory.mktemp("hostile"))
    try:
        # Up: static data served, lines in sync (the controller's start-up holds echoed).
        s.wait_status(lambda st: st["verdict"].startswith("waiting"), timeout_s=600)
        s.frames.start()
        s.wait_status(lambda st: st["verdict"] == "ok", timeout_s=60)
        yield s
    finally:
        s.close()
