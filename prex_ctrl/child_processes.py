"""Child processes that leave Ctrl-C to their parent and never outlive it.

A terminal's Ctrl-C reaches the whole foreground process group. The parent decides what an
interrupt means (hold the lines, stop the children, one line on stderr); a child that got the
SIGINT as well would only print a second traceback, the more so during its start-up, before
its own code could ignore it. And a child whose parent was killed (SIGKILL, a crash) must not
keep running: a HIL plant or a worker left over holds memory, CPU and sockets.

Both are needed by every package that starts processes (the plant, the wind-fit worker, the
open-loop stream's workers, the HIL settings), so this module imports nothing of the project.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["die_with_parent", "sigint_ignored_in_children"]

_PR_SET_PDEATHSIG = 1  # linux/prctl.h


@contextmanager
def sigint_ignored_in_children() -> Iterator[None]:
    """Start processes inside this block with SIGINT ignored from their first instruction.

    An ignored signal stays ignored across exec, and Python then installs no
    KeyboardInterrupt handler, so a Ctrl-C during a child's start-up gives no traceback from
    it. The parent's own handler is back on leaving the block. Main thread only (signal
    handlers can be set there only); elsewhere a no-op.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def die_with_parent(parent_pid: int) -> None:
    """In a child: ask the kernel for SIGKILL when the parent dies; exit at once if it already has.

    ``PR_SET_PDEATHSIG`` (Linux) fires however the parent ends, a kill -9 included; the
    parent-pid check closes the race of a parent that died before the call. Elsewhere only the
    check runs, and the parent's clean-up stops its children.

    Parameters
    ----------
    parent_pid : int
        The pid of the process that started this one (``os.getpid()`` there, passed down).
    """
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):
            pass  # no prctl: the parent's clean-up still stops the child
    if os.getppid() != parent_pid:
        os._exit(1)
