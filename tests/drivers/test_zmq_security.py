"""CURVE on TCP links: the right key gets data, every other client gets nothing and injects nothing."""

from __future__ import annotations

import os
import stat
import shutil
import time
import uuid

import pytest
import zmq

from drivers.zmq_security import (
    LinkSecurity,
    LinkSecurityError,
    authenticator_for,
    create_keys,
    secure_client,
    secure_server,
    start_authenticator,
)

WAIT_MS = 500  # bounded wait for "gets nothing"


@pytest.fixture
def keys(tmp_path):
    made = create_keys(tmp_path / "keys", ["server", "client", "stranger", "impostor"])
    authorized = tmp_path / "authorized"
    authorized.mkdir()
    shutil.copy(made["client"][0], authorized)  # only the controller's public key is enrolled
    return made, authorized


def server_security(keys) -> LinkSecurity:
    made, authorized = keys
    return LinkSecurity(curve=True, server_secret_key_file=made["server"][1],
                        server_public_key_file=made["server"][0], authorized_clients_dir=authorized)


def client_security(keys, client="client", server="server") -> LinkSecurity:
    made, _ = keys
    return LinkSecurity(curve=True, client_secret_key_file=made[client][1],
                        client_public_key_file=made[client][0], server_public_key_file=made[server][0])


def bind(socket, endpoint, security, authenticator=None) -> str:
    secure_server(socket, endpoint, security, authenticator)
    socket.bind(endpoint)
    return socket.getsockopt_string(zmq.LAST_ENDPOINT)


@pytest.fixture
def server(keys):
    """A CURVE PUB and a CURVE SUB bound on random loopback ports, with their authenticator."""
    ctx = zmq.Context()
    auth = start_authenticator(ctx, server_security(keys))
    pub, sub = ctx.socket(zmq.PUB), ctx.socket(zmq.SUB)
    pub_ep = bind(pub, "tcp://127.0.0.1:*", server_security(keys), auth)
    sub_ep = bind(sub, "tcp://127.0.0.1:*", server_security(keys))  # the context's authenticator
    sub.subscribe(b"")
    yield pub, pub_ep, sub, sub_ep
    for s in (pub, sub):
        s.close(linger=0)
    auth.stop()
    ctx.term()


def published_reaches(pub, client_sub, deadline_s: float = WAIT_MS / 1000) -> bool:
    """Publish repeatedly (slow joiner) until the client receives or the deadline passes."""
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        pub.send_multipart([b"ao/U1", b"payload"])
        if client_sub.poll(20):
            assert client_sub.recv_multipart() == [b"ao/U1", b"payload"]
            return True
    return False


def injected_reaches(client_pub, server_sub, deadline_s: float = WAIT_MS / 1000) -> bool:
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        client_pub.send_multipart([b"dl/0", b"setpoint"])
        if server_sub.poll(20):
            server_sub.recv_multipart()
            return True
    return False


def client_pair(ctx, pub_ep, sub_ep, security: LinkSecurity | None):
    sub, pub = ctx.socket(zmq.SUB), ctx.socket(zmq.PUB)
    for s, ep in ((sub, pub_ep), (pub, sub_ep)):
        s.linger = 0
        if security is not None:  # None: a client that does not speak CURVE at all
            secure_client(s, ep, security)
        s.connect(ep)
    sub.subscribe(b"")
    return sub, pub


def test_authorised_client_receives_and_sends(server, keys):
    pub, pub_ep, server_sub, sub_ep = server
    ctx = zmq.Context()
    try:
        sub, cpub = client_pair(ctx, pub_ep, sub_ep, client_security(keys))
        assert published_reaches(pub, sub, 30.0)
        assert injected_reaches(cpub, server_sub, 30.0)
        sub.close(), cpub.close()
    finally:
        ctx.term()


@pytest.mark.parametrize(
    "who",
    ["no curve", "unknown client key", "wrong server key"],
)
def test_unauthenticated_clients_get_nothing_and_inject_nothing(server, keys, who):
    pub, pub_ep, server_sub, sub_ep = server
    security = {
        "no curve": None,
        "unknown client key": client_security(keys, client="stranger"),
        "wrong server key": client_security(keys, server="impostor"),
    }[who]
    ctx = zmq.Context()
    try:
        sub, cpub = client_pair(ctx, pub_ep, sub_ep, security)
        assert not published_reaches(pub, sub)
        assert not injected_reaches(cpub, server_sub)
        # The same server still serves an authorised client meanwhile: the refusal is per key.
        good_sub, _good_pub = client_pair(ctx, pub_ep, sub_ep, client_security(keys))
        assert published_reaches(pub, good_sub, 30.0)
        for s in (sub, cpub, good_sub, _good_pub):
            s.close()
    finally:
        ctx.term()


