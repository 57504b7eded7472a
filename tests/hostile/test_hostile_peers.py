"""``prex run`` among hostile peers, over real sockets, as a subprocess.

Every case breaks what the controller receives (or a helper it relies on) for a while and
checks, on the messages themselves (their ``timestamp_ns``, the status's ledgers):

- the process stays alive;
- every bad message is counted with its reason (``counters.rtc.<telescope>.dropped``);
- the status is honest within 1 s: never ``ok`` unless a track command went out in the
  second before it, and not ``ok`` 1 s into a stall;
- holds go out in a stall, within the stall timeout of its detection;
- every command is within stroke and slew (and integer nanometres, so finite);
- the loop acts again within 1 s of good frames.

The cases share one ``prex run`` (start-up costs tens of seconds) and run in this file's
order; the last ones take helpers away for good (the fit worker, the delay lines) and end
it with SIGTERM.
"""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.hostile import wire
from tests.hostile.conftest import (
    A,
    LINES,
    MASK,
    N,
    NAMES,
    RATE_HZ,
    SLEW_M_S,
    STALL_TIMEOUT_S,
    STATUS_TIMEOUT_S,
    STROKE_M,
    good_frame,
)

S = 1_000_000_000  # ns per second
MAX_STEP_NM = SLEW_M_S / RATE_HZ * 1e9


# ---------------------------------------------------------------------------- the checks


def ledger(status: dict, name: str) -> dict:
    return status["counters"]["rtc"][name]


def dropped(status: dict, name: str) -> dict:
    return dict(ledger(status, name)["dropped"])


def wait_drops(session, name: str, before: dict, expected: dict, timeout_s: float = 60.0) -> dict:
    """Wait until ``name``'s drops grew by exactly ``expected`` (reason -> n); the status."""
    want = {r: before.get(r, 0) + n for r, n in expected.items()}
    status = session.wait_status(lambda s: all(dropped(s, name).get(r, 0) >= v for r, v in want.items()),
                                 timeout_s=timeout_s)
    got = dropped(status, name)
    assert {r: got.get(r, 0) for r in want} == want, (got, want)
    return status


def assert_exact_ledgers(status: dict) -> None:
    for name in (*NAMES, "other topics", "fringe tracker"):
        book = ledger(status, name)
        assert book["received"] == book["used"] + sum(book["dropped"].values()), (name, book)


def commands_between(session, t0_ns: int, t1_ns: int | None = None) -> list[wire.Command]:
    return [c for c in list(session.lines.commands) if c.timestamp_ns >= t0_ns
            and (t1_ns is None or c.timestamp_ns <= t1_ns)]


def assert_commands_within_limits(session) -> None:
    """Every command ever received: inside the stroke; per line, steps within the slew."""
    cmds = list(session.lines.commands)
    assert cmds
    for line in LINES:
        sp = np.array([c.setpoint_nm for c in cmds if c.line == line], dtype=np.int64)
        assert np.all(np.abs(sp) <= STROKE_M * 1e9), line
        assert np.all(np.abs(np.diff(sp)) <= MAX_STEP_NM + 1), (line, np.abs(np.diff(sp)).max())
        assert all(c.command in (wire.TRACK, wire.HOLD, wire.SAFE) for c in cmds)


def assert_honest(session, t0_ns: int, t1_ns: int) -> None:
    """An ``ok`` status in [t0, t1] has a track command in the second before it."""
    tracks = np.array(sorted(c.timestamp_ns for c in session.lines.commands if c.command == wire.TRACK))
    for s in list(session.display.statuses):
        if t0_ns <= s["timestamp_ns"] <= t1_ns and s["verdict"] == "ok":
            i = np.searchsorted(tracks, s["timestamp_ns"], side="right")
            assert i > 0 and s["timestamp_ns"] - tracks[i - 1] <= 1 * S, (s["verdict"], s["timestamp_ns"])


