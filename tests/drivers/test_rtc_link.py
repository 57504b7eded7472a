"""The RTC link end to end: EmulatedRTC -> ZeroMQ -> RTCClient, with CURVE, faults and stalls."""

from __future__ import annotations

import itertools
import shutil
import threading
import time
import uuid

import numpy as np
import pytest
import zmq

from drivers.wire.fringe import FringeWireMeasurement, encode_fringe_measurement
from drivers.rtc_client import (
    FRINGE_TRACKER,
    OTHER_TOPICS,
    FrameSet,
    RTCClient,
    RTCLinkError,
)
from drivers.wire.ao import StaticData, encode_ao_frame
from drivers.zmq_security import LinkSecurity, create_keys
from hil_sim.faults.messages import MessageFaults
from hil_sim.plant import HILPlant
from hil_sim.nodes import rtc_emulator
from hil_sim.nodes.rtc_emulator import EmulatedRTC
from hil_sim.config import load_plant_config

PLAIN = LinkSecurity.plain_local()
NAMES = ("A", "B")
N = 300  # counters per fault stream


def ipc() -> str:
    """A fresh abstract-namespace ipc endpoint (Linux; no file, no path-length limit)."""
    return f"ipc://@prex-test-{uuid.uuid4().hex}"


def small_static(names=NAMES, n=4, a=5) -> dict[str, StaticData]:
    mask = np.ones((n, n), bool)
    mask[0, 0] = False
    im = np.arange(2 * int(mask.sum()) * a, dtype=float).reshape(-1, a)
    return {name: StaticData(i + 1, mask, im, 0.5, 500.0, 2, "rad") for i, name in enumerate(names)}


def frame_arrays(counter: int, n=4, a=5):
    slopes = np.full((2, n, n), float(counter), np.float32)
    slopes[:, 0, 0] = np.nan
    return slopes, np.full(a, -float(counter), np.float32)


def assert_exact(client: RTCClient) -> None:
    for name, ledger in client.ledgers.items():
        assert ledger.is_exact(), (name, ledger)


def drain(client: RTCClient, timeout_s: float, into: list) -> None:
    """Receive until nothing more arrives within ``timeout_s``, checking the ledgers each time."""
    while True:
        item = client.receive(timeout_s)
        assert_exact(client)
        if item is None:
            return
        into.append(item)


@pytest.fixture
def link():
    """A plain ipc emulator (static server in its thread) and a connected client, subscribed."""
    made = []

    def make(faults=None, client_kwargs=None, names=NAMES, **rtc_kwargs):
        rtc = EmulatedRTC(small_static(), ipc(), ipc(), security=PLAIN, faults=faults, **rtc_kwargs)
        made.append(rtc)
        rtc.start_static_server()
        client = RTCClient(*rtc.endpoints, names, security=PLAIN, fringe_endpoint=rtc.fringe_endpoint,
                           **(client_kwargs or {}))
        made.append(client)
        assert rtc.wait_for_subscribers(5.0)
        if rtc.fringe_endpoint is not None:
            time.sleep(0.05)  # the FT PUB is a plain PUB: give its subscription time to arrive
        return rtc, client

    yield make
    for thing in reversed(made):
        thing.close()


# ------------------------------------------------------------------ a plant's stream over CURVE


@pytest.fixture(scope="module")
def plant():
    config = load_plant_config(None, overrides={
        "simulation.duration_s": 0.6,
        "array.telescopes": [{"name": "U1", "x_m": 0.0, "y_m": 0.0}, {"name": "U2", "x_m": 47.0, "y_m": 10.0}],
    })
    return HILPlant(config, seed=5)


def curve_pair(tmp_path):
    keys = create_keys(tmp_path / "keys", ["rtc", "controller"])
    authorized = tmp_path / "authorized"
    authorized.mkdir()
    shutil.copy(keys["controller"][0], authorized)
    server = LinkSecurity(curve=True, server_secret_key_file=keys["rtc"][1], authorized_clients_dir=authorized)
    client = LinkSecurity(curve=True, client_secret_key_file=keys["controller"][1],
                          client_public_key_file=keys["controller"][0], server_public_key_file=keys["rtc"][0])
    return server, client


