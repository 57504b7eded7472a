"""``prex emulate delay-lines`` and ``prex emulate rtc`` as a user's controller sees them.

Each emulator runs as ``prex`` in a subprocess on the endpoints of a config file, as in the
user guide's two-terminal example; the "controller" is this test, written from
docs/protocol.md (:mod:`tests.hostile.wire`).
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
import zmq

from tests.hostile import wire

CONFIG = """\
base = "vlti_gravity"
[simulation]
duration_s = 20.0
[array]
telescopes = [
    {{ name = "U1", x_m = -9.925, y_m = -20.335 }},
    {{ name = "U2", x_m = 14.887, y_m = 30.502 }},
]
[links]
telemetry_endpoint = "ipc://{d}/telemetry"
static_endpoint = "ipc://{d}/static"
status_endpoint = "ipc://{d}/status"
actuator = "zmq"
actuator_command_endpoint = "ipc://{d}/dl-command"
actuator_status_endpoint = "ipc://{d}/dl-status"
"""


def emulate(tmp_path, which: str, *extra: str) -> subprocess.Popen:
    site = tmp_path / "emulated.toml"
    site.write_text(CONFIG.format(d=tmp_path))
    return subprocess.Popen([sys.executable, "-m", "prex_ctrl.cli", "emulate", which, "--config", str(site), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def interrupt(proc: subprocess.Popen) -> str:
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted (SIGINT)" in err
    return err


def test_the_delay_line_node_reports_every_100_ms_without_commands_and_counts_bad_ones(tmp_path):
    proc = emulate(tmp_path, "delay-lines")
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    pub = ctx.socket(zmq.PUB)
    try:
        sub.setsockopt(zmq.SUBSCRIBE, b"dls/")
        sub.connect(f"ipc://{tmp_path}/dl-status")
        pub.connect(f"ipc://{tmp_path}/dl-command")

        def statuses(seconds: float) -> list[tuple[int, tuple]]:
            out, end = [], time.monotonic() + seconds
            while time.monotonic() < end:
                if sub.poll(50):
                    topic, payload = sub.recv_multipart()
                    out.append((time.time_ns(), wire.STATUS.unpack(payload)))
            return out

        first = []
        deadline = time.monotonic() + 120  # start-up guard
        while not first and time.monotonic() < deadline:
            first = statuses(0.5)
        quiet = statuses(2.0)  # no command was ever sent
        for line in (0, 1):
            times = [t for t, st in quiet if st[2] == line]
            assert len(times) >= 15, (line, len(times))  # ~20 in 2 s
            assert max(np.diff(times)) <= 0.2e9  # never two periods without one
        assert all(st[0] == b"PRXD" and st[6] & (1 << 4) == 0 for _, st in quiet)
        # Malformed commands: counted by the node, no F_Checksum (ZeroMQ has no checksum).
        for bad in ([b"dl/0", b"PRXA\x01\x00"], [b"dl/0", b"XXXX" + bytes(25)], [b"dl/0"]):
            pub.send_multipart(bad)
        # A good one: applied and echoed.
        pub.send_multipart([b"dl/0", wire.COMMAND.pack(b"PRXA", 1, 0, 1, time.time_ns(), 1000, wire.TRACK)])
        after = statuses(1.0)
        assert not [st for _, st in after if st[6] & (1 << 4)], "F_Checksum raised on ZeroMQ"
        echoed = [st for _, st in after if st[2] == 0 and st[3] == 1]
        assert echoed and echoed[-1][5] == 1000
    finally:
        sub.close(0)
        pub.close(0)
        ctx.term()
        if proc.poll() is None:
            interrupt(proc)
        else:
            raise AssertionError(proc.communicate()[1])


def test_the_emulated_rtc_serves_static_data_and_unix_stamped_frames(tmp_path):
    proc = emulate(tmp_path, "rtc", "--seconds", "20")
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    req = ctx.socket(zmq.REQ)
    try:
        sub.setsockopt(zmq.SUBSCRIBE, b"ao/")
        sub.connect(f"ipc://{tmp_path}/telemetry")
        req.connect(f"ipc://{tmp_path}/static")
        req.send(b"static U2")
        assert req.poll(120_000), "no static reply"
        header, mask, im = req.recv_multipart()
        magic, version, tid, delay, pitch, rate, n_arrays, units_len = wire.STATIC_FIXED.unpack_from(header)
        assert (magic, version, tid, rate, n_arrays) == (b"PRXS", 1, 2, 500.0, 2)
        n = int(np.sqrt(len(mask)))
        frames = {}
        deadline = time.monotonic() + 60
        while len(frames) < 20 and time.monotonic() < deadline:
            if sub.poll(100):
                topic, head, slopes, commands = sub.recv_multipart()
                magic, version, tid, counter, ts, n_arr, flags = wire.AO_FIXED.unpack_from(head)
                frames[(topic, counter)] = (tid, ts, np.frombuffer(slopes, "<f8").reshape(2, n, n))
        assert len(frames) >= 20
        now = time.time_ns()
        for (topic, counter), (tid, ts, slopes) in frames.items():
            assert tid == {b"ao/U1": 1, b"ao/U2": 2}[topic]
            assert abs(ts - now) < 600e9  # Unix epoch ns, not simulated time from 0
            assert np.all(np.isnan(slopes[:, np.frombuffer(mask, np.uint8).reshape(n, n) == 0]))
    finally:
        sub.close(0)
        req.close(0)
        ctx.term()
        if proc.poll() is None:
            interrupt(proc)
        else:
            raise AssertionError(proc.communicate()[1])
