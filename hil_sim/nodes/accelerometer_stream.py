"""The plant's accelerometer samples on the wire: one PRXA message per sample (docs/protocol.md).

The plant node publishes, at every tick of the accelerometers' rate and before the tick's
FT measurements and AO frames, the current sample of
:class:`hil_sim.interferometer.accelerometers.Accelerometers` through the emulated RTC
(:meth:`hil_sim.nodes.rtc_emulator.EmulatedRTC.publish_accelerometers`): the order in which
the in-process loop (prex_ctrl/hil/in_process.py) hands them to the controller, so that on
one socket a lock-stepped run over the links is the in-process run. Timestamps are the
plant's simulated sample times plus the sender's epoch (0 in a lock-stepped run, the Unix time
of its start for ``prex emulate rtc``), ns; the counter counts samples from 0.
"""
from __future__ import annotations

from typing import Any

from hil_sim import plant_models
from hil_sim.config import PlantConfig
from hil_sim.interferometer.accelerometers import Accelerometers

__all__ = ["AccelerometerStream"]


class AccelerometerStream:
    """Publishes a plant's accelerometer samples, one per ``every`` plant ticks.

    Parameters
    ----------
    accelerometers : Accelerometers
        The sensors (their own clock, stepped once per published sample).
    every : int
        Plant ticks per sample (``clock_rate_hz / accelerometers.rate_hz``, >= 1).
    rtc : EmulatedRTC
        The sender.
    """

    def __init__(self, accelerometers: Accelerometers, every: int, rtc: Any) -> None:
        if int(every) < 1:
            raise ValueError(f"every must be >= 1 plant tick, got {every!r}")
        self.accelerometers = accelerometers
        self.every = int(every)
        self.rtc = rtc
        self.published = 0

    @classmethod
    def for_plant(cls, config: PlantConfig, seed: int, rtc: Any) -> AccelerometerStream | None:
        """The stream of ``config.accelerometers`` for the plant of ``seed`` (None when not enabled)."""
        sensors = plant_models.accelerometers(config, seed)
        if sensors is None:
            return None
        return cls(sensors, int(round(config.simulation.clock_rate_hz / config.accelerometers.rate_hz)), rtc)

    def publish_due(self, tick: int, epoch_ns: int = 0) -> None:
        """At plant tick ``tick`` (from 0): publish the current sample if one is due (stamped
        ``epoch_ns`` + its time, ns), and advance the sensors."""
        if tick % self.every:
            return
        sensors = self.accelerometers
        t = sensors.time_s
        self.rtc.publish_accelerometers(self.published, epoch_ns + round(t * 1e9), sensors.acceleration_m_s2(),
                                       now_s=t)
        sensors.step()
        self.published += 1