def test_plant_stream_arrives_whole_over_curve_tcp(plant, tmp_path):
    server_sec, client_sec = curve_pair(tmp_path)
    epoch_ns = 1_700_000_000_000_000_000
    rtc = EmulatedRTC.from_plant(plant, telemetry_endpoint="tcp://127.0.0.1:*",
                                 static_endpoint="tcp://127.0.0.1:*", security=server_sec)
    client = RTCClient(*rtc.endpoints, plant.names, security=client_sec, request_timeout_s=2.0)
    try:
        assert all(ep.startswith("tcp://127.0.0.1:") and not ep.endswith("*") for ep in rtc.endpoints)
        # The static data first: the REP is served from the plant loop's thread here.
        for i, name in enumerate(plant.names):
            result: dict = {}
            t = threading.Thread(target=lambda n=name, out=result: out.update(s=client.fetch_static(n)))
            t.start()
            while t.is_alive():
                rtc.serve_static(0.05)
            s = result["s"]
            assert s.telescope_id == i + 1 and s.slope_units == "rad"
            np.testing.assert_array_equal(s.subap_mask, plant.subap_mask)
            np.testing.assert_array_equal(s.interaction_matrix, plant.interaction_matrix)
            assert s.subap_pitch_m == plant.pupil.pitch_m
            assert (s.frame_rate_hz, s.loop_delay_frames) == (500.0, plant.config.ao.loop_delay_frames)
        assert rtc.wait_for_subscribers(5.0)
        sets, fringes = 0, 0
        for _ in range(plant.n_ticks):
            step = plant.step()
            rtc.publish_step(step, epoch_ns)
            got: list = []
            expected = (1 if step.ao_frames else 0) + len(step.fringe_measurements)
            while len(got) < expected:
                item = client.receive(2.0)
                assert item is not None, f"tick {step.tick}: {len(got)} of {expected} messages arrived"
                got.append(item)
            for item in got:
                if isinstance(item, FrameSet):
                    sets += 1
                    assert item.frame_counter == step.ao_frames[0].counter
                    assert list(item.frames) == plant.names
                    for frame in step.ao_frames:
                        wire = item.frames[frame.telescope]
                        assert wire.counter == frame.counter
                        assert wire.timestamp_ns == epoch_ns + round(frame.time_s * 1e9)
                        np.testing.assert_array_equal(wire.residual_slopes, frame.residual_slopes.astype(np.float32))
                        np.testing.assert_array_equal(wire.commands, frame.commands.astype(np.float32))
                    assert item.timestamp_ns == epoch_ns + round(step.time_s * 1e9)
                else:
                    assert isinstance(item, FringeWireMeasurement)
                    fringes += 1
                    match = [f for f in step.fringe_measurements if f.index == item.counter]
                    assert len(match) == 1
                    np.testing.assert_array_equal(item.opd_m, match[0].opd_m)
                    end_s = match[0].time_s + 0.5 / plant.config.fringe_tracker.rate_hz  # the centroid + half an exposure
                    assert item.timestamp_ns == epoch_ns + round(end_s * 1e9)
        assert sets == 300 and fringes > 500
        counters = client.counters()
        for name in plant.names:
            assert counters[name] == {"received": 300, "used": 300, "dropped": {}, "gaps": 0, "restarts": 0}
        assert counters[FRINGE_TRACKER]["used"] == fringes
        assert counters["frame sets"] == {"completed": 300, "incomplete": 0, "pending": 0}
        assert not client.stalled
    finally:
        client.close()
        rtc.close()


# ------------------------------------------------------------------ faults


def publish_stream(rtc: EmulatedRTC, client: RTCClient, received: list, n: int = N) -> None:
    for counter in range(n):
        for name in NAMES:
            rtc.publish_frame(name, counter, counter * 2_000_000, *frame_arrays(counter))
        if counter % 20 == 19:  # keep the queues far below the high-water marks
            drain(client, 0.0, received)
    rtc.flush()
    drain(client, 0.3, received)


