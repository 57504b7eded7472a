"""The production loop: RTC telemetry in, P-REx + woofer, delay-line setpoints out.

:class:`ControllerNode` wires the controller core (:class:`PrexPipeline`,
:class:`TwoStageController`) to the real-time links of ``config.links``: an
:class:`drivers.rtc_client.RTCClient` (AO frames, FT measurements, static data), an actuator
backend from the driver registry (``zmq``, ``can``, ``virtual``) and a status PUB (JSON,
docs/protocol.md section 6). The delay-line limits are the controller's limiter's, applied and
counted there once; the backend only checks them. The same code runs against the HIL plant (``prex hil``) and
against a telescope (``prex run``): only the endpoints and driver names in the config differ.

Policy, per event:

- a complete AO frame set -> P-REx update -> setpoints -> actuator (one command per frame);
- an FT measurement -> woofer update (applied with the next frame's setpoints);
- with ``accelerometers.enabled`` and the state-space woofer, an accelerometer sample -> the
  woofer's second measurement of the vibration lines
  (:class:`~prex_ctrl.runtime.accelerometer_feed.AccelerometerFeed`); no sample for
  ``accelerometers.stall_timeout_s`` of frame time -> the feed-forward stops, the woofer goes
  on with the FT alone and the status says ``degraded`` until samples come again;
- telemetry stalled longer than ``links.stall_timeout_s`` -> the tweeter is frozen (no
  frames, no increments) and the actuator holds its position; the first new frame set
  resumes tracking;
- the wind-fit worker dead or not answering (checked on its process sentinel at every
  status period, not at the next fit) -> an alarm, the fits run inline, the status says
  ``degraded``;
- the frame path waiting for the wind-fit worker -> the status goes on at its rate; in
  ``realtime`` (``prex run``), past ``links.stall_timeout_s`` the lines hold, and after
  :data:`FIT_WAIT_S` the worker is given up;
- in ``realtime``: no status from a line for ``links.actuator_status_timeout_s`` of wall time
  (the backend's own watchdog runs on the frame clock, which stops with the telemetry and
  runs slow when frames come late) -> the safe state. Only for a line that has shown it
  reports on its own (two statuses with the same echo: a periodic one, docs/protocol.md
  section 4); a lock-stepped plant's node reports on simulated time, which stands still when
  the plant does;
- an actuator alarm (send failures beyond the retries, bus-off, a silent or faulty line, a
  setpoint outside the backend's envelope: the controller's limiter and the link disagree)
  -> the backend is in its safe state; the loop keeps receiving and reporting, commands
  are refused until a fault reset;
- on close the actuator is left holding (or safe after a fault).

Time inside the controller, the actuator backend's clock included, is
``frame_counter / frame_rate`` (the counter is authoritative, docs/conventions.md), so a
lock-stepped HIL run is the in-process run of the same seed. The FT's exposures and the
accelerometers' samples are put on that clock through the last frame set's timestamp
(:class:`~prex_ctrl.runtime.sender_clock.SenderClock`); an exposure's time is its centroid,
half an exposure before its stamped end.

What is built (pipeline, controller, backend options) comes from :mod:`prex_ctrl.runtime.assembly`,
the functions the in-process harness uses too; what is reported, from
:mod:`prex_ctrl.runtime.status`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from itertools import combinations

import numpy as np

from prex_ctrl.control.modes import MODE_OPEN, MODE_PREX_WOOFER
from prex_ctrl.config import Config
from prex_ctrl.estimation.pipeline import PrexPipeline
from prex_ctrl.estimation.wind_fit_runner import warm_up_slopes
from prex_ctrl.runtime.accelerometer_feed import LIVE, STALE, AccelerometerFeed
from prex_ctrl.runtime.assembly import actuator_options, geometry_from_static, make_controller, make_pipeline
from prex_ctrl.runtime.status import PROTOCOL, ControllerLog, StatusPublisher, gain_calibration_status, status_message
from prex_ctrl.runtime.sender_clock import SenderClock
from prex_ctrl.runtime.status_series import ResidualOpdSeries, display_fields

__all__ = ["FIT_HISTORY_UNRECORDED", "PROTOCOL", "ControllerLog", "ControllerNode", "RTCRestartError",
           "static_changes"]

#: Longest wait for the wind-fit worker's answer before it is given up, s.
FIT_WAIT_S = 1.0
#: Wind updates the pipeline keeps when the node does not record (one a second: the last 10 s; the status stream carries each).
FIT_HISTORY_UNRECORDED = 10


class RTCRestartError(ConnectionError):
    """The RTC restarted in a way the running controller cannot follow (new static data).

    A ConnectionError, as the RTC link's own errors: ``prex run`` reports it in one line.
    """


def static_changes(before, after) -> list[str]:
    """What differs between two telescopes' static data that the P-REx pipeline depends on.

    Parameters
    ----------
    before, after : drivers.wire.ao.StaticData

    Returns
    -------
    list of str
        The names of the fields that changed (empty: the same geometry and timing).
    """
    out = []
    for name in ("subap_mask", "interaction_matrix"):
        a, b = getattr(before, name), getattr(after, name)
        if a.shape != b.shape or not np.array_equal(a, b):
            out.append(name)
    for name in ("frame_rate_hz", "subap_pitch_m", "loop_delay_frames", "slope_units"):
        if getattr(before, name) != getattr(after, name):
            out.append(f"{name} {getattr(before, name)!r} -> {getattr(after, name)!r}")
    return out


class ControllerNode:
    """The two-stage controller on the real-time links of ``config.links``.

    Parameters
    ----------
    config : Config
        Telescope names (``array.telescopes``), telescope geometry (the subapertures' lit-area
        centroids), delay lines and links.
    mode : {"open", "woofer", "prex+woofer"}
        Controller mode.
    woofer_gain : float
        Woofer integrator gain.
    crossover_hz : float
        Tweeter/woofer crossover, Hz.
    pipeline_options, controller_options : dict, optional
        Further arguments of :class:`PrexPipeline` and :class:`TwoStageController`.
    context : zmq.Context, optional
        ZeroMQ context (default: a new one, terminated on close).
    record : bool
        Keep the per-frame :class:`ControllerLog` and every wind update (HIL runs); off for the
        production loop, whose memory must stay flat over a night: it keeps the last
        :data:`FIT_HISTORY_UNRECORDED` wind updates.
    realtime : bool
        The devices run on the wall clock (``prex run``): silent lines are also watched on
        it, a late wind-fit worker holds the lines past the stall timeout and is given up
        after :data:`FIT_WAIT_S` (see the module docstring). Off for lock-stepped HIL runs,
        whose plant waits for the controller and answers on its simulated clock.
    """

    def __init__(self, config: Config, mode: str, woofer_gain: float, crossover_hz: float, *,
                 pipeline_options: dict | None = None, controller_options: dict | None = None,
                 context=None, record: bool = True, realtime: bool = False) -> None:
        import zmq

        from drivers.actuators import open_actuator
        from drivers.rtc_client import RTCClient
        from drivers.zmq_security import LinkSecurity

        self.config = config
        links = config.links
        self.names = [t.name for t in config.array.telescopes]
        self._own_context = context is None
        self.context = zmq.Context() if context is None else context
        self.security = LinkSecurity(**dataclasses.asdict(links.security))
        # The accelerometers feed the state-space woofer only, and nothing in open mode.
        self._with_accelerometers = (config.accelerometers.enabled and mode != MODE_OPEN
                                     and config.controller.woofer_model == "state_space")
        self.rtc = RTCClient(
            links.telemetry_endpoint, links.static_endpoint, self.names, security=self.security,
            context=self.context, stall_timeout_s=links.stall_timeout_s,
            request_timeout_s=links.request_timeout_s, request_retries=links.request_retries,
            fringe_endpoint=links.fringe_endpoint, accelerometers=self._with_accelerometers,
            accelerometer_endpoint=links.accelerometer_endpoint if self._with_accelerometers else None,
            pixel_scale_arcsec=links.rtc_pixel_scale_arcsec,
            max_slope_rad=links.max_slope_rad, max_command=links.max_dm_command)
        self.pipeline = None
        self.actuator = None
        self.publisher = None
        try:
            static = [self.rtc.fetch_static(name) for name in self.names]
            geometry = geometry_from_static(config, self.names, static)
        except BaseException:  # no RTC (yet), or not the config's: release the sockets before the caller retries
            self._release()
            raise
        self.frame_rate_hz = geometry.frame_rate_hz
        ref = static[0]
        self.slope_units = ref.slope_units
        self.static = static  # what the pipeline was built for: an RTC restart must serve the same
        options = {"fit_history_limit": None if record else FIT_HISTORY_UNRECORDED, **(pipeline_options or {})}
        runner = options.pop("fit_runner", config.controller.wind_fit_runner)
        if realtime and runner == "process" and "fit_runner_options" not in options:
            # A worker that does not answer within a second is given up (alarm, inline fits):
            # --seconds and a Ctrl-C are never held up longer than that.
            options["fit_runner_options"] = {"timeout_s": FIT_WAIT_S}
        with make_pipeline(config, geometry, fit_runner="inline", **options) as throwaway:  # compile now, not mid-loop
            _warm_up(throwaway, geometry.subap_mask, geometry.n_commands)
        self.pipeline = make_pipeline(config, geometry, fit_runner=runner, **options)
        try:
            self.mode = mode
            self.controller = make_controller(config, mode, woofer_gain, crossover_hz, **(controller_options or {}))
            self.actuator = open_actuator(links.actuator, lines=config.delay_line_indices,
                                          **actuator_options(config, self.frame_rate_hz, security=self.security,
                                                             context=self.context))
            self.publisher = StatusPublisher(self.context, links.status_endpoint, self.security,
                                             links.status_rate_hz)
        except BaseException:  # release what was opened: the lines, the worker, the sockets
            if self.actuator is not None:
                self.actuator.close()
            self._release()
            raise
        self._busy_poll = bool(links.busy_poll)
        self.clock = SenderClock()
        acc = config.accelerometers
        self.accelerometers = (AccelerometerFeed(self.controller, acc.rate_hz, acc.stall_timeout_s, self.clock)
                               if self._with_accelerometers else None)
        self.frozen = False
        self.freezes = 0
        self.last_counter: int | None = None
        #: The frame index of the last set acted on: the counter, continued across RTC restarts.
        self.last_frame_index: int | None = None
        self._index_offset = 0          # frame index - frame counter (changes at an RTC restart)
        self._last_timestamp_ns = 0     # the last set's exposure time, ns
        self._last_set_wall = 0.0       # and when it was acted on, s (time.monotonic)
        self.rtc_restarts = 0
        self.log = ControllerLog()
        self.record = bool(record)
        self._last_setpoints = np.zeros(len(self.names))
        self._last_pistons = np.zeros(len(self.names))
        self._started = False
        #: The node's own alarms (the actuator's are ``actuator.alarms``), oldest first.
        self.alarms: list[str] = []
        self._worker_lost = False
        self._realtime = bool(realtime)
        self._status_wall = {line: time.monotonic() for line in self.actuator.lines}
        self._status_seen: dict[int, object] = {}
        self._reports_alone: set[int] = set()  # lines seen sending periodic statuses
        self._waiting_for_fit = False
        if hasattr(self.pipeline.fit_runner, "idle"):
            self.pipeline.fit_runner.idle = self._while_fit_waits
        # What a live display needs beyond the base status (prex_ctrl/runtime/status_series.py).
        self.residual = ResidualOpdSeries([f"{a}-{b}" for a, b in combinations(self.names, 2)],
                                          config.fringe_tracker.rate_hz, links.status_rate_hz,
                                          config.fringe_tracker.wavelength_m)
        self._positions: dict = {}

    # ------------------------------------------------------------------ start-up

    def wait_ready(self, timeout_s: float = 30.0, should_stop: Callable[[], bool] | None = None) -> None:
        """Hold every delay line until each has answered (the links are up both ways).

        Returns early, lines not all answered, once ``should_stop()`` is true (e.g. the
        process serving them has exited).
        """
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if should_stop is not None and should_stop():
                return
            self.actuator.hold("start-up")
            # Wait for this hold's echo before sending another: a node that is busy (a plant
            # compiling its kernels) must not be flooded, nor the echo chased for ever.
            resend = min(deadline, time.monotonic() + 0.25)
            while time.monotonic() < resend:
                self.actuator.poll_status(timeout_s=0.01)
                if self.actuator.in_sync():  # every line echoed the last command: both ways are up
                    self._status_wall = dict.fromkeys(self.actuator.lines, time.monotonic())
                    return
        raise TimeoutError(f"delay lines {self.actuator.lines} did not answer within {timeout_s} s "
                           f"(links.actuator = {self.config.links.actuator!r})")

    # ------------------------------------------------------------------ loop

    def step(self, timeout_s: float) -> bool:
        """Handle at most one event; True if an AO frame set was acted on."""
        from drivers.wire.accelerometer import AccelerometerSample
        from drivers.wire.fringe import FringeWireMeasurement
        from drivers.rtc_client import FrameSet

        event = self._receive(timeout_s)
        now = time.monotonic()
        acted = False
        if isinstance(event, AccelerometerSample):
            self.accelerometers.on_sample(event)
        elif isinstance(event, FringeWireMeasurement):
            # Stamped at the exposure's end: its centroid is half an exposure earlier.
            end_s = self.clock.time_s(event.timestamp_ns)
            centroid_s = None if end_s is None else end_s - 0.5 / self.config.fringe_tracker.rate_hz
            # The controller masks (and counts) the unlocked baselines; the status shows no value for them.
            self.controller.on_fringe_measurement(event.opd_m, centroid_s, locked=event.locked)
            self.residual.add(event.opd_m if event.locked.all() else np.where(event.locked, event.opd_m, np.nan))
        elif isinstance(event, FrameSet):
            self._on_frame_set(event)
            acted = True
        if not acted and not self.frozen and self.rtc.stalled:
            # No telemetry: nothing to predict from; hold rather than extrapolate.
            self.frozen = True
            self.freezes += 1
            self.actuator.hold("telemetry stalled")
            self.publisher.expedite()  # "frozen" goes out now, not at the next period
        self._note_statuses(now)
        if self._realtime:
            self._watch_actuator(now)
        if self.publisher.due(now):
            self._check_worker()
            self.publisher.publish(self.status())
        return acted

    def _while_fit_waits(self, waited_s: float) -> None:
        """Liveness while the frame path waits for the wind-fit worker (a loaded machine, a
        stopped worker): the status goes on at its rate and, in realtime, past the stall
        timeout the lines hold (this frame's setpoints come late: nothing is acted on meanwhile)."""
        now = time.monotonic()
        self._note_statuses(now)
        if self._realtime and waited_s > self.config.links.stall_timeout_s and not self._waiting_for_fit:
            self._waiting_for_fit = True
            self.freezes += 1
            self.actuator.hold("waiting for the wind-fit worker")
        if self.publisher.due(now):
            self._check_worker()
            self.publisher.publish(self.status())

    def _note_statuses(self, now: float) -> None:
        """Drain the actuator's statuses; note when each line last reported, and whether on its own."""
        self._positions = self.actuator.poll_status(timeout_s=0.0)
        for line, status in self._positions.items():
            previous = self._status_seen.get(line)
            if status is not previous:  # a new status came from this line
                if previous is not None and status.sequence_echo == previous.sequence_echo:
                    self._reports_alone.add(line)  # no new command echoed: a periodic status
                self._status_seen[line] = status
                self._status_wall[line] = now

    def _check_worker(self) -> None:
        """Raise the alarm once when the wind-fit worker is lost (dead, or given up on)."""
        runner = self.pipeline.fit_runner
        if not self._worker_lost and not runner.check_worker():
            self._worker_lost = True
            reasons = getattr(runner, "fallback_reasons", [])
            self.alarms.append(f"wind-fit worker lost ({reasons[-1] if reasons else 'unknown'}): fits run inline")

    def _watch_actuator(self, now: float) -> None:
        """The safe state for a line silent on the wall clock (the frame clock may stand still)."""
        if self.actuator.state == "safe":
            return
        timeout = self.config.links.actuator_status_timeout_s
        silent = [line for line, t in self._status_wall.items() if line in self._reports_alone and now - t > timeout]
        if silent:
            self.actuator.safe_state(f"line {silent[0]} silent (no status for {timeout:g} s)" if len(silent) == 1
                                     else f"lines {silent} silent (no status for {timeout:g} s)")

    def _receive(self, timeout_s: float):
        """The RTC client's next event; with ``links.busy_poll`` by spinning, not sleeping."""
        if not self._busy_poll:
            return self.rtc.receive(timeout_s)
        deadline = time.monotonic() + timeout_s
        while True:
            event = self.rtc.receive(0.0)
            if event is not None or time.monotonic() >= deadline:
                return event

    def _on_frame_set(self, frames) -> None:
        t0 = time.perf_counter()
        if not self._started:
            self.controller.start()
            self._started = True
        elif frames.restarted:
            self._on_rtc_restart(frames)
        if self.frozen:
            self.publisher.expedite()  # acting again: say so now
        self.frozen = False
        res = np.stack([frames.frames[name].residual_slopes for name in self.names])  # m/m: the RTC client converts
        cmd = np.stack([frames.frames[name].commands for name in self.names])
        index = frames.frame_counter + self._index_offset
        t = index / self.frame_rate_hz
        self.clock.set_reference(t, frames.timestamp_ns)
        if self.accelerometers is not None:
            self.accelerometers.on_frame_set(t)
        out = self.pipeline.on_frames(res, cmd, t)
        self._waiting_for_fit = False
        if self.mode == MODE_PREX_WOOFER:
            sp = self.controller.on_ao_frame(out.pistons, quality=out.quality, wind_state=out.wind_state, now_s=t)
        else:
            sp = self.controller.on_ao_frame(None)
        # The actuator's clock (heartbeats, silent-line timeout) is the frame clock too: a
        # lock-stepped plant's node reports on simulated time, and a telemetry stall (no
        # frames, lines holding) must not read as a silent actuator. After a gap (a stall,
        # frames lost) the clock jumps: the statuses of the gap count as of now.
        if self.last_frame_index is not None and index - self.last_frame_index > 1:
            self.actuator.bridge_clock(t)
        self.actuator.send(sp, now_s=t)
        self.last_counter = frames.frame_counter
        self.last_frame_index = index
        self._last_timestamp_ns = frames.timestamp_ns
        self._last_set_wall = time.monotonic()
        self._last_setpoints = np.asarray(sp, dtype=float)
        self._last_pistons = np.asarray(out.pistons, dtype=float)
        if not self.record:
            return
        log = self.log
        log.step_s.append(time.perf_counter() - t0)
        log.frame_counter.append(index)
        log.setpoints_m.append(np.array(sp, dtype=float))
        log.pistons_m.append(np.asarray(out.pistons, dtype=float))
        log.gate_weight.append(self.controller.gate.weight if self.mode == MODE_PREX_WOOFER else 0.0)

    def run(self, until_counter: int | None = None, duration_s: float | None = None,
            should_stop: Callable[[], bool] | None = None, idle_timeout_s: float | None = None) -> None:
        """Run until the frame of index ``until_counter`` (the frame counter, continued across
        RTC restarts: :attr:`last_frame_index`) was acted on, ``duration_s`` passed,
        ``should_stop()`` or no telemetry for ``idle_timeout_s`` (after the first frame)."""
        start = time.monotonic()
        last_frame = start
        while True:
            if self.step(timeout_s=0.01):
                last_frame = time.monotonic()
                if (until_counter is not None and self.last_frame_index is not None
                        and self.last_frame_index >= until_counter):
                    return
            now = time.monotonic()
            if duration_s is not None and now - start >= duration_s:
                return
            if should_stop is not None and should_stop():
                return
            if idle_timeout_s is not None and self._started and now - last_frame > idle_timeout_s:
                return

    def _on_rtc_restart(self, frames) -> None:
        """The RTC's stream began again (docs/protocol.md section 8): check, re-clock, restart P-REx.

        Raises
        ------
        RTCRestartError
            If the RTC's static data cannot be fetched or differ from what the pipeline was
            built for; the lines are then holding.
        """
        from drivers.rtc_client import RTCLinkError

        self.rtc_restarts += 1
        try:
            changed = [f"{name}: {what}" for name, before in zip(self.names, self.static)
                       for what in static_changes(before, self.rtc.fetch_static(name))]
        except RTCLinkError as exc:
            self.actuator.hold("RTC restarted, static data unavailable")
            raise RTCRestartError(f"the RTC restarted and its static data could not be fetched: {exc}") from exc
        if changed:
            self.actuator.hold("RTC restarted with other static data")
            raise RTCRestartError("the RTC restarted with other static data (" + "; ".join(changed)
                                  + "): the controller must be restarted for the new geometry")
        # The exposure times bridge the outage (the RTC's clock runs on while its counter
        # starts again); the wall clock only if they do not increase.
        rate = self.frame_rate_hz
        elapsed_s = (frames.timestamp_ns - self._last_timestamp_ns) * 1e-9
        if not elapsed_s > 0:
            elapsed_s = time.monotonic() - self._last_set_wall
        index = self.last_frame_index + max(1, round(elapsed_s * rate))
        self._index_offset = index - frames.frame_counter
        self.pipeline.reset()
        self.controller.restart_tweeter()

    def drain(self, quiet_s: float = 0.2) -> None:
        """Handle whatever is still queued, until the links have been quiet for ``quiet_s``."""
        quiet_since = time.monotonic()
        while time.monotonic() - quiet_since < quiet_s:
            before = self.rtc.counters()
            self.step(timeout_s=0.02)
            if self.rtc.counters() != before:
                quiet_since = time.monotonic()

    # ------------------------------------------------------------------ status

    def verdict(self) -> str:
        """``waiting``, ``ok``, ``degraded``, ``frozen`` or ``safe`` (with the reason), as in the status message.

        ``ok`` only while frame sets are acted on (none yet: ``waiting``; none for the stall
        timeout: ``frozen``), every helper is alive and, when the woofer uses them, the
        accelerometers' samples come (``degraded`` otherwise).
        """
        if self.actuator.state == "safe":
            reason = self.actuator.alarms[-1] if self.actuator.alarms else "fault"
            return f"safe: {reason}"
        if not self._started:
            return "waiting: no frame set yet"
        if self._waiting_for_fit:
            return "frozen: waiting for the wind-fit worker"
        if self.frozen or self.rtc.stalled:
            return "frozen: telemetry stalled"
        if self._worker_lost:
            return "degraded: wind-fit worker lost, fits inline"
        if self.accelerometers is not None and self.accelerometers.state != LIVE:
            what = "stalled" if self.accelerometers.state == STALE else "no sample yet"
            return f"degraded: accelerometers {what}, woofer on the FT alone"
        return "ok"

    def status(self) -> dict:
        """The status object of docs/protocol.md section 6 (:func:`~prex_ctrl.runtime.status.status_message`).

        The delay-line clips are the controller's limiter's (``counters.controller``); the
        actuator's counters are its link's (commands, retries, refusals, status ledger).
        """
        counters = {"rtc": self.rtc.counters(), "actuator": self.actuator.counters(),
                    "freezes": self.freezes, "rtc restarts": self.rtc_restarts,
                    "alarms": list(self.actuator.alarms) + self.alarms,
                    "controller": self.controller.counters, "wind fits": self.wind_fit_counters()}
        message = status_message(names=self.names, estimates=self.pipeline.estimates, pistons_m=self._last_pistons,
                                 lines=self.actuator.lines, setpoints_m=self._last_setpoints,
                                 frame_counter=self.last_counter, verdict=self.verdict(), counters=counters,
                                 gain_calibration=gain_calibration_status(self.names, self.controller.calibration))
        message["accelerometers"] = ({"state": "off"} if self.accelerometers is None
                                     else self.accelerometers.status())
        message.update(self._display_fields())
        return message

    def _display_fields(self) -> dict:
        """Mode, time, Kalman state, delay lines against stroke, residual OPD (docs/protocol.md section 6)."""
        limiter = self.controller.limiter
        time_s = None if self.last_frame_index is None else self.last_frame_index / self.frame_rate_hz
        return display_fields(mode=self.mode, time_s=time_s, names=self.names, kalman=self.pipeline.kalman,
                              lines=self.actuator.lines, positions=self._positions, centre_m=limiter.centre_m,
                              stroke_m=limiter.stroke_m, residual=self.residual)

    def wind_fit_counters(self) -> dict:
        """Where the wind fits ran, how many, how many fell back inline, the longest wait (s)."""
        pipeline = self.pipeline
        runner = pipeline.fit_runner
        return {"runner": runner.kind, "worker pid": getattr(runner, "worker_pid", None),
                "worker alive": bool(getattr(runner, "alive", True)),
                "fits": pipeline.fit_count, "fallbacks": int(runner.fallbacks),
                "fallback reasons": list(getattr(runner, "fallback_reasons", []))[-3:],
                "longest wait s": pipeline.longest_fit_wait_s}

    # ------------------------------------------------------------------ shutdown

    def close(self) -> None:
        """Leave the actuator holding (or safe), close the links."""
        try:
            self.actuator.close()
        finally:
            self._release()

    def _release(self) -> None:
        """Stop the wind-fit worker and close the sockets (not the actuator)."""
        if self.pipeline is not None:
            self.pipeline.close()
        self.rtc.close()
        if self.publisher is not None:
            self.publisher.close()
        if self._own_context:
            self.context.term()

    def __enter__(self) -> ControllerNode:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _warm_up(pipeline: PrexPipeline, subap_mask: np.ndarray, n_commands: int) -> None:
    """Run a throwaway pipeline to its first wind fit on a synthetic moving field.

    numba compiles the covariance and fit kernels on their first call (seconds on a cold
    cache); inside the loop that would stall one frame for that long.
    """
    frames = pipeline.window_frames + pipeline.fit_delay_frames + 1
    slopes = warm_up_slopes(subap_mask, frames)
    commands = np.zeros((pipeline.n_telescopes, n_commands))
    for k in range(frames):
        pipeline.on_frames(np.broadcast_to(slopes[k], (pipeline.n_telescopes, *slopes.shape[1:])), commands,
                           k * pipeline.dt)
