"""A client written only from docs/protocol.md drives the emulated plant end to end.

The client half of this file (`DocClient`, `can_setpoint`, `can_heartbeat`, `read_can_status`,
`crc8`) uses nothing but ``zmq``, ``struct``, ``numpy`` and ``python-can``: every layout,
constant and rule in it is taken from docs/protocol.md (sections 1-5 and 7), so a change
of the wire that the document does not follow fails here. It imports none of
``prex_ctrl``, ``drivers`` or ``hil_sim``; only the test half starts the emulators (an
`EmulatedRTC` on a `HILPlant`, a `ZmqDelayLineNode`, a `CanDelayLineNode` on a virtual
bus) and compares what the client decoded with what they published or applied.

`tests/drivers/test_wire_protocol.py` tests the decoders message by message; this file is the
whole conversation: static data by REQ, the AO and FT stream, the actuator handshake of
section 8, track/hold/safe and the fault reset of section 3, the CAN checksum.
"""

from __future__ import annotations

import struct
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import pytest
import zmq

# ============================================================================ the client
# Everything below this line and above "the test half" is docs/protocol.md, nothing else.

# General rules: dtype codes (uint8).
DTYPES = {1: np.dtype("<f4"), 2: np.dtype("<f8"), 3: np.dtype("u1")}
# Section 1: AO header "<4sHHqqBB" then one descriptor per array.
AO_FIXED = struct.Struct("<4sHHqqBB")
# Section 2: static reply header "<4sHHIddBB", two descriptors, then the units string.
STATIC_FIXED = struct.Struct("<4sHHIddBB")
# Section 3 and 4: actuator command and status payloads.
COMMAND = struct.Struct("<4sHHIqqB")
STATUS = struct.Struct("<4sHHIqqH")
# Section 7: fringe-tracker payload "<4sHHqq", then B float64 OPDs.
FT_FIXED = struct.Struct("<4sHHqq")
TRACK, HOLD, SAFE = 0, 1, 2  # section 3 "command"
F_CHECKSUM, F_SEQUENCE, F_HOLD = 1 << 4, 1 << 5, 1 << 6  # section 5 fault bits


def descriptors(header: bytes, offset: int, count: int) -> tuple[list[tuple[np.dtype, tuple]], int]:
    """Array descriptors: uint8 dtype code, uint8 ndim, ndim x uint32 shape; and the end offset."""
    out = []
    for _ in range(count):
        code, ndim = struct.unpack_from("<BB", header, offset)
        shape = struct.unpack_from(f"<{ndim}I", header, offset + 2)
        out.append((DTYPES[code], shape))
        offset += 2 + 4 * ndim
    return out, offset


def array(buffer: bytes, dtype: np.dtype, shape: tuple) -> np.ndarray:
    """One array frame: exactly prod(shape) * itemsize bytes, C order, mapped without copy."""
    if len(buffer) != int(np.prod(shape)) * dtype.itemsize:
        raise ValueError(f"array frame of {len(buffer)} bytes for {dtype} {shape}")
    return np.frombuffer(buffer, dtype=dtype).reshape(shape)


@dataclass(frozen=True)
class Static:
    telescope_id: int
    loop_delay_frames: int
    subap_pitch_m: float
    frame_rate_hz: float
    slope_units: str
    subap_mask: np.ndarray
    interaction_matrix: np.ndarray


@dataclass(frozen=True)
class AOFrame:
    telescope: str
    telescope_id: int
    frame_counter: int
    timestamp_ns: int
    residual_slopes: np.ndarray
    commands: np.ndarray


@dataclass(frozen=True)
class FTMessage:
    counter: int
    timestamp_ns: int
    opd_m: np.ndarray


@dataclass(frozen=True)
class Status:
    line: int
    sequence: int
    timestamp_ns: int
    position_nm: int
    faults: int


