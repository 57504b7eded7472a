"""The controller's configuration schema: the instrument it works with, its loop and its links.

Sections (``docs/user_guide.md`` has the full key reference):

- the instrument, as the controller sees it: ``telescope`` (aperture), ``ao`` (the AO loop's
  rate and delay), ``array`` (telescopes and stations), ``fringe_tracker`` (its rate, latency
  and photon budget, which set the woofer's rate and noise);
- the controller: ``controller`` (mode, woofer, P-REx windows) and ``actuator_limits`` (what the
  real delay line accepts);
- the links: ``links`` (endpoints, actuator backend, CAN bus, security).

The plant's own models (atmosphere, WFS noise, mirrors, delay-line dynamics, vibrations, the
simulation clock) are the plant's schema, ``hil_sim.config``, which extends :class:`Config`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from prex_ctrl.config.loader import ConfigError, bounded, non_negative, positive
from prex_ctrl.control.modes import CONTROLLER_MODES, MODE_PREX_WOOFER, WOOFER_MODELS

__all__ = ["TelescopeConfig", "AOLoopConfig", "StationConfig", "ArrayConfig", "FringeTrackerConfig",
           "ControllerConfig", "SecurityConfig", "CanBusConfig", "LinksConfig",
           "ActuatorLimitsConfig", "AccelerometersConfig", "Config", "CONTROLLER_MODES", "ACTUATOR_BACKENDS"]

#: Piston-actuator backends of the driver registry (``links.actuator``), declared here because
#: the controller core may not import ``drivers`` and a bad name must be refused at load time;
#: ``tests/test_registry_names.py`` holds them equal to ``drivers.actuators.BACKEND_NAMES``, and
#: ``open_actuator`` checks the name again against its registry.
ACTUATOR_BACKENDS = ("virtual", "can", "zmq")


@dataclass(frozen=True)
class TelescopeConfig:
    """Pupil of every telescope of the array.

    Attributes
    ----------
    diameter_m : float
        Outer pupil diameter, m.
    central_obstruction_m : float
        Diameter of the central obstruction, m (0 for none).
    pupil_pixels_per_subaperture : int
        Pupil sampling of the simulation: pixels across one subaperture.
    """

    diameter_m: float = bounded(0.1, 50.0)
    central_obstruction_m: float = non_negative()
    pupil_pixels_per_subaperture: int = bounded(2, 32)

    def check(self, path: str) -> None:
        if self.central_obstruction_m >= self.diameter_m:
            raise ConfigError(
                f"{path}.central_obstruction_m: must be < diameter_m "
                f"({self.diameter_m} m), got {self.central_obstruction_m} m"
            )


@dataclass(frozen=True)
class AOLoopConfig:
    """Integrator AO loop.

    Attributes
    ----------
    frame_rate_hz : float
        WFS frame rate, Hz.
    loop_gain : float
        Integrator gain.
    loop_delay_frames : int
        k >= 1: the residual slopes of frame n are measured with the commands
        of frame n - k applied, so S_pol[n] = S_res[n] + IM @ V[n - k].
    integrator_leak : float
        Leak per frame, 0 for a pure integrator.
    regularisation : float
        Tikhonov weight of the reconstructor, relative to the largest
        eigenvalue of IM^T IM.
    """

    frame_rate_hz: float = bounded(1.0, 1e4)
    loop_gain: float = bounded(0.0, 1.0, low_open=True)
    loop_delay_frames: int = bounded(1, 10)
    integrator_leak: float = bounded(0.0, 0.5)
    regularisation: float = bounded(0.0, 1.0)


@dataclass(frozen=True)
class StationConfig:
    """A telescope at its station, VLTI frame coordinates (m)."""

    name: str
    x_m: float = bounded(-1e4, 1e4)
    y_m: float = bounded(-1e4, 1e4)


@dataclass(frozen=True)
class ArrayConfig:
    """The interferometric array: its telescopes and their stations."""

    telescopes: list[StationConfig] = field(default_factory=list)

    def check(self, path: str) -> None:
        if not self.telescopes:
            raise ConfigError(f"{path}.telescopes: at least one telescope is required")
        names = [t.name for t in self.telescopes]
        if len(set(names)) != len(names):
            raise ConfigError(f"{path}.telescopes: names must be unique, got {names}")


@dataclass(frozen=True)
class FringeTrackerConfig:
    """Fringe tracker measuring the residual OPD of every baseline.

    Attributes
    ----------
    rate_hz : float
        Measurement rate, Hz (exposure = 1 / rate).
    latency_s : float
        Delay from the end of an exposure to the measurement being available, s.
    wavelength_m : float
        Fringe-tracking wavelength, m.
    photons_per_exposure : float
        Photons per baseline per exposure (sets the noise); for the plant's fringe-measuring
        tracker, at full fibre coupling (the detected count follows the AO Strehl).
    visibility : float
        Fringe visibility.
    noise_rms_m : float or None
        Explicit OPD noise rms, m; overrides the photon-noise estimate.
    """

    #: Keys of this section that the plant's schema adds (``hil_sim.config``): the simulated
    #: tracker's model. The controller's loader leaves them to it.
    OTHER_SCHEMA_KEYS: ClassVar[tuple[str, ...]] = ("model",)

    rate_hz: float = positive()
    latency_s: float = non_negative()
    wavelength_m: float = bounded(5e-7, 2e-5)
    photons_per_exposure: float = positive()
    visibility: float = bounded(0.0, 1.0, low_open=True)
    noise_rms_m: float | None = non_negative(default=None)


@dataclass(frozen=True)
class ControllerConfig:
    """The production controller's settings (``prex run``; ``prex hil`` and ``prex tune`` tune their own).

    Attributes
    ----------
    mode : {"open", "woofer", "prex+woofer"}
        ``open``: delay lines held; ``woofer``: fringe-tracker loop alone; ``prex+woofer``:
        P-REx feed-forward plus the woofer.
    woofer_gain : float
        Woofer integrator gain per FT measurement (``prex tune`` designs it).
    crossover_hz : float
        Tweeter high-pass crossover, Hz (0 = none).
    wind_window_s : float
        Telemetry window of each wind fit, s.
    wind_every_s : float
        Interval between wind fits, s.
    wind_fit_delay_s : float
        From the end of a wind fit's window to the frame its wind takes effect, s (shorter than
        ``wind_every_s``): the time the fit has off the frame path. The same in every run of a
        config, so where the fit runs does not change the result.
    wind_fit_runner : {"process", "inline"}
        Where the controller node (``prex run``, ``prex hil`` over links) fits the wind:
        ``process``, a worker process beside the frame path (no 6-15 ms fit inside a frame);
        ``inline``, in the frame path. The in-process loop (``--links in-process``) and the
        offline tools always fit inline.
    gain_calibration : bool
        Regress the fringe tracker's OPD increments on P-REx's and scale P-REx's increments
        by the learnt gain per telescope (:mod:`prex_ctrl.control.prex_calibration`), in
        ``prex+woofer``: removes an optical-gain or interaction-matrix scale error online. On by
        default: it leaves the ideal sensors' residual as it is and removes the image-based
        sensors' scale error (``benchmarks/bench_gain_calibration.py``).
    gain_calibration_window_s : float
        Averaging window of the regressed increments, s (the FT's white noise is averaged
        down over it; P-REx's slow drift, the woofer's, stays out of the increments).
    gain_calibration_drift_per_sqrt_s : float
        Random-walk rate of the true gains the filter allows, 1/sqrt(s): the larger, the
        faster the gains follow a change and the noisier they are.
    gain_calibration_gate_probability : float
        False-rejection probability of the chi-square innovation gate: a window whose
        normalised innovation squared exceeds the ``1 - p`` quantile (a fringe jump, an
        outlier) is rejected and counted.
    gain_calibration_noise_windows : float
        Averaging length, windows, of the increments' noise variance learnt from the
        accepted innovations.
    gain_calibration_min, gain_calibration_max : float
        Range of the gains applied (the estimate itself is kept unclipped).
    gain_calibration_delay_line_latency_s : float
        The delay lines' latency from setpoint to position, s: the regression adds the
        position of the time the FT measured to its residual, so it needs this delay.
    woofer_model : {"integrator", "state_space"}
        ``integrator``: today's integrator woofer; ``state_space``: a Kalman filter over the
        turbulence remainder and the vibration lines it identifies in the FT data, with a
        predictive command (``woofer_gain`` is then its turbulence gain, in (0, 1)).
    woofer_max_modes : int
        Most vibration lines the state-space woofer models per baseline (0: none).
    woofer_command_delay_s : float
        State-space woofer: from a setpoint's computation to the delay line's response, s, as
        a continuous-time delay (the link, the line's latency and its group delay). 2.2 ms for
        the VLTI preset's delay line in the plant: one 1 ms clock tick, then 1.7 ms measured
        from its phase at 13-166 Hz (1 ms latency and its 200 Hz piezo), less half a tick
        (a sampled command that reaches sample k switches at k - 1/2 in continuous time).
    woofer_identify_window_s : float
        State-space woofer: FT history the vibration lines are identified on, s.
    """

    mode: str = MODE_PREX_WOOFER
    woofer_gain: float = bounded(0.0, 2.0, low_open=True, default=0.3)
    crossover_hz: float = non_negative(default=0.0)
    wind_window_s: float = bounded(0.1, 60.0, default=2.0)
    wind_every_s: float = bounded(0.01, 60.0, default=1.0)
    wind_fit_delay_s: float = bounded(0.0, 10.0, default=0.1)
    wind_fit_runner: str = "process"
    gain_calibration: bool = True
    gain_calibration_window_s: float = bounded(0.002, 10.0, default=0.1)
    gain_calibration_drift_per_sqrt_s: float = bounded(0.0, 1.0, default=0.01)
    gain_calibration_gate_probability: float = bounded(1e-12, 0.5, default=1e-3)
    gain_calibration_noise_windows: float = bounded(1.0, 1e6, default=50.0)
    gain_calibration_min: float = bounded(0.01, 100.0, default=0.2)
    gain_calibration_max: float = bounded(0.01, 100.0, default=5.0)
    gain_calibration_delay_line_latency_s: float = bounded(0.0, 1.0, default=0.001)
    woofer_model: str = "integrator"
    woofer_max_modes: int = bounded(0, 32, default=8)
    woofer_command_delay_s: float = bounded(0.0, 0.1, default=2.2e-3)
    woofer_identify_window_s: float = bounded(0.5, 60.0, default=4.0)

    def check(self, path: str) -> None:
        if self.mode not in CONTROLLER_MODES:
            raise ConfigError(f"{path}.mode: expected one of {', '.join(CONTROLLER_MODES)}, got {self.mode!r}")
        if self.woofer_model not in WOOFER_MODELS:
            raise ConfigError(f"{path}.woofer_model: expected one of {', '.join(WOOFER_MODELS)}, "
                              f"got {self.woofer_model!r}")
        if self.woofer_model == "state_space" and not self.woofer_gain < 1.0:
            raise ConfigError(f"{path}.woofer_gain: must be in (0, 1) with woofer_model = 'state_space' "
                              f"(the turbulence state's Kalman gain), got {self.woofer_gain}")
        # The runner registry itself (its module loads the estimator, so only when checking).
        from prex_ctrl.estimation.wind_fit_runner import FIT_RUNNERS

        if self.wind_fit_runner not in FIT_RUNNERS:
            raise ConfigError(f"{path}.wind_fit_runner: expected one of {', '.join(FIT_RUNNERS)}, "
                              f"got {self.wind_fit_runner!r}")
        if not self.wind_fit_delay_s < self.wind_every_s:
            raise ConfigError(f"{path}.wind_fit_delay_s: must be shorter than wind_every_s "
                              f"({self.wind_every_s} s), got {self.wind_fit_delay_s} s")
        if not self.gain_calibration_min < self.gain_calibration_max:
            raise ConfigError(f"{path}.gain_calibration_min: must be below gain_calibration_max "
                              f"({self.gain_calibration_max}), got {self.gain_calibration_min}")


@dataclass(frozen=True)
class SecurityConfig:
    """ZeroMQ transport security (prex-wire 1, "Security").

    Every TCP endpoint uses CURVE; plain sockets are refused unless ``allow_plain`` is true
    and the endpoint is ipc or loopback TCP. Key files are those written by
    ``zmq.auth.create_certificates`` (``NAME.key`` public, ``NAME.key_secret`` secret).

    Attributes
    ----------
    curve : bool
        Use CURVE authentication and encryption.
    allow_plain : bool
        Allow unencrypted sockets on ipc and loopback TCP only.
    server_secret_key_file, server_public_key_file : str or None
        Key pair of the binding side (RTC, actuator node, controller status).
    client_secret_key_file, client_public_key_file : str or None
        Key pair of the connecting side.
    authorized_clients_dir : str or None
        Directory of the public keys a server accepts; any other client is refused.
    """

    curve: bool = False
    allow_plain: bool = True
    server_secret_key_file: str | None = None
    server_public_key_file: str | None = None
    client_secret_key_file: str | None = None
    client_public_key_file: str | None = None
    authorized_clients_dir: str | None = None

    def check(self, path: str) -> None:
        if self.curve:
            for name in ("server_public_key_file", "client_secret_key_file", "client_public_key_file"):
                if getattr(self, name) is None:
                    raise ConfigError(f"{path}.{name}: required when curve = true")


@dataclass(frozen=True)
class CanBusConfig:
    """python-can bus of the CAN actuator backend.

    Attributes
    ----------
    interface : str
        python-can interface: ``"virtual"`` (in-process twin), ``"zmq_ipc"`` (between the
        processes of this host, never beyond it), ``"socketcan"`` (hardware), or
        ``"udp_multicast"`` (between hosts: its frames go out on the network, so only where
        a user names it).
    channel : str
        Channel of that interface (e.g. ``"can0"``, a ``zmq_ipc`` bus name or directory, a
        multicast group address).
    bitrate : int
        Bus bit rate, bit/s (used by hardware interfaces).
    port : int or None
        UDP port of the ``udp_multicast`` interface (None: python-can's default).
    """

    interface: str = "virtual"
    channel: str = "prex"
    bitrate: int = bounded(10_000, 8_000_000, default=1_000_000)
    port: int | None = bounded(1, 65535, default=None)

    @property
    def bus_options(self) -> dict:
        """Extra keyword arguments of ``can.Bus`` for this interface."""
        return {} if self.port is None else {"port": self.port}


@dataclass(frozen=True)
class LinksConfig:
    """Real-time links: AO telemetry in, actuator commands out (docs/protocol.md).

    Attributes
    ----------
    telemetry_endpoint : str
        RTC telemetry PUB (the RTC binds; the controller connects).
    static_endpoint : str
        RTC static-data REP.
    fringe_endpoint : str or None
        Fringe-tracker measurements PUB; None = on the telemetry socket.
    accelerometer_endpoint : str or None
        Accelerometer samples PUB (``accelerometers.enabled``); None = on the telemetry socket.
    status_endpoint : str
        Controller status PUB (the controller binds).
    status_rate_hz : float
        Controller status rate, Hz.
    stall_timeout_s : float
        Telemetry silence after which the tweeter freezes and the actuator holds, s.
    request_timeout_s : float
        Timeout of one static-data request, s (retried ``request_retries`` times).
    request_retries : int
        Static-data request attempts.
    actuator : {"virtual", "can", "zmq"}
        Actuator backend (driver registry name).
    actuator_command_endpoint, actuator_status_endpoint : str
        ZeroMQ actuator node: command SUB and status PUB (the node binds).
    delay_lines : list of int
        Delay-line index (0-7, as on CAN) of each telescope, in ``array.telescopes`` order;
        empty = 0, 1, 2, ...
    send_retries : int
        Transport retries of one setpoint before the safe state.
    actuator_status_timeout_s : float
        An actuator silent for longer is an alarm and the safe state, s.
    can : CanBusConfig
        The CAN bus.
    security : SecurityConfig
        CURVE keys and the plain-socket policy.
    busy_poll : bool
        The controller spins on its telemetry sockets instead of sleeping in ``poll``: saves
        the wake-up of the frame path (~0.1-0.2 ms a frame on a VM) at the cost of a whole
        core; only with a core to spare (an isolated CPU), never on a shared machine.
    start_timeout_s : float
        A plant node started on its own: the longest it waits for its controller to subscribe
        and reach every delay line, s. ``prex hil`` over the links starts by handshake instead
        (plant and controller wait for each other as long as the other's process lives).
    rtc_pixel_scale_arcsec : float or None
        WFS detector pixel scale of the RTC's slopes, arcsec per pixel: the RTC client
        converts slopes in pixels to m/m with it (the static data carries no pixel scale);
        needed only when the RTC declares ``slope_units = "pixel"``.
    max_slope_rad : float
        Largest ``|slope|`` of a valid subaperture the controller accepts, m/m; a frame with
        a larger one is dropped as ``out of range`` (default: 10 x a 2 arcsec field of view).
    max_dm_command : float or None
        Largest ``|DM command|`` accepted (units of the interaction matrix's columns): far
        beyond any DM's range in any unit (volts, metres, DAC counts), it stops numbers that
        would overflow the pseudo-open-loop slopes; None: any finite value.
    """

    telemetry_endpoint: str = "ipc:///tmp/prex-rtc-telemetry"
    static_endpoint: str = "ipc:///tmp/prex-rtc-static"
    fringe_endpoint: str | None = None
    accelerometer_endpoint: str | None = None
    status_endpoint: str = "ipc:///tmp/prex-status"
    status_rate_hz: float = bounded(0.1, 1000.0, default=10.0)
    stall_timeout_s: float = bounded(1e-3, 60.0, default=0.1)
    request_timeout_s: float = bounded(1e-3, 60.0, default=1.0)
    request_retries: int = bounded(1, 100, default=3)
    actuator: str = "zmq"
    actuator_command_endpoint: str = "ipc:///tmp/prex-dl-command"
    actuator_status_endpoint: str = "ipc:///tmp/prex-dl-status"
    delay_lines: list[int] = field(default_factory=list)
    send_retries: int = bounded(0, 100, default=3)
    actuator_status_timeout_s: float = bounded(1e-3, 60.0, default=0.5)
    can: CanBusConfig = field(default_factory=CanBusConfig)
    security: SecurityConfig = field(default_factory=SecurityConfig)
    busy_poll: bool = False
    start_timeout_s: float = bounded(1.0, 3600.0, default=120.0)
    rtc_pixel_scale_arcsec: float | None = positive(default=None)
    max_slope_rad: float = positive(default=1e-4)
    max_dm_command: float | None = positive(default=1e9)

    def check(self, path: str) -> None:
        if self.actuator not in ACTUATOR_BACKENDS:
            raise ConfigError(f"{path}.actuator: expected one of {', '.join(ACTUATOR_BACKENDS)}, "
                              f"got {self.actuator!r}")
        for i, line in enumerate(self.delay_lines):
            if not 0 <= line <= 7:
                raise ConfigError(f"{path}.delay_lines[{i}]: delay-line index 0-7 (CAN id nibble), got {line}")
        if len(set(self.delay_lines)) != len(self.delay_lines):
            raise ConfigError(f"{path}.delay_lines: indices must be distinct, got {self.delay_lines}")


@dataclass(frozen=True)
class ActuatorLimitsConfig:
    """What the real delay-line actuator accepts: the controller's safety limits.

    These are the limits of the hardware the commands go to, set by the controller's side
    (``[actuator_limits]``), not read from the simulated delay line's model (``[delay_line]``):
    the two are different things that the default presets happen to set alike.

    Attributes
    ----------
    stroke_m : float
        Accepted half-range of the OPD setpoint about the centre, m: setpoints are clipped to
        centre +- stroke_m.
    slew_rate_m_s : float
        Largest accepted rate of change of the setpoint, m/s (per command period:
        slew_rate_m_s / frame rate).
    """

    stroke_m: float = positive()
    slew_rate_m_s: float = positive()


@dataclass(frozen=True)
class AccelerometersConfig:
    """The telescopes' mirror accelerometers (the VLTI's MANHATTAN II system: accelerometers on
    the UTs' M1-M3 whose vibration OPD is fed forward to the delay lines; Di Lieto et al. 2007,
    ICALEPCS, ROAA05, for its first version).

    One stream per telescope of the OPD-equivalent acceleration of the mirrors (the sensors'
    combination into OPD is the sensor system's), sampled at ``rate_hz``, through the sensors'
    band (a 2nd-order Butterworth band-pass ``highpass_hz`` - ``lowpass_hz``), plus white noise.
    An accelerometer sees the mirrors' motion (the vibration lines), not the atmosphere nor
    the internal seeing.

    Attributes
    ----------
    enabled : bool
        Whether the stream exists and the state-space woofer uses it.
    rate_hz : float
        Sampling rate, Hz (a divisor of the plant clock).
    highpass_hz, lowpass_hz : float
        The sensors' band, Hz. Assumption: 1 Hz (piezo accelerometers' roll-off) to 400 Hz
        (anti-aliasing at 1 kHz).
    noise_m_s2_rthz : float
        White noise floor, m/s^2/sqrt(Hz) OPD-equivalent. Assumption: 2e-5 (a seismic piezo
        accelerometer's floor of a few ug/sqrt(Hz) at 10-100 Hz).
    stall_timeout_s : float
        The controller node (``prex run``): no sample for this long on the frame clock and the
        stream is stale; the feed-forward stops and the woofer goes on with the FT alone, s.
    """

    enabled: bool = False
    rate_hz: float = positive(default=1000.0)
    highpass_hz: float = positive(default=1.0)
    lowpass_hz: float = positive(default=400.0)
    noise_m_s2_rthz: float = non_negative(default=2e-5)
    stall_timeout_s: float = bounded(1e-3, 60.0, default=0.05)

    def check(self, path: str) -> None:
        if not self.highpass_hz < self.lowpass_hz < 0.5 * self.rate_hz:
            raise ConfigError(f"{path}: need highpass_hz < lowpass_hz < rate_hz / 2, got {self.highpass_hz}, "
                              f"{self.lowpass_hz}, {self.rate_hz} Hz")


@dataclass(frozen=True, kw_only=True)
class Config:
    """What the controller needs of a run's configuration.

    ``hil_sim.config.PlantConfig`` extends it with the plant's sections; the controller's code
    takes either.
    """

    telescope: TelescopeConfig
    ao: AOLoopConfig
    array: ArrayConfig
    fringe_tracker: FringeTrackerConfig
    actuator_limits: ActuatorLimitsConfig
    links: LinksConfig = field(default_factory=LinksConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    accelerometers: AccelerometersConfig = field(default_factory=AccelerometersConfig)
    name: str = ""

    def check(self, path: str) -> None:
        n_lines = len(self.links.delay_lines)
        if n_lines and n_lines != len(self.array.telescopes):
            raise ConfigError(
                f"links.delay_lines: one delay-line index per telescope ({len(self.array.telescopes)} "
                f"in array.telescopes), got {n_lines}"
            )

    @property
    def delay_line_indices(self) -> list[int]:
        """Delay-line index of each telescope (``links.delay_lines``, default 0, 1, 2, ...)."""
        return list(self.links.delay_lines) or list(range(len(self.array.telescopes)))
