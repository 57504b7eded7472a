"""The monitor's status subscriber on real ZeroMQ sockets: plain on ipc, CURVE on loopback TCP."""

import json
import time

import pytest
import zmq

from drivers.zmq_security import LinkSecurity, LinkSecurityError, create_keys, secure_server, start_authenticator
from prex_ctrl.monitor.subscriber import StatusSubscriber, decode_status

GOOD = {"protocol": "prex-wire 1", "verdict": "ok", "frame_counter": 1}


def wait_for(predicate, timeout_s=20.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return False


def publish_until(pub, frames, done, timeout_s=20.0):
    """Send ``frames`` until ``done()`` (a SUB misses what is sent before it joined)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not done():
        pub.send_multipart(frames)
        time.sleep(0.02)
    return done()


def test_well_formed_statuses_reach_the_callback_and_malformed_ones_are_counted(tmp_path):
    endpoint = f"ipc://{tmp_path / 'status'}"
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.bind(endpoint)
    got = []
    try:
        with StatusSubscriber(endpoint, LinkSecurity.plain_local(), lambda s, t: got.append((s, t))) as sub:
            assert publish_until(pub, [b"status", json.dumps(GOOD).encode()], lambda: got)
            bad = [[b"status"], [b"status", b"{", b"x"], [b"statusx", b"{}"], [b"status", b"\xff"],
                   [b"status", b"[1]"], [b"status", json.dumps({"protocol": "other"}).encode()],
                   [b"status", json.dumps({**GOOD, "residual_opd": {"baselines": ["A-B"], "rate_hz": 1.0,
                                                                     "series": {"opd_m": [[1], [2]]}}}).encode()]]
            for frames in bad:
                pub.send_multipart(frames)
            pub.send_multipart([b"status", json.dumps({**GOOD, "frame_counter": 2}).encode()])
            assert wait_for(lambda: got[-1][0]["frame_counter"] == 2)
            ledger = sub.ledger()
    finally:
        pub.close(linger=0)
        ctx.term()
    assert got[0][0]["verdict"] == "ok" and got[0][1] <= time.monotonic()
    # b"statusx" passes the SUB's prefix filter (b"status"): the topic is checked for equality.
    assert ledger["dropped"] == {"missing frames": 1, "extra frames": 1, "bad topic": 1, "not JSON": 1,
                                 "not an object": 1, "unknown protocol": 1}
    assert ledger["received"] == ledger["used"] + sum(ledger["dropped"].values())


def test_a_field_of_the_wrong_kind_is_dropped_by_the_state(tmp_path):
    from prex_ctrl.monitor.view_state import MonitorState

    endpoint = f"ipc://{tmp_path / 'status'}"
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.bind(endpoint)
    state = MonitorState(1.0)
    bad = {**GOOD, "residual_opd": {"baselines": ["A-B"], "rate_hz": 1.0, "series": {"opd_m": [[1], [2]]}}}
    try:
        with StatusSubscriber(endpoint, LinkSecurity.plain_local(), state.ingest) as sub:
            assert publish_until(pub, [b"status", json.dumps(bad).encode()],
                                 lambda: sub.ledger()["dropped"].get("bad field", 0) > 0)
            assert publish_until(pub, [b"status", json.dumps(GOOD).encode()], lambda: state.messages > 0)
    finally:
        pub.close(linger=0)
        ctx.term()


def test_decode_checks_in_order():
    assert decode_status([b"status", json.dumps(GOOD).encode()]) == GOOD
    with pytest.raises(ValueError, match="missing frames"):
        decode_status([])


@pytest.fixture
def curve(tmp_path):
    keys = create_keys(tmp_path / "keys", ["server", "client", "stranger"])
    clients = tmp_path / "authorized"
    clients.mkdir()
    (clients / "client.key").write_bytes(keys["client"][0].read_bytes())
    server = LinkSecurity(curve=True, server_secret_key_file=keys["server"][1], authorized_clients_dir=clients)

    def client(name):
        return LinkSecurity(curve=True, server_public_key_file=keys["server"][0],
                            client_secret_key_file=keys[name][1])

    return server, client


def test_curve_admits_the_authorised_display_only(curve):
    server, client = curve
    ctx = zmq.Context()
    auth = start_authenticator(ctx, server)
    pub = ctx.socket(zmq.PUB)
    secure_server(pub, "tcp://127.0.0.1:*", server)
    pub.bind("tcp://127.0.0.1:*")
    endpoint = pub.getsockopt_string(zmq.LAST_ENDPOINT)
    got, strange = [], []
    try:
        with StatusSubscriber(endpoint, client("client"), lambda s, t: got.append(s)), \
                StatusSubscriber(endpoint, client("stranger"), lambda s, t: strange.append(s)):
            assert publish_until(pub, [b"status", json.dumps(GOOD).encode()], lambda: len(got) > 20)
    finally:
        pub.close(linger=0)
        auth.stop()
        ctx.term()
    assert strange == []  # the stranger's key is not in authorized_clients_dir: no handshake


def test_a_plain_subscriber_on_a_non_local_endpoint_is_refused():
    with pytest.raises(LinkSecurityError, match="needs CURVE"):
        StatusSubscriber("tcp://192.0.2.1:5555", LinkSecurity.plain_local(), lambda s, t: None)