@pytest.mark.parametrize("endpoint", ["tcp://192.0.2.1:5555", "tcp://*:5555", "tcp://example.org:5555",
                                      "tcp://eth0;127.0.0.1:5555"])
def test_plain_tcp_off_loopback_is_refused_even_with_allow_plain(endpoint):
    ctx = zmq.Context()
    try:
        s = ctx.socket(zmq.SUB)
        with pytest.raises(LinkSecurityError, match="needs CURVE") as err:
            secure_client(s, endpoint, LinkSecurity(curve=False, allow_plain=True))
        assert endpoint in str(err.value)
        with pytest.raises(LinkSecurityError, match="needs CURVE"):
            secure_server(s, endpoint, LinkSecurity(curve=False, allow_plain=True))
        s.close(linger=0)
    finally:
        ctx.term()


@pytest.mark.parametrize("endpoint", ["tcp://127.0.0.1:*", "tcp://[::1]:*", "tcp://localhost:*", "ipc://@prex-test-sec"])
def test_plain_local_needs_allow_plain(endpoint):
    if endpoint.startswith("ipc://@"):  # abstract names are machine-wide: concurrent runs must not collide
        endpoint = f"{endpoint}-{uuid.uuid4().hex}"
    ctx = zmq.Context()
    try:
        s = ctx.socket(zmq.PUB)
        s.ipv6 = True
        with pytest.raises(LinkSecurityError, match="allow_plain = true") as err:
            secure_server(s, endpoint, LinkSecurity(curve=False))
        assert endpoint in str(err.value)
        bound = bind(s, endpoint, LinkSecurity.plain_local())
        assert bound.split("://")[0] == endpoint.split("://")[0]
        s.close(linger=0)
    finally:
        ctx.term()


def test_unknown_transport_is_refused():
    ctx = zmq.Context()
    try:
        s = ctx.socket(zmq.PUB)
        with pytest.raises(LinkSecurityError, match="transport"):
            secure_server(s, "udp://127.0.0.1:5555", LinkSecurity.plain_local())
        s.close(linger=0)
    finally:
        ctx.term()


def test_missing_or_unusable_key_files_are_named(keys, tmp_path):
    made, authorized = keys
    ctx = zmq.Context()
    auth = start_authenticator(ctx, server_security(keys))
    try:
        s = ctx.socket(zmq.PUB)
        missing = tmp_path / "nope.key_secret"
        sec = LinkSecurity(curve=True, server_secret_key_file=missing, authorized_clients_dir=authorized)
        with pytest.raises(LinkSecurityError, match="nope.key_secret"):
            secure_server(s, "tcp://127.0.0.1:*", sec, auth)
        public_only = LinkSecurity(curve=True, server_secret_key_file=made["server"][0],
                                   authorized_clients_dir=authorized)
        with pytest.raises(LinkSecurityError, match="no CURVE secret key in .*server.key"):
            secure_server(s, "tcp://127.0.0.1:*", public_only, auth)
        with pytest.raises(LinkSecurityError, match="client_secret_key_file"):
            secure_client(s, "tcp://127.0.0.1:5555", LinkSecurity(curve=True))
        garbage = tmp_path / "garbage.key"
        garbage.write_text("not a certificate\n")
        bad_server = LinkSecurity(curve=True, client_secret_key_file=made["client"][1],
                                  server_public_key_file=garbage)
        with pytest.raises(LinkSecurityError, match="garbage.key"):
            secure_client(s, "tcp://127.0.0.1:5555", bad_server)
        s.close(linger=0)
    finally:
        auth.stop()
        ctx.term()


def test_curve_server_refuses_to_run_without_its_authenticator(keys):
    ctx, other = zmq.Context(), zmq.Context()
    auth_elsewhere = start_authenticator(other, server_security(keys))
    try:
        s = ctx.socket(zmq.PUB)
        with pytest.raises(LinkSecurityError, match="authenticator"):
            secure_server(s, "tcp://127.0.0.1:*", server_security(keys))
        with pytest.raises(LinkSecurityError, match="another zmq.Context"):
            secure_server(s, "tcp://127.0.0.1:*", server_security(keys), auth_elsewhere)
        s.close(linger=0)
    finally:
        auth_elsewhere.stop()
        ctx.term()
        other.term()


