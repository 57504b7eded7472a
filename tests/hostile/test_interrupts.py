"""Ctrl-C, SIGTERM and a killed parent during ``prex hil``: a clean end and no orphaned plant.

A terminal's Ctrl-C reaches the whole foreground process group (the plant process too), so
the tests start ``prex`` in a session of its own and signal the group, as the terminal does.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest


def _group(pgid: int) -> list[int]:
    """Live (not zombie) processes of a process group."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            out.append(int(entry.name))
    return out


def _start_hil() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "prex_ctrl.cli", "hil", "--config", "vlti_gravity",
                             "--seconds", "5"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def _wait_for_plant(proc: subprocess.Popen) -> list[int]:
    deadline = time.monotonic() + 300  # start-up guard (imports, the plant's screens)
    while time.monotonic() < deadline:
        others = [p for p in _group(proc.pid) if p != proc.pid]
        if others and proc.poll() is None:
            time.sleep(2.0)  # inside the run, not at its first instruction
            return others
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.2)
    raise AssertionError("no plant process")


def _wait_gone(pgid: int, timeout_s: float = 30.0) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and _group(pgid):
        time.sleep(0.1)
    return _group(pgid)


@pytest.mark.parametrize("sig, code, stopped", [(signal.SIGINT, 130, False), (signal.SIGTERM, 143, False),
                                               (signal.SIGINT, 130, True)],
                         ids=["Ctrl-C", "SIGTERM", "Ctrl-Z, fg, Ctrl-C"])
def test_an_interrupted_prex_hil_ends_with_one_line_and_no_plant_left(sig, code, stopped):
    proc = _start_hil()
    try:
        _wait_for_plant(proc)
        if stopped:  # the terminal's Ctrl-Z (the whole group stops), then fg
            os.killpg(proc.pid, signal.SIGSTOP)
            time.sleep(1.0)
            os.killpg(proc.pid, signal.SIGCONT)
        if sig == signal.SIGINT:
            os.killpg(proc.pid, sig)  # the terminal's Ctrl-C
        else:
            proc.send_signal(sig)     # kill PID
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == code, err
        assert "Traceback" not in err and f"interrupted ({sig.name})" in err, err
        assert _wait_gone(proc.pid) == []
    finally:
        if _group(proc.pid):
            os.killpg(proc.pid, signal.SIGKILL)


def test_a_plant_never_outlives_a_killed_prex_hil():
    proc = _start_hil()
    try:
        _wait_for_plant(proc)
        proc.kill()  # SIGKILL: no clean-up runs in the parent
        proc.wait(timeout=30)
        assert _wait_gone(proc.pid) == []
    finally:
        if _group(proc.pid):
            os.killpg(proc.pid, signal.SIGKILL)


def test_a_negative_seed_is_refused_up_front_naming_the_flag():
    result = subprocess.run([sys.executable, "-m", "prex_ctrl.cli", "hil", "--seed", "-1", "--seconds", "5"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "--seed" in result.stderr and "-1" in result.stderr and ">= 0" in result.stderr, result.stderr