def assert_stall_handled(session, since_ns: int, resumed_ns: int) -> None:
    """Holds on every line and a "frozen" status in the stall; no "ok" 1 s into it."""
    last_track = max(c.timestamp_ns for c in session.lines.commands
                     if c.command == wire.TRACK and since_ns <= c.timestamp_ns <= resumed_ns)
    for line in LINES:
        holds = [c.timestamp_ns for c in session.lines.commands
                 if c.line == line and c.command == wire.HOLD and last_track < c.timestamp_ns <= resumed_ns]
        assert holds, f"line {line}: no hold in the stall"
        # Declared after the stall timeout (measured by the controller), the hold follows
        # within the stall timeout of that.
        assert holds[0] - last_track <= 2 * STALL_TIMEOUT_S * S, (line, (holds[0] - last_track) / S)
    statuses = [s for s in session.display.statuses if last_track < s["timestamp_ns"] <= resumed_ns]
    frozen = [s["timestamp_ns"] for s in statuses if s["verdict"].startswith("frozen")]
    assert frozen and frozen[0] - last_track <= 1 * S, "no 'frozen' status within 1 s of the stall"
    assert not [s for s in statuses if s["timestamp_ns"] - last_track > 1 * S and s["verdict"] == "ok"]


def assert_recovers(session, resumed_ns: int, verdict: str = "ok") -> None:
    """A track command and a ``verdict`` status within 1 s of the first good frame."""
    session.wait_status(lambda s: s["timestamp_ns"] > resumed_ns and s["verdict"].startswith(verdict),
                        timeout_s=30)
    tracks = [c.timestamp_ns for c in session.lines.commands if c.command == wire.TRACK and c.timestamp_ns > resumed_ns]
    assert tracks and tracks[0] - resumed_ns <= 1 * S, "no track command within 1 s of good frames"
    ok = [s["timestamp_ns"] for s in session.display.statuses
          if s["timestamp_ns"] > resumed_ns and s["verdict"].startswith(verdict)]
    assert ok[0] - resumed_ns <= 1 * S, f"no {verdict!r} status within 1 s of good frames"


def assert_alive(session) -> None:
    assert session.proc.poll() is None, session.stderr()


def replace_u1(session, make, seconds: float = 1.0) -> tuple[int, int]:
    """U1's good frames replaced by ``make(counter, parts) -> messages`` for ``seconds``;
    (time of the last good set, time good frames resumed), ns."""
    before = session.frames.last_good_ns
    session.frames.mutate = lambda name, counter, parts: make(counter, parts) if name == "U1" else [parts]
    time.sleep(seconds)
    session.frames.mutate = None
    resumed = time.time_ns()
    return before, resumed


def u1_frame(counter: int, slopes=None, commands=None, timestamp_ns=None, telescope_id: int = 1) -> list[bytes]:
    s, c = good_frame(counter)
    return wire.ao_message("U1", telescope_id, counter, time.time_ns() if timestamp_ns is None else timestamp_ns,
                           s if slopes is None else slopes, c if commands is None else commands)


# ---------------------------------------------------------------------------- the cases


def test_good_stream_is_acted_on_and_reported_ok(session):
    t0 = time.time_ns()
    status = session.wait_status(lambda s: s["timestamp_ns"] > t0 + S and s["verdict"] == "ok")
    assert status["protocol"] == "prex-wire 1" and set(status["commands_m"]) == {"0", "1"}
    assert ledger(status, "U1")["used"] > 0 and not dropped(status, "U1")
    assert_exact_ledgers(status)
    assert_commands_within_limits(session)


def _malformed(counter: int) -> dict[str, list[list[bytes]]]:
    """Wire-level breakage of a U1 frame, by the reason docs/protocol.md gives it."""
    topic, header, slopes, commands = u1_frame(counter)
    bad_version = header[:4] + struct.pack("<H", 2) + header[6:]
    n_arrays_3 = header[:24] + bytes([3]) + header[25:]
    dtype_u8 = header[:26] + bytes([3]) + header[27:]
    negative = header[:8] + struct.pack("<q", -1) + header[16:]
    return {
        "truncated": [[topic, header[:10], slopes, commands], [topic, header[:30], slopes, commands]],
        "bad magic": [[topic, b"XXXX" + header[4:], slopes, commands]],
        "unknown version": [[topic, bad_version, slopes, commands], [topic, bad_version]],
        "missing frames": [[topic, header], [topic, header, slopes]],
        "extra frames": [[topic, header, slopes, commands, b"more"]],
        "shape mismatch": [[topic, header, slopes[:-8], commands], [topic, header, slopes, commands + b"\0" * 8]],
        "dtype": [[topic, dtype_u8, slopes, commands]],
        "bad header": [[topic, n_arrays_3, slopes, commands], [topic, negative, slopes, commands],
                       [topic, header + b"\0", slopes, commands]],
    }


