"""Accelerometer samples end to end: EmulatedRTC -> ZeroMQ (ipc) -> RTCClient, whole, in order, faults counted."""

from __future__ import annotations

import struct
import time
import uuid

import numpy as np
import pytest

from drivers.rtc_client import ACCELEROMETERS, FrameSet, RTCClient
from drivers.wire.accelerometer import ACC_MAGIC, ACC_TOPIC, AccelerometerSample
from drivers.wire.ao import StaticData
from drivers.zmq_security import LinkSecurity
from hil_sim.faults.messages import MessageFaults
from hil_sim.nodes.rtc_emulator import EmulatedRTC

PLAIN = LinkSecurity.plain_local()
NAMES = ("A", "B")


def ipc() -> str:
    """A fresh abstract-namespace ipc endpoint (Linux)."""
    return f"ipc://@prex-acc-test-{uuid.uuid4().hex}"


def static() -> dict[str, StaticData]:
    mask = np.ones((4, 4), bool)
    im = np.arange(2 * 16 * 3, dtype=float).reshape(-1, 3)
    return {name: StaticData(i + 1, mask, im, 0.5, 500.0, 2, "rad") for i, name in enumerate(NAMES)}


def sample_values(k: int) -> np.ndarray:
    return np.array([1e-3 * k, -2e-3 * k + 0.5])


@pytest.fixture
def link():
    """An emulator and a client subscribed to the accelerometers (on the telemetry socket or their own)."""
    made = []

    def make(accelerometer_endpoint=None, accelerometers=True, **rtc_kwargs):
        rtc = EmulatedRTC(static(), ipc(), ipc(), security=PLAIN, accelerometer_endpoint=accelerometer_endpoint,
                          **rtc_kwargs)
        made.append(rtc)
        client = RTCClient(*rtc.endpoints, NAMES, security=PLAIN, accelerometers=accelerometers,
                           accelerometer_endpoint=rtc.accelerometer_endpoint)
        made.append(client)
        assert rtc.wait_for_subscribers(5.0)
        if rtc.accelerometer_endpoint is not None:
            time.sleep(0.05)  # a plain PUB: give the subscription time to arrive
        return rtc, client

    yield make
    for thing in reversed(made):
        thing.close()


def drain(client: RTCClient, timeout_s: float = 0.3) -> list:
    out = []
    while (item := client.receive(timeout_s)) is not None:
        for ledger in client.ledgers.values():
            assert ledger.is_exact()
        out.append(item)
    return out


def publish_run(rtc: EmulatedRTC, n: int) -> None:
    """n ticks: a sample, then one AO frame per telescope, as the plant node orders them."""
    slopes, commands = np.zeros((2, 4, 4), np.float32), np.zeros(3, np.float32)
    for k in range(n):
        rtc.publish_accelerometers(k, k * 1_000_000, sample_values(k))
        for name in NAMES:
            rtc.publish_frame(name, k, k * 1_000_000, slopes, commands)
    rtc.flush()


def test_samples_arrive_whole_and_in_order_with_the_frames(link):
    rtc, client = link()
    publish_run(rtc, 200)
    got = drain(client)
    kinds = [type(g).__name__ for g in got]
    assert kinds == ["AccelerometerSample", "FrameSet"] * 200  # one socket keeps the order
    samples = [g for g in got if isinstance(g, AccelerometerSample)]
    for k, s in enumerate(samples):
        assert s.counter == k and s.timestamp_ns == k * 1_000_000
        np.testing.assert_array_equal(s.acceleration_m_s2, sample_values(k))
    assert [g.frame_counter for g in got if isinstance(g, FrameSet)] == list(range(200))
    assert client.counters()[ACCELEROMETERS] == {"received": 200, "used": 200, "dropped": {}, "gaps": 0}
    assert rtc.published[ACC_TOPIC] == 200