def expected_gaps(counters) -> int:
    c = sorted(counters)
    return sum(b - a - 1 for a, b in itertools.pairwise(c))


@pytest.mark.parametrize("fault", ["drop", "duplicate", "reorder", "truncate", "corrupt"])
def test_each_fault_is_counted_with_its_reason(link, fault):
    faults = MessageFaults(np.random.default_rng(11), **{fault: 0.08})
    rtc, client = link(faults={"B": faults})
    received: list = []
    publish_stream(rtc, client, received)
    hit = {i for i, f in faults.injected if f == fault}
    assert len(hit) == faults.log[fault] >= 10, faults.log  # enough faults to mean something
    assert all(isinstance(r, FrameSet) for r in received)
    for r in received:  # what arrived is what was published, whole
        for name in NAMES:
            slopes, commands = frame_arrays(r.frame_counter)
            np.testing.assert_array_equal(r.frames[name].residual_slopes, slopes)
            np.testing.assert_array_equal(r.frames[name].commands, commands)
    delivered = [r.frame_counter for r in received]
    assert delivered == sorted(set(delivered))  # increasing, no repeats
    a, b = client.ledgers["A"], client.ledgers["B"]
    assert a.received == N and b.received == faults.log["sent"]
    lost = hit - {N - 1} if fault == "reorder" else hit  # a last held message is flushed intact
    if fault == "duplicate":
        assert delivered == list(range(N))
        assert dict(b.dropped) == {"duplicate": len(hit)} and not a.dropped
        assert b.received == N + len(hit)
    else:
        assert set(delivered) == set(range(N)) - lost
        reason = {"drop": None, "reorder": "stale", "truncate": "truncated"}.get(fault)
        if fault == "corrupt":
            assert set(b.dropped) <= {"bad magic", "unknown version"}
            assert sum(b.dropped.values()) == len(hit)
        elif reason is None:
            assert not b.dropped and b.received == N - len(hit)
        else:
            assert dict(b.dropped) == {reason: len(lost)}
        # A's frames of the lost counters wait, then go when a later set completes.
        pending = 1 if (N - 1) in lost else 0
        assert dict(a.dropped) == ({"incomplete set": len(lost) - pending} if len(lost) > pending else {})
        assert client.counters()["frame sets"] == {"completed": len(delivered),
                                                   "incomplete": len(lost) - pending, "pending": pending}
        if fault in ("drop", "truncate", "corrupt"):
            assert client.gaps["B"] == expected_gaps(set(range(N)) - hit)
        assert client.gaps["A"] == 0
    assert a.used - len(delivered) == client.pending_sets  # pending frames are still 'used'


def test_stall_sets_stalled_during_and_clears_after(link):
    faults = MessageFaults(np.random.default_rng(0), stall=(0.100, 0.160))  # counters 50..79 silent
    rtc, client = link(faults=faults, client_kwargs={"stall_timeout_s": 0.1})
    assert not client.stalled  # before the first set the link is starting, not stalled
    seen = []
    for counter in range(120):
        t_s = counter * 0.002
        for name in NAMES:
            rtc.publish_frame(name, counter, round(t_s * 1e9), *frame_arrays(counter))
        in_stall = 0.100 <= t_s < 0.160
        item = client.receive(0.01 if in_stall else 2.0)
        assert_exact(client)
        if in_stall:
            assert item is None
        else:
            assert isinstance(item, FrameSet) and item.frame_counter == counter
            assert not client.stalled
        seen.append((counter, client.stalled))
    stalled_at = [c for c, s in seen if s]
    assert stalled_at and all(50 <= c < 80 for c in stalled_at)  # True only inside the stall
    assert seen[79][1], "30 x 10 ms without a set > 0.1 s: stalled by the stall's end"
    assert not seen[80][1]
    assert faults.log["stall"] == 60
    assert client.gaps == {"A": 30, "B": 30}
    assert all(not ledger.dropped for ledger in client.ledgers.values())