class DocClient:
    """A controller's side of prex-wire 1 on ZeroMQ, from docs/protocol.md alone.

    It connects (the RTC and the nodes bind: "Who binds"), plain TCP on loopback.
    """

    def __init__(self, telemetry_ep: str, static_ep: str, command_ep: str, status_ep: str) -> None:
        self.ctx = zmq.Context()
        self.static_ep = static_ep
        self.sub = self._socket(zmq.SUB, telemetry_ep)
        self.sub.setsockopt(zmq.SUBSCRIBE, b"ao/")
        self.sub.setsockopt(zmq.SUBSCRIBE, b"ft")
        self.cmd = self._socket(zmq.PUB, command_ep)
        self.status = self._socket(zmq.SUB, status_ep)
        self.status.setsockopt(zmq.SUBSCRIBE, b"dls/")
        self.sequence = 0  # section 3: +1 per command (one counter per line would do too)

    def _socket(self, kind: int, endpoint: str) -> zmq.Socket:
        s = self.ctx.socket(kind)
        s.linger = 0
        s.connect(endpoint)
        return s

    def close(self) -> None:
        self.ctx.destroy(linger=0)

    # ---------------------------------------------------------------- section 2

    def fetch_static(self, telescope: str, timeout_s: float = 2.0) -> Static:
        """REQ ``static <telescope>``; raises LookupError with the reason of a PRXE reply."""
        req = self._socket(zmq.REQ, self.static_ep)
        try:
            req.send(f"static {telescope}".encode("ascii"))
            if not req.poll(int(timeout_s * 1000)):
                raise TimeoutError(f"no static reply for {telescope} in {timeout_s} s")
            reply = req.recv_multipart()
        finally:
            req.close(linger=0)
        if reply[0][:4] == b"PRXE":
            (version,) = struct.unpack_from("<H", reply[0], 4)
            assert version == 1 and len(reply) == 1
            raise LookupError(reply[0][6:].decode("utf-8"))
        assert len(reply) == 3, f"static reply of {len(reply)} frames"
        header = reply[0]
        magic, version, tid, delay, pitch, rate, n_arrays, units_len = STATIC_FIXED.unpack_from(header)
        assert (magic, version, n_arrays) == (b"PRXS", 1, 2)
        (mask_d, im_d), end = descriptors(header, STATIC_FIXED.size, 2)
        assert end == 50 and len(header) == 50 + units_len  # "exactly 50 + L bytes"
        mask = array(reply[1], *mask_d)
        im = array(reply[2], *im_d)
        assert mask_d[0] == np.dtype("u1") and im_d[0] == np.dtype("<f8")
        assert set(np.unique(mask)) <= {0, 1} and im.shape[0] == 2 * int(mask.sum())
        return Static(tid, delay, pitch, rate, header[50:].decode("utf-8"), mask.astype(bool), im)

    # ---------------------------------------------------------------- sections 1 and 7

    def receive(self, timeout_s: float = 2.0) -> AOFrame | FTMessage | None:
        """The next AO frame or FT message, or None after the timeout."""
        if not self.sub.poll(int(timeout_s * 1000)):
            return None
        parts = self.sub.recv_multipart()
        if parts[0] == b"ft":  # exactly "ft": the prefix also matches longer topics
            return self._ft(parts)
        return self._ao(parts)

    @staticmethod
    def _ao(parts: list[bytes]) -> AOFrame:
        assert parts[0].startswith(b"ao/") and len(parts) == 4
        header = parts[1]
        magic, version, tid, counter, ts, n_arrays, flags = AO_FIXED.unpack_from(header)
        assert (magic, version, n_arrays, flags) == (b"PRXT", 1, 2, 0)
        (slopes_d, cmd_d), end = descriptors(header, AO_FIXED.size, 2)
        assert end == len(header) == 46 and len(slopes_d[1]) == 3 and len(cmd_d[1]) == 1
        slopes = array(parts[2], *slopes_d)
        assert slopes.shape[0] == 2 and slopes.shape[1] == slopes.shape[2]
        return AOFrame(parts[0][3:].decode("ascii"), tid, counter, ts, slopes, array(parts[3], *cmd_d))

    @staticmethod
    def _ft(parts: list[bytes]) -> FTMessage:
        assert len(parts) == 2
        payload = parts[1]
        magic, version, n_baselines, counter, ts = FT_FIXED.unpack_from(payload)
        # PRXF: the OPDs; PRXL: the OPDs, then one lock flag (0 or 1) per baseline.
        flags = {b"PRXF": 0, b"PRXL": 1}[magic]
        assert version == 1 and len(payload) == 24 + (8 + flags) * n_baselines
        opd = np.frombuffer(payload, dtype="<f8", offset=24, count=n_baselines)
        locks = np.frombuffer(payload, dtype="u1", offset=24 + 8 * n_baselines)
        assert np.all(np.isfinite(opd)) and counter >= 0 and np.all(locks <= 1)
        return FTMessage(counter, ts, opd)

    # ---------------------------------------------------------------- sections 3 and 4

    def command(self, line: int, setpoint_nm: int, command: int = TRACK) -> int:
        """Publish one PRXA command on ``dl/<line>``; its sequence."""
        self.sequence = (self.sequence + 1) % 2**32
        payload = COMMAND.pack(b"PRXA", 1, line, self.sequence, time.time_ns(), int(setpoint_nm), command)
        self.cmd.send_multipart([f"dl/{line}".encode("ascii"), payload])
        return self.sequence

    def statuses(self, timeout_s: float, count: int | None = None) -> list[Status]:
        """PRXD statuses: ``count`` of them within ``timeout_s``, or (None) all that come in it."""
        out: list[Status] = []
        deadline = time.monotonic() + timeout_s
        while count is None or len(out) < count:
            left = deadline - time.monotonic()
            if left <= 0 or not self.status.poll(max(1, int(left * 1000))):
                break
            topic, payload = self.status.recv_multipart()
            magic, version, line, seq, ts, pos, faults = STATUS.unpack(payload)
            assert (magic, version) == (b"PRXD", 1) and topic == f"dls/{line}".encode("ascii")
            assert faults >> 8 == 0  # bits 8-15 reserved
            out.append(Status(line, seq, ts, pos, faults))
        return out


