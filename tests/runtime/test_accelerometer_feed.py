"""The accelerometer feed of the controller node: the senders' clock, the wait for the first frame set, the stall."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from prex_ctrl.runtime.accelerometer_feed import LIVE, STALE, WAITING, AccelerometerFeed
from prex_ctrl.runtime.sender_clock import SenderClock

EPOCH_NS = 1_766_000_000_123_456_789  # a Unix-epoch stamp: no ns left in a float64


class Recorder:
    """Stands in for the TwoStageController: records what the feed hands it."""

    def __init__(self):
        self.samples: list[tuple[np.ndarray, float]] = []
        self.stalled = 0

    def on_accelerometers(self, a, t):
        self.samples.append((np.array(a), t))

    def accelerometers_stalled(self):
        self.stalled += 1


def sample(k: int, rate_hz: float = 1000.0):
    return SimpleNamespace(counter=k, timestamp_ns=EPOCH_NS + round(k * 1e9 / rate_hz),
                           acceleration_m_s2=np.array([k, -k], dtype=float))


def test_the_clock_maps_epoch_stamps_onto_the_frame_clock_to_the_ns():
    clock = SenderClock()
    assert clock.time_s(EPOCH_NS) is None and not clock.ready
    clock.set_reference(12.5, EPOCH_NS)
    assert clock.time_s(EPOCH_NS + 1) == pytest.approx(12.5 + 1e-9, abs=1e-15)
    assert clock.time_s(EPOCH_NS - 2_500_000) == pytest.approx(12.4975, abs=1e-15)


def test_samples_wait_for_the_first_frame_set_then_go_in_order_on_its_clock():
    ctrl, clock = Recorder(), SenderClock()
    feed = AccelerometerFeed(ctrl, 1000.0, 0.05, clock)
    for k in range(3):
        feed.on_sample(sample(k))
    assert ctrl.samples == [] and feed.state == WAITING
    clock.set_reference(0.0, EPOCH_NS)  # frame 0, stamped at the first sample's time
    feed.on_frame_set(0.0)
    assert [t for _, t in ctrl.samples] == pytest.approx([0.0, 1e-3, 2e-3], abs=1e-15)
    np.testing.assert_array_equal(ctrl.samples[2][0], [2.0, -2.0])
    assert feed.state == LIVE and feed.fed == 3
    feed.on_sample(sample(3))
    assert ctrl.samples[-1][1] == pytest.approx(3e-3, abs=1e-15)


def test_the_wait_is_bounded_and_counted():
    ctrl, clock = Recorder(), SenderClock()
    feed = AccelerometerFeed(ctrl, 100.0, 0.05, clock)  # 1 s at 100 Hz: 100 samples wait at most
    for k in range(150):
        feed.on_sample(sample(k, 100.0))
    clock.set_reference(1.5, EPOCH_NS + 1_500_000_000)
    feed.on_frame_set(1.5)
    assert feed.fed == 100 and feed.not_fed_before_start == 50
    assert ctrl.samples[0][1] == pytest.approx(0.5, abs=1e-12)  # the oldest were pushed out


def test_a_stream_silent_for_the_timeout_is_stale_once_and_live_again_with_the_next_sample():
    ctrl, clock = Recorder(), SenderClock()
    feed = AccelerometerFeed(ctrl, 1000.0, 0.05, clock)
    for k in range(100):  # frames every 2 ms, a sample every 1 ms, until 0.1 s
        if k % 2 == 0:
            clock.set_reference(k * 1e-3, EPOCH_NS + k * 1_000_000)
            feed.on_frame_set(k * 1e-3)
        feed.on_sample(sample(k))
    assert feed.state == LIVE and ctrl.stalled == 0
    t = 0.1
    while t < 0.149:  # silent: frames go on
        clock.set_reference(t, EPOCH_NS + round(t * 1e9))
        feed.on_frame_set(t)
        t += 2e-3
    assert feed.state == LIVE  # 0.049 s without a sample: not yet
    for _ in range(5):
        clock.set_reference(t, EPOCH_NS + round(t * 1e9))
        feed.on_frame_set(t)
        t += 2e-3
    assert feed.state == STALE and ctrl.stalled == 1 and feed.stalls == 1
    assert feed.status()["age s"] > 0.05
    feed.on_sample(sample(round(t * 1000)))
    assert feed.state == LIVE and feed.stalls == 1


def test_no_sample_at_all_is_stale_after_the_timeout_from_the_first_frame_set():
    ctrl, clock = Recorder(), SenderClock()
    feed = AccelerometerFeed(ctrl, 1000.0, 0.05, clock)
    for k in range(30):
        clock.set_reference(k * 2e-3, EPOCH_NS + k * 2_000_000)
        feed.on_frame_set(k * 2e-3)
    assert feed.state == STALE and ctrl.stalled == 1


def test_bad_arguments_are_refused_by_name():
    with pytest.raises(ValueError, match="rate_hz"):
        AccelerometerFeed(Recorder(), 0.0, 0.05, SenderClock())
    with pytest.raises(ValueError, match="stall_timeout_s"):
        AccelerometerFeed(Recorder(), 1000.0, float("nan"), SenderClock())