def test_bad_topics_and_garbage_never_raise(link):
    ctx = zmq.Context()
    pub = ctx.socket(zmq.XPUB)
    pub.linger = 0
    endpoint = ipc()
    pub.bind(endpoint)
    client = RTCClient(endpoint, ipc(), NAMES, security=PLAIN, context=ctx)
    try:
        assert pub.poll(5000) and pub.recv()  # subscriptions arrived
        slopes, commands = frame_arrays(1)
        good = [bytes(p) for p in encode_ao_frame(1, 1, 0, slopes, commands, telescope="A")]
        messages = [
            [b"ao/A0", *good[1:]],                  # prefix of a configured name: not it
            [b"ao/", *good[1:]],                    # no name
            [b"ao/\x01x", *good[1:]],               # non-printable name
            [b"ftx", b"whatever"],                  # starts like ft
            [b"ft"],                                # FT without payload
            [b"ft", *encode_fringe_measurement(0, 0, [1.0])[1:], b"extra"],
            [b"ao/A", b"XXXX" + good[1][4:], *good[2:]],
            [b"ao/A", good[1]],
            [b"ao/B", *good[1:3], b"\x00" * 3],
        ]
        for m in messages:
            pub.send_multipart(m)
        pub.send_multipart(good)
        pub.send_multipart([b"ao/B", *[bytes(p) for p in encode_ao_frame(2, 1, 5, slopes, commands)][1:]])
        item = client.receive(2.0)
        assert isinstance(item, FrameSet) and item.frame_counter == 1 and item.timestamp_ns == 5
        assert_exact(client)
        c = client.counters()
        assert c[OTHER_TOPICS]["dropped"] == {"unknown telescope": 1, "bad topic": 3}
        assert c[FRINGE_TRACKER]["dropped"] == {"missing frames": 1, "extra frames": 1}
        assert c["A"]["dropped"] == {"bad magic": 1, "missing frames": 1} and c["A"]["used"] == 1
        assert c["B"]["dropped"] == {"shape mismatch": 1} and c["B"]["used"] == 1
    finally:
        client.close()
        pub.close()
        ctx.term()


def test_dead_telescope_cannot_grow_the_pending_sets(link):
    rtc, client = link(client_kwargs={"max_pending_sets": 8})
    for counter in range(40):
        rtc.publish_frame("A", counter, 0, *frame_arrays(counter))
    assert client.receive(0.3) is None
    assert_exact(client)
    assert client.pending_sets == 8
    assert client.ledgers["A"].dropped == {"incomplete set": 32}
    assert client.ledgers["A"].used == 8


def _publish(rtc: EmulatedRTC, counter: int, timestamp_ns: int, names=NAMES) -> None:
    for name in names:
        rtc.publish_frame(name, counter, timestamp_ns, *frame_arrays(counter))


def test_an_rtc_restart_begins_a_new_stream_and_a_reordered_frame_stays_stale(link):
    """Counter back with a later timestamp: a restart; counter back with an older one: stale."""
    rtc, client = link()
    period = 2_000_000
    received: list = []
    for counter in range(100, 120):
        _publish(rtc, counter, counter * period)
    # A's frame 115 again, a reordered copy (older exposure): stale, not a restart.
    rtc.publish_frame("A", 115, 115 * period, *frame_arrays(115))
    # A's stream restarts (counter 0, exposure later) while B's frame 120 of the old stream waits.
    rtc.publish_frame("B", 120, 120 * period, *frame_arrays(120))
    for counter in range(0, 10):
        _publish(rtc, counter, (200 + counter) * period)
    drain(client, 0.3, received)
    # A restart needs CONFIRM consecutive frames of the new stream: the ones before are stale.
    confirm = client.restart_confirm_frames
    counters = [r.frame_counter for r in received]
    assert counters == list(range(100, 120)) + list(range(confirm - 1, 10))
    assert [r.restarted for r in received] == [False] * 20 + [True] + [False] * (10 - confirm)
    assert client.restarts == {"A": 1, "B": 1}
    assert dict(client.ledgers["A"].dropped) == {"stale": 1 + confirm - 1}
    # B's 120 was pending when A restarted (A's restart keeps it: no A frame in it); B's
    # restart drops it, as a set of the old stream that can no longer complete.
    assert dict(client.ledgers["B"].dropped) == {"incomplete set": 1, "stale": confirm - 1}
    assert client.gaps == {"A": 0, "B": 0}
    assert client.counters()["A"]["restarts"] == 1
    assert_exact(client)


