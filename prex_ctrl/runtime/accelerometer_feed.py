"""The accelerometer stream of ``prex run``: samples to the state-space woofer, and their staleness.

:class:`AccelerometerFeed` sits between the RTC client (which decodes, counts and drops the
malformed, duplicate and stale samples, drivers/rtc_client.py) and
:meth:`prex_ctrl.control.two_stage.TwoStageController.on_accelerometers`:

- a sample is put on the controller's clock (:class:`~prex_ctrl.runtime.sender_clock.SenderClock`)
  and fed to the woofer; samples that come before the first frame set (no clock yet, and the
  controller's start resets the woofer) wait, at most :data:`MAX_WAITING_S` of them, and are
  fed in order when it comes;
- at every frame set the stream's age is checked on the frame clock: no sample for
  ``accelerometers.stall_timeout_s`` and the stream is **stale**: the woofer forgets the
  samples, drops the lines only they showed and goes on with the FT alone
  (:meth:`~prex_ctrl.control.two_stage.TwoStageController.accelerometers_stalled`); the next
  sample makes it **live** again. The frame clock, not the wall clock: a lock-stepped run
  stays the run of its seed however loaded the machine, and a stream that stops while the
  frames go on is seen within the timeout. When the frames stop too, the telemetry stall
  holds the lines anyway.
"""
from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

from prex_ctrl.runtime.sender_clock import SenderClock

__all__ = ["AccelerometerFeed", "MAX_WAITING_S", "LIVE", "STALE", "WAITING"]

#: Samples kept waiting for the first frame set, in seconds of the stream.
MAX_WAITING_S = 1.0
#: States of the stream (the status's ``accelerometers.state``).
WAITING, LIVE, STALE = "waiting", "live", "stale"


class AccelerometerFeed:
    """Feeds decoded accelerometer samples to the controller and watches the stream's age.

    Parameters
    ----------
    controller : TwoStageController
        With the state-space woofer built with its accelerometers.
    rate_hz : float
        The samples' nominal rate, Hz (sizes the wait before the first frame set).
    stall_timeout_s : float
        No sample for this long on the frame clock: the stream is stale, s.
    clock : SenderClock
        The senders' timestamps on the controller's clock (the node sets its reference).
    """

    def __init__(self, controller: Any, rate_hz: float, stall_timeout_s: float, clock: SenderClock) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0.0):
            raise ValueError(f"rate_hz must be finite and > 0 Hz, got {rate_hz!r}")
        if not (math.isfinite(stall_timeout_s) and stall_timeout_s > 0.0):
            raise ValueError(f"stall_timeout_s must be finite and > 0 s, got {stall_timeout_s!r}")
        self.controller = controller
        self.stall_timeout_s = float(stall_timeout_s)
        self.clock = clock
        self._waiting: deque = deque(maxlen=max(1, int(round(MAX_WAITING_S * rate_hz))))
        self.state = WAITING
        self.fed = 0
        self.stalls = 0
        self.not_fed_before_start = 0  # waiting samples pushed out by newer ones
        self._last_sample_s: float | None = None  # controller time of the last sample fed
        self._now_s: float | None = None          # controller time of the last frame set

    def on_sample(self, sample: Any) -> None:
        """One decoded sample (``drivers.wire.accelerometer.AccelerometerSample``)."""
        if not self.clock.ready:
            if len(self._waiting) == self._waiting.maxlen:
                self.not_fed_before_start += 1
            # A copy: the decoded values are a view on a ZeroMQ frame.
            self._waiting.append((sample.timestamp_ns, np.array(sample.acceleration_m_s2)))
            return
        self._feed(sample.timestamp_ns, sample.acceleration_m_s2)

    def on_frame_set(self, now_s: float) -> None:
        """A frame set at controller time ``now_s`` (s), its clock reference already set and the
        controller started: feed the samples that waited for it, then check the stream's age."""
        self._now_s = float(now_s)
        while self._waiting:
            self._feed(*self._waiting.popleft())
        if self._last_sample_s is None:
            self._last_sample_s = self._now_s  # the timeout runs from the first frame set
        if self.state != STALE and self._now_s - self._last_sample_s > self.stall_timeout_s:
            self.state = STALE
            self.stalls += 1
            self.controller.accelerometers_stalled()

    @property
    def age_s(self) -> float | None:
        """Frame-clock time since the last sample fed, s (None before both a sample and a frame set)."""
        if self._now_s is None or self._last_sample_s is None:
            return None
        return max(0.0, self._now_s - self._last_sample_s)

    def status(self) -> dict:
        """JSON-ready: state, samples fed, stalls, the last sample's age (s)."""
        age = self.age_s
        return {"state": self.state, "fed": self.fed, "stalls": self.stalls,
                "age s": None if age is None else round(age, 6),
                "pushed out before the first frame set": self.not_fed_before_start}

    def _feed(self, timestamp_ns: int, acceleration_m_s2: Any) -> None:
        t = self.clock.time_s(timestamp_ns)
        self.controller.on_accelerometers(acceleration_m_s2, t)
        self.fed += 1
        self._last_sample_s = t if self._last_sample_s is None else max(self._last_sample_s, t)
        self.state = LIVE
