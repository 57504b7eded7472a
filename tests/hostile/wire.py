"""prex-wire 1 written from docs/protocol.md alone: ``struct``, ``numpy`` and ZeroMQ, nothing of the project.

What an integrator would write to feed ``prex run`` (an RTC: telemetry PUB, static-data REP;
a delay-line node: command SUB, status PUB) and to listen to it (status SUB). Every layout
here is the table of its section; the hostile suite builds its bad messages by breaking
these on purpose.
"""

from __future__ import annotations

import json
import struct
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zmq

# Section 1: AO telemetry header, "<4sHHqqBB" then one descriptor per array.
AO_FIXED = struct.Struct("<4sHHqqBB")
AO_MAGIC = b"PRXT"
# Section 2: static reply header, "<4sHHIddBB", two descriptors, the units string.
STATIC_FIXED = struct.Struct("<4sHHIddBB")
# Section 3: actuator command, "<4sHHIqqB".
COMMAND = struct.Struct("<4sHHIqqB")
# Section 4: actuator status, "<4sHHIqqH".
STATUS = struct.Struct("<4sHHIqqH")
VERSION = 1
DTYPE_CODE = {np.dtype("<f4"): 1, np.dtype("<f8"): 2, np.dtype("u1"): 3}
TRACK, HOLD, SAFE = 0, 1, 2


def descriptor(code: int, shape: tuple[int, ...]) -> bytes:
    """An array descriptor: uint8 dtype code, uint8 ndim, ndim x uint32 shape."""
    return struct.pack(f"<BB{len(shape)}I", code, len(shape), *shape)


def ao_message(name: str, telescope_id: int, counter: int, timestamp_ns: int, slopes: np.ndarray,
               commands: np.ndarray) -> list[bytes]:
    """One AO frame: topic ``ao/<name>``, header, slopes (2, N, N), commands (A,)."""
    slopes = np.ascontiguousarray(slopes)
    commands = np.ascontiguousarray(commands)
    header = (AO_FIXED.pack(AO_MAGIC, VERSION, telescope_id, counter, timestamp_ns, 2, 0)
              + descriptor(DTYPE_CODE[slopes.dtype], slopes.shape)
              + descriptor(DTYPE_CODE[commands.dtype], commands.shape))
    return [f"ao/{name}".encode(), header, slopes.tobytes(), commands.tobytes()]


def static_reply(telescope_id: int, mask: np.ndarray, im: np.ndarray, loop_delay: int, pitch_m: float,
                 rate_hz: float, units: str = "rad") -> list[bytes]:
    """A static-data reply: header (50 + L bytes), mask uint8 (N, N), IM float64 (2V, A)."""
    u = units.encode()
    header = (STATIC_FIXED.pack(b"PRXS", VERSION, telescope_id, loop_delay, pitch_m, rate_hz, 2, len(u))
              + descriptor(3, mask.shape) + descriptor(2, im.shape) + u)
    return [header, mask.astype("u1").tobytes(), np.ascontiguousarray(im, dtype="<f8").tobytes()]


def error_reply(reason: str) -> list[bytes]:
    return [b"PRXE" + struct.pack("<H", VERSION) + reason.encode()]


@dataclass(frozen=True)
class Command:
    """One actuator command as the node received it (section 3), with its arrival time."""

    received_ns: int
    line: int
    sequence: int
    timestamp_ns: int
    setpoint_nm: int
    command: int


class FakeRTC:
    """An RTC: a telemetry PUB and a static-data REP (thread), bound as section "Who binds" says.

    The PUB keeps every message (SNDHWM 0): a bounded flood is then counted exactly by the
    receiver rather than lost in the sender's queue.
    """

    def __init__(self, ctx: zmq.Context, telemetry: str, static: str, statics: dict[str, list[bytes]]) -> None:
        self.pub = ctx.socket(zmq.PUB)
        self.pub.setsockopt(zmq.SNDHWM, 0)
        self.pub.setsockopt(zmq.LINGER, 0)
        self.pub.bind(telemetry)
        self.lock = threading.Lock()
        self.statics = statics
        self.static_requests = 0
        self._rep = ctx.socket(zmq.REP)
        self._rep.setsockopt(zmq.LINGER, 0)
        self._rep.bind(static)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def send(self, parts: list[bytes]) -> None:
        with self.lock:
            self.pub.send_multipart(parts)

    def _serve(self) -> None:
        while not self._stop.is_set():
            if not self._rep.poll(50):
                continue
            request = self._rep.recv()
            self.static_requests += 1
            name = request.decode(errors="replace").removeprefix("static ")
            reply = self.statics.get(name) if request.startswith(b"static ") else None
            self._rep.send_multipart(reply if reply is not None else error_reply("unknown telescope"))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self._rep.close(0)
        self.pub.close(0)