def test_a_restart_on_a_clock_that_starts_again_is_found_by_the_counter(link):
    """An emulator on simulated time restarts its timestamps too: a counter 1000 back is a restart."""
    rtc, client = link(client_kwargs={"restart_frames": 1000})
    received: list = []
    for counter in range(1500, 1520):
        _publish(rtc, counter, counter * 2_000_000)
    for counter in (600, 601):          # 919 back, older timestamps: reordered, stale
        _publish(rtc, counter, counter * 2_000_000)
    confirm = client.restart_confirm_frames
    for counter in range(confirm + 2):  # 1519 back: a restart although the clock restarted too
        _publish(rtc, counter, counter * 2_000_000)
    drain(client, 0.3, received)
    assert [r.frame_counter for r in received] == list(range(1500, 1520)) + list(range(confirm - 1, confirm + 2))
    assert client.restarts == {"A": 1, "B": 1}
    assert all(dict(client.ledgers[n].dropped) == {"stale": 2 + confirm - 1} for n in NAMES)
    assert_exact(client)


def test_one_replayed_frame_or_a_short_burst_is_no_restart(link):
    """A frame 3000 back (later timestamp or not), or fewer than CONFIRM in a row between live
    frames, is stale: the old stream goes on and P-REx is not reset."""
    rtc, client = link()
    received: list = []
    confirm = client.restart_confirm_frames
    for counter in range(5000, 5010):
        _publish(rtc, counter, counter * 2_000_000)
    _publish(rtc, 2000, 10**15)                       # one stray frame, 3000 back, "later"
    for counter in range(5010, 5012):
        _publish(rtc, counter, counter * 2_000_000)
    for counter in range(100, 100 + confirm - 1):     # a replayed burst one short of a restart
        _publish(rtc, counter, 10**15 + counter)
    for counter in range(5012, 5015):                 # the live stream goes on
        _publish(rtc, counter, counter * 2_000_000)
    drain(client, 0.3, received)
    assert [r.frame_counter for r in received] == list(range(5000, 5015))
    assert not any(r.restarted for r in received) and client.restarts == {"A": 0, "B": 0}
    assert all(dict(client.ledgers[n].dropped) == {"stale": 1 + confirm - 1} for n in NAMES)
    assert_exact(client)


def test_a_restart_drops_the_old_streams_pending_sets(link):
    """A's old frames waiting for B's can never complete once A restarted: incomplete set."""
    rtc, client = link()
    received: list = []
    for counter in range(50, 55):
        _publish(rtc, counter, counter * 2_000_000)
    for counter in range(55, 58):       # B's frames of these never come (B is down)
        rtc.publish_frame("A", counter, counter * 2_000_000, *frame_arrays(counter))
    confirm = client.restart_confirm_frames
    for counter in range(0, confirm + 4):  # both restart
        _publish(rtc, counter, (100 + counter) * 2_000_000)
    drain(client, 0.3, received)
    assert [r.frame_counter for r in received] == [50, 51, 52, 53, 54] + list(range(confirm - 1, confirm + 4))
    assert dict(client.ledgers["A"].dropped) == {"incomplete set": 3, "stale": confirm - 1}
    assert client.pending_sets == 0 and client.counters()["frame sets"]["incomplete"] == 3
    assert_exact(client)


