"""The piston-actuator backend interface: policy in public methods, transport in hooks.

Every backend (virtual twin, CAN, ZeroMQ) commands a set of delay lines with one integer
setpoint in nm per line and command period, and reads back their status. The policy lives
here, once: validation of the setpoints, the envelope check (a setpoint beyond the stroke or
the slew step is refused as a fault, never clipped: limiting is the controller's
``CommandLimiter``, which counts its clips), sequence counters, retries of a failing
transport and the safe state, heartbeats, the status ledger and the "line silent" watchdog. A subclass only moves bytes, through five narrow hooks
(the pattern of python-can's ``BusABC.recv`` -> ``_recv_internal``).
"""

from __future__ import annotations

import abc
import math
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from drivers.wire.actuator_states import Command, ControllerState, DelayLineFault
from drivers.wire.errors import WireError
from drivers.wire.ledger import MessageLedger

__all__ = ["ActuatorBackend", "ActuatorStatus", "ActuatorTransportError"]

State = Literal["tracking", "hold", "safe"]
#: Highest delay-line index on both links (the CAN identifier's low nibble, 0-7).
MAX_LINE = 7
_UINT32 = 0xFFFFFFFF
_DRIVE = int(DelayLineFault.DRIVE)  # a plain int: IntFlag's & runs in Python, per status
# A received-status drain stops after this many messages per line and call, so a flood
# cannot starve the control loop; the rest stays queued for the next call.
_DRAIN_PER_LINE = 64


class ActuatorTransportError(RuntimeError):
    """The transport could not hand a frame to the link (bus error, bus off, full queue)."""


@dataclass(frozen=True)
class ActuatorStatus:
    """The latest status of one delay line, as its node reported it.

    Attributes
    ----------
    line : int
        Delay-line index.
    sequence_echo : int
        Sequence of the last command the node applied: the full uint32 on ZeroMQ, its
        low 8 bits on CAN.
    position_m : float
        Measured optical path (metrology readback), m (integer nm on the wire).
    faults : DelayLineFault
        Active fault bits.
    timestamp_ns : int or None
        Node time of the readback, ns since the Unix epoch; None where the link carries
        none (CAN).
    """

    line: int
    sequence_echo: int
    position_m: float
    faults: DelayLineFault
    timestamp_ns: int | None = None


def _check_lines(lines: Sequence[int]) -> tuple[int, ...]:
    try:
        out = tuple(lines)
    except TypeError:
        raise ValueError(f"lines must be a sequence of delay-line indices, got {lines!r}") from None
    if not out:
        raise ValueError("lines must name at least one delay line")
    for line in out:
        if isinstance(line, bool) or not isinstance(line, (int, np.integer)) or not 0 <= line <= MAX_LINE:
            raise ValueError(f"lines: each index must be an integer 0-{MAX_LINE}, got {line!r} in {lines!r}")
    if len(set(out)) != len(out):
        raise ValueError(f"lines must not repeat an index, got {lines!r}")
    return tuple(int(line) for line in out)


def _per_line(value: ArrayLike, n: int, name: str, *, positive: bool) -> NDArray[np.float64]:
    try:
        v = np.array(np.broadcast_to(np.asarray(value, dtype=np.float64), (n,)))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a number or an array of shape ({n},) in m, got {value!r}") from exc
    bad = ~np.isfinite(v) | (positive & ~(v > 0.0))
    if bad.any():
        what = "finite and > 0" if positive else "finite"
        raise ValueError(f"{name} must be {what} m (one value or one per line), got {value!r}")
    return v


def _non_negative(value: float, name: str, unit: str) -> float:
    number = float(value)
    if not (math.isfinite(number) and number >= 0.0):
        raise ValueError(f"{name} must be finite and >= 0 {unit}, got {value!r}")
    return number