def test_malformed_messages_are_dropped_by_reason_while_the_loop_runs(session):
    t0 = time.time_ns()
    before = dropped(session.display.latest(), "U1")
    other_before = dropped(session.display.latest(), "other topics")
    kinds = _malformed(session.frames.counter)
    expected = {}
    for _ in range(20):
        for reason, messages in kinds.items():
            for m in messages:
                session.rtc.send(m)
            expected[reason] = expected.get(reason, 0) + len(messages)
    topic, header, slopes, commands = u1_frame(0)
    for _ in range(20):
        session.rtc.send([b"ao/", header, slopes, commands])        # no name
        session.rtc.send([b"ao/U 1", header, slopes, commands])     # a space
        session.rtc.send([b"ao/U9", header, slopes, commands])      # not configured
        session.rtc.send([b"ao/U1\xff", header, slopes, commands])  # not printable
    status = wait_drops(session, "U1", before, expected)
    wait_drops(session, "other topics", other_before, {"bad topic": 60, "unknown telescope": 20})
    assert_exact_ledgers(status)
    assert_alive(session)
    assert status["verdict"] == "ok"  # the good frames kept flowing beside them
    assert_honest(session, t0, time.time_ns())
    assert_commands_within_limits(session)


@pytest.mark.parametrize("reason, build", [
    ("grid mismatch", lambda c: u1_frame(c, slopes=np.zeros((2, N - 1, N - 1)))),
    ("command count mismatch", lambda c: u1_frame(c, commands=np.zeros(10))),
    ("mask mismatch", lambda c: u1_frame(c, slopes=np.where(MASK, 0.0, 1e-7) * np.ones((2, 1, 1)))),
    ("bad value", lambda c: u1_frame(c, slopes=np.where(MASK, np.inf, np.nan) * np.ones((2, 1, 1)))),
    ("bad value", lambda c: u1_frame(c, slopes=np.where(MASK, -np.inf, np.nan) * np.ones((2, 1, 1)))),
    ("bad value", lambda c: u1_frame(c, commands=np.full(A, np.nan))),
    ("out of range", lambda c: u1_frame(c, slopes=np.where(MASK, 1.0, np.nan) * np.ones((2, 1, 1)))),
    ("out of range", lambda c: u1_frame(c, slopes=np.where(MASK, 1e300, np.nan) * np.ones((2, 1, 1)))),
    ("out of range", lambda c: u1_frame(c, commands=np.full(A, 1e300))),
], ids=["8x8 grid", "10 commands", "value outside mask", "+inf", "-inf", "NaN command", "1 rad",
        "1e300 slopes", "1e300 commands"])
def test_a_single_frame_not_matching_the_static_data_is_dropped_not_used(session, reason, build):
    before = dropped(session.display.latest(), "U1")
    used_before = ledger(session.display.latest(), "U1")["used"]
    for _ in range(5):
        session.rtc.send(build(session.frames.counter))  # beside the good frames
    status = wait_drops(session, "U1", before, {reason: 5})
    assert_exact_ledgers(status)
    assert ledger(status, "U1")["used"] > used_before  # the good ones go on
    assert_alive(session)
    assert_commands_within_limits(session)


@pytest.mark.parametrize("reason, build", [
    ("grid mismatch", lambda c: u1_frame(c, slopes=np.zeros((2, N - 1, N - 1)))),
    ("bad value", lambda c: u1_frame(c, slopes=np.where(MASK, np.inf, np.nan) * np.ones((2, 1, 1)))),
], ids=["8x8 grid", "+inf"])
def test_a_stream_not_matching_the_static_data_stalls_the_loop_safely(session, reason, build):
    """U1 sends only wrong frames for 1 s: no set completes, the lines hold, "frozen", then recovery."""
    before = dropped(session.display.latest(), "U1")
    sent = []
    last_good, resumed = replace_u1(session, lambda c, parts: sent.append(c) or [build(c)])
    status = wait_drops(session, "U1", before, {reason: len(sent)})
    assert_alive(session)
    assert_stall_handled(session, last_good, resumed)
    assert_recovers(session, resumed)
    assert_exact_ledgers(session.display.latest())
    assert_honest(session, last_good, time.time_ns())
    assert_commands_within_limits(session)
    del status


def test_nan_in_valid_subapertures_is_no_measurement_and_used(session):
    t0 = time.time_ns()
    before = dropped(session.display.latest(), "U1")
    used_before = ledger(session.display.latest(), "U1")["used"]

    def some_nan(counter, parts):
        slopes, commands = good_frame(counter)
        slopes[:, 4, 2:5] = np.nan  # three subapertures without a measurement
        return [u1_frame(counter, slopes=slopes, commands=commands)]

    replace_u1(session, some_nan)
    t1 = time.time_ns()
    status = session.wait_status(lambda s: s["timestamp_ns"] > t1)
    assert dropped(status, "U1") == before and ledger(status, "U1")["used"] >= used_before + 0.5 * RATE_HZ
    assert status["verdict"] == "ok" and all(v is not None for v in status["commands_m"].values())
    assert_honest(session, t0, time.time_ns())
    assert_commands_within_limits(session)


