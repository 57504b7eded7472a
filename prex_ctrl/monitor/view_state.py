"""What the monitor page shows, accumulated from the status messages, and how fresh it is.

:class:`MonitorState` takes each status object (docs/protocol.md section 6) as it arrives and
keeps the latest one, the recent residual-OPD series (the decimated points of the messages'
``residual_opd.series``, each appended once by its sample index, a gap marked by a NaN row), the
latest PSD, and short histories of the gate weight and the Kalman wind on the controller's
clock. A new run (the residual sample count or the controller's time going back, another mode
or other baselines) starts the histories again.

:meth:`MonitorState.freshness` is the page's honesty: ``live`` while messages arrive,
``stale`` once the last one is older than ``stale_after_s``, ``silent`` before the first.
A stale controller's last verdict is never shown as current.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["Freshness", "MonitorState", "stale_after_s"]


def stale_after_s(status_rate_hz: float) -> float:
    """Age after which the controller is shown stale, s: three status periods, at least 1 s."""
    return max(1.0, 3.0 / float(status_rate_hz))


@dataclass(frozen=True)
class Freshness:
    """How fresh the page's data are.

    Attributes
    ----------
    state : {"live", "stale", "silent"}
    age_s : float or None
        Age of the last message, s (None: none yet).
    """

    state: str
    age_s: float | None


class MonitorState:
    """The page's data, fed by :meth:`ingest` from the subscriber thread, read by the pages.

    Parameters
    ----------
    stale_after_s : float
        Age of the last message beyond which the data are stale, s.
    history_s : float
        Span of the residual, gate and wind histories kept, s.
    """

    def __init__(self, stale_after_s: float, history_s: float = 20.0) -> None:
        if not stale_after_s > 0 or not history_s > 0:
            raise ValueError(f"stale_after_s and history_s must be positive, got {stale_after_s}, {history_s}")
        self.stale_after_s = float(stale_after_s)
        self.history_s = float(history_s)
        self._lock = threading.Lock()
        self.latest: dict | None = None
        self.last_arrival_s: float | None = None
        self.messages = 0
        #: Increments at every new run: a page replaces what it shows.
        self.run = 0
        self._reset_histories()

    def _reset_histories(self) -> None:
        self.baselines: list[str] = []
        self.rate_hz = math.nan
        self._count = -1
        self._time_s = -math.inf
        self._mode: str | None = None
        self._next_index: int | None = None  # the sample index the next block would start at
        self._decimation = 1
        self.residual_index: deque[int] = deque()
        self.residual_m: deque[list[float]] = deque()
        self.psd: dict | None = None
        self.gate: deque[tuple[float, float]] = deque()
        self.kalman: dict[str, deque[tuple[float, float, float, float]]] = {}

    # ------------------------------------------------------------------ ingest

    def ingest(self, status: dict, arrival_s: float) -> None:
        """One status object, received at ``arrival_s`` (``time.monotonic``).

        Raises
        ------
        KeyError, TypeError, ValueError
            A field of the wrong kind (the subscriber counts the message as dropped).
        """
        residual = status.get("residual_opd") or {}
        time_s = status.get("time_s")
        with self._lock:
            baselines = list(residual.get("baselines", self.baselines))
            count = int(residual.get("count", self._count))
            if (count < self._count or baselines != self.baselines
                    or status.get("mode") != self._mode
                    or (time_s is not None and float(time_s) < self._time_s)):
                self._reset_histories()
                self.run += 1
                self.baselines = baselines
                self._mode = status.get("mode")
            self._count = count
            if residual:
                self.rate_hz = float(residual["rate_hz"])
                self._decimation = int(residual.get("decimation", 1))
                self._add_series(residual.get("series") or {})
                if "psd" in residual:
                    self.psd = residual["psd"]
            if time_s is not None:
                self._time_s = float(time_s)
                self._add_history(status, self._time_s)
            self.latest = status
            self.last_arrival_s = float(arrival_s)
            self.messages += 1

    def _add_series(self, series: dict) -> None:
        first = int(series.get("first_index", 0))
        columns = series.get("opd_m") or []
        n = len(columns[0]) if columns else 0
        if any(len(c) != n for c in columns) or len(columns) != len(self.baselines):
            raise ValueError("residual_opd.series: one column of equal length per baseline")
        d = self._decimation
        for k in range(n):
            index = first + k * d
            if self._next_index is not None and index < self._next_index:
                continue  # seen in an earlier message
            if self._next_index is not None and index > self._next_index:  # points lost: break the line
                self.residual_index.append(self._next_index)
                self.residual_m.append([math.nan] * len(columns))
            self.residual_index.append(index)
            self.residual_m.append([math.nan if c[k] is None else float(c[k]) for c in columns])
            self._next_index = index + d
        span = self.history_s * self.rate_hz
        while self.residual_index and self.residual_index[-1] - self.residual_index[0] > span:
            self.residual_index.popleft()
            self.residual_m.popleft()

    def _add_history(self, status: dict, t: float) -> None:
        weight = (status.get("counters") or {}).get("controller", {}).get("gate_weight")
        if weight is not None:
            self.gate.append((t, float(weight)))
        for name, kf in (status.get("kalman") or {}).items():
            self.kalman.setdefault(name, deque()).append(
                (t, float(kf["speed_m_s"]), float(kf["direction_deg"]),
                 math.hypot(float(kf["sigma_vx_m_s"]), float(kf["sigma_vy_m_s"]))))
        for history in (self.gate, *self.kalman.values()):
            while history and history[-1][0] - history[0][0] > self.history_s:
                history.popleft()

    # ------------------------------------------------------------------ read

    @property
    def decimation(self) -> int:
        """FT samples per point of the residual series (the status's ``residual_opd.decimation``)."""
        return max(1, self._decimation)

    def freshness(self, now_s: float) -> Freshness:
        """``live``, ``stale`` or ``silent``, and the age of the last message at ``now_s`` (monotonic)."""
        with self._lock:
            if self.last_arrival_s is None:
                return Freshness("silent", None)
            age = max(0.0, now_s - self.last_arrival_s)
        return Freshness("stale" if age > self.stale_after_s else "live", age)

    def residual_after(self, index: int | None) -> tuple[int, np.ndarray, np.ndarray]:
        """The residual rows after sample ``index`` (None: all kept).

        Returns
        -------
        run : int
            The run they belong to (:attr:`run`).
        indices : ndarray of int, shape (rows,)
        opd_m : ndarray, shape (rows, n_baselines)
        """
        with self._lock:
            idx = np.fromiter(self.residual_index, dtype=np.int64, count=len(self.residual_index))
            rows = np.array(self.residual_m, dtype=float).reshape(len(idx), len(self.baselines))
            run = self.run
        keep = slice(None) if index is None else idx > index
        return run, idx[keep], rows[keep]

    def histories(self) -> dict[str, Any]:
        """Copies of the gate and Kalman histories, the latest status and PSD, the baselines and rate."""
        with self._lock:
            return {"run": self.run, "latest": self.latest, "psd": self.psd, "baselines": list(self.baselines),
                    "rate_hz": self.rate_hz, "gate": list(self.gate),
                    "kalman": {k: list(v) for k, v in self.kalman.items()}, "messages": self.messages}
