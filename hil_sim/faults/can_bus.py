"""Fault injection on a python-can bus: send errors, bus-off windows, corrupted frames.

`FaultyBus` wraps any python-can bus and is itself a ``can.BusABC``, so a backend or an
emulated node takes it in place of the real bus. Every injection is drawn from the
``numpy.random.Generator`` it is given (reproducible from a seed) and counted in `log`.
"""

from __future__ import annotations

import time
from collections import Counter, deque
from collections.abc import Callable
from typing import Any

import can
import numpy as np

__all__ = ["FaultyBus"]


class FaultyBus(can.BusABC):
    """A python-can bus that fails on purpose.

    Parameters
    ----------
    bus : can.BusABC
        The bus to wrap; shut down with this one.
    rng : numpy.random.Generator
        Source of every random injection.
    error_rate : float, default 0
        Probability that a `send` raises ``can.CanOperationError`` (the frame is not sent).
    bus_off : tuple of float, optional
        ``(start_s, end_s)`` on ``clock``: every `send` in ``[start_s, end_s)`` raises
        ``can.CanOperationError`` (a controller in bus-off).
    clock : callable, default time.monotonic
        Time source for ``bus_off``, s (a simulation clock in lock-stepped runs).
    corrupt_rate : float, default 0
        Probability that a received frame has one random data bit flipped.
    drop_rate : float, default 0
        Probability that a received frame is lost.
    duplicate_rate : float, default 0
        Probability that a received frame is delivered twice.

    Attributes
    ----------
    log : collections.Counter
        Injections by kind: ``"send error"``, ``"bus off"``, ``"corrupted"``, ``"dropped"``,
        ``"duplicated"``; also ``"sent"`` and ``"received"`` for what passed.
    """

    def __init__(
        self,
        bus: can.BusABC,
        rng: np.random.Generator,
        *,
        error_rate: float = 0.0,
        bus_off: tuple[float, float] | None = None,
        clock: Callable[[], float] = time.monotonic,
        corrupt_rate: float = 0.0,
        drop_rate: float = 0.0,
        duplicate_rate: float = 0.0,
        **kwargs: Any,
    ) -> None:
        for name, p in (("error_rate", error_rate), ("corrupt_rate", corrupt_rate),
                        ("drop_rate", drop_rate), ("duplicate_rate", duplicate_rate)):
            if not 0.0 <= float(p) <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {p!r}")
        if bus_off is not None:
            start, end = (float(t) for t in bus_off)
            if not start <= end:
                raise ValueError(f"bus_off must be (start_s, end_s) with start_s <= end_s, got {bus_off!r}")
            bus_off = (start, end)
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        self.inner = bus
        self.rng = rng
        self.error_rate = float(error_rate)
        self.bus_off = bus_off
        self.clock = clock
        self.corrupt_rate = float(corrupt_rate)
        self.drop_rate = float(drop_rate)
        self.duplicate_rate = float(duplicate_rate)
        self.log: Counter = Counter()
        self._pending: deque[can.Message] = deque()
        self.channel_info = f"faulty({getattr(bus, 'channel_info', '?')})"
        super().__init__(channel=getattr(bus, "channel", None), **kwargs)

    def in_bus_off(self) -> bool:
        """True while the clock is inside the bus-off window."""
        return self.bus_off is not None and self.bus_off[0] <= self.clock() < self.bus_off[1]

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send through the wrapped bus, unless an injected error refuses the frame.

        Raises
        ------
        can.CanOperationError
            In a bus-off window, or with probability ``error_rate``.
        """
        if self.in_bus_off():
            self.log["bus off"] += 1
            raise can.CanOperationError("injected: bus off")
        if self.error_rate and self.rng.random() < self.error_rate:
            self.log["send error"] += 1
            raise can.CanOperationError("injected: send error")
        self.inner.send(msg, timeout=timeout)
        self.log["sent"] += 1

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._pending:
            return self._pending.popleft(), False
        msg = self.inner.recv(timeout=timeout)
        while msg is not None and self.drop_rate and self.rng.random() < self.drop_rate:
            self.log["dropped"] += 1
            msg = self.inner.recv(timeout=0.0)  # a lost frame must not hide the next one
        if msg is None:
            return None, False
        if self.corrupt_rate and msg.dlc and self.rng.random() < self.corrupt_rate:
            data = bytearray(msg.data)
            bit = int(self.rng.integers(8 * len(data)))
            data[bit // 8] ^= 1 << (bit % 8)
            msg = can.Message(
                timestamp=msg.timestamp, arbitration_id=msg.arbitration_id, data=bytes(data),
                is_extended_id=msg.is_extended_id, channel=msg.channel)
            self.log["corrupted"] += 1
        if self.duplicate_rate and self.rng.random() < self.duplicate_rate:
            self._pending.append(msg)
            self.log["duplicated"] += 1
        self.log["received"] += 1
        return msg, False

    def shutdown(self) -> None:
        """Shut down the wrapped bus, then this one."""
        try:
            self.inner.shutdown()
        finally:
            super().shutdown()