@pytest.mark.parametrize("zmq_default", [False, True])
def test_a_held_up_client_gets_its_backlog_within_the_queues(link, monkeypatch, zmq_default):
    # 6000 messages (3000 sets) published while the client reads nothing: 1.5 s of 2
    # telescopes at 2 kHz. The project's queues keep them all; with ZeroMQ's default 1000 on
    # both sides the newest sets are lost, and the next set that gets through shows them as
    # gaps in the ledgers.
    if zmq_default:
        monkeypatch.setattr(rtc_emulator, "SEND_QUEUE_MESSAGES", 1000)
    rtc, client = link(client_kwargs={"receive_queue_messages": 1000} if zmq_default else {})
    n_sets = 3000
    for counter in range(n_sets + 1):
        if counter == n_sets:  # the backlog is read: one more set
            drain(client, 0.5, got := [])
        for name in NAMES:
            rtc.publish_frame(name, counter, 0, *frame_arrays(counter))
    drain(client, 0.5, last := [])
    counters = [s.frame_counter for s in got + last if isinstance(s, FrameSet)]
    lost = [client.gaps[name] for name in NAMES]
    if zmq_default:
        assert counters[-1] == n_sets and len(counters) < n_sets
        assert lost == [n_sets + 1 - len(counters)] * 2
    else:
        assert counters == list(range(n_sets + 1)) and lost == [0, 0]


def test_fringe_measurements_on_their_own_endpoint(link):
    rtc, client = link(fringe_endpoint=ipc())
    assert rtc.fringe_endpoint is not None
    rtc.publish_fringe(3, 100, [1e-7, -2e-7])  # two OPDs for one baseline (A-B): dropped
    rtc.publish_fringe(4, 123, [-2e-7])
    for name in NAMES:
        rtc.publish_frame(name, 0, 0, *frame_arrays(0))
    got: list = []
    drain(client, 0.5, got)
    kinds = sorted(type(g).__name__ for g in got)
    assert kinds == ["FrameSet", "FringeWireMeasurement"]
    ft = next(g for g in got if isinstance(g, FringeWireMeasurement))
    assert ft.counter == 4 and ft.timestamp_ns == 123
    np.testing.assert_array_equal(ft.opd_m, [-2e-7])
    assert client.ledgers[FRINGE_TRACKER].dropped == {"shape mismatch": 1}
    assert client.ledgers[FRINGE_TRACKER].used == 1


# ------------------------------------------------------------------ static data


class _CountedPoll:
    """A REQ socket that records how long each ``poll`` may wait, ms."""

    def __init__(self, socket, waits_ms: list[int]) -> None:
        self._socket = socket
        self._waits_ms = waits_ms

    def poll(self, timeout=None, *args, **kwargs):
        self._waits_ms.append(timeout)
        return self._socket.poll(timeout, *args, **kwargs)

    def __getattr__(self, name):
        return getattr(self._socket, name)


def test_fetch_static_without_server_fails_in_time_and_recovers(link):
    rtc, _ = link()
    late = ipc()
    client = RTCClient(rtc.endpoints[0], late, NAMES, security=PLAIN, request_timeout_s=0.1, request_retries=3)
    try:
        assert rtc.wait_for_subscribers(5.0, count=2)
        # "In time" is the mechanism, not a stopwatch: exactly request_retries waits of
        # request_timeout_s each, every one on a fresh REQ socket (a REQ that lost its reply
        # cannot send again), so the call is bounded by 3 x 0.1 s whatever the load.
        waits_ms: list[int] = []
        sockets: list = []
        make_req = client._req_socket

        def counted_req():
            req = make_req()
            sockets.append(req)
            return _CountedPoll(req, waits_ms)

        client._req_socket = counted_req
        with pytest.raises(RTCLinkError, match=f"'B'.*{late}.*3 attempts"):
            client.fetch_static("B")
        del client._req_socket
        assert waits_ms == [100, 100, 100]
        assert len({id(s) for s in sockets}) == 3 and all(s.closed for s in sockets)
        for name in NAMES:  # telemetry still flows
            rtc.publish_frame(name, 0, 0, *frame_arrays(0))
        assert isinstance(client.receive(2.0), FrameSet)
        # A server appears at the static endpoint: the recreated REQ socket reaches it.
        with EmulatedRTC(small_static(), ipc(), late, security=PLAIN) as server:
            server.start_static_server()
            s = client.fetch_static("B")
        assert s.telescope_id == 2
        np.testing.assert_array_equal(s.interaction_matrix, small_static()["B"].interaction_matrix)
    finally:
        client.close()


