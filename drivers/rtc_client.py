"""The controller's link to the AO real-time computer: telemetry in, static data on request.

`RTCClient` connects to what the RTC binds (docs/protocol.md): a PUB of AO frames
(``ao/<telescope>``, section 1), fringe-tracker measurements (``ft``, section 7) and, when
asked for, the mirrors' accelerometer samples (``acc``), each on the same socket or on an
endpoint of its own, and a REP for the static data (section 2). The same
class talks to the real RTC and to `hil_sim.nodes.rtc_emulator.EmulatedRTC`; only the endpoints
and keys in the config differ.

`receive` assembles one `FrameSet` per AO frame counter, with the frame of every configured
telescope, and keeps the ledgers exact: for each telescope
``received == used + sum(dropped by reason)`` after every call. Stream rules:

- a frame is accepted if its counter is above the last accepted counter of its telescope;
  equal -> ``duplicate``, lower -> ``stale`` (reordered);
- except a restart of the RTC, which needs a consistent new stream: a lower counter with a
  later timestamp than the last accepted frame (a reordered frame is older), or one at
  least ``restart_frames`` below it, is a restart *candidate*; ``restart_confirm_frames``
  consecutive candidates (counter +1 each, timestamps not decreasing, no frame of the old
  stream between them) begin the new stream. The candidates before the last are dropped as
  ``stale`` (one replayed or stray frame never resets the controller); the last is
  accepted, the telescope's ``restarts`` counted, and the pending sets holding its frames
  of the old stream are dropped (``incomplete set``); the next completed set carries
  ``restarted=True``;
- a set completes when every telescope has its counter; then every pending set with a
  lower counter can never complete and its frames are dropped as ``incomplete set``;
- at most ``max_pending_sets`` sets wait; the oldest is dropped (``incomplete set``)
  beyond that, so a dead telescope cannot grow memory.

Every frame that decodes is then checked against its telescope's static data
(`drivers.wire.frame_check.StaticFrameCheck`, set by `fetch_static`): another grid, another
number of commands, numbers outside the mask, infinite or out-of-range values are dropped
under their own reason before any stream rule, so nothing reaches the pipeline that it
cannot use. NaN in a valid subaperture is "no measurement" and passes.

A frame counts as ``used`` once accepted; it stays used when its set is delivered and moves
to dropped if its set is abandoned. Frames waiting in a pending set are in ``used``.

Residual slopes are delivered in m/m: the client converts them on receipt (docs/protocol.md
section 2) with the factor of the unit the telescope's static data declares
(`drivers.slope_units`), learnt by `fetch_static`. Slopes in pixels need the WFS pixel
scale, which the static data does not carry: it is the ``pixel_scale_arcsec`` argument.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import zmq

from drivers.wire.accelerometer import ACC_TOPIC, AccelerometerSample, decode_accelerometer_sample
from drivers.wire.fringe import (
    FT_TOPIC,
    FringeWireMeasurement,
    decode_fringe_measurement,
)
from drivers.wire.ao import (
    AOFrameDecoder,
    AOWireFrame,
    StaticData,
    WireError,
    decode_static_reply,
    encode_static_request,
)
from drivers.slope_units import slope_unit_factor
from drivers.wire.frame_check import DEFAULT_MAX_SLOPE_RAD, StaticFrameCheck
from drivers.wire.ledger import MessageLedger
from drivers.zmq_security import LinkSecurity, secure_client

__all__ = ["RTCClient", "RTCLinkError", "FrameSet", "OTHER_TOPICS", "FRINGE_TRACKER", "ACCELEROMETERS"]

#: Ledger keys besides the telescopes; a space cannot occur in a telescope name (topic rule).
OTHER_TOPICS = "other topics"
FRINGE_TRACKER = "fringe tracker"
ACCELEROMETERS = "accelerometers"

_AO_PREFIX = b"ao/"
# Plain ints: flag arithmetic on pyzmq's IntFlag constants runs in Python, per message.
_NOBLOCK = int(zmq.NOBLOCK)
_EVENTS = int(zmq.EVENTS)
_POLLIN = int(zmq.POLLIN)


class RTCLinkError(ConnectionError):
    """The RTC did not answer, or answered with an error, naming endpoint and telescope."""


@dataclass(frozen=True)
class FrameSet:
    """The AO frames of every telescope for one frame counter.

    Attributes
    ----------
    frame_counter : int
        The common AO frame counter.
    frames : dict of str to AOWireFrame
        One frame per configured telescope, in configuration order, residual slopes in
        m/m. The arrays are read-only views on the received ZeroMQ buffers (no copy;
        slopes sent in another unit than rad are a converted copy); numpy keeps those
        buffers alive, so they stay valid as long as they are referenced.
    timestamp_ns : int
        The latest of the frames' timestamps, ns.
    restarted : bool
        The first set completed since a telescope's stream restarted (an RTC restart: the
        counter began again); its counter is not comparable with the sets before it.
    """

    frame_counter: int
    frames: dict[str, AOWireFrame]
    timestamp_ns: int
    restarted: bool = False


class RTCClient:
    """Receiver of AO telemetry, FT measurements and accelerometer samples, and static-data client.

    Parameters
    ----------
    telemetry_endpoint : str
        The RTC's telemetry PUB, e.g. ``"tcp://rtc:5555"``.
    static_endpoint : str
        The RTC's static-data REP.
    telescopes : sequence of str
        Configured telescope names (topics ``ao/<name>``), in config order.
    security : LinkSecurity
        Client side: with ``curve``, ``client_secret_key_file`` and
        ``server_public_key_file``.
    context : zmq.Context, optional
        Shared context; by default the client makes and terminates its own.
    stall_timeout_s : float, default 0.1
        `stalled` is True when no complete frame set arrived for longer than this, s.
    request_timeout_s : float, default 1.0
        Wait for one static-data reply, s.
    request_retries : int, default 3
        Static-data attempts before `fetch_static` gives up.
    fringe_endpoint : str, optional
        A separate PUB of FT measurements; by default they come on the telemetry socket.
    accelerometers : bool, default False
        Subscribe to the accelerometer samples (topic ``acc``) too.
    accelerometer_endpoint : str, optional
        A separate PUB of accelerometer samples; by default they come on the telemetry socket.
    max_pending_sets : int, default 64
        Incomplete sets kept waiting for their last frames.
    receive_queue_messages : int, default 20000
        Messages ZeroMQ queues on the receiving side before it drops (the SUB's ``RCVHWM``;
        ZeroMQ's default is 1000): 5 s of 4 telescopes at 1 kHz, ~20 MB at most of 40x40
        frames. P-REx integrates every frame's increment, so a controller that was held up
        (a descheduled process) works off its backlog rather than losing frames, which
        would show as ``gaps``.
    restart_frames : int, default 1000
        A counter this far or further below the last accepted one of its telescope is an
        RTC restart whatever its timestamp: ZeroMQ never reorders that far (1 s at 1 kHz),
        and an RTC whose clock is not UTC (an emulator on simulated time) still restarts.
    restart_confirm_frames : int, default 5
        Consecutive frames of a new stream that make an RTC restart (module docstring).
    pixel_scale_arcsec : float, optional
        WFS detector pixel scale, arcsec per pixel: needed only if the RTC's static data
        declares slopes in pixels (`fetch_static` raises `RTCLinkError` without it).
    max_slope_rad : float, default `DEFAULT_MAX_SLOPE_RAD`
        Largest accepted ``|slope|`` in a valid subaperture, m/m; beyond: ``out of range``.
    max_command : float, optional
        Largest accepted ``|DM command|``; None: any finite value.

    Attributes
    ----------
    ledgers : dict of str to MessageLedger
        One per telescope, plus `OTHER_TOPICS` (messages with a bad or unknown topic,
        ``unknown telescope`` for ``ao/<name>`` with a name not configured) and
        `FRINGE_TRACKER` (FT messages; ``shape mismatch`` also for a number of OPDs other
        than the configured number of baselines) and, with ``accelerometers``,
        `ACCELEROMETERS` (``shape mismatch`` also for a number of samples other than the
        configured number of telescopes; ``duplicate`` and ``stale`` by sample counter).
    gaps : dict of str to int
        Frame counters skipped per telescope: the sum of ``counter - last - 1`` over
        accepted frames (counted from the first frame; reordered frames show as a gap
        and then as ``stale``).
    restarts : dict of str to int
        Stream restarts per telescope (see the module docstring).

    Notes
    -----
    Not thread-safe: one thread calls `receive` and `fetch_static` (ZeroMQ sockets may not
    be shared between threads).
    """

    def __init__(
        self,
        telemetry_endpoint: str,
        static_endpoint: str,
        telescopes: Sequence[str],
        *,
        security: LinkSecurity,
        context: zmq.Context | None = None,
        stall_timeout_s: float = 0.1,
        request_timeout_s: float = 1.0,
        request_retries: int = 3,
        fringe_endpoint: str | None = None,
        accelerometers: bool = False,
        accelerometer_endpoint: str | None = None,
        max_pending_sets: int = 64,
        receive_queue_messages: int = 20_000,
        restart_frames: int = 1000,
        restart_confirm_frames: int = 5,
        pixel_scale_arcsec: float | None = None,
        max_slope_rad: float = DEFAULT_MAX_SLOPE_RAD,
        max_command: float | None = None,
    ) -> None:
        names = list(telescopes)
        if not names:
            raise ValueError("telescopes: at least one telescope is needed")
        if len(set(names)) != len(names):
            raise ValueError(f"telescopes: duplicate names in {names}")
        for name in names:
            raw = name.encode("ascii", "replace")
            if not raw or not all(0x21 <= b <= 0x7E for b in raw):
                raise ValueError(f"telescope name {name!r} must be non-empty printable ASCII without spaces")
        for label, value in (("stall_timeout_s", stall_timeout_s), ("request_timeout_s", request_timeout_s)):
            if not value > 0:
                raise ValueError(f"{label} must be > 0 s, got {value!r}")
        if int(request_retries) < 1:
            raise ValueError(f"request_retries must be >= 1, got {request_retries!r}")
        if int(max_pending_sets) < 1:
            raise ValueError(f"max_pending_sets must be >= 1, got {max_pending_sets!r}")
        if isinstance(receive_queue_messages, bool) or int(receive_queue_messages) < 1:
            raise ValueError(f"receive_queue_messages must be >= 1, got {receive_queue_messages!r}")
        self.receive_queue_messages = int(receive_queue_messages)
        if isinstance(restart_frames, bool) or int(restart_frames) < 2:
            raise ValueError(f"restart_frames must be >= 2 frames, got {restart_frames!r}")
        self.restart_frames = int(restart_frames)
        if isinstance(restart_confirm_frames, bool) or int(restart_confirm_frames) < 1:
            raise ValueError(f"restart_confirm_frames must be >= 1 frame, got {restart_confirm_frames!r}")
        self.restart_confirm_frames = int(restart_confirm_frames)
        if not max_slope_rad > 0:
            raise ValueError(f"max_slope_rad must be > 0 m/m, got {max_slope_rad!r}")
        if max_command is not None and not max_command > 0:
            raise ValueError(f"max_command must be > 0, got {max_command!r}")
        self.max_slope_rad = float(max_slope_rad)
        self.max_command = None if max_command is None else float(max_command)
        self.pixel_scale_arcsec = pixel_scale_arcsec
        self.telescopes = tuple(names)
        #: Baselines of the FT messages: the pairs (i < j) of the telescopes.
        self.n_baselines = len(names) * (len(names) - 1) // 2
        self.telemetry_endpoint = telemetry_endpoint
        self.static_endpoint = static_endpoint
        self.fringe_endpoint = fringe_endpoint
        if accelerometer_endpoint is not None and not accelerometers:
            raise ValueError("accelerometer_endpoint is given but accelerometers is False")
        self.accelerometers = bool(accelerometers)
        self.accelerometer_endpoint = accelerometer_endpoint
        self.security = security
        self.stall_timeout_s = float(stall_timeout_s)
        self.request_timeout_s = float(request_timeout_s)
        self.request_retries = int(request_retries)
        self.max_pending_sets = int(max_pending_sets)

        # Each telescope's ledger decodes with its own stream decoder (it remembers the
        # stream's layout); the other two count messages decoded here.
        self.ledgers: dict[str, MessageLedger] = {name: MessageLedger(AOFrameDecoder().decode) for name in names}
        self.ledgers[OTHER_TOPICS] = MessageLedger()
        self.ledgers[FRINGE_TRACKER] = MessageLedger()
        if self.accelerometers:
            self.ledgers[ACCELEROMETERS] = MessageLedger()
        self.gaps: dict[str, int] = {name: 0 for name in names}
        # Factor of each telescope's slopes to m/m, from its static data (1 until fetched).
        self._slope_factor: dict[str, float] = {name: 1.0 for name in names}
        self._by_topic = {_AO_PREFIX + name.encode("ascii"): name for name in names}
        self._last: dict[str, int | None] = {name: None for name in names}
        self._last_ns: dict[str, int] = {name: 0 for name in names}
        self.restarts: dict[str, int] = {name: 0 for name in names}
        # Restart candidates per telescope: (counter, timestamp_ns, how many in a row).
        self._candidate: dict[str, tuple[int, int, int] | None] = {name: None for name in names}
        # Each telescope's frame check, from its static data (None until fetched).
        self._checks: dict[str, StaticFrameCheck | None] = {name: None for name in names}
        self._restarted = False  # a restart not yet reported by a completed set
        # FT exposures are counted like AO frames: a duplicate applied twice would double a
        # woofer step, a reordered one would apply an old error.
        # The counted vector streams (FT measurements, accelerometer samples): last counter and gaps.
        self._last_counter: dict[str, int | None] = {FRINGE_TRACKER: None, ACCELEROMETERS: None}
        self._gaps = {FRINGE_TRACKER: 0, ACCELEROMETERS: 0}
        self._pending: dict[int, dict[str, AOWireFrame]] = {}
        self._sets_completed = 0
        self._sets_incomplete = 0
        self._last_set_s: float | None = None

        self._own_context = context is None
        self._ctx = zmq.Context() if context is None else context
        self._req: zmq.Socket | None = None
        self._subs: list[zmq.Socket] = []
        try:
            acc_here = self.accelerometers and accelerometer_endpoint is None
            telemetry = self._sub(telemetry_endpoint, [_AO_PREFIX] + ([] if fringe_endpoint else [FT_TOPIC])
                                  + ([ACC_TOPIC] if acc_here else []))
            self._subs.append(telemetry)
            if fringe_endpoint is not None:
                self._subs.append(self._sub(fringe_endpoint, [FT_TOPIC]))
            if accelerometer_endpoint is not None:
                self._subs.append(self._sub(accelerometer_endpoint, [ACC_TOPIC]))
        except BaseException:
            self.close()
            raise
        self._next_sub = 0  # the socket `receive` reads first
        self._poller = zmq.Poller()
        for s in self._subs:
            self._poller.register(s, zmq.POLLIN)

    # ------------------------------------------------------------------ telemetry

    def receive(self, timeout_s: float) -> FrameSet | FringeWireMeasurement | AccelerometerSample | None:
        """The next complete frame set, FT measurement or accelerometer sample, waiting up to ``timeout_s``.

        Every message read is counted in a ledger; malformed messages are dropped by
        reason and never raise.

        Parameters
        ----------
        timeout_s : float
            Longest wait, s (0 = only what is already queued).

        Returns
        -------
        FrameSet, FringeWireMeasurement, AccelerometerSample or None
            None if nothing completed within the timeout.
        """
        deadline = time.monotonic() + max(0.0, float(timeout_s))
        subs = self._subs
        while True:
            # Drain what is queued before sleeping in poll: reading the EVENTS option costs
            # far less than a poll system call per message at 4 kHz. The sockets take turns
            # (the next call starts after the one that gave a result): a backlog on one
            # (the telemetry) must not starve another (FT, accelerometers).
            for k in range(len(subs)):
                i = (self._next_sub + k) % len(subs)
                sock = subs[i]
                while sock.getsockopt(_EVENTS) & _POLLIN:
                    result = self._handle(self._recv_internal(sock))
                    if result is not None:
                        self._next_sub = (i + 1) % len(subs)
                        return result
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            self._poller.poll(max(1, int(remaining * 1000 + 0.999)))

    @property
    def stalled(self) -> bool:
        """True when no complete frame set arrived for more than ``stall_timeout_s``.

        Wall clock (`time.monotonic`). False before the first set (the link is starting,
        not stalled). A set counts, not a single frame: P-REx needs every telescope, so one
        silent telescope stalls the tweeter.
        """
        return self._last_set_s is not None and time.monotonic() - self._last_set_s > self.stall_timeout_s

    @property
    def pending_sets(self) -> int:
        """Incomplete sets waiting for frames."""
        return len(self._pending)

    def counters(self) -> dict[str, Any]:
        """JSON-ready counters for the controller status message (docs/protocol.md section 6).

        Returns
        -------
        dict
            Per telescope ``{"received", "used", "dropped": {reason: n}, "gaps", "restarts"}``; the same
            (without gaps) under `OTHER_TOPICS`, with gaps under `FRINGE_TRACKER` (and
            `ACCELEROMETERS` when subscribed); and ``"frame sets"``:
            ``{"completed", "incomplete", "pending"}``.
        """
        out: dict[str, Any] = {}
        for name in self.telescopes:
            out[name] = {**self.ledgers[name].as_dict(), "gaps": self.gaps[name], "restarts": self.restarts[name]}
        out[OTHER_TOPICS] = self.ledgers[OTHER_TOPICS].as_dict()
        out[FRINGE_TRACKER] = {**self.ledgers[FRINGE_TRACKER].as_dict(), "gaps": self._gaps[FRINGE_TRACKER]}
        if self.accelerometers:
            out[ACCELEROMETERS] = {**self.ledgers[ACCELEROMETERS].as_dict(), "gaps": self._gaps[ACCELEROMETERS]}
        out["frame sets"] = {
            "completed": self._sets_completed,
            "incomplete": self._sets_incomplete,
            "pending": len(self._pending),
        }
        return out

    # ------------------------------------------------------------------ static data

    def fetch_static(self, telescope: str) -> StaticData:
        """Request one telescope's static data (ZeroMQ "lazy pirate" REQ/REP).

        Each attempt waits ``request_timeout_s``; after a timeout the REQ socket is closed
        and a fresh one connected (a REQ that lost its reply cannot send again). Total wait
        at most ``request_retries * request_timeout_s``.

        Parameters
        ----------
        telescope : str
            A configured telescope name.

        Returns
        -------
        StaticData
            As the RTC sent it (interaction matrix and ``slope_units`` unchanged); from now
            on the telescope's residual slopes are converted from ``slope_units`` to m/m.

        Raises
        ------
        ValueError
            If the telescope is not configured.
        RTCLinkError
            After ``request_retries`` timeouts, on an error reply (with the RTC's reason),
            on a malformed reply, or for slope units that cannot be converted (unknown, or
            pixels without ``pixel_scale_arcsec``), naming the endpoint and the telescope.
        """
        if telescope not in self._last:
            raise ValueError(f"telescope {telescope!r} is not configured ({', '.join(self.telescopes)})")
        request = encode_static_request(telescope)
        for _attempt in range(self.request_retries):
            req = self._req_socket()
            req.send(request)
            if req.poll(int(self.request_timeout_s * 1000)):
                parts = req.recv_multipart(copy=False)
                try:
                    static = decode_static_reply(parts)
                except WireError as exc:
                    what = "error reply" if exc.reason == "error reply" else f"malformed reply ({exc.reason})"
                    raise RTCLinkError(
                        f"static data of {telescope!r} from {self.static_endpoint}: {what}: {exc.detail}"
                    ) from exc
                try:
                    self._slope_factor[telescope] = slope_unit_factor(static.slope_units, self.pixel_scale_arcsec)
                except ValueError as exc:
                    raise RTCLinkError(
                        f"static data of {telescope!r} from {self.static_endpoint}: slope units: {exc}"
                    ) from exc
                self._checks[telescope] = StaticFrameCheck.from_static(static, self.max_slope_rad, self.max_command)
                return static
            self._drop_req()
        raise RTCLinkError(
            f"static data of {telescope!r}: no reply from {self.static_endpoint} "
            f"after {self.request_retries} attempts of {self.request_timeout_s:g} s"
        )

    # ------------------------------------------------------------------ lifetime

    def close(self) -> None:
        """Close the sockets (and the context if the client made it). Idempotent."""
        self._drop_req()
        for s in self._subs:
            if not s.closed:
                s.close(linger=0)
        self._subs = []
        if self._own_context and not self._ctx.closed:
            self._ctx.term()

    def __enter__(self) -> RTCClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ private: transport

    def _sub(self, endpoint: str, topics: list[bytes]) -> zmq.Socket:
        s = self._ctx.socket(zmq.SUB)
        s.linger = 0
        try:
            s.rcvhwm = self.receive_queue_messages  # before connect: it sizes the pipe
            for topic in topics:
                s.subscribe(topic)
            secure_client(s, endpoint, self.security)
            s.connect(endpoint)
        except BaseException:
            s.close(linger=0)
            raise
        return s

    @staticmethod
    def _recv_internal(sock: zmq.Socket) -> list[zmq.Frame]:
        """One queued multipart message, without copying its buffers.

        ``recv_multipart`` asks the socket for ``RCVMORE`` after each part; a received
        ``zmq.Frame`` already carries it (``Frame.more``), which halves the cost. The parts of
        a message arrive together, so none of the later ``NOBLOCK`` receives can fail.
        """
        frame = sock.recv(_NOBLOCK, copy=False)
        parts = [frame]
        while frame.more:
            frame = sock.recv(_NOBLOCK, copy=False)
            parts.append(frame)
        return parts

    def _req_socket(self) -> zmq.Socket:
        if self._req is None:
            req = self._ctx.socket(zmq.REQ)
            req.linger = 0
            try:
                secure_client(req, self.static_endpoint, self.security)
                req.connect(self.static_endpoint)
            except BaseException:
                req.close(linger=0)
                raise
            self._req = req
        return self._req

    def _drop_req(self) -> None:
        if self._req is not None:
            self._req.close(linger=0)
            self._req = None

    # ------------------------------------------------------------------ private: stream logic

    def _handle(self, parts: list[zmq.Frame]) -> FrameSet | FringeWireMeasurement | AccelerometerSample | None:
        """Count one message in its ledger; a completed set, FT measurement or accelerometer sample, else None."""
        topic = parts[0].bytes if parts else b""
        name = self._by_topic.get(topic)
        if name is not None:
            frame = self.ledgers[name].decode(parts)
            if frame is None:
                return None
            factor = self._slope_factor[name]
            if factor != 1.0:  # m/m on the wire (rad) needs no copy
                frame = replace(frame, residual_slopes=frame.residual_slopes * factor)
            check = self._checks[name]
            if check is not None:
                reason = check.reason(frame.residual_slopes, frame.commands)
                if reason is not None:
                    self.ledgers[name].reject(reason)
                    return None
            return self._assemble(name, frame)
        if topic == FT_TOPIC:
            return self._fringe(parts)
        if topic == ACC_TOPIC and self.accelerometers:
            return self._accelerometer(parts)
        other = self.ledgers[OTHER_TOPICS]
        if not parts:
            other.drop("missing frames")
        elif topic.startswith(_AO_PREFIX) and len(topic) > len(_AO_PREFIX) and all(0x21 <= b <= 0x7E for b in topic[3:]):
            other.drop("unknown telescope")
        else:
            other.drop("bad topic")
        return None

    def _fringe(self, parts: list[zmq.Frame]) -> FringeWireMeasurement | None:
        return self._counted_vector(parts, decode_fringe_measurement, FRINGE_TRACKER, "opd_m", self.n_baselines)

    def _accelerometer(self, parts: list[zmq.Frame]) -> AccelerometerSample | None:
        return self._counted_vector(parts, decode_accelerometer_sample, ACCELEROMETERS, "acceleration_m_s2",
                                    len(self.telescopes))

    def _counted_vector(self, parts: list[zmq.Frame], decode: Callable[[list[zmq.Frame]], Any], stream: str,
                        values: str, size: int) -> Any:
        """One message of a counted vector stream (FT, accelerometers), or None if it is not used.

        Decode errors and a vector of the wrong ``size`` are dropped under their reason; a
        counter at or before the last used one is rejected (``duplicate``/``stale``); skipped
        counters count as gaps.
        """
        ledger = self.ledgers[stream]
        try:
            message = decode(parts)
        except WireError as exc:
            ledger.drop(exc.reason)
            return None
        if getattr(message, values).size != size:
            ledger.drop("shape mismatch")
            return None
        ledger.use()
        n, last = message.counter, self._last_counter[stream]
        if last is not None and n <= last:
            ledger.reject("duplicate" if n == last else "stale")
            return None
        if last is not None and n > last + 1:
            self._gaps[stream] += n - last - 1
        self._last_counter[stream] = n
        return message

    def _assemble(self, name: str, frame: AOWireFrame) -> FrameSet | None:
        n = frame.counter
        last = self._last[name]
        if last is not None and n <= last:
            if n == last or (frame.timestamp_ns <= self._last_ns[name] and n > last - self.restart_frames):
                self.ledgers[name].reject("duplicate" if n == last else "stale")
                return None
            if not self._confirms_restart(name, frame):
                self.ledgers[name].reject("stale")
                return None
            self._restart(name)
        else:
            self._candidate[name] = None  # the old stream goes on: a candidate stream was stray
            if last is not None and n > last + 1:
                self.gaps[name] += n - last - 1
        self._last[name] = n
        self._last_ns[name] = frame.timestamp_ns
        all_pending = self._pending
        pending = all_pending.get(n)
        if pending is None:
            pending = all_pending[n] = {}
        pending[name] = frame
        if len(pending) < len(self.telescopes):
            if len(all_pending) > self.max_pending_sets:
                self._abandon(min(all_pending))
            return None
        del all_pending[n]
        if all_pending:  # usually empty: every set completes in order
            for older in [c for c in all_pending if c < n]:
                self._abandon(older)
        self._sets_completed += 1
        self._last_set_s = time.monotonic()
        restarted, self._restarted = self._restarted, False
        frames = {}
        latest_ns = None
        for t in self.telescopes:  # configuration order, and the latest timestamp on the way
            f = frames[t] = pending[t]
            if latest_ns is None or f.timestamp_ns > latest_ns:
                latest_ns = f.timestamp_ns
        return FrameSet(n, frames, latest_ns, restarted)

    def _confirms_restart(self, name: str, frame: AOWireFrame) -> bool:
        """Count a restart candidate; True once ``restart_confirm_frames`` came in a row."""
        previous = self._candidate[name]
        if (previous is not None and frame.counter == previous[0] + 1
                and frame.timestamp_ns >= previous[1]):
            run = previous[2] + 1
        else:
            run = 1
        if run >= self.restart_confirm_frames:
            self._candidate[name] = None
            return True
        self._candidate[name] = (frame.counter, frame.timestamp_ns, run)
        return False

    def _restart(self, name: str) -> None:
        """``name``'s stream began again: its old frames can complete no set any more."""
        self.restarts[name] += 1
        self._restarted = True
        for counter in [c for c, pending in self._pending.items() if name in pending]:
            self._abandon(counter)

    def _abandon(self, counter: int) -> None:
        """Drop a set that can no longer complete; its frames go to ``incomplete set``."""
        for telescope in self._pending.pop(counter):
            self.ledgers[telescope].reject("incomplete set")
        self._sets_incomplete += 1
