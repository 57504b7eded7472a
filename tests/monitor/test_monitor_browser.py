"""`prex monitor` in a real headless Chromium, against a running `prex hil`.

Two processes as a user starts them (the monitor, then the HIL run on the same config), one
browser on the page. The page must load silent and greyed, show the run's data as they come
(residual series and PSD per baseline, wind and Kalman, gate, ledgers, delay lines), and turn
stale, greyed with the age of the last message, once the controller is gone (its process group
killed, as a crash would).

In CI (``CI=true``) a missing browser is a failure, not a skip: ``.ci/run`` installs it.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from prex_ctrl.monitor.page import GREYED
from tests.monitor.browser import Browser, missing

ROOT = Path(__file__).resolve().parents[2]
CONFIG = """base = "vlti_gravity"

[[array.telescopes]]
name = "U1"
x_m = -9.925
y_m = -20.335

[[array.telescopes]]
name = "U2"
x_m = 14.887
y_m = 30.502

[[array.telescopes]]
name = "U3"
x_m = 44.915
y_m = 66.183

[links]
status_endpoint = "ipc://{endpoint}"
"""
BASELINES = ["U1-U2", "U1-U3", "U2-U3"]


@pytest.fixture(scope="module")
def browser():
    why = missing()
    if why is not None:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"CI: the browser test cannot run: {why}")
        pytest.skip(why)
    with Browser() as b:
        yield b


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def prex(*args, **kwargs) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    # A session of its own: the test ends the process and its children (the plant) by group.
    return subprocess.Popen([sys.executable, "-m", "prex_ctrl.cli", *args], cwd=ROOT, env=env,
                            start_new_session=True, **kwargs)


def end(process: subprocess.Popen, sig=signal.SIGKILL) -> None:
    if process.poll() is None:
        try:
            os.killpg(process.pid, sig)
        except ProcessLookupError:
            pass
    try:
        process.wait(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait(timeout=30)


def until(predicate, timeout_s, what):
    """Poll ``predicate`` (a deadlock guard, not a timing requirement).

    A browser too starved of CPU to answer one script in time (this machine is shared) is
    asked again, within the same deadline.
    """
    from selenium.common.exceptions import TimeoutException

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            value = predicate()
        except TimeoutException:
            continue
        if value:
            return value
        time.sleep(0.25)
    raise AssertionError(f"not within {timeout_s} s: {what}")


def test_the_page_follows_a_hil_run_and_greys_out_when_it_stops(browser, tmp_path):
    config = tmp_path / "monitored.toml"
    config.write_text(CONFIG.format(endpoint=tmp_path / "status"))
    port = free_port()
    monitor = prex("monitor", "--config", str(config), "--port", str(port), "--json",
                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    hil = None
    try:
        started = json.loads(monitor.stdout.readline())
        assert started == {"url": f"http://127.0.0.1:{port}/", "status_endpoint": f"ipc://{tmp_path / 'status'}"}
        browser.open(started["url"])

        # Before any controller: silent, greyed, no data.
        banner = until(lambda: browser.model("banner", "text"), 60, "the page's banner")
        assert "SILENT" in banner and "no status received" in banner
        assert browser.model("panels", "styles")["opacity"] == GREYED["opacity"]

        # Long enough that its first mode (open loop) outlasts the checks; it is ended below.
        hil = prex("hil", "--config", str(config), "--seconds", "60", "--links", "ipc", stdout=subprocess.DEVNULL,
                   stderr=subprocess.PIPE)
        # Live: the banner says so and the panels are no longer greyed (together: a controller
        # that pauses between statuses, e.g. while it waits for its delay lines, goes stale again).
        until(lambda: "LIVE" in (browser.model("banner", "text") or "")
              and browser.model("panels", "styles")["opacity"] == "1", 240, "the live banner, panels not greyed")

        # The plots receive data: the residual series of every baseline grows, the PSD arrives.
        lengths = until(lambda: (n := browser.column_lengths("residual_source")) and n.get("t", 0) >= 20 and n,
                        120, "residual points in the browser")
        assert set(lengths) == {"t", "b_U1_U2", "b_U1_U3", "b_U2_U3"}
        last = browser.column("residual_source", "t")[-1]
        until(lambda: browser.column("residual_source", "t")[-1] > last, 60, "newer residual points")
        opd = [v for v in browser.column("residual_source", "b_U1_U2") if v is not None]
        assert opd and all(abs(v) < 1e5 for v in opd)  # nm: a residual, not metres nor garbage
        psd = until(lambda: (f := browser.column("psd_source", "f")) and f, 120, "the PSD in the browser")
        assert all(a < b for a, b in zip(psd, psd[1:])) and len(browser.column("psd_source", "b_U2_U3")) == len(psd)
        until(lambda: browser.column("gate_source", "w"), 60, "the gate weight history")
        until(lambda: browser.column("wind_source", "telescope") == ["U1", "U2", "U3"], 120, "the wind table")
        assert browser.column("stats_source", "baseline") == BASELINES
        assert browser.column("lines_source", "line") == ["DL0", "DL1", "DL2"]
        ledger = browser.column("ledger_source", "source")
        assert {"U1", "U2", "U3", "fringe tracker", "monitor (this page)"} <= set(ledger)
        text = browser.text()  # rendered in the DOM, not only received (plot titles are on canvases)
        for word in ("messages from", "U1-U2", "U2-U3", "alarms", "fringe tracker", "frame sets completed",
                     "P-REx wind fit", "within lambda/4", "monitor (this page)"):
            assert word in text, (word, text[:2000])
        browser.screenshot(tmp_path / "live.png")
        assert (tmp_path / "live.png").stat().st_size > 20_000

        # The controller stops: stale, greyed, with the age of its last message; never a frozen "ok".
        end(hil)
        stale = until(lambda: "STALE" in (t := browser.model("banner", "text") or "") and t, 30, "the stale banner")
        assert "last said" in stale and "LIVE" not in stale
        assert browser.model("panels", "styles")["opacity"] == GREYED["opacity"]
        age = float(stale.split("no status for ")[1].split(" s")[0])
        later = until(lambda: (a := float(browser.model("banner", "text").split("no status for ")[1].split(" s")[0]))
                      > age + 0.5 and a, 30, "the age growing")
        assert later > age
        assert "STALE" in browser.text()
        browser.screenshot(tmp_path / "stale.png")
    finally:
        if hil is not None:
            end(hil)
        end(monitor, signal.SIGINT)
    # Ctrl-C ends the monitor cleanly, with its ledger of the messages shown.
    assert monitor.returncode == 0, monitor.stderr.read()
    final = json.loads(monitor.stdout.readline())
    assert final["ledger"]["used"] > 10 and final["ledger"]["dropped"] == {}
    assert "Traceback" not in monitor.stderr.read()