def test_fetch_static_error_reply_and_unconfigured_telescope(link):
    rtc = EmulatedRTC({"A": small_static()["A"]}, ipc(), ipc(), security=PLAIN)
    rtc.start_static_server()
    client = RTCClient(*rtc.endpoints, NAMES, security=PLAIN, request_timeout_s=1.0)
    try:
        assert client.fetch_static("A").telescope_id == 1
        with pytest.raises(RTCLinkError, match="'B'.*error reply: unknown telescope"):
            client.fetch_static("B")
        with pytest.raises(ValueError, match="'C' is not configured"):
            client.fetch_static("C")
        assert client.fetch_static("A").telescope_id == 1  # the REQ socket is still usable
    finally:
        client.close()
        rtc.close()


def test_constructors_refuse_bad_arguments():
    with pytest.raises(ValueError, match="duplicate"):
        RTCClient(ipc(), ipc(), ["A", "A"], security=PLAIN)
    with pytest.raises(ValueError, match="printable"):
        RTCClient(ipc(), ipc(), ["U 1"], security=PLAIN)
    with pytest.raises(ValueError, match="request_retries"):
        RTCClient(ipc(), ipc(), ["A"], security=PLAIN, request_retries=0)
    with pytest.raises(ValueError, match="unknown telescopes"):
        EmulatedRTC(small_static(), ipc(), ipc(), security=PLAIN,
                    faults={"Z": MessageFaults(np.random.default_rng(0))})
    with pytest.raises(ValueError, match="sum to"):
        MessageFaults(np.random.default_rng(0), drop=0.6, corrupt=0.6)


# ------------------------------------------------------------------ the fault model itself


def test_message_faults_are_reproducible_and_at_their_rates():
    def run(seed):
        f = MessageFaults(np.random.default_rng(seed), drop=0.2, duplicate=0.1, corrupt=0.05)
        for i in range(4000):
            f.apply([b"t", bytes([i % 256]) * 8], 0.0)
        return f
    f1, f2 = run(3), run(3)
    assert f1.injected == f2.injected and f1.injected != run(4).injected
    for name, p in (("drop", 0.2), ("duplicate", 0.1), ("corrupt", 0.05)):
        assert abs(f1.log[name] - 4000 * p) < 5 * np.sqrt(4000 * p * (1 - p)), (name, f1.log)
    assert f1.log["sent"] == 4000 - f1.log["drop"] + f1.log["duplicate"]


def test_reorder_swaps_neighbours_and_damage_is_what_it_says():
    f = MessageFaults(np.random.default_rng(0), reorder=1.0)
    out = [f.apply([b"t", bytes([i])], 0.0) for i in range(4)]
    assert out == [[], [[b"t", b"\x01"], [b"t", b"\x00"]], [], [[b"t", b"\x03"], [b"t", b"\x02"]]]
    assert f.log["reorder"] == 2 and f.flush() == []
    header = b"PRXT\x01\x00" + bytes(40)
    t = MessageFaults(np.random.default_rng(1), truncate=1.0)
    c = MessageFaults(np.random.default_rng(1), corrupt=1.0)
    for _ in range(50):
        (cut,) = t.apply([b"ao/A", header, b"x"], 0.0)
        assert len(cut[1]) < len(header) and header.startswith(cut[1]) and cut[2] == b"x"
        (flipped,) = c.apply([b"ao/A", header, b"x"], 0.0)
        diff = np.unpackbits(np.frombuffer(flipped[1], "u1") ^ np.frombuffer(header, "u1"))
        assert diff.sum() == 1 and np.flatnonzero(diff)[0] < 48  # one bit, in magic or version
    s = MessageFaults(np.random.default_rng(0), stall=(1.0, 2.0))
    assert [len(s.apply([b"t", b"p"], t_s)) for t_s in (0.5, 1.0, 1.5, 2.0)] == [1, 0, 0, 1]
    assert s.log["stall"] == 2
