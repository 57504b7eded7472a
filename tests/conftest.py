"""Test-wide settings.

BLAS is pinned to one thread: on the project's shared 2-core machines threaded
OpenBLAS made small float32 products (covariance maps) 50x slower. This must
run before numpy is imported, which conftest does.

Tests reach only this host: the network guard (``tests/network_guard``) refuses and records any
socket call that names an address beyond loopback, in this process and, through
``PYTHONPATH``, in every Python process a test starts; a test in whose time such a call was
recorded fails.

Open-loop streams (hil_sim.stream) that tests and the `prex hil` they start compute go to a
folder of the test session's, removed at its end, not to the user's cache.
"""

import atexit
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

if "PREX_STREAM_DIR" not in os.environ:
    os.environ["PREX_STREAM_DIR"] = tempfile.mkdtemp(prefix="prex-test-streams-")
    atexit.register(shutil.rmtree, os.environ["PREX_STREAM_DIR"], True)

GUARD_DIR = Path(__file__).resolve().parent / "network_guard"
sys.path.insert(0, str(GUARD_DIR))
import prex_network_guard  # noqa: E402

# One log per test process (each xdist worker has its own), inherited by the processes it starts.
_log_fd, GUARD_LOG = tempfile.mkstemp(prefix="prex-network-guard-", suffix=".jsonl")
os.close(_log_fd)
atexit.register(lambda: os.path.exists(GUARD_LOG) and os.unlink(GUARD_LOG))
os.environ[prex_network_guard.LOG_VARIABLE] = GUARD_LOG
os.environ.setdefault(prex_network_guard.NETNS_VARIABLE, prex_network_guard.current_network_namespace())
os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(GUARD_DIR), os.environ.get("PYTHONPATH")) if p)
prex_network_guard.install()


def guard_log_size() -> int:
    """Bytes in this process's network-guard log so far."""
    return os.path.getsize(GUARD_LOG)


def guard_entries_since(offset: int) -> list[dict]:
    """Refusals recorded in the log after ``offset`` bytes."""
    with open(GUARD_LOG, encoding="utf-8") as log:
        log.seek(offset)
        return [json.loads(line) for line in log if line.strip()]


@pytest.fixture(autouse=True)
def stays_on_this_host():
    """Fail the test if it, or a process it started, named an address beyond this host."""
    start = guard_log_size()
    yield
    refused = guard_entries_since(start)
    if refused:
        lines = [f"pid {e['pid']} {' '.join(map(str, e['argv']))}: {e['call']} {e['address']}\n"
                 + "".join(e["stack"][-3:]) for e in refused]
        pytest.fail("socket calls beyond this host:\n" + "\n".join(lines), pytrace=False)