def test_duplicates_reorders_stale_and_spoofed_restarts_are_dropped_without_a_restart(session):
    t0 = time.time_ns()
    latest = session.display.latest()
    before = {name: dropped(latest, name) for name in NAMES}
    restarts_before = latest["counters"]["rtc restarts"]
    counts = {"duplicate": 0, "stale": 0}
    held: dict[str, list] = {}

    def hostile(name, counter, parts):
        k = counter % 10
        if k == 0:                       # sent twice
            counts["duplicate"] += name == "U1"
            return [parts, parts]
        if k == 2:                       # held back, sent after the next one: reordered
            held[name] = parts
            return []
        if k == 3:
            late = held.pop(name, None)
            if late is None:  # the mutation began between this telescope's k == 2 and k == 3
                return [parts]
            counts["stale"] += name == "U1"
            return [parts, late]
        if k == 5:                       # 100 frames back, older exposure
            counts["stale"] += name == "U1"
            s, c = good_frame(counter - 100)
            return [parts, wire.ao_message(name, NAMES.index(name) + 1, counter - 100, time.time_ns() - S, s, c)]
        if k == 7:                       # a spoofed restart: counter 0, a later exposure
            counts["stale"] += name == "U1"
            s, c = good_frame(0)
            return [parts, wire.ao_message(name, NAMES.index(name) + 1, 0, time.time_ns() + 10 * S, s, c)]
        if k == 8:                       # a replayed burst 3000 back, one frame short of a restart
            counts["stale"] += 4 * (name == "U1")
            s, c = good_frame(1)
            base = max(0, counter - 3000)
            return [parts] + [wire.ao_message(name, NAMES.index(name) + 1, base + i, time.time_ns() + i, s, c)
                              for i in range(4)]
        return [parts]

    session.frames.mutate = hostile
    time.sleep(2.0)
    session.frames.mutate = None
    for name in NAMES:
        status = wait_drops(session, name, before[name], counts)
    assert status["counters"]["rtc restarts"] == restarts_before  # P-REx was never reset
    assert all(ledger(status, n)["restarts"] == 0 for n in NAMES)
    assert status["verdict"] == "ok"
    assert_exact_ledgers(status)
    assert_honest(session, t0, time.time_ns())
    assert_commands_within_limits(session)


def test_a_real_rtc_restart_is_followed(session):
    restarts_before = session.display.latest()["counters"]["rtc restarts"]
    last_good = session.frames.pause()
    time.sleep(0.5)
    session.frames.counter = 0  # the RTC came back counting from 0
    resumed = session.frames.start()
    status = session.wait_status(lambda s: s["counters"]["rtc restarts"] == restarts_before + 1)
    assert all(ledger(status, n)["restarts"] >= 1 for n in NAMES)
    assert_stall_handled(session, last_good, resumed)
    assert_recovers(session, resumed)
    assert_commands_within_limits(session)


@pytest.mark.parametrize("stall_s", [0.5, 5.0])
def test_a_stall_holds_the_lines_and_the_loop_resumes(session, stall_s):
    last_good = session.frames.pause()
    time.sleep(stall_s)
    resumed = session.frames.start()
    assert_alive(session)
    assert_recovers(session, resumed)
    assert_stall_handled(session, last_good, resumed)
    # The status went on at its rate through the stall (10 Hz: at least 5 a second).
    during = [s for s in session.display.statuses if last_good < s["timestamp_ns"] < resumed]
    assert len(during) >= 5 * stall_s * 0.9
    assert_honest(session, last_good, time.time_ns())
    assert_commands_within_limits(session)


