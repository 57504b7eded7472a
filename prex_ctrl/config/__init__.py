"""Typed, validated configuration read from TOML.

Layering (DESIGN.md, "Config"): the packaged preset ``vlti_gravity`` is the
embedded default; a user's file is laid over it (or over the preset it names
with a top-level ``base = "NAME"`` key); keyword overrides (dotted keys) come
last. Tables merge key by key; arrays of tables (layers, telescopes, vibration
lines) are replaced whole.

Every leaf is checked: an unknown key, a wrong type or a value out of range is
a :class:`ConfigError` whose message names the dotted key and the allowed
range. All quantities are SI with the unit in the key's name.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

DEFAULT_PRESET = "vlti_gravity"
#: Shack-Hartmann slope models of the plant (``wfs.model``).
WFS_MODELS = ("geometric", "diffractive")
_PRESET_PACKAGE = "prex_ctrl.presets"


class ConfigError(ValueError):
    """A configuration value is missing, unknown, mistyped or out of range."""


def _bounded(
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
    high_open: bool = False,
    default: Any = dataclasses.MISSING,
) -> Any:
    """Dataclass field with an allowed range, checked by :func:`_build`."""
    meta = {"range": (low, high, low_open, high_open)}
    if default is dataclasses.MISSING:
        return field(metadata=meta)
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


def _positive(**kw: Any) -> Any:
    return _bounded(0.0, None, low_open=True, **kw)


def _non_negative(**kw: Any) -> Any:
    return _bounded(0.0, None, **kw)


# --------------------------------------------------------------------------- sections


@dataclass(frozen=True)
class SimulationConfig:
    """Simulation clock and reproducibility.

    Attributes
    ----------
    seed : int
        Seed of every random generator of the run.
    duration_s : float
        Length of a run, s. Phase screens are sized for it (no wrap-around).
    clock_rate_hz : float
        Rate of the plant's common clock, Hz; the AO frame rate and the fringe
        tracker rate must divide it exactly.
    """

    seed: int = _non_negative()
    duration_s: float = _bounded(0.0, 3600.0, low_open=True)
    clock_rate_hz: float = _bounded(1.0, 1e5)


@dataclass(frozen=True)
class LayerConfig:
    """One frozen-flow turbulent layer.

    Attributes
    ----------
    altitude_m : float
        Layer altitude above the telescope, m.
    cn2_fraction : float
        Fraction of the integrated Cn2 in this layer; fractions sum to 1.
    wind_speed_m_s : float
        Layer speed, m/s.
    wind_direction_deg : float
        Direction of motion, degrees counter-clockwise from +x (WFS axes).
    """

    altitude_m: float = _bounded(0.0, 30_000.0)
    cn2_fraction: float = _bounded(0.0, 1.0, low_open=True)
    wind_speed_m_s: float = _bounded(0.0, 100.0)
    wind_direction_deg: float = _bounded(0.0, 360.0, high_open=True)


@dataclass(frozen=True)
class AtmosphereConfig:
    """Von Karman turbulence.

    Attributes
    ----------
    r0_m : float
        Fried parameter at 500 nm, m (integrated over all layers).
    L0_m : float
        Outer scale, m.
    layers : list of LayerConfig
        The layers; their ``cn2_fraction`` must sum to 1.
    """

    r0_m: float = _bounded(0.005, 2.0)
    L0_m: float = _bounded(1.0, 1e4)
    layers: list[LayerConfig] = field(default_factory=list)

    def check(self, path: str) -> None:
        if not self.layers:
            raise ConfigError(f"{path}.layers: at least one layer is required")
        total = sum(layer.cn2_fraction for layer in self.layers)
        if abs(total - 1.0) > 1e-6:
            raise ConfigError(
                f"{path}.layers: cn2_fraction values must sum to 1, got {total:.6g}"
            )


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

    diameter_m: float = _bounded(0.1, 50.0)
    central_obstruction_m: float = _non_negative()
    pupil_pixels_per_subaperture: int = _bounded(2, 32)

    def check(self, path: str) -> None:
        if self.central_obstruction_m >= self.diameter_m:
            raise ConfigError(
                f"{path}.central_obstruction_m: must be < diameter_m "
                f"({self.diameter_m} m), got {self.central_obstruction_m} m"
            )


@dataclass(frozen=True)
class WavefrontSensorConfig:
    """Shack-Hartmann wavefront sensor.

    Attributes
    ----------
    subapertures : int
        Subapertures across the pupil (N of the N x N grid).
    subaperture_pitch_m : float or None
        Optional explicit subaperture size on the pupil, m; if given it must
        tile the pupil exactly (``subapertures * pitch == diameter``).
    wavelength_m : float
        Sensing wavelength, m.
    field_of_view_arcsec : float
        Field of view of one subaperture, arcsec.
    pixel_scale_arcsec : float
        Detector pixel scale, arcsec/pixel; the field must be a whole number of pixels.
    min_illumination : float
        Minimum illuminated fraction for a subaperture to be valid.
    photons_per_subaperture : float
        Detected photons per subaperture per frame; 0 means noiseless.
    read_noise_electrons : float
        Detector read noise, e- rms per pixel.
    model : {"geometric", "diffractive"}
        Slope model: ``"geometric"`` (mean wavefront gradient per subaperture, linear) or
        ``"diffractive"`` (spot images from the subaperture's field, pixelated, centroided).
    """

    subapertures: int = _bounded(1, 128)
    wavelength_m: float = _bounded(3e-7, 5e-6)
    field_of_view_arcsec: float = _positive()
    pixel_scale_arcsec: float = _positive()
    min_illumination: float = _bounded(0.0, 1.0, low_open=True)
    photons_per_subaperture: float = _non_negative()
    read_noise_electrons: float = _non_negative()
    subaperture_pitch_m: float | None = _positive(default=None)
    model: str = "geometric"

    def check(self, path: str) -> None:
        if self.model not in WFS_MODELS:
            raise ConfigError(f"{path}.model: expected one of {', '.join(WFS_MODELS)}, got {self.model!r}")
        pixels = self.field_of_view_arcsec / self.pixel_scale_arcsec
        if abs(pixels - round(pixels)) > 1e-6 or round(pixels) < 2:
            raise ConfigError(
                f"{path}.field_of_view_arcsec: must be a whole number (>= 2) of "
                f"pixel_scale_arcsec ({self.pixel_scale_arcsec}\"), got {pixels:.4g} pixels"
            )


@dataclass(frozen=True)
class DeformableMirrorConfig:
    """Deformable mirror and tip-tilt mirror.

    Attributes
    ----------
    layout : str
        ``"fried"`` (an actuator at every corner of every valid subaperture)
        or ``"rings"`` (concentric electrode rings, a bimorph stand-in).
    actuators : int or None
        Expected number of DM actuators, checked against the geometry.
    coupling : float
        Influence of one actuator at one actuator spacing (Gaussian influence).
    tip_tilt_mirror : bool
        Whether a separate tip-tilt mirror is present (2 more commands).
    ring_actuators : list of int
        Actuators per ring, innermost first (``"rings"`` only).
    actuator_radius_frac : float
        Outer extent of the rings, in pupil diameters (``"rings"`` only).
    """

    layout: str
    coupling: float = _bounded(0.01, 0.6)
    tip_tilt_mirror: bool = True
    actuators: int | None = _bounded(1, 100_000, default=None)
    ring_actuators: list[int] = field(default_factory=list)
    actuator_radius_frac: float = _bounded(0.0, 1.0, low_open=True, default=0.5)

    def check(self, path: str) -> None:
        if self.layout not in ("fried", "rings"):
            raise ConfigError(f"{path}.layout: must be 'fried' or 'rings', got {self.layout!r}")
        if self.layout == "rings":
            if not self.ring_actuators or min(self.ring_actuators) < 1:
                raise ConfigError(f"{path}.ring_actuators: the rings layout needs counts >= 1")
            if self.actuators is not None and sum(self.ring_actuators) != self.actuators:
                raise ConfigError(
                    f"{path}.ring_actuators: sum {sum(self.ring_actuators)} != "
                    f"{path}.actuators {self.actuators}"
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

    frame_rate_hz: float = _bounded(1.0, 1e4)
    loop_gain: float = _bounded(0.0, 1.0, low_open=True)
    loop_delay_frames: int = _bounded(1, 10)
    integrator_leak: float = _bounded(0.0, 0.5)
    regularisation: float = _bounded(0.0, 1.0)


@dataclass(frozen=True)
class StationConfig:
    """A telescope at its station, VLTI frame coordinates (m)."""

    name: str
    x_m: float = _bounded(-1e4, 1e4)
    y_m: float = _bounded(-1e4, 1e4)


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
class VibrationLineConfig:
    """One sinusoidal vibration line in a telescope's optical path."""

    telescope: str
    frequency_hz: float = _positive()
    amplitude_rms_m: float = _non_negative()


@dataclass(frozen=True)
class VibrationsConfig:
    """Instrument vibrations that the AO cannot see.

    Attributes
    ----------
    lines : list of VibrationLineConfig
        Sinusoidal lines.
    broadband_rms_m : float
        Rms of low-passed white OPD noise per telescope, m.
    broadband_corner_hz : float
        Corner frequency of the broadband noise, Hz.
    """

    lines: list[VibrationLineConfig] = field(default_factory=list)
    broadband_rms_m: float = _non_negative(default=0.0)
    broadband_corner_hz: float = _positive(default=20.0)


@dataclass(frozen=True)
class DelayLineConfig:
    """Two-stage delay line (carriage on rails + piezo translator)."""

    latency_s: float = _non_negative()
    piezo_bandwidth_hz: float = _positive()
    piezo_damping: float = _bounded(0.05, 2.0)
    piezo_stroke_m: float = _positive()
    carriage_bandwidth_hz: float = _positive()
    carriage_damping: float = _bounded(0.05, 2.0)
    carriage_stroke_m: float = _positive()
    slew_rate_m_s: float = _positive()
    readback_noise_m: float = _non_negative(default=0.0)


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
        Photons per baseline per exposure (sets the noise).
    visibility : float
        Fringe visibility.
    noise_rms_m : float or None
        Explicit OPD noise rms, m; overrides the photon-noise estimate.
    """

    rate_hz: float = _positive()
    latency_s: float = _non_negative()
    wavelength_m: float = _bounded(5e-7, 2e-5)
    photons_per_exposure: float = _positive()
    visibility: float = _bounded(0.0, 1.0, low_open=True)
    noise_rms_m: float | None = _non_negative(default=None)


#: Controller modes (``controller.mode``).
CONTROLLER_MODES = ("open", "woofer", "prex+woofer")

#: Where the controller node fits the wind (``controller.wind_fit_runner``;
#: :data:`prex_ctrl.estimation.wind_fit_runner.FIT_RUNNERS`).
WIND_FIT_RUNNERS = ("process", "inline")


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
    """

    mode: str = "prex+woofer"
    woofer_gain: float = _bounded(0.0, 2.0, low_open=True, default=0.3)
    crossover_hz: float = _non_negative(default=0.0)
    wind_window_s: float = _bounded(0.1, 60.0, default=2.0)
    wind_every_s: float = _bounded(0.01, 60.0, default=1.0)
    wind_fit_delay_s: float = _bounded(0.0, 10.0, default=0.1)
    wind_fit_runner: str = "process"

    def check(self, path: str) -> None:
        if self.mode not in CONTROLLER_MODES:
            raise ConfigError(f"{path}.mode: expected one of {', '.join(CONTROLLER_MODES)}, got {self.mode!r}")
        if self.wind_fit_runner not in WIND_FIT_RUNNERS:
            raise ConfigError(f"{path}.wind_fit_runner: expected one of {', '.join(WIND_FIT_RUNNERS)}, "
                              f"got {self.wind_fit_runner!r}")
        if not self.wind_fit_delay_s < self.wind_every_s:
            raise ConfigError(f"{path}.wind_fit_delay_s: must be shorter than wind_every_s "
                              f"({self.wind_every_s} s), got {self.wind_fit_delay_s} s")


#: Piston-actuator backends known to the driver registry (``links.actuator``).
ACTUATOR_BACKENDS = ("virtual", "can", "zmq")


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
        python-can interface: ``"virtual"`` (in-process twin), ``"udp_multicast"`` (between
        processes on one host), ``"socketcan"`` (hardware).
    channel : str
        Channel of that interface (e.g. ``"can0"``, a multicast group address).
    bitrate : int
        Bus bit rate, bit/s (used by hardware interfaces).
    port : int or None
        UDP port of the ``udp_multicast`` interface (None: python-can's default).
    """

    interface: str = "virtual"
    channel: str = "prex"
    bitrate: int = _bounded(10_000, 8_000_000, default=1_000_000)
    port: int | None = _bounded(1, 65535, default=None)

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
        HIL runs (`prex hil` over the links): the longest the plant process waits for the
        controller to subscribe and reach every delay line, and the controller for the plant,
        s. On a fresh install numba compiles the controller's kernels before its first
        command (measured 21 s on a 2-core VM), so this is generous.
    rtc_pixel_scale_arcsec : float or None
        WFS detector pixel scale of the RTC's slopes, arcsec per pixel: the RTC client
        converts slopes in pixels to m/m with it (the static data carries no pixel scale);
        needed only when the RTC declares ``slope_units = "pixel"``.
    """

    telemetry_endpoint: str = "ipc:///tmp/prex-rtc-telemetry"
    static_endpoint: str = "ipc:///tmp/prex-rtc-static"
    fringe_endpoint: str | None = None
    status_endpoint: str = "ipc:///tmp/prex-status"
    status_rate_hz: float = _bounded(0.1, 1000.0, default=10.0)
    stall_timeout_s: float = _bounded(1e-3, 60.0, default=0.1)
    request_timeout_s: float = _bounded(1e-3, 60.0, default=1.0)
    request_retries: int = _bounded(1, 100, default=3)
    actuator: str = "zmq"
    actuator_command_endpoint: str = "ipc:///tmp/prex-dl-command"
    actuator_status_endpoint: str = "ipc:///tmp/prex-dl-status"
    delay_lines: list[int] = field(default_factory=list)
    send_retries: int = _bounded(0, 100, default=3)
    actuator_status_timeout_s: float = _bounded(1e-3, 60.0, default=0.5)
    can: CanBusConfig = field(default_factory=CanBusConfig)
    security: SecurityConfig = field(default_factory=SecurityConfig)
    busy_poll: bool = False
    start_timeout_s: float = _bounded(1.0, 3600.0, default=120.0)
    rtc_pixel_scale_arcsec: float | None = _positive(default=None)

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
        Total accepted stroke of the OPD setpoint, m (commands are clipped to +-stroke_m / 2
        about the centre).
    slew_rate_m_s : float
        Largest accepted rate of change of the setpoint, m/s (per command period:
        slew_rate_m_s / frame rate).
    """

    stroke_m: float = _positive()
    slew_rate_m_s: float = _positive()


@dataclass(frozen=True)
class Config:
    """The whole configuration of a run."""

    simulation: SimulationConfig
    atmosphere: AtmosphereConfig
    telescope: TelescopeConfig
    wfs: WavefrontSensorConfig
    dm: DeformableMirrorConfig
    ao: AOLoopConfig
    array: ArrayConfig
    delay_line: DelayLineConfig
    fringe_tracker: FringeTrackerConfig
    actuator_limits: ActuatorLimitsConfig
    vibrations: VibrationsConfig = field(default_factory=VibrationsConfig)
    links: LinksConfig = field(default_factory=LinksConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    name: str = ""

    @property
    def subaperture_pitch_m(self) -> float:
        """Subaperture size on the pupil, m."""
        return self.telescope.diameter_m / self.wfs.subapertures

    def check(self, path: str) -> None:
        pitch = self.wfs.subaperture_pitch_m
        if pitch is not None:
            tiled = pitch * self.wfs.subapertures
            if abs(tiled - self.telescope.diameter_m) > 1e-6 * self.telescope.diameter_m:
                raise ConfigError(
                    f"wfs.subaperture_pitch_m: {self.wfs.subapertures} subapertures of "
                    f"{pitch} m span {tiled:.4g} m and do not tile the "
                    f"{self.telescope.diameter_m} m pupil (telescope.diameter_m)"
                )
        clock = self.simulation.clock_rate_hz
        for key, rate in (
            ("ao.frame_rate_hz", self.ao.frame_rate_hz),
            ("fringe_tracker.rate_hz", self.fringe_tracker.rate_hz),
        ):
            ratio = clock / rate
            if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
                raise ConfigError(
                    f"{key}: {rate} Hz must divide simulation.clock_rate_hz "
                    f"({clock} Hz) exactly"
                )
        names = {t.name for t in self.array.telescopes}
        for i, line in enumerate(self.vibrations.lines):
            if line.telescope not in names:
                raise ConfigError(
                    f"vibrations.lines[{i}].telescope: {line.telescope!r} is not one of "
                    f"array.telescopes {sorted(names)}"
                )
            if line.frequency_hz >= clock / 2:
                raise ConfigError(
                    f"vibrations.lines[{i}].frequency_hz: must be below the Nyquist "
                    f"frequency {clock / 2} Hz of simulation.clock_rate_hz"
                )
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


# --------------------------------------------------------------------------- building


def _describe_range(spec: tuple) -> str:
    low, high, low_open, high_open = spec
    left = "(" if low_open else "["
    right = ")" if high_open else "]"
    lo = "-inf" if low is None else f"{low:g}"
    hi = "inf" if high is None else f"{high:g}"
    return f"{left}{lo}, {hi}{right}"


def _check_range(value: float, spec: tuple, path: str) -> None:
    low, high, low_open, high_open = spec
    bad = not math.isfinite(value)
    if low is not None:
        bad |= value <= low if low_open else value < low
    if high is not None:
        bad |= value >= high if high_open else value > high
    if bad:
        raise ConfigError(f"{path}: {value!r} is out of range, allowed {_describe_range(spec)}")


def _coerce(value: Any, annotation: Any, path: str, meta: Mapping) -> Any:
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], path, meta)
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"{path}: expected an array, got {type(value).__name__}")
        return [_coerce(v, args[0], f"{path}[{i}]", {}) for i, v in enumerate(value)]
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{path}: expected a table, got {type(value).__name__}")
        return _build(annotation, value, path)
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
    elif annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        value = float(value)
    elif annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    if "range" in meta:
        _check_range(value, meta["range"], path)
    return value


def _build(cls: type, mapping: Mapping, path: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in mapping:
        if key not in fields:
            where = f"{path}.{key}" if path else key
            raise ConfigError(f"{where}: unknown key; allowed keys: {', '.join(sorted(fields))}")
    values = {}
    for name, f in fields.items():
        where = f"{path}.{name}" if path else name
        if name not in mapping:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"{where}: missing required key")
            continue
        values[name] = _coerce(mapping[name], hints[name], where, f.metadata)
    obj = cls(**values)
    if hasattr(obj, "check"):
        obj.check(path)
    return obj


def _merge(base: dict, over: Mapping) -> dict:
    merged = dict(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def preset_names() -> list[str]:
    """Names of the packaged presets (the TOML files shipped in ``config/``)."""
    root = resources.files(_PRESET_PACKAGE)
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def _is_path(source: str) -> bool:
    """A file path (not a preset name): ends in .toml or has a directory separator."""
    return source.endswith(".toml") or "/" in source or "\\" in source


def _read_toml(source: str | Path) -> tuple[dict, str]:
    """Read a preset by name or a TOML file by path; returns (table, label)."""
    text_source = str(source)
    if not _is_path(text_source):
        resource = resources.files(_PRESET_PACKAGE) / f"{text_source}.toml"
        if not resource.is_file():
            raise ConfigError(
                f"unknown preset {text_source!r}; presets: {', '.join(preset_names())}"
            )
        label, data = f"preset {text_source}", resource.read_text(encoding="utf-8")
    else:
        path = Path(source)
        if not path.is_file():
            raise ConfigError(f"{path}: configuration file not found")
        label, data = str(path), path.read_text(encoding="utf-8")
    try:
        return tomllib.loads(data), label
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{label}: not valid TOML: {exc}") from exc


def _resolve(source: str | Path, seen: tuple[str, ...] = ()) -> dict:
    table, label = _read_toml(source)
    base = table.pop("base", None if str(source) == DEFAULT_PRESET else DEFAULT_PRESET)
    if base is None:
        return table
    if not isinstance(base, str):
        raise ConfigError(f"{label}: base: expected a preset name or path, got {base!r}")
    if base in seen:
        raise ConfigError(f"{label}: base: circular reference through {base!r}")
    if _is_path(base) and not Path(base).is_absolute() and _is_path(str(source)):
        base = str(Path(source).parent / base)  # a relative base is relative to the file naming it
    return _merge(_resolve(base, seen + (str(source),)), table)


def _apply_overrides(table: dict, overrides: Mapping[str, Any]) -> dict:
    for dotted, value in overrides.items():
        keys = dotted.split(".")
        node = table
        for key in keys[:-1]:
            node = node.setdefault(key, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{dotted}: {key} is not a table")
        node[keys[-1]] = value
    return table


def load_config(
    source: str | Path | None = None, overrides: Mapping[str, Any] | None = None
) -> Config:
    """Load and validate a configuration.

    Parameters
    ----------
    source : str or Path, optional
        A preset name (``"vlti_gravity"``, ``"gravity_plus"``, ...) or a TOML
        file. A file is laid over the preset named by its ``base`` key, or over
        the packaged default ``vlti_gravity``. None gives the packaged default.
    overrides : mapping, optional
        Dotted keys and values applied last, e.g. ``{"simulation.seed": 3}``.

    Returns
    -------
    Config
        The validated configuration.

    Raises
    ------
    ConfigError
        Naming the key (and the file) of any unknown, missing, mistyped or
        out-of-range value.
    """
    source = DEFAULT_PRESET if source is None else source
    table = _resolve(source)
    if overrides:
        table = _apply_overrides(table, overrides)
    table.setdefault("name", Path(str(source)).stem)
    try:
        return _build(Config, table, "")
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def config_from_mapping(table: Mapping[str, Any]) -> Config:
    """Validate a complete configuration given as nested mappings."""
    return _build(Config, table, "")
