"""An emulated AO real-time computer: the plant's telemetry on the prex-wire 1 sockets.

`EmulatedRTC` binds what a real RTC binds (docs/protocol.md, "Who binds"): an XPUB for the
AO telemetry (topics ``ao/<telescope>``) and fringe-tracker measurements (``ft``), and a REP
answering static-data requests. It also stands in for the mirrors' accelerometer system
(``acc``, :meth:`EmulatedRTC.publish_accelerometers`), on the telemetry socket or a PUB of
its own. The controller's `drivers.rtc_client.RTCClient` cannot tell
it from the real one except by its endpoints.

The telemetry socket is an XPUB rather than a PUB so that the emulator sees subscriptions
arrive (`wait_for_subscribers`): lock-step tests publish only once the subscriber is known,
which sidesteps ZeroMQ's slow-joiner loss.

What it does not model: the RTC's own timing (messages go out when the caller publishes),
send-side queue overflow policies other than ZeroMQ's (PUB drops at the high-water mark),
and the static data changing during a run (a restart with other static data is a new
emulator on the same endpoints). A restart (``restarts_at_s``) only starts the counter again:
the sockets stay bound.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import zmq

from drivers.wire.accelerometer import ACC_TOPIC, encode_accelerometer_sample
from drivers.wire.fringe import FT_TOPIC, encode_fringe_measurement
from drivers.wire.ao import (
    AOFrameEncoder,
    StaticData,
    WireError,
    decode_static_request,
    encode_ao_frame,
    encode_error_reply,
    encode_static_reply,
)
from drivers.zmq_parts import send_parts
from drivers.zmq_security import (
    LinkSecurity,
    authenticator_for,
    secure_server,
    start_authenticator,
)
from hil_sim.faults.messages import MessageFaults

__all__ = ["EmulatedRTC"]

_AO_PREFIX = b"ao/"
_STATIC_POLL_MS = 50  # static server thread: how often it checks for its stop request
#: Telemetry messages queued per subscriber before the PUB drops (``SNDHWM``; ZeroMQ default 1000).
SEND_QUEUE_MESSAGES = 20_000


class EmulatedRTC:
    """Stand-in for the AO RTC: publishes telemetry and serves static data over ZeroMQ.

    Parameters
    ----------
    static : mapping of str to StaticData
        Static data per telescope name; the names are the topics ``ao/<name>``.
    telemetry_endpoint : str
        Where the XPUB binds, e.g. ``"tcp://127.0.0.1:*"`` or ``"ipc:///tmp/rtc-ao"``.
    static_endpoint : str
        Where the REP binds.
    security : LinkSecurity
        Server side: with ``curve``, ``server_secret_key_file`` and
        ``authorized_clients_dir`` (an authenticator is started on the context).
    context : zmq.Context, optional
        Shared context; by default the emulator makes and terminates its own.
    faults : MessageFaults or mapping of str to MessageFaults, optional
        Faults on every outgoing telemetry and FT message, or per telescope name (then FT
        messages are not faulted).
    dtype : numpy dtype, default float32
        Wire dtype of slopes and commands (float32 or float64).
    fringe_endpoint : str, optional
        If given, FT measurements go out on a PUB bound there instead of the telemetry XPUB.
    accelerometer_endpoint : str, optional
        If given, accelerometer samples go out on a PUB bound there instead of the telemetry XPUB.
    accelerometer_faults : MessageFaults, optional
        Faults on the accelerometer samples (the ``faults`` above never touch them).
    restarts_at_s : sequence of float, optional
        The RTC restarts at these times (s, on the clock of the faults): from the first AO
        frame published at or after each, its frame counter begins again at 0. The
        timestamps run on, as a real RTC's UTC clock does; pair it with a
        `MessageFaults` stall for the time the RTC is down.

    Notes
    -----
    Not thread-safe: one thread publishes. The static server may run in its own thread
    (`start_static_server`); it then owns the REP socket and touches only immutable data.
    """

    def __init__(
        self,
        static: Mapping[str, StaticData],
        telemetry_endpoint: str,
        static_endpoint: str,
        *,
        security: LinkSecurity,
        context: zmq.Context | None = None,
        faults: MessageFaults | Mapping[str, MessageFaults] | None = None,
        dtype: Any = np.float32,
        fringe_endpoint: str | None = None,
        restarts_at_s: Sequence[float] = (),
        accelerometer_endpoint: str | None = None,
        accelerometer_faults: MessageFaults | None = None,
    ) -> None:
        if not static:
            raise ValueError("static: at least one telescope is needed")
        self.dtype = np.dtype(dtype)
        if self.dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
            raise ValueError(f"dtype must be float32 or float64, got {self.dtype}")
        if isinstance(faults, Mapping):
            unknown = set(faults) - set(static)
            if unknown:
                raise ValueError(f"faults for unknown telescopes {sorted(unknown)}; known: {sorted(static)}")
        self.static = dict(static)
        self.faults = faults
        self.accelerometer_faults = accelerometer_faults
        self._restarts_at_s = sorted(float(t) for t in restarts_at_s)
        self._counter_base: int | None = 0  # wire counter = plant counter - base; None: at the next frame
        self.restarts = 0
        # Replies are encoded once: the static server thread then reads only immutable bytes.
        self._replies = {
            name: [bytes(p) for p in encode_static_reply(data)] for name, data in self.static.items()
        }
        self.subscriptions: Counter = Counter()
        self.published: Counter = Counter()
        self.static_requests: Counter = Counter()
        self._encoders: dict[str, AOFrameEncoder] = {}  # per telescope, prepared on its first frame
        self._server: threading.Thread | None = None
        self._stop = threading.Event()
        self._ft_exposure_s: float | None = None
        self._sockets: list[zmq.Socket] = []
        self._own_context = context is None
        self._ctx = zmq.Context() if context is None else context
        self._auth = None
        self._own_auth = False
        try:
            if security.curve:
                # ZAP is per context: reuse a running authenticator, stop only our own.
                self._own_auth = authenticator_for(self._ctx) is None
                self._auth = start_authenticator(self._ctx, security)
            self._pub = self._socket(zmq.XPUB)
            self._pub.setsockopt(zmq.XPUB_VERBOSE, 1)  # see every subscriber, not the first only
            # As the RTC client's receive queue (ZeroMQ's default 1000 messages is 0.25 s of
            # 4 telescopes at 1 kHz): a subscriber that was held up gets its backlog.
            self._pub.sndhwm = SEND_QUEUE_MESSAGES
            self._telemetry_ep = self._bind(self._pub, telemetry_endpoint, security)
            self._rep = self._socket(zmq.REP)
            self._static_ep = self._bind(self._rep, static_endpoint, security)
            self._ft_pub = self._pub
            self._fringe_ep = None
            if fringe_endpoint is not None:
                self._ft_pub = self._socket(zmq.PUB)
                self._fringe_ep = self._bind(self._ft_pub, fringe_endpoint, security)
            self._acc_pub = self._pub
            self._accelerometer_ep = None
            if accelerometer_endpoint is not None:
                self._acc_pub = self._socket(zmq.PUB)
                self._accelerometer_ep = self._bind(self._acc_pub, accelerometer_endpoint, security)
        except BaseException:
            self.close()
            raise

    @classmethod
    def from_plant(cls, plant: Any, **kwargs: Any) -> EmulatedRTC:
        """An emulator for a `hil_sim.plant.HILPlant`: one telescope per plant telescope.

        Static data from the plant's public attributes: ``subap_mask``,
        ``interaction_matrix``, ``pupil.pitch_m``, ``config.ao.frame_rate_hz`` and
        ``loop_delay_frames``, slopes in ``"rad"`` (m/m); telescope ids 1, 2, ... in
        ``plant.names`` order.

        Parameters
        ----------
        plant : HILPlant
            The plant.
        **kwargs
            `EmulatedRTC` arguments (endpoints, security, ...).
        """
        ao = plant.config.ao
        mask, im = np.asarray(plant.subap_mask, dtype=bool), np.asarray(plant.interaction_matrix)
        static = {
            name: StaticData(
                telescope_id=i + 1, subap_mask=mask, interaction_matrix=im,
                subap_pitch_m=float(plant.pupil.pitch_m), frame_rate_hz=float(ao.frame_rate_hz),
                loop_delay_frames=int(ao.loop_delay_frames), slope_units="rad",
            )
            for i, name in enumerate(plant.names)
        }
        rtc = cls(static, **kwargs)
        rtc._ft_exposure_s = 1.0 / float(plant.config.fringe_tracker.rate_hz)
        return rtc

    # ------------------------------------------------------------------ endpoints

    @property
    def endpoints(self) -> tuple[str, str]:
        """``(telemetry, static)`` endpoints as bound (a ``*`` port resolved)."""
        return self._telemetry_ep, self._static_ep

    @property
    def fringe_endpoint(self) -> str | None:
        """The FT PUB's bound endpoint, or None when FT shares the telemetry socket."""
        return self._fringe_ep

    @property
    def accelerometer_endpoint(self) -> str | None:
        """The accelerometers' PUB's bound endpoint, or None when they share the telemetry socket."""
        return self._accelerometer_ep

    # ------------------------------------------------------------------ telemetry

    def publish_frame(
        self,
        telescope: str,
        frame_counter: int,
        timestamp_ns: int,
        residual_slopes: np.ndarray,
        commands: np.ndarray,
        *,
        now_s: float | None = None,
    ) -> None:
        """Publish one AO frame of one telescope (through the faults, if any).

        Parameters
        ----------
        telescope : str
            A name of the static data.
        frame_counter : int
            AO frame counter, >= 0.
        timestamp_ns : int
            End of the WFS exposure, ns.
        residual_slopes : ndarray, shape (2, N, N)
            m/m (the units of the static data); converted to the emulator's dtype.
        commands : ndarray, shape (A,)
            DM commands.
        now_s : float, optional
            Clock of the fault model (stall window), s; default ``timestamp_ns * 1e-9``.
        """
        static = self.static.get(telescope)
        if static is None:
            raise ValueError(f"unknown telescope {telescope!r}; known: {sorted(self.static)}")
        clock_s = timestamp_ns * 1e-9 if now_s is None else now_s
        while self._restarts_at_s and clock_s >= self._restarts_at_s[0]:
            del self._restarts_at_s[0]
            self._counter_base = None
            self.restarts += 1
        if self._counter_base is None:  # the first frame of the new run: every telescope's counter is the same
            self._counter_base = frame_counter
        slopes = np.asarray(residual_slopes, dtype=self.dtype)
        cmds = np.asarray(commands, dtype=self.dtype)
        counter = frame_counter - self._counter_base
        encoder = self._encoders.get(telescope)
        if encoder is not None and encoder.slopes_shape == slopes.shape and encoder.commands_shape == cmds.shape:
            parts = encoder.encode(counter, timestamp_ns, slopes, cmds)
        else:
            # The general encoder checks this telescope's first frame (and raises on a bad one);
            # its later frames of the same shapes take the prepared encoder.
            parts = encode_ao_frame(static.telescope_id, counter, timestamp_ns, slopes, cmds, telescope=telescope)
            self._encoders[telescope] = AOFrameEncoder(static.telescope_id, telescope, slopes.shape, cmds.size,
                                                       self.dtype)
        self._send(self._pub, parts, self._faults_for(telescope), clock_s)

    def publish_fringe(self, counter: int, timestamp_ns: int, opd_m: Any, *, locked: Any = None,
                       now_s: float | None = None) -> None:
        """Publish one fringe-tracker measurement (docs/protocol.md section 7).

        Parameters
        ----------
        counter : int
            Exposure counter.
        timestamp_ns : int
            End of the exposure, ns.
        opd_m : array_like, shape (B,)
            Residual OPD per baseline, m.
        locked : array_like of bool, shape (B,), optional
            Lock state per baseline (sent as the message's flags); None sends none.
        now_s : float, optional
            Clock of the fault model, s; default ``timestamp_ns * 1e-9``.
        """
        parts = encode_fringe_measurement(counter, timestamp_ns, opd_m, locked)
        faults = self.faults if isinstance(self.faults, MessageFaults) else None
        self._send(self._ft_pub, parts, faults, timestamp_ns * 1e-9 if now_s is None else now_s)

    def publish_accelerometers(self, counter: int, timestamp_ns: int, acceleration_m_s2: Any, *,
                               now_s: float | None = None) -> None:
        """Publish one accelerometer sample of every telescope (docs/protocol.md, "Accelerometer samples").

        Parameters
        ----------
        counter : int
            Sample counter.
        timestamp_ns : int
            Sample time, ns.
        acceleration_m_s2 : array_like, shape (T,)
            OPD-equivalent acceleration per telescope, m/s^2, telescopes in config order.
        now_s : float, optional
            Clock of ``accelerometer_faults``, s; default ``timestamp_ns * 1e-9``.
        """
        parts = encode_accelerometer_sample(counter, timestamp_ns, acceleration_m_s2)
        self._send(self._acc_pub, parts, self.accelerometer_faults,
                   timestamp_ns * 1e-9 if now_s is None else now_s)

    def publish_step(self, step: Any, epoch_ns: int = 0) -> int:
        """Publish what one `hil_sim.plant.PlantStep` emitted; the number of messages.

        AO frames carry ``epoch_ns + time_s`` as their timestamp; FT measurements the end of
        their exposure (needs an emulator from `from_plant`): the plant's tracker averages
        samples taken at instants, each of which stands for the tick centred on it, so the
        exposure ends half an exposure after its samples' centroid ``time_s``, and a
        receiver's ``end - 1 / (2 rate)`` is the centroid the measurement refers to.
        FT measurements go first, as the in-process loop hands them to the controller: on one
        socket the order holds, so the woofer sees a tick's measurement before its AO frame.
        """
        if step.fringe_measurements and self._ft_exposure_s is None:
            raise RuntimeError("publish_step needs the FT's exposure: build the emulator with from_plant")
        for m in step.fringe_measurements:
            end_s = m.time_s + 0.5 * self._ft_exposure_s
            self.publish_fringe(m.index, epoch_ns + round(end_s * 1e9), m.opd_m, locked=m.locked, now_s=step.time_s)
        for frame in step.ao_frames:
            self.publish_frame(
                frame.telescope, frame.counter, epoch_ns + round(frame.time_s * 1e9),
                frame.residual_slopes, frame.commands, now_s=frame.time_s,
            )
        return len(step.ao_frames) + len(step.fringe_measurements)

    def flush(self) -> None:
        """Send messages that the faults hold back (reorder) at the end of a stream."""
        for faults in self._all_faults() + ([self.accelerometer_faults] if self.accelerometer_faults else []):
            for message in faults.flush():
                topic = bytes(message[0])
                socket = {FT_TOPIC: self._ft_pub, ACC_TOPIC: self._acc_pub}.get(topic, self._pub)
                socket.send_multipart(message)
                self.published[topic] += 1

    def wait_for_subscribers(self, timeout_s: float, count: int = 1, topic: bytes = _AO_PREFIX) -> bool:
        """Wait until ``count`` subscriptions that cover ``topic`` have reached the XPUB.

        Parameters
        ----------
        timeout_s : float
            Longest wait, s.
        count : int, default 1
            Number of subscribers (each subscribing socket counts once per matching prefix).
        topic : bytes, default ``b"ao/"``
            A topic the subscribers must receive (a subscription to a prefix of it counts).

        Returns
        -------
        bool
            True if they are there; False after the timeout.
        """
        end = time.monotonic() + float(timeout_s)
        while True:
            self._read_subscriptions()
            if self.subscribers(topic) >= count:
                return True
            remaining = end - time.monotonic()
            if remaining <= 0:
                return False
            self._pub.poll(max(1, int(remaining * 1000)))

    def has_subscriber(self, topic: bytes = _AO_PREFIX) -> bool:
        """True once at least one subscription covering ``topic`` has arrived (no wait)."""
        return self.subscribers(topic) >= 1

    def subscribers(self, topic: bytes = _AO_PREFIX) -> int:
        """Subscriptions seen so far whose prefix matches ``topic``."""
        self._read_subscriptions()
        return sum(n for prefix, n in self.subscriptions.items() if topic.startswith(prefix))

    # ------------------------------------------------------------------ static data

    def serve_static(self, timeout_s: float = 0.0) -> int:
        """Answer the pending static-data requests; the number answered.

        Waits up to ``timeout_s`` for the first request, then answers every request already
        queued. A bad request or an unknown telescope gets the ``PRXE`` error reply.
        """
        if self._server is not None:
            raise RuntimeError("the static server runs in its thread (start_static_server)")
        return self._serve(self._rep, timeout_s)

    def start_static_server(self) -> None:
        """Serve static data from a daemon thread until `close`.

        The thread takes over the REP socket (a ZeroMQ socket may change threads, never be
        shared); it reads only the pre-encoded replies, so it needs no lock. `serve_static`
        is then unavailable.
        """
        if self._server is not None:
            return
        rep, self._rep = self._rep, None  # ownership passes to the thread

        def run() -> None:
            try:
                while not self._stop.is_set():
                    self._serve(rep, _STATIC_POLL_MS / 1000)
            finally:
                rep.close(linger=0)

        self._server = threading.Thread(target=run, name="rtc-emulator-static", daemon=True)
        self._server.start()

    def close(self) -> None:
        """Stop the static server, close the sockets, stop the authenticator."""
        self._stop.set()
        if self._server is not None:
            self._server.join(timeout=2.0)  # the thread closes the REP it owns
        for s in self._sockets:
            if not s.closed:
                s.close(linger=0)
        if self._auth is not None and self._own_auth:
            self._auth.stop()
        self._auth = None
        if self._own_context and not self._ctx.closed:
            self._ctx.term()

    def __enter__(self) -> EmulatedRTC:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ private

    def _socket(self, kind: int) -> zmq.Socket:
        s = self._ctx.socket(kind)
        s.linger = 0
        self._sockets.append(s)
        return s

    def _bind(self, socket: zmq.Socket, endpoint: str, security: LinkSecurity) -> str:
        """Secure and bind; the endpoint as bound (``LAST_ENDPOINT``, a ``*`` port resolved)."""
        secure_server(socket, endpoint, security, self._auth)
        socket.bind(endpoint)
        return socket.getsockopt_string(zmq.LAST_ENDPOINT)

    def _faults_for(self, telescope: str) -> MessageFaults | None:
        if isinstance(self.faults, Mapping):
            return self.faults.get(telescope)
        return self.faults

    def _all_faults(self) -> list[MessageFaults]:
        if self.faults is None:
            return []
        return list(self.faults.values()) if isinstance(self.faults, Mapping) else [self.faults]

    def _send(self, socket: zmq.Socket, parts: list[Any], faults: MessageFaults | None, now_s: float) -> None:
        messages = [parts] if faults is None else faults.apply(parts, now_s)
        for message in messages:
            send_parts(socket, message)
            self.published[bytes(message[0])] += 1

    def _read_subscriptions(self) -> None:
        """Drain the XPUB's subscription messages (``\\x01`` + prefix, ``\\x00`` to leave)."""
        while self._pub.poll(0):
            msg = self._pub.recv()
            if msg[:1] == b"\x01":
                self.subscriptions[msg[1:]] += 1
            elif msg[:1] == b"\x00" and self.subscriptions[msg[1:]] > 0:
                self.subscriptions[msg[1:]] -= 1

    def _serve(self, rep: zmq.Socket, timeout_s: float) -> int:
        answered = 0
        timeout_ms = max(0, int(timeout_s * 1000))
        while rep.poll(timeout_ms if answered == 0 else 0):
            request = rep.recv_multipart()
            try:
                if len(request) != 1:
                    raise WireError("bad request", f"{len(request)} frames")
                name = decode_static_request(request[0])
                reply = self._replies.get(name)
                if reply is None:
                    reply = encode_error_reply("unknown telescope")
                    self.static_requests["unknown telescope"] += 1
                else:
                    self.static_requests[name] += 1
            except WireError as exc:
                reply = encode_error_reply(exc.reason)
                self.static_requests[exc.reason] += 1
            rep.send_multipart(reply)
            answered += 1
        return answered