# ---------------------------------------------------------------- section 5: CAN


def crc8(data: bytes) -> int:
    """CRC-8/SAE-J1850: poly 0x1D, init 0xFF, no reflection, final XOR 0xFF."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def with_crc(frame_id: int, body: bytes) -> bytes:
    """``body`` + the checksum over the id as two bytes little-endian, then the body."""
    return body + bytes([crc8(bytes([frame_id & 0xFF, frame_id >> 8]) + body)])


def can_setpoint(line: int, setpoint_nm: int, sequence: int, command: int = TRACK) -> can.Message:
    """``DL<l>_Setpoint``: Setpoint_nm (0, 40, signed), Sequence (40, 8), Command (48, 4)."""
    if not -(2**39) <= setpoint_nm < 2**39:
        raise ValueError(f"setpoint {setpoint_nm} nm outside 40-bit signed")
    frame_id = 0x200 + line
    body = (setpoint_nm & (2**40 - 1)).to_bytes(5, "little") + bytes([sequence & 0xFF, command & 0x0F])
    return can.Message(arbitration_id=frame_id, data=with_crc(frame_id, body), is_extended_id=False)


def can_heartbeat(line: int, counter: int, state: int) -> can.Message:
    """``DL<l>_Heartbeat``: Counter (0, 8), State (8, 8), Checksum (16, 8); DLC 3."""
    frame_id = 0x700 + line
    return can.Message(arbitration_id=frame_id, data=with_crc(frame_id, bytes([counter & 0xFF, state])),
                       is_extended_id=False)


def read_can_status(message: can.Message) -> Status:
    """``DL<l>_Status`` (0x280 + l): Position_nm (0, 40, signed), SequenceEcho (40, 8), faults (48-55)."""
    frame_id, data = message.arbitration_id, bytes(message.data)
    assert 0x280 <= frame_id <= 0x287 and not message.is_extended_id and len(data) == 8
    assert data[7] == crc8(bytes([frame_id & 0xFF, frame_id >> 8]) + data[:7]), "status checksum"
    raw = int.from_bytes(data[:5], "little")
    position = raw - 2**40 if raw >= 2**39 else raw
    return Status(frame_id - 0x280, data[5], 0, position, data[6])


# ============================================================================ the test half

from drivers.zmq_security import LinkSecurity  # noqa: E402
from hil_sim.nodes.delay_line_node_can import CanDelayLineNode  # noqa: E402
from hil_sim.nodes.delay_line_node_zmq import ZmqDelayLineNode  # noqa: E402
from hil_sim.plant import HILPlant  # noqa: E402
from hil_sim.nodes.rtc_emulator import EmulatedRTC  # noqa: E402
from hil_sim.config import load_plant_config  # noqa: E402

LOOPBACK = "tcp://127.0.0.1:*"
DBC = Path(__file__).resolve().parents[2] / "config" / "prex_actuator.dbc"  # named by the doc
EPOCH_NS = 1_700_000_000_000_000_000
PLAIN = LinkSecurity(curve=False, allow_plain=True)


@pytest.fixture(scope="module")
def plant():
    config = load_plant_config(None, overrides={
        "simulation.duration_s": 0.1,
        "array.telescopes": [{"name": "U1", "x_m": 0.0, "y_m": 0.0},
                             {"name": "U2", "x_m": 47.0, "y_m": 10.0},
                             {"name": "U3", "x_m": 80.0, "y_m": 60.0}],
    })
    return HILPlant(config, seed=7)


@pytest.fixture
def zmq_node():
    node = ZmqDelayLineNode([0, 1], LOOPBACK, LOOPBACK, context=zmq.Context.instance(), watchdog_s=10.0)
    yield node
    node.close()


@pytest.fixture
def rtc(plant):
    rtc = EmulatedRTC.from_plant(plant, telemetry_endpoint=LOOPBACK, static_endpoint=LOOPBACK, security=PLAIN)
    rtc.start_static_server()
    yield rtc
    rtc.close()


@pytest.fixture
def client(rtc, zmq_node):
    c = DocClient(*rtc.endpoints, zmq_node.command_endpoint, zmq_node.status_endpoint)
    yield c
    c.close()


def targets_nm(node) -> np.ndarray:
    """Where the node drives its lines, nm (the emulator's truth, to compare with the commands)."""
    return np.round(node.targets_m * 1e9).astype(np.int64)


def exchange(client: DocClient, node, now_s: float, *commands: tuple) -> list[Status]:
    """Lock-step: the client sends, the node polls (and answers each), the client reads."""
    for c in commands:
        client.command(*c)
    got = 0
    while got < len(commands):  # a node poll may pick up only part of a burst
        n = node.poll(now_s, timeout_s=1.0)
        assert n, f"node received {got} of {len(commands)} commands"
        got += n
    # One answer per commanded line; a periodic status (every 100 ms of node time) of
    # another line may come too and is left out.
    lines = {c[0] for c in commands}
    answers: dict[int, Status] = {}
    deadline = time.monotonic() + 10.0  # generous: it returns once every line answered
    while set(answers) != lines and time.monotonic() < deadline:
        for status in client.statuses(0.05, count=1):
            if status.line in lines:
                answers[status.line] = status
    return [answers[line] for line in sorted(answers)]


def test_client_gets_static_data_and_the_plant_s_stream(plant, rtc, client):
    for i, name in enumerate(plant.names):
        s = client.fetch_static(name)
        assert (s.telescope_id, s.slope_units, s.loop_delay_frames) == (i + 1, "rad", plant.config.ao.loop_delay_frames)
        assert (s.subap_pitch_m, s.frame_rate_hz) == (plant.pupil.pitch_m, plant.config.ao.frame_rate_hz)
        np.testing.assert_array_equal(s.subap_mask, plant.subap_mask)
        np.testing.assert_array_equal(s.interaction_matrix, plant.interaction_matrix)
    with pytest.raises(LookupError, match="unknown telescope"):
        client.fetch_static("U9")
    assert rtc.static_requests["unknown telescope"] == 1

    mask = client.fetch_static("U1").subap_mask
    assert rtc.wait_for_subscribers(5.0) and rtc.wait_for_subscribers(5.0, topic=b"ft")
    ao_seen, ft_seen, n_ao, n_ft = 0, 0, 0, 0
    last_counter: dict[str, int] = {}
    for _ in range(plant.n_ticks):
        step = plant.step()
        rtc.publish_step(step, EPOCH_NS)
        n_ao, n_ft = n_ao + len(step.ao_frames), n_ft + len(step.fringe_measurements)
        for _ in range(len(step.ao_frames) + len(step.fringe_measurements)):
            msg = client.receive(2.0)
            assert msg is not None, f"tick {step.tick}: message lost"
            if isinstance(msg, AOFrame):
                truth = {f.telescope: f for f in step.ao_frames}[msg.telescope]
                assert msg.telescope_id == plant.names.index(msg.telescope) + 1
                assert msg.frame_counter == truth.counter
                assert msg.frame_counter == last_counter.get(msg.telescope, msg.frame_counter - 1) + 1
                last_counter[msg.telescope] = msg.frame_counter
                assert msg.timestamp_ns == EPOCH_NS + round(truth.time_s * 1e9)
                assert msg.residual_slopes.dtype == np.float32  # the emulator's wire dtype
                np.testing.assert_array_equal(msg.residual_slopes, truth.residual_slopes.astype(np.float32))
                np.testing.assert_array_equal(msg.commands, truth.commands.astype(np.float32))
                # NaN exactly outside the static mask; A matches the IM's columns.
                assert np.array_equal(np.isnan(msg.residual_slopes[0]), ~mask)
                assert msg.commands.shape == (plant.interaction_matrix.shape[1],)
                ao_seen += 1
            else:
                truth = {m.index: m for m in step.fringe_measurements}[msg.counter]
                np.testing.assert_array_equal(msg.opd_m, truth.opd_m)
                assert msg.opd_m.shape == (3,)  # U1U2, U1U3, U2U3
                end_s = truth.time_s + 0.5 / plant.config.fringe_tracker.rate_hz  # the centroid + half an exposure
                assert msg.timestamp_ns == EPOCH_NS + round(end_s * 1e9)
                ft_seen += 1
    assert client.receive(0.05) is None  # nothing more than was published
    assert ao_seen == n_ao > 0 and ft_seen == n_ft > 0


def test_client_commands_the_zmq_node_track_hold_safe_and_reset(zmq_node, client):
    node, t = zmq_node, 0.0
    assert zmq_node.wait_ready(5.0)  # the node's status PUB sees the client's SUB
    # Section 8 handshake: hold until each line echoes (the first commands may be lost
    # while the node's subscription travels to the client's PUB).
    echoed: dict[int, int] = {}
    for _ in range(200):
        t += 0.002
        seqs = {line: client.command(line, 0, HOLD) for line in (0, 1)}
        node.poll(t, timeout_s=0.01)
        for s in client.statuses(0.02):
            if s.sequence == seqs[s.line]:
                echoed[s.line] = s.sequence
        if len(echoed) == 2:
            break
    assert set(echoed) == {0, 1}, f"no echo from lines {set((0, 1)) - set(echoed)}"
    assert all(node.nodes[line].mode == "hold" for line in (0, 1))

    # Track: the node's targets follow the commanded nm; statuses echo the sequences.
    rng = np.random.default_rng(3)
    for _ in range(20):
        t += 0.002
        nm = rng.integers(-5_000_000, 5_000_000, size=2)
        statuses = exchange(client, node, t, (0, int(nm[0])), (1, int(nm[1])))
        np.testing.assert_array_equal(targets_nm(node), nm)
        by_line = {s.line: s for s in statuses}
        assert set(by_line) == {0, 1}
        for line in (0, 1):
            assert by_line[line].position_nm == nm[line]
            assert by_line[line].sequence == client.sequence - 1 + line
            assert not by_line[line].faults & F_HOLD
    tracked = node.targets_m.copy()

    # Hold: the setpoint in a hold command is not applied; F_Hold is reported.
    (s,) = exchange(client, node, t + 0.002, (0, 123_456, HOLD))
    assert node.nodes[0].mode == "hold" and node.targets_m[0] == tracked[0]
    assert s.faults & F_HOLD and s.sequence == client.sequence
    t += 0.004
    (s,) = exchange(client, node, t, (0, 7_000))
    assert node.nodes[0].mode == "track" and targets_nm(node)[0] == 7_000  # hold is left by 0

    # Safe: setpoints are ignored, still echoed; a hold is the fault reset, then 0 tracks.
    t += 0.002
    exchange(client, node, t, (1, 0, SAFE))
    assert node.nodes[1].mode == "safe"
    t += 0.002
    (s,) = exchange(client, node, t, (1, 999_000))
    assert node.nodes[1].mode == "safe" and node.targets_m[1] == tracked[1]
    assert s.sequence == client.sequence and s.faults & F_HOLD and s.position_nm == round(tracked[1] * 1e9)
    assert node.nodes[1].counts["ignored (safe)"] == 1
    t += 0.002
    exchange(client, node, t, (1, 0, HOLD))
    assert node.nodes[1].mode == "hold"
    t += 0.002
    (s,) = exchange(client, node, t, (1, -42_000))
    assert node.nodes[1].mode == "track" and targets_nm(node)[1] == -42_000
    assert s.position_nm == -42_000 and not s.faults & F_HOLD

    # A command for a line this node does not serve, and one with a bad magic, are counted.
    before = node.ledger.received
    client.command(5, 1_000)
    client.cmd.send_multipart([b"dl/0", b"XXXX" + COMMAND.pack(b"PRXA", 1, 0, 0, 0, 0, 0)[4:]])
    for _ in range(2):
        node.poll(t, timeout_s=1.0)
    assert node.ledger.received == before + 2
    assert node.ledger.dropped["other line"] == 1 and node.ledger.dropped["bad magic"] == 1
    assert node.ledger.is_exact()


@pytest.fixture
def can_pair():
    channel = f"prex-doc-client-{uuid.uuid4().hex}"
    client_bus = can.Bus(interface="virtual", channel=channel)
    node_bus = can.Bus(interface="virtual", channel=channel)
    node = CanDelayLineNode([0, 3], bus=node_bus, watchdog_s=0.05)
    yield client_bus, node
    node.close()
    node_bus.shutdown()
    client_bus.shutdown()


def can_exchange(bus: can.BusABC, node: CanDelayLineNode, now_s: float, *frames: can.Message) -> list[Status]:
    """Lock-step on the bus: the client sends, the node polls, the client reads the statuses."""
    for frame in frames:
        bus.send(frame)
    got = 0
    while got < len(frames):
        n = node.poll(now_s, timeout_s=1.0)
        assert n, f"node received {got} of {len(frames)} frames"
        got += n
    out = []
    while (msg := bus.recv(timeout=0.01)) is not None:  # the virtual bus delivers at once
        out.append(read_can_status(msg))
    # The node clock stays below the 100 ms status period here: only answers come back.
    assert now_s < 0.1
    return out


def test_client_s_own_checksum_has_the_documented_check_value():
    assert crc8(b"123456789") == 0x4B


def test_client_packs_the_documented_layout_that_the_dbc_holds():
    """The doc's bit table and the normative DBC agree (cantools reads the DBC only)."""
    import cantools

    db = cantools.database.load_file(str(DBC))
    msg = db.get_message_by_name("DL3_Setpoint")
    frame = can_setpoint(3, -123_456_789_012, 0xA7, HOLD)
    assert frame.arbitration_id == msg.frame_id and len(frame.data) == msg.length
    values = msg.decode(bytes(frame.data), decode_choices=False)
    assert (values["Setpoint_nm"], values["Sequence"], values["Command"]) == (-123_456_789_012, 0xA7, HOLD)
    assert values["Checksum"] == frame.data[7]


def test_client_commands_the_can_node(can_pair):
    bus, node = can_pair
    t = 0.0
    # Sequences start anywhere and wrap at 256 on CAN: 250 .. 265.
    rng = np.random.default_rng(11)
    for k in range(250, 266):
        t += 0.002
        nm = rng.integers(-29_000_000_000, 29_000_000_000, size=2)  # within the node's +-30 m
        statuses = can_exchange(bus, node, t, can_setpoint(0, int(nm[0]), k), can_setpoint(3, int(nm[1]), k))
        np.testing.assert_array_equal(targets_nm(node), nm)
        by_line = {s.line: s for s in statuses}
        assert set(by_line) == {0, 3}
        for i, line in enumerate((0, 3)):
            assert by_line[line].sequence == k % 256 and by_line[line].position_nm == nm[i]
            assert not by_line[line].faults & (F_SEQUENCE | F_HOLD | F_CHECKSUM)
    assert node.ledger.dropped == {}

    # A wrong checksum: discarded, counted, the target stays; F_Checksum at that line.
    held = targets_nm(node)
    bad = can_setpoint(0, 5_000, 10)
    bad.data[7] ^= 0x01
    t += 0.002
    assert can_exchange(bus, node, t, bad) == []  # F_Checksum goes out with the next status
    assert node.ledger.dropped["checksum"] == 1
    # The same setpoint under line 3's id fails too: the id is in the checksum.
    moved = can.Message(arbitration_id=0x203, data=can_setpoint(0, 5_000, 10).data, is_extended_id=False)
    t += 0.002
    assert can_exchange(bus, node, t, moved) == []
    assert node.ledger.dropped["checksum"] == 2
    np.testing.assert_array_equal(targets_nm(node), held)
    seq = 266
    t += 0.002
    statuses = can_exchange(bus, node, t, *(can_setpoint(line, int(held[i]), seq) for i, line in enumerate((0, 3))))
    assert {s.line: s.position_nm for s in statuses} == {0: held[0], 3: held[1]}
    assert all(s.faults & F_CHECKSUM for s in statuses)
    # A sequence already applied is never re-applied (266 = 10 mod 256 was the last).
    t += 0.002
    assert can_exchange(bus, node, t, can_setpoint(0, 1, seq)) == []
    assert node.nodes[0].counts["stale"] == 1 and targets_nm(node)[0] == held[0]

    # Hold, safe, fault reset (hold), then track again.
    t += 0.002
    (s,) = can_exchange(bus, node, t, can_setpoint(0, 1_000, seq + 1, HOLD))
    assert node.nodes[0].mode == "hold" and s.faults & F_HOLD and s.sequence == (seq + 1) % 256
    assert s.faults & F_SEQUENCE  # the stale frame is reported with the next status
    t += 0.002
    can_exchange(bus, node, t, can_setpoint(0, 0, seq + 2, SAFE))
    t += 0.002
    (s,) = can_exchange(bus, node, t, can_setpoint(0, 2_000, seq + 3))
    assert node.nodes[0].mode == "safe" and targets_nm(node)[0] == held[0] and s.sequence == (seq + 3) % 256
    t += 0.002
    can_exchange(bus, node, t, can_setpoint(0, 0, seq + 4, HOLD))
    assert node.nodes[0].mode == "hold"
    t += 0.002
    (s,) = can_exchange(bus, node, t, can_setpoint(0, -3_000, seq + 5))
    assert node.nodes[0].mode == "track" and s.position_nm == -3_000 and not s.faults & F_HOLD

    # A heartbeat with State 1 (hold) makes a tracking line hold.
    t += 0.002
    can_exchange(bus, node, t, can_heartbeat(3, 0, 1))
    assert node.nodes[3].mode == "hold"
    assert node.ledger.is_exact() and node.ledger.used == 2 * 17 + 1 + 5 + 1


def test_the_client_half_imports_nothing_of_the_project():
    """The client above is the document's: only the libraries docs/protocol.md allows."""
    import ast

    lines = Path(__file__).read_text(encoding="utf-8").splitlines()
    end = next(i for i, line in enumerate(lines) if line.startswith("# ===") and line.endswith(" the test half"))
    client_half = "\n".join(lines[:end])
    imported = set()
    for node in ast.walk(ast.parse(client_half)):
        if isinstance(node, ast.Import):
            imported |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            imported.add((node.module or "").split(".")[0])
    assert imported <= {"__future__", "struct", "time", "uuid", "dataclasses", "pathlib",
                        "can", "numpy", "pytest", "zmq"}, imported
    assert imported.isdisjoint({"prex_ctrl", "drivers", "hil_sim", "config"})