class ActuatorBackend(abc.ABC):
    """Commands a set of delay lines and reads back their status.

    Parameters
    ----------
    lines : sequence of int
        Delay-line indices (0-7, distinct), in the order of the setpoint arrays.
    stroke_m : float or array_like, shape (n_lines,)
        Half-range around ``centre_m`` a setpoint may take, m (> 0).
    max_step_m : float or array_like, shape (n_lines,)
        Largest change between two consecutive setpoints of a line, m (> 0): the slew
        rate times the command period.
    centre_m : float or array_like, shape (n_lines,), default 0
        Centre of the stroke, m.
    send_retries : int, default 3
        Further attempts after a transport failure before the safe state.
    heartbeat_period_s : float, default 0.05
        Heartbeat period, s (on the ``now_s`` clock of `send`); links without heartbeats
        ignore it.
    status_timeout_s : float, default 0.2
        A line whose node sends no status for this long is declared silent: alarm and safe
        state.

    Attributes
    ----------
    lines : tuple of int
        The delay-line indices.
    state : {"tracking", "hold", "safe"}
        Backend state: tracking after a successful `send`, hold after `hold`, safe after
        `safe_state` (entered on any fault) until `reset_fault`.
    alarms : list of str
        Every alarm raised, oldest first.

    Notes
    -----
    The backend does not limit: the controller's limiter does, once, and feeds what it
    applied back to its integrator (anti-windup). What reaches the backend is checked
    against the same envelope, per line, with ``r`` the request and ``r_prev`` the previous
    accepted request (m)::

        |r - c| <= s + 0.5 nm        and        |r - r_prev| <= max_step + 0.5 nm

    (the half nanometre is the wire's rounding). A command with a line outside is refused
    whole, nothing of it transmitted: the lines enter the safe state with the alarm
    ``"line <l>: setpoint ... beyond the envelope"``, counted per line in ``"refused: out of
    envelope"``. A request inside is transmitted to the nearest integer nanometre within the
    integer envelope, so that a transmitted ``q`` satisfies ``|q - c| <= s`` and
    ``|q - q_prev| <= max_step`` exactly; that rounding moves a setpoint by at most the
    wire's resolution and is not a clip (where ``max_step`` is not a whole number of
    nanometres, a ramp at the full slew trails the requests by that fraction per command
    until it ends). Before the first setpoint, the slew reference of a
    line is its reported position if a status has arrived, else ``centre_m``.
    """

    #: Bits of the sequence that the link's status echoes (uint32 by default; CAN: 8 bits).
    echo_mask: int = _UINT32

    def __init__(
        self,
        lines: Sequence[int],
        *,
        stroke_m: ArrayLike,
        max_step_m: ArrayLike,
        centre_m: ArrayLike = 0.0,
        send_retries: int = 3,
        heartbeat_period_s: float = 0.05,
        status_timeout_s: float = 0.2,
    ) -> None:
        self.lines = _check_lines(lines)
        n = len(self.lines)
        self._stroke = _per_line(stroke_m, n, "stroke_m", positive=True)
        self._max_step = _per_line(max_step_m, n, "max_step_m", positive=True)
        self._centre = _per_line(centre_m, n, "centre_m", positive=False)
        if isinstance(send_retries, bool) or not isinstance(send_retries, (int, np.integer)) or send_retries < 0:
            raise ValueError(f"send_retries must be an integer >= 0, got {send_retries!r}")
        self.send_retries = int(send_retries)
        self.heartbeat_period_s = _non_negative(heartbeat_period_s, "heartbeat_period_s", "s")
        self.status_timeout_s = _non_negative(status_timeout_s, "status_timeout_s", "s")
        if self.status_timeout_s == 0.0:
            raise ValueError("status_timeout_s must be > 0 s")
        # Integer limits: the transmitted value obeys these exactly.
        lo_nm = np.ceil((self._centre - self._stroke) * 1e9).astype(np.int64)
        hi_nm = np.floor((self._centre + self._stroke) * 1e9).astype(np.int64)
        step_nm = np.floor(self._max_step * 1e9).astype(np.int64)
        if np.any(lo_nm > hi_nm) or np.any(step_nm < 1):
            raise ValueError("stroke_m and max_step_m must each span at least 1 nm")
        # The per-command state and limits are Python scalars in lists: for 2-8 lines a loop
        # over floats and ints costs a fraction of the numpy calls on arrays that small
        # (each ~1 us), and gives the same IEEE results (see `_quantise`).
        self._lo_nm: list[int] = lo_nm.tolist()
        self._hi_nm: list[int] = hi_nm.tolist()
        self._step_nm: list[int] = step_nm.tolist()
        half_nm = 0.5e-9  # the wire's rounding: a request this close to a limit is inside it
        self._centre_l: list[float] = self._centre.tolist()
        self._stroke_lo_m: list[float] = (self._centre - self._stroke).tolist()
        self._stroke_hi_m: list[float] = (self._centre + self._stroke).tolist()
        self._stroke_tol_m: list[float] = (self._stroke + half_nm).tolist()
        self._step_tol_m: list[float] = (self._max_step + half_nm).tolist()
        self._index = {line: i for i, line in enumerate(self.lines)}
        self._last_nm: list[int] = np.round(self._centre * 1e9).astype(np.int64).tolist()
        # The slew reference of the envelope check: the last accepted request, m (the integer
        # sent may trail it by the rounding; checking against it would refuse a limited ramp).
        self._last_request_m: list[float] = self._centre.tolist()
        self._started = False
        self._tracking = False  # a track command went out: the slew reference is ours from then on
        # Next sequence per line (uint32). It starts at 1 so that a node's "nothing applied
        # yet" echo (0) never looks like an echo of this backend's first command.
        self._sequence: list[int] = [1] * n
        self._heartbeat_counter = 0
        self._last_heartbeat_s: float | None = None
        self._now_s: float | None = None
        self._last_status_s: list[float] = [math.nan] * n
        self._status_clock_unset = True  # some _last_status_s still NaN: no command on a clock yet
        self._silent: list[bool] = [False] * n
        self._latest: dict[int, ActuatorStatus] = {}
        self.state: State = "hold"
        self.alarms: list[str] = []
        self.last_reason = ""
        self.ledger = MessageLedger()
        self._counts: Counter = Counter()
        self._out_of_envelope: list[int] = [0] * n
        self._closed = False

    # ------------------------------------------------------------------ commands

    @property
    def n_lines(self) -> int:
        """Number of delay lines."""
        return len(self.lines)

    @property
    def last_sent_m(self) -> NDArray[np.float64]:
        """Last setpoint transmitted per line (the slew reference), m."""
        return np.array(self._last_nm, dtype=np.float64) * 1e-9

    def send(self, setpoints_m: ArrayLike, now_s: float) -> NDArray[np.float64]:
        """Command one tracking setpoint per line.

        Parameters
        ----------
        setpoints_m : array_like, shape (n_lines,)
            Requested optical path per line, m, in the order of `lines`.
        now_s : float
            Controller time, s (drives heartbeats and the silent-line watchdog).

        Returns
        -------
        ndarray, shape (n_lines,)
            What the lines were commanded, m (integer nm): the setpoints to the wire's
            resolution, or when refused (safe state, or a setpoint beyond the envelope, which
            enters it) the last ones sent, which the lines hold.

        Raises
        ------
        ValueError
            If ``setpoints_m`` does not have shape ``(n_lines,)`` or holds NaN or infinity
            (nothing is sent); if ``now_s`` is not finite.
        RuntimeError
            After `close`.
        """
        if self._closed:
            raise RuntimeError(f"{type(self).__name__} is closed")
        now_s = self._tick_clock(now_s)
        requested = self._check_setpoints(setpoints_m)
        self._maybe_heartbeat(now_s)
        if self.state == "safe":
            self._counts["refused: safe state"] += 1
            return self.last_sent_m
        target_nm = self._quantise(requested)
        if target_nm is None:
            return self.last_sent_m
        if self._command_all(target_nm, Command.TRACK):
            self.state = "tracking"
            self._counts["sent"] += 1
        return self.last_sent_m

    def hold(self, reason: str) -> None:
        """Command every line to hold its present position (command 1).

        Refused (counted ``"refused: safe state"``) in the safe state, which only
        `reset_fault` leaves. A transport failure enters the safe state.

        Parameters
        ----------
        reason : str
            Why, kept in `last_reason`.
        """
        if self.state == "safe":
            self._counts["refused: safe state"] += 1
            return
        self.last_reason = str(reason)
        if self._command_all(self._last_nm, Command.HOLD):
            self.state = "hold"
            self._counts["holds"] += 1

    def safe_state(self, reason: str) -> None:
        """Enter the safe state: command 2 to every line and record an alarm.

        Never raises: a dead transport is counted (``"safe-state send failures"``) and
        the state is safe regardless, so that no further setpoint leaves.

        Parameters
        ----------
        reason : str
            The alarm text.
        """
        self.state = "safe"
        self.alarms.append(str(reason))
        self.last_reason = str(reason)
        self._counts["safe states"] += 1
        self._broadcast_safe()

    def reset_fault(self) -> None:
        """Leave the safe state: command hold to every line (the nodes' fault reset).

        The next `send` returns the lines to tracking. Silent-line timers restart.
        """
        if self.state != "safe":
            return
        self._silent = [False] * self.n_lines
        if self._now_s is not None:
            self._last_status_s = [self._now_s] * self.n_lines
            self._status_clock_unset = False
        self.state = "hold"
        self._counts["fault resets"] += 1
        self.hold("fault reset")

    # ------------------------------------------------------------------ status

    def poll_status(self, timeout_s: float = 0.0, now_s: float | None = None) -> dict[int, ActuatorStatus]:
        """Drain the received status messages; the latest status per line.

        Malformed messages are counted by reason in `ledger`. A line that sent no status
        for `status_timeout_s` since the first setpoint raises the alarm ``"line <l>
        silent"`` and the safe state; a status with ``F_Drive`` raises the safe state.

        Parameters
        ----------
        timeout_s : float, default 0
            Longest wait for the first message, s.
        now_s : float, optional
            Controller time, s; by default the latest time given to `send` or here.

        Returns
        -------
        dict of int to ActuatorStatus
            Latest status of each line that reported so far.
        """
        timeout_s = _non_negative(timeout_s, "timeout_s", "s")
        if now_s is not None:
            self._tick_clock(now_s)
        if not self._closed:
            wait = timeout_s
            for _ in range(_DRAIN_PER_LINE * self.n_lines):
                raw = self._receive_status(wait)
                if raw is None:
                    break
                wait = 0.0
                self._accept_status(raw)
        self._check_silent()
        return dict(self._latest)

    def _accept_status(self, raw: Any) -> None:
        try:
            status = self._decode_status(raw)
        except WireError as exc:
            self.ledger.drop(exc.reason)
            return
        i = self._index.get(status.line)
        if i is None:
            self.ledger.drop("other line")
            return
        self.ledger.use()
        self._latest[status.line] = status
        if self._now_s is not None:
            self._last_status_s[i] = self._now_s
        if not self._tracking:  # slew reference before the first setpoint: where the line is
            self._last_nm[i] = min(max(round(status.position_m * 1e9), self._lo_nm[i]), self._hi_nm[i])
            self._last_request_m[i] = min(max(status.position_m, self._stroke_lo_m[i]), self._stroke_hi_m[i])
        if int(status.faults) & _DRIVE and self.state != "safe":
            self.safe_state(f"line {status.line} drive fault")

    def _check_silent(self) -> None:
        if not self._started or self._now_s is None or self._closed:
            return
        now, timeout, silent = self._now_s, self.status_timeout_s, self._silent
        for i, last in enumerate(self._last_status_s):
            if now - last > timeout:  # False for NaN: a line not yet on the clock
                if not silent[i]:
                    silent[i] = True
                    self.safe_state(f"line {self.lines[i]} silent")
            else:
                silent[i] = False  # a line that answers again may alarm again later

    def bridge_clock(self, now_s: float) -> None:
        """Move the controller clock forward over a gap in it (telemetry that stalled or lost frames).

        The clock of `send` is the caller's frame clock, which stands still while no frames
        come; statuses received meanwhile are stamped with the frame time before the gap.
        A line that reported during the gap is taken as having reported at ``now_s``, so
        the jump does not read as silence; a line silent since before the gap stays so.

        Parameters
        ----------
        now_s : float
            The clock after the gap, s (at least the present one).
        """
        if self._now_s is None:
            self._tick_clock(now_s)
            return
        before = self._now_s
        now = self._tick_clock(max(float(now_s), before))
        self._last_status_s = [now if t >= before else t for t in self._last_status_s]

    def in_sync(self) -> bool:
        """True when every line's latest status echoes the last command sent to it.

        The echo is compared on the bits the link carries (`echo_mask`). Use it to know
        that a freshly connected link delivers (e.g. ZeroMQ's slow joiner): send holds
        and poll until it is True.
        """
        if not self._started:
            return False
        for i, line in enumerate(self.lines):
            status = self._latest.get(line)
            if status is None or status.sequence_echo != (self._sequence[i] - 1) & self.echo_mask:
                return False
        return True

    # ------------------------------------------------------------------ accounting

    def counters(self) -> dict[str, Any]:
        """JSON-ready counters: commands sent, retries, failures, refusals, status ledger.

        No clip counts: the backend does not clip (the controller's limiter counts its clips).
        """
        return {
            "state": self.state,
            "sent": self._counts["sent"],
            "holds": self._counts["holds"],
            "frames sent": self._counts["frames sent"],
            "heartbeats": self._counts["heartbeats"],
            "retries": self._counts["retries"],
            "send failures": self._counts["send failures"],
            "heartbeat failures": self._counts["heartbeat failures"],
            "refused: safe state": self._counts["refused: safe state"],
            "safe states": self._counts["safe states"],
            "safe-state send failures": self._counts["safe-state send failures"],
            "fault resets": self._counts["fault resets"],
            "refused: out of envelope": {str(l): int(c) for l, c in zip(self.lines, self._out_of_envelope)},
            "status": self.ledger.as_dict(),
            "alarms": len(self.alarms),
        }

    # ------------------------------------------------------------------ lifetime

    def close(self) -> None:
        """Leave every line defined, then close the transport; idempotent.

        Lines hold (command 1), or get command 2 again if the backend is in the safe
        state; a final heartbeat says "shutdown". Transport errors are counted, not raised.
        """
        if self._closed:
            return
        try:
            if self.state == "safe":
                self._broadcast_safe()
            else:
                self.hold("close")
            self._heartbeat_all(ControllerState.SHUTDOWN)
        finally:
            self._closed = True
            self._close_transport()

    @property
    def closed(self) -> bool:
        """True after `close`."""
        return self._closed

    def __enter__(self) -> ActuatorBackend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ policy helpers

    def _tick_clock(self, now_s: float) -> float:
        now = float(now_s)
        if not math.isfinite(now):
            raise ValueError(f"now_s must be finite, got {now_s!r}")
        self._now_s = now
        return now

    def _check_setpoints(self, setpoints_m: ArrayLike) -> list[float]:
        try:
            q = np.asarray(setpoints_m, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"setpoints_m must be an array of shape ({self.n_lines},) in m, got {setpoints_m!r}") from exc
        if q.shape != (self.n_lines,):
            raise ValueError(
                f"setpoints_m must have shape ({self.n_lines},), one per line {list(self.lines)}, got {q.shape}"
            )
        values = q.tolist()
        for i, v in enumerate(values):
            if not math.isfinite(v):
                raise ValueError(f"setpoints_m[{i}] (line {self.lines[i]}) is not finite: {q[i]!r}")
        return values

    def _quantise(self, requested: list[float]) -> list[int] | None:
        """Integer setpoints, nm, of a request inside the envelope; None (safe state) otherwise.

        Per line, in float64 and integer arithmetic: the envelope check of the class Notes on
        the request in metres, then the nearest integer nanometre (half to even) within
        ``[lo, hi]`` and ``prev +- step``. Any line outside refuses the whole command (the
        lines are commanded together), counted per line.
        """
        centre, stroke_tol, step_tol = self._centre_l, self._stroke_tol_m, self._step_tol_m
        last_request = self._last_request_m
        outside = [i for i, r in enumerate(requested)
                   if abs(r - centre[i]) > stroke_tol[i] or abs(r - last_request[i]) > step_tol[i]]
        if outside:
            for i in outside:
                self._out_of_envelope[i] += 1
            lines = ", ".join(f"line {self.lines[i]}: setpoint {requested[i]!r} m" for i in outside)
            self.safe_state(f"{lines} beyond the envelope (stroke {self._stroke.tolist()} m, "
                            f"step {self._max_step.tolist()} m)")
            return None
        out = []
        prev_nm, lo_nm, hi_nm, step_nm = self._last_nm, self._lo_nm, self._hi_nm, self._step_nm
        for i, r in enumerate(requested):
            x, lo, hi = r * 1e9, lo_nm[i], hi_nm[i]
            # Round, then keep within the integer envelope: lo and hi are integers, so this is
            # round-half-even then the nearest integer inside (at most the wire's resolution away).
            target = hi if x >= hi else lo if x <= lo else round(x)
            prev, step = prev_nm[i], step_nm[i]
            out.append(prev + step if target > prev + step else prev - step if target < prev - step else target)
            last_request[i] = r
        return out

    def _command_all(self, setpoints_nm: Sequence[int], command: Command) -> bool:
        """Transmit one command per line with retries; False (and safe state) on failure."""
        timestamp_ns = time.time_ns()
        transmit = self._transmit_setpoint
        sequences, last_nm = self._sequence, self._last_nm
        sent = 0
        for i, line in enumerate(self.lines):
            nm = int(setpoints_nm[i])
            sequence = sequences[i]
            try:
                transmit(line, sequence, nm, command, timestamp_ns)
            except ActuatorTransportError as first:
                error = self._retry(lambda: transmit(line, sequence, nm, command, timestamp_ns), first)
                if error is not None:
                    self._counts["frames sent"] += sent
                    self._counts["send failures"] += 1
                    self.safe_state(f"line {line}: transmit failed after {self.send_retries} retries: {error}")
                    return False
            # The number is consumed only once the frame is out: the node sees no gap.
            sequences[i] = (sequence + 1) & _UINT32
            last_nm[i] = nm
            sent += 1
        self._counts["frames sent"] += sent
        self._started = True
        self._tracking |= command == Command.TRACK
        if self._status_clock_unset and self._now_s is not None:
            # Silence is measured from the first command, not from construction.
            self._last_status_s = [self._now_s if math.isnan(t) else t for t in self._last_status_s]
            self._status_clock_unset = False
        return True

    def _retry(self, transmit: Any, error: ActuatorTransportError) -> ActuatorTransportError | None:
        """Further attempts after the failed first one; None once one succeeds, else the last error."""
        for _ in range(self.send_retries):
            self._counts["retries"] += 1  # the previous attempt failed and is retried
            try:
                transmit()
                return None
            except ActuatorTransportError as exc:
                error = exc
        return error

    def _with_retries(self, transmit: Any) -> ActuatorTransportError | None:
        try:
            transmit()
            return None
        except ActuatorTransportError as first:
            return self._retry(transmit, first)

    def _broadcast_safe(self) -> None:
        for i, line in enumerate(self.lines):
            sequence = self._sequence[i]
            try:
                self._transmit_setpoint(line, sequence, self._last_nm[i], Command.SAFE, time.time_ns())
            except Exception:  # the safe state must be entered even with a dead link
                self._counts["safe-state send failures"] += 1
                continue
            self._sequence[i] = (sequence + 1) & _UINT32
            self._counts["frames sent"] += 1

    def _maybe_heartbeat(self, now_s: float) -> None:
        last = self._last_heartbeat_s
        if last is not None and now_s - last < self.heartbeat_period_s:
            return
        self._last_heartbeat_s = now_s
        state = ControllerState.RUNNING if self.state == "tracking" else ControllerState.HOLD
        self._heartbeat_all(state)

    def _heartbeat_all(self, state: ControllerState) -> None:
        counter = self._heartbeat_counter
        self._heartbeat_counter = (counter + 1) & 0xFF
        failed = []
        for line in self.lines:
            error = self._with_retries(lambda: self._transmit_heartbeat(line, counter, state))
            if error is not None:
                self._counts["heartbeat failures"] += 1
                failed.append(line)
        self._counts["heartbeats"] += 1
        if failed and self.state != "safe" and not self._closed:
            self.safe_state(f"lines {failed}: heartbeat failed after {self.send_retries} retries")

    # ------------------------------------------------------------------ transport hooks

    @abc.abstractmethod
    def _transmit_setpoint(
        self, line: int, sequence: int, setpoint_nm: int, command: Command, timestamp_ns: int
    ) -> None:
        """Hand one command to the link; raise `ActuatorTransportError` on failure."""

    @abc.abstractmethod
    def _transmit_heartbeat(self, line: int, counter: int, state: ControllerState) -> None:
        """Hand one heartbeat to the link (a no-op where the link has none)."""

    @abc.abstractmethod
    def _receive_status(self, timeout_s: float) -> Any | None:
        """One raw status message, waiting at most ``timeout_s``; None if none came."""

    @abc.abstractmethod
    def _decode_status(self, raw: Any) -> ActuatorStatus:
        """Decode a raw status message; raise `WireError` with its reason if malformed."""

    @abc.abstractmethod
    def _close_transport(self) -> None:
        """Release the link (sockets, bus)."""