def test_authenticator_needs_its_directory(tmp_path):
    ctx = zmq.Context()
    try:
        with pytest.raises(LinkSecurityError, match="authorized_clients_dir"):
            start_authenticator(ctx, LinkSecurity(curve=True))
        with pytest.raises(LinkSecurityError, match="not a directory"):
            start_authenticator(ctx, LinkSecurity(curve=True, authorized_clients_dir=tmp_path / "absent"))
    finally:
        ctx.term()


def test_create_keys_writes_loadable_pairs(tmp_path):
    made = create_keys(tmp_path / "k", ["a", "b"])
    assert set(made) == {"a", "b"}
    pub_a, sec_a = (zmq.auth.load_certificate(str(p)) for p in made["a"])
    assert pub_a[1] is None and sec_a[0] == pub_a[0] and len(sec_a[1]) == 40
    assert zmq.auth.load_certificate(str(made["b"][0]))[0] != pub_a[0]


def test_key_files_are_0600_and_their_folder_0700_whatever_the_umask(tmp_path):
    previous = os.umask(0o022)  # the usual umask, which would give 644 files
    try:
        made = create_keys(tmp_path / "k", ["a"])
        again = create_keys(tmp_path / "k", ["b"])  # an existing folder is tightened too
    finally:
        os.umask(previous)
    assert stat.S_IMODE((tmp_path / "k").stat().st_mode) == 0o700
    for path in (*made["a"], *again["b"]):
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path


def test_one_authenticator_per_context(keys, tmp_path):
    ctx = zmq.Context()
    started = []
    try:
        first = start_authenticator(ctx, server_security(keys))
        started.append(first)
        assert start_authenticator(ctx, server_security(keys)) is first
        other = tmp_path / "other"
        other.mkdir()
        with pytest.raises(LinkSecurityError, match="already accepts"):
            start_authenticator(ctx, LinkSecurity(curve=True, authorized_clients_dir=other))
        assert authenticator_for(ctx) is first
        # (Restarting ZAP on the same context after stop() races libzmq's release of the ZAP
        # endpoint; the project makes one context per process and never restarts it.)
    finally:
        for auth in started:  # stop what this test started, whatever failed above
            auth.stop()
        ctx.term()


@pytest.mark.parametrize("intruder", ["plain", "stranger", "impostor-server-key"])
def test_an_unauthenticated_peer_cannot_command_the_actuator(keys, intruder):
    """The CURVE delay-line node obeys the enrolled controller only; nobody else moves it."""
    from drivers.wire.actuator import encode_command
    from drivers.actuators import open_actuator
    from hil_sim.nodes.delay_line_node_zmq import ZmqDelayLineNode

    ctx = zmq.Context()
    auth = start_authenticator(ctx, server_security(keys))
    node = ZmqDelayLineNode([0], "tcp://127.0.0.1:*", "tcp://127.0.0.1:*", security=server_security(keys),
                            context=ctx, stroke_m=1e-3)
    rogue = ctx.socket(zmq.PUB)
    rogue.linger = 0
    if intruder == "stranger":
        secure_client(rogue, node.command_endpoint, client_security(keys, client="stranger"))
    elif intruder == "impostor-server-key":
        secure_client(rogue, node.command_endpoint, client_security(keys, server="impostor"))
    rogue.connect(node.command_endpoint)
    try:
        end = time.monotonic() + WAIT_MS / 1000
        sequence = 1
        while time.monotonic() < end:
            rogue.send_multipart(encode_command(0, sequence, time.time_ns(), 400_000))  # 0.4 mm
            sequence += 1
            node.poll(0.0, timeout_s=0.01)
        assert node.ledger.as_dict()["received"] == 0 and node.targets_m[0] == 0.0
        # The enrolled controller, over the same node, does command it.
        with open_actuator("zmq", lines=[0], command_endpoint=node.command_endpoint,
                           status_endpoint=node.status_endpoint, security=client_security(keys), context=ctx,
                           stroke_m=1e-3, max_step_m=1e-3) as act:
            end = time.monotonic() + 5.0
            while not act.in_sync() and time.monotonic() < end:
                act.hold("start-up")
                node.poll(0.0, timeout_s=0.01)
                act.poll_status(timeout_s=0.01, now_s=0.0)
            assert act.in_sync()
            act.send([2e-4], now_s=0.0)
            for _ in range(50):
                node.poll(0.0, timeout_s=0.01)
                if node.targets_m[0] != 0.0:
                    break
            assert node.targets_m[0] == pytest.approx(2e-4, abs=1e-9)
    finally:
        rogue.close(0)
        node.close()
        auth.stop()
        ctx.term()