def test_samples_on_their_own_endpoint(link):
    rtc, client = link(accelerometer_endpoint=ipc())
    assert rtc.accelerometer_endpoint is not None
    publish_run(rtc, 20)
    got = drain(client)
    samples = [g for g in got if isinstance(g, AccelerometerSample)]
    assert [s.counter for s in samples] == list(range(20))
    assert sum(isinstance(g, FrameSet) for g in got) == 20


def test_a_client_that_does_not_ask_gets_none(link):
    rtc, client = link(accelerometers=False)
    publish_run(rtc, 10)
    got = drain(client)
    assert all(isinstance(g, FrameSet) for g in got) and len(got) == 10
    assert ACCELEROMETERS not in client.counters()
    with pytest.raises(ValueError, match="accelerometer_endpoint"):
        RTCClient(*rtc.endpoints, NAMES, security=PLAIN, accelerometer_endpoint=ipc())


@pytest.mark.parametrize("fault, reasons", [
    ("truncate", {"truncated", "shape mismatch"}),  # cut inside the header, or inside the samples
    ("corrupt", {"bad magic", "unknown version"}),
    ("duplicate", {"duplicate"}),
    ("reorder", {"stale"}),
])
def test_damaged_repeated_and_reordered_samples_are_counted_and_dropped(link, fault, reasons):
    faults = MessageFaults(np.random.default_rng(5), **{fault: 0.08})
    rtc, client = link(accelerometer_faults=faults)
    n = 300
    publish_run(rtc, n)
    got = drain(client)
    hit = {i for i, f in faults.injected if f == fault}
    assert len(hit) == faults.log[fault] >= 10, faults.log
    ledger = client.ledgers[ACCELEROMETERS]
    assert ledger.received == faults.log["sent"]
    assert set(ledger.dropped) <= reasons
    lost = hit - {n - 1} if fault == "reorder" else hit  # a last held sample is flushed intact
    assert sum(ledger.dropped.values()) == len(lost)
    counters = [g.counter for g in got if isinstance(g, AccelerometerSample)]
    assert counters == sorted(set(counters))  # increasing, never twice
    if fault == "duplicate":
        assert counters == list(range(n))
    else:
        assert set(counters) == set(range(n)) - lost
    # The faults on the samples never touch the AO telemetry.
    assert [g.frame_counter for g in got if isinstance(g, FrameSet)] == list(range(n))


def test_malformed_samples_never_raise_and_are_counted_by_reason(link):
    rtc, client = link()
    pub = rtc._pub  # a buggy sender on the same socket
    header = struct.Struct("<4sHHqq")
    nan = header.pack(ACC_MAGIC, 1, 2, 7, 0) + np.array([0.0, np.nan]).tobytes()
    good = header.pack(ACC_MAGIC, 1, 2, 8, 0) + np.array([1.0, 2.0]).tobytes()
    for parts in ([ACC_TOPIC],                                                   # missing frames
                  [ACC_TOPIC, nan],                                              # bad value
                  [ACC_TOPIC, header.pack(ACC_MAGIC, 1, 3, 9, 0) + bytes(24)],   # 3 telescopes: shape mismatch
                  [ACC_TOPIC, header.pack(ACC_MAGIC, 1, 2, 9, 0) + bytes(8)],    # too short: shape mismatch
                  [ACC_TOPIC, header.pack(ACC_MAGIC, 1, 2, -1, 0) + bytes(16)],  # bad header
                  [ACC_TOPIC, good, b"x"],                                       # extra frames
                  [ACC_TOPIC, b"PRXF" + good[4:]],                               # bad magic
                  [ACC_TOPIC, good]):
        pub.send_multipart(parts)
    got = drain(client)
    assert len(got) == 1 and got[0].counter == 8
    np.testing.assert_array_equal(got[0].acceleration_m_s2, [1.0, 2.0])
    assert client.counters()[ACCELEROMETERS] == {
        "received": 8, "used": 1, "gaps": 0,
        "dropped": {"missing frames": 1, "bad value": 1, "shape mismatch": 2, "bad header": 1,
                    "extra frames": 1, "bad magic": 1}}