class FakeDelayLines:
    """Delay-line nodes (sections 3-4) in a process of their own (a loaded test process must not
    make them late): command SUB and status PUB bound, a status per line after every command
    and every 50 ms, echoing the last sequence; every command recorded (`commands`)."""

    def __init__(self, command_endpoint: str, status_endpoint: str, lines: list[int]) -> None:
        import multiprocessing

        self.command_endpoint, self.status_endpoint = command_endpoint, status_endpoint
        self.lines = list(lines)
        self._mp = multiprocessing.get_context("spawn")
        self._queue = self._mp.Queue()
        self._commands: list[Command] = []
        self._process = None

    @property
    def commands(self) -> list[Command]:
        """Every command received so far, in arrival order."""
        import queue

        while True:
            try:
                self._commands.extend(Command(*c) for c in self._queue.get_nowait())
            except queue.Empty:
                return self._commands

    def start(self) -> None:
        self._process = self._mp.Process(target=_serve_delay_lines, daemon=True,
                                         args=(self.command_endpoint, self.status_endpoint, self.lines, self._queue))
        self._process.start()

    def kill(self) -> None:
        """The node dies (SIGKILL): no more statuses, the endpoints released."""
        if self._process is not None and self._process.is_alive():
            self._process.kill()
            self._process.join(timeout=5)
        self._process = None


def _serve_delay_lines(command_endpoint: str, status_endpoint: str, lines: list[int], out) -> None:
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    pub = ctx.socket(zmq.PUB)
    for s in (sub, pub):
        s.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.SUBSCRIBE, b"dl/")
    sub.bind(command_endpoint)
    pub.bind(status_endpoint)
    seq = {line: 0 for line in lines}
    pos = {line: 0 for line in lines}
    next_status = 0.0
    while True:
        answered = set()
        batch = []
        if sub.poll(10):
            while True:
                try:
                    parts = sub.recv_multipart(zmq.NOBLOCK)
                except zmq.Again:
                    break
                now = time.time_ns()
                if len(parts) != 2 or len(parts[1]) != COMMAND.size:
                    continue
                magic, version, line, sequence, ts, sp, cmd = COMMAND.unpack(parts[1])
                if magic != b"PRXA" or version != VERSION or line not in seq:
                    continue
                batch.append((now, line, sequence, ts, sp, cmd))
                seq[line] = sequence
                if cmd == TRACK:
                    pos[line] = sp
                answered.add(line)
        if batch:
            out.put(batch)
        due = time.monotonic() >= next_status
        for line in lines:
            if due or line in answered:
                pub.send_multipart([f"dls/{line}".encode(),
                                    STATUS.pack(b"PRXD", VERSION, line, seq[line], time.time_ns(), pos[line], 0)])
        if due:
            next_status = time.monotonic() + 0.05


@dataclass
class StatusListener:
    """The controller's status SUB (section 6): every status with its arrival time."""

    ctx: zmq.Context
    endpoint: str
    statuses: list[dict] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._listen, daemon=True)
        self._thread.start()

    def _listen(self) -> None:
        sub = self.ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.LINGER, 0)
        sub.setsockopt(zmq.SUBSCRIBE, b"status")
        sub.connect(self.endpoint)
        try:
            while not self._stop.is_set():
                if sub.poll(50):
                    topic, body = sub.recv_multipart()
                    if topic == b"status":
                        self.statuses.append(json.loads(body))
        finally:
            sub.close(0)

    def latest(self) -> dict | None:
        return self.statuses[-1] if self.statuses else None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
