"""SIGINT and SIGTERM for every ``prex`` command: a clean end, one line, the conventional exit code.

:func:`interrupts_raise` makes both signals raise :class:`Interrupted` in the main thread,
wherever it is (a ZeroMQ poll, a static-data retry, a numba kernel returning), so the
command's ``with`` and ``finally`` blocks run: a controller leaves its delay lines holding,
child processes are stopped, sockets closed. Only the first signal raises; a second one
during that clean-up is noted and ignored, so the clean-up itself is never cut short.
:func:`report` prints the one line and gives the exit code: 128 + the signal number, the
shell's convention (130 for SIGINT, 143 for SIGTERM).
"""

from __future__ import annotations

import signal
import sys
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["Interrupted", "interrupts_raise", "report"]

#: The signals that end a command.
SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(BaseException):
    """A command was interrupted by ``signum``.

    A BaseException, as KeyboardInterrupt: ``except Exception`` in library code (a retry
    loop, a decoder's safety net) must not swallow it.
    """

    def __init__(self, signum: int) -> None:
        self.signum = int(signum)
        super().__init__(signal.Signals(self.signum).name)

    @property
    def exit_code(self) -> int:
        """128 + the signal number."""
        return 128 + self.signum


@contextmanager
def interrupts_raise() -> Iterator[None]:
    """Within the block, SIGINT and SIGTERM raise :class:`Interrupted` (the first one only).

    Restores the previous handlers on leaving. Only from the main thread (Python runs
    signal handlers there); elsewhere it does nothing.
    """
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    raised = False

    def handler(signum: int, frame: object) -> None:  # noqa: ARG001 - signal handler signature
        nonlocal raised
        if raised:  # the clean-up of the first signal is running: let it finish
            return
        raised = True
        raise Interrupted(signum)

    previous = {sig: signal.signal(sig, handler) for sig in SIGNALS}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def report(command: str, exc: BaseException) -> int:
    """Print the one line of an interrupted command on stderr; its exit code.

    Parameters
    ----------
    command : str
        The sub-command's name.
    exc : Interrupted or KeyboardInterrupt
        What ended it (a KeyboardInterrupt: a SIGINT before the handlers were installed).
    """
    signum = exc.signum if isinstance(exc, Interrupted) else int(signal.SIGINT)
    print(f"\nprex {command}: interrupted ({signal.Signals(signum).name}), stopped cleanly", file=sys.stderr,
          flush=True)
    return 128 + signum
