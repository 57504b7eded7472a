"""Fault injection on outgoing multipart messages: what a bad link or a buggy sender does.

`MessageFaults` sits between an emulated sender (the RTC emulator) and its socket. For each
message it decides what actually goes out now: nothing (drop, stall), the message, two
copies (duplicate), the message with a held-back earlier one after it (reorder), or a damaged
copy (truncate, corrupt). Every injection is logged, so that a test can reconcile the
receiver's ledger with what was done.

What it does not model: damage inside ZeroMQ or TCP (both deliver whole, intact messages or
nothing), latency jitter, or loss correlated between messages other than the stall window.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["MessageFaults", "FAULTS"]

#: Fault names, in the order their probabilities are stacked on one uniform draw.
FAULTS = ("drop", "duplicate", "reorder", "truncate", "corrupt")

# Corruption flips a bit of the header's magic or version (its first 6 bytes): prex-wire has
# no checksum (ZMTP over TCP or ipc delivers intact messages), so a flipped bit elsewhere
# would be an undetectable wrong value; this models a sender speaking another layout.
_CORRUPT_BYTES = 6


class MessageFaults:
    """Random, reproducible faults on a stream of multipart messages.

    Faults are mutually exclusive per message: one uniform draw ``u`` picks ``drop`` if
    ``u < drop``, else ``duplicate`` if ``u < drop + duplicate``, and so on in the order of
    `FAULTS`; the probabilities must sum to at most 1.

    Parameters
    ----------
    rng : numpy.random.Generator
        The only source of randomness.
    drop : float
        Probability that a message is not sent.
    duplicate : float
        Probability that it is sent twice in a row.
    reorder : float
        Probability that it is held back and sent right after the next message that goes out
        (a swap of two neighbours). While one message is held, a second ``reorder`` draw
        sends its message normally (no nesting); `flush` releases a held message at the end.
    truncate : float
        Probability that a copy goes out with frame 1 (the header, or the payload of a
        two-frame message) cut to a random length in ``[0, len - 1]`` bytes.
    corrupt : float
        Probability that a copy goes out with one random bit flipped in the first 6 bytes
        of frame 1 (magic and version), so the receiver drops it as ``bad magic`` or
        ``unknown version``.
    stall : tuple of float, optional
        ``(start_s, end_s)``: nothing is sent for ``start_s <= now_s < end_s`` (seconds of
        the caller's clock, the simulation time); the messages are lost (counted as
        ``stall``), a held message stays held.

    Attributes
    ----------
    log : collections.Counter
        Messages handled (``"messages"``), messages put on the wire (``"sent"``, copies
        included) and each fault injected, by name (``"stall"`` for messages lost to it).
    injected : list of tuple(int, str)
        ``(message index, fault)`` for every injection, the index counting `apply` calls
        from 0; lets a test tell which message got what.
    """

    def __init__(
        self,
        rng: np.random.Generator,
        drop: float = 0.0,
        duplicate: float = 0.0,
        reorder: float = 0.0,
        truncate: float = 0.0,
        corrupt: float = 0.0,
        stall: tuple[float, float] | None = None,
    ) -> None:
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        probabilities = {"drop": drop, "duplicate": duplicate, "reorder": reorder, "truncate": truncate,
                         "corrupt": corrupt}
        for name, p in probabilities.items():
            if not (isinstance(p, (int, float)) and 0.0 <= p <= 1.0):
                raise ValueError(f"{name} must be a probability in [0, 1], got {p!r}")
        total = sum(probabilities.values())
        if total > 1.0 + 1e-12:
            raise ValueError(f"fault probabilities sum to {total:g} > 1 ({probabilities})")
        if stall is not None:
            start, end = (float(v) for v in stall)
            if not (np.isfinite(start) and np.isfinite(end) and start <= end):
                raise ValueError(f"stall must be (start_s, end_s) with start_s <= end_s, got {stall!r}")
            stall = (start, end)
        self.rng = rng
        self.probabilities = probabilities
        self.stall = stall
        self._edges = np.cumsum([probabilities[name] for name in FAULTS])
        self._held: list[bytes] | None = None
        self.log: Counter = Counter()
        self.injected: list[tuple[int, str]] = []

    def stalled(self, now_s: float) -> bool:
        """True if ``now_s`` is inside the stall window."""
        return self.stall is not None and self.stall[0] <= now_s < self.stall[1]

    def apply(self, parts: Sequence[Any], now_s: float) -> list[list[Any]]:
        """What to send now for one outgoing message.

        Parameters
        ----------
        parts : sequence of bytes-like
            The multipart message.
        now_s : float
            The sender's clock, s (for the stall window).

        Returns
        -------
        list of list
            Messages to send, in order (possibly none). Unchanged messages are ``parts``
            itself; a held or damaged message is a copy as bytes, so the caller may reuse
            its buffers once the returned messages are sent.
        """
        index = self.log["messages"]
        self.log["messages"] += 1
        if self.stalled(now_s):
            return self._record(index, "stall", [])
        fault = self._draw()
        if fault is None:
            out = [list(parts)]
        elif fault == "drop":
            out = []
        elif fault == "duplicate":
            out = [list(parts), list(parts)]
        elif fault == "reorder":
            if self._held is not None:  # one held message at a time: send this one normally
                fault, out = None, [list(parts)]
            else:
                self._held = [bytes(p) for p in parts]
                out = []
        elif fault == "truncate":
            out = [self._truncated(parts)]
        else:
            out = [self._corrupted(parts)]
        if self._held is not None and out and fault != "reorder":
            out.append(self._held)
            self._held = None
        return self._record(index, fault, out)

    def flush(self) -> list[list[bytes]]:
        """Release a held-back message (end of a stream); the messages to send."""
        if self._held is None:
            return []
        held, self._held = self._held, None
        self.log["sent"] += 1
        return [held]

    # ------------------------------------------------------------------ private

    def _draw(self) -> str | None:
        u = self.rng.random()
        k = int(np.searchsorted(self._edges, u, side="right"))
        return FAULTS[k] if k < len(FAULTS) else None

    def _record(self, index: int, fault: str | None, out: list[list[Any]]) -> list[list[Any]]:
        if fault is not None:
            self.log[fault] += 1
            self.injected.append((index, fault))
        self.log["sent"] += len(out)
        return out

    def _truncated(self, parts: Sequence[Any]) -> list[bytes]:
        copy = [bytes(p) for p in parts]
        if len(copy) > 1 and copy[1]:
            copy[1] = copy[1][: int(self.rng.integers(0, len(copy[1])))]
        return copy

    def _corrupted(self, parts: Sequence[Any]) -> list[bytes]:
        copy = [bytes(p) for p in parts]
        if len(copy) > 1 and copy[1]:
            head = bytearray(copy[1])
            bit = int(self.rng.integers(0, 8 * min(_CORRUPT_BYTES, len(head))))
            head[bit // 8] ^= 1 << (bit % 8)
            copy[1] = bytes(head)
        return copy
