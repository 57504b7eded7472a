"""The frame ledger of every prex-wire receiver: ``received == used + sum(dropped)``, exactly.

docs/protocol.md ("General rules", "Receiver obligations") requires every receiver to count
each message it reads once: as used, or as dropped with the `WireError` reason of its
decoder or a stream reason (``duplicate``, ``stale``, ``incomplete set``, ``other line``,
...). One `MessageLedger` class serves every message kind (AO frames and FT measurements in
the RTC client, delay-line status in the actuator backends, delay-line commands in the
emulated nodes), so that the counters and their JSON form are the same everywhere. Gaps in
a counter are stream logic and stay with the stream (the RTC client), which reports them
next to the ledger.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from drivers.wire.errors import WireError

__all__ = ["MessageLedger"]


@dataclass
class MessageLedger:
    """Exact accounting of received messages: ``received == used + sum(dropped)``.

    Owned by one receive loop (not thread-safe). A message is counted with `use` or
    `drop`, or through `decode`, which runs the ledger's decoder and does one or the other.
    A message decoded but refused later by the stream logic (duplicate, stale, ...) is
    moved from used to dropped with `reject`.

    Parameters
    ----------
    decoder : callable, optional
        ``decoder(parts) -> message``, raising `WireError` for a malformed message: what
        `decode` runs (e.g. ``drivers.wire.ao.AOFrameDecoder().decode`` for one AO stream).
        Not a counter (excluded from comparison and repr).

    Attributes
    ----------
    received : int
        Messages counted.
    decoded : int
        Messages that decoded (used + rejected after decoding).
    used : int
        Messages passed on.
    dropped : collections.Counter
        Dropped messages by reason.
    """

    decoder: Callable[[Sequence[Any]], Any] | None = field(default=None, repr=False, compare=False)
    received: int = 0
    decoded: int = 0
    used: int = 0
    dropped: Counter = field(default_factory=Counter)

    def decode(self, parts: Sequence[Any]) -> Any | None:
        """Decode and count one message with the ledger's decoder.

        Returns
        -------
        object or None
            The decoded message, or None if it was dropped (counted by its `WireError`
            reason).

        Raises
        ------
        RuntimeError
            If the ledger has no decoder.
        """
        if self.decoder is None:
            raise RuntimeError("MessageLedger.decode needs a decoder")
        self.received += 1
        try:
            message = self.decoder(parts)
        except WireError as exc:
            self.dropped[exc.reason] += 1
            return None
        self.decoded += 1
        self.used += 1
        return message

    def use(self) -> None:
        """Count one message received, decoded and used."""
        self.received += 1
        self.decoded += 1
        self.used += 1

    def drop(self, reason: str) -> None:
        """Count one message received and dropped for ``reason`` (not decoded, or refused)."""
        self.received += 1
        self.dropped[reason] += 1

    def reject(self, reason: str) -> None:
        """Move one used message to dropped (stream reasons: duplicate, stale, ...).

        Raises
        ------
        RuntimeError
            If no message is counted as used.
        """
        if self.used < 1:
            raise RuntimeError("reject() without a used frame")
        self.used -= 1
        self.dropped[reason] += 1

    @property
    def dropped_total(self) -> int:
        """Sum of dropped messages over all reasons."""
        return sum(self.dropped.values())

    def is_exact(self) -> bool:
        """True when ``received == used + sum(dropped)``."""
        return self.received == self.used + self.dropped_total

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready counters: ``{"received", "used", "dropped": {reason: n}}``."""
        return {"received": self.received, "used": self.used, "dropped": dict(self.dropped)}