def test_a_bounded_flood_is_counted_message_by_message(session):
    """100 000 bad messages as fast as the socket takes them, good frames beside them."""
    t0 = time.time_ns()
    latest = session.display.latest()
    before, other_before = dropped(latest, "U1"), dropped(latest, "other topics")
    topic, header, slopes, commands = u1_frame(0)
    kinds = {
        "truncated": [topic, header[:12], slopes, commands],
        "bad magic": [topic, b"PRXX" + header[4:], slopes, commands],
        "grid mismatch": u1_frame(0, slopes=np.zeros((2, 4, 4))),
        "out of range": u1_frame(0, slopes=np.where(MASK, 1e9, np.nan) * np.ones((2, 1, 1))),
    }
    unknown = [b"ao/U7", header, slopes, commands]
    n = 100_000
    per = n // (len(kinds) + 1)
    for i in range(per):
        for m in kinds.values():
            session.rtc.send(m)
        session.rtc.send(unknown)
    status = wait_drops(session, "U1", before, {r: per for r in kinds}, timeout_s=300)
    wait_drops(session, "other topics", other_before, {"unknown telescope": per}, timeout_s=60)
    assert_alive(session)
    flood_end = time.time_ns()
    assert_recovers(session, flood_end)
    assert_exact_ledgers(session.display.latest())
    assert_honest(session, t0, time.time_ns())
    assert_commands_within_limits(session)
    del status


def test_a_killed_fit_worker_is_noticed_at_once_and_reported_degraded(session):
    status = session.display.latest()
    fits = status["counters"]["wind fits"]
    if fits["runner"] != "process":
        pytest.skip("the wind fit runs inline")
    pid = fits["worker pid"]
    assert fits["worker alive"]
    killed = time.time_ns()
    os.kill(pid, signal.SIGKILL)
    degraded = session.wait_status(lambda s: s["verdict"].startswith("degraded"))
    assert degraded["timestamp_ns"] - killed <= 1 * S
    assert any("wind-fit worker lost" in a for a in degraded["counters"]["alarms"])
    # The loop goes on (fits inline), and never says "ok" again.
    later = session.wait_status(lambda s: s["timestamp_ns"] > killed + 2 * S)
    assert later["verdict"].startswith("degraded")
    assert not [s for s in session.display.statuses if s["timestamp_ns"] > degraded["timestamp_ns"]
                and s["verdict"] == "ok"]
    assert [c for c in commands_between(session, killed + S) if c.command == wire.TRACK]
    assert_alive(session)
    assert_commands_within_limits(session)


def test_a_killed_delay_line_node_puts_the_lines_in_the_safe_state(session):
    session.lines.kill()
    killed = time.time_ns()
    safe = session.wait_status(lambda s: s["verdict"].startswith("safe"))
    assert safe["timestamp_ns"] - killed <= STATUS_TIMEOUT_S * S + 1 * S and "silent" in safe["verdict"]
    # Telemetry stops too: the controller, with nothing to command and no answer, stays up
    # and says so at its rate.
    session.frames.pause()
    t = time.time_ns()
    session.wait_status(lambda s: s["timestamp_ns"] > t + 2 * S)
    during = [s for s in session.display.statuses if t < s["timestamp_ns"] <= t + 2 * S]
    assert len(during) >= 15 and all(s["verdict"].startswith("safe") for s in during)
    assert_alive(session)


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry.name))
    return out


def test_sigterm_ends_prex_run_with_143_one_line_and_no_orphans(session):
    children = _children(session.proc.pid)
    session.proc.send_signal(signal.SIGTERM)
    out, _ = session.proc.communicate(timeout=30)
    err = session.stderr()
    assert session.proc.returncode == 143, err
    assert "Traceback" not in err and err.count("interrupted (SIGTERM)") == 1
    import json
    final = json.loads(out)
    assert final["verdict"].startswith("safe")
    time.sleep(0.5)
    assert not [c for c in children if Path(f"/proc/{c}").exists()
                and "Z" not in Path(f"/proc/{c}/stat").read_text().rsplit(")", 1)[1].split()[0]]


def test_sigint_while_connecting_ends_prex_run_with_130_and_no_traceback(tmp_path):
    """An RTC that takes the static request and never answers: prex run waits in its retries
    (30 x 1 s); Ctrl-C there ends it at once, cleanly."""
    import zmq

    from tests.hostile.conftest import write_site

    site = write_site(tmp_path)
    ctx = zmq.Context()
    mute = ctx.socket(zmq.ROUTER)  # takes requests, never replies
    mute.setsockopt(zmq.LINGER, 0)
    mute.bind(f"ipc://{tmp_path}/static")
    proc = subprocess.Popen([sys.executable, "-m", "prex_ctrl.cli", "run", "--config", str(site)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert mute.poll(300_000), "no static request"  # start-up guard: prex run is connecting now
        mute.recv_multipart()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        mute.close(0)
        ctx.term()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and err.count("interrupted (SIGINT)") == 1
