"""Closed-loop HIL run, in process: the plant, streaming P-REx and the two-stage controller on one clock.

Per plant tick (``simulation.clock_rate_hz``)::

    step = plant.step(setpoints)                      # setpoints computed at the previous AO frame
    for each FT measurement m:  controller.on_fringe_measurement(m.opd_m)
    on AO frames:
        out = pipeline.on_frames(residual slopes, DM commands, t)          # P-REx, every mode
        setpoints = controller.on_ao_frame(out.pistons, quality=out.quality,
                                           wind_state=out.wind_state, now_s=t)

P-REx runs in every mode (its OPD is recorded for the coherence); only ``"prex+woofer"`` sends
it to the delay lines. Statistics are taken after ``settle_s`` (default: the wind window plus
one fit interval plus the gate's fade, 3 s with the defaults: the tweeter is fully in by then),
on the residual OPD of every plant tick.

Woofer gain and crossover: unless given, they are tuned (:func:`prex_ctrl.design.tuning.tune`,
gain margin >= 2, phase margin >= 45 deg) on the open-loop run of the same configuration and
seed: its measured true-OPD PSD per baseline, the FT noise and the whole-chain latency
(:func:`chain_latency_s`: FT latency + delay-line latency + one AO frame). For ``"prex+woofer"``
the tuner also gets the P-REx OPD's PSD and cross-spectrum with the true OPD from that run and
picks the crossover. :func:`compare_modes` runs the open loop once and reuses it.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Literal

import numpy as np
from scipy import signal

from hil_sim import plant_models
from hil_sim.plant import HILPlant, PlantStep
from hil_sim.stream.closed_plant import StreamPlant
from hil_sim.stream.store import StreamStore
from hil_sim.recording.recorder import TelemetryRecorder
from hil_sim.config import PlantConfig
from prex_ctrl.design import TuningResult, tune, woofer_loop
from prex_ctrl.design.state_space_tuning import StateSpaceTuning, estimate_age_s, tune_state_space
from prex_ctrl.estimation.pipeline import PrexPipeline
from prex_ctrl.estimation.spectra import band_mean, coherence
from prex_ctrl.control.modes import CONTROLLER_MODES, ControllerMode, MODE_OPEN, MODE_PREX_WOOFER, MODE_WOOFER
from prex_ctrl.control.woofer import BaselineToDelayLines
from prex_ctrl.runtime.assembly import AOGeometry, make_controller, make_pipeline

__all__ = [
    "ClosedLoopResult",
    "LAMBDA_K_M",
    "chain_latency_s",
    "compare_modes",
    "format_table",
    "plant_geometry",
    "run_closed_loop",
    "tune_from_open_loop",
]

#: Fringe-tracking wavelength of the lambda/4 statistic, m (K band).
LAMBDA_K_M = 2.2e-6
#: Crossover used when P-REx is on and nothing is tuned or given, Hz: none. With an integrator
#: woofer a one-pole high-pass hurts (measured on the faint preset, 10 s: 0.02 Hz doubles the
#: residual, 0.1 Hz makes it worse than FT alone): the woofer is left ``|1 - H_hp| ~ f_c / f`` of
#: the OPD with a phase lead, and after the fade-in the high-passed cumulative piston decays as a
#: ramp, which an integrator follows with a constant lag.
DEFAULT_CROSSOVER_HZ = 0.0
#: Crossover grid of the tuner here, Hz: 0 (no high-pass) and 0.005 to 3 Hz.
TUNING_CROSSOVERS_HZ = np.concatenate([[0.0], np.geomspace(0.005, 3.0, 16)])


@dataclass
class ClosedLoopResult:
    """One closed-loop run.

    Attributes
    ----------
    mode : str
        ``"open"``, ``"woofer"`` or ``"prex+woofer"``.
    baselines : list of str
        Baseline names (e.g. ``"U1U2"``).
    rms_m : ndarray, shape (n_baselines,)
        Residual OPD rms after ``settle_s``, m (mean removed only in ``"open"``, where the
        delay lines do nothing and the OPD's mean is arbitrary).
    within_quarter_wave : ndarray, shape (n_baselines,)
        Fraction of ticks after ``settle_s`` with ``|residual| < lambda/4`` at 2.2 um (550 nm).
    woofer_gain, crossover_hz : float
        Controller settings used (``crossover_hz`` NaN when P-REx is not commanded).
    margins : (float, float)
        Gain margin and phase margin (deg) of the woofer loop model with those settings.
    settle_s, seconds : float
        Statistics start and run length, s.
    tick_time_s, residual_opd_m, true_opd_m : ndarray
        Per plant tick: time, residual OPD and true OPD (n_ticks, n_baselines), m.
    setpoints_m : ndarray, shape (n_frames, n_telescopes)
        Setpoints sent at each AO frame, m.
    frame_time_s, prex_opd_m, frame_true_opd_m : ndarray
        Per AO frame: time, P-REx OPD (n_frames, n_baselines) and the true OPD at the frame.
    gate_weight : ndarray, shape (n_frames,)
        Tweeter gate weight per AO frame (0 outside ``"prex+woofer"``).
    ft_time_s, ft_opd_m : ndarray
        FT measurement times and measured residual OPD (n_meas, n_baselines), m.
    stroke_m, max_step_m : ndarray, shape (n_telescopes,)
        The controller's stroke half-range and per-frame slew step.
    counters : dict
        The controller's counters at the end.
    wind_fits : list
        (time, per-telescope estimates, aggregated Kalman state) of each wind update.
    fit_durations_s : ndarray
        Wall time of each wind update (4 telescopes), s.
    step_durations_s : ndarray
        Wall time of each per-frame controller step (P-REx update + controller), s.
    wall_s : float
        Wall time of the run, s.
    tuning : TuningResult or None
        The tuner's result when the settings were tuned.
    calibrated_prex_opd_m : ndarray or None
        Per AO frame, the P-REx OPD with the online gain calibration applied (what the tweeter
        followed), (n_frames, n_baselines), m; None when the controller ran without it, and
        over the links (the node logs P-REx's raw pistons).
    calibration : dict or None
        The gain calibration's state at the end
        (:meth:`~prex_ctrl.control.prex_calibration.PrexGainCalibration.status`), None without it.
    """

    mode: str
    baselines: list[str]
    rms_m: np.ndarray
    within_quarter_wave: np.ndarray
    woofer_gain: float
    crossover_hz: float
    margins: tuple[float, float]
    settle_s: float
    seconds: float
    tick_time_s: np.ndarray = field(repr=False)
    residual_opd_m: np.ndarray = field(repr=False)
    true_opd_m: np.ndarray = field(repr=False)
    setpoints_m: np.ndarray = field(repr=False)
    frame_time_s: np.ndarray = field(repr=False)
    prex_opd_m: np.ndarray = field(repr=False)
    frame_true_opd_m: np.ndarray = field(repr=False)
    gate_weight: np.ndarray = field(repr=False)
    ft_time_s: np.ndarray = field(repr=False)
    ft_opd_m: np.ndarray = field(repr=False)
    stroke_m: np.ndarray = field(repr=False)
    max_step_m: np.ndarray = field(repr=False)
    counters: dict = field(repr=False)
    wind_fits: list = field(repr=False)
    fit_durations_s: np.ndarray = field(repr=False)
    step_durations_s: np.ndarray = field(repr=False)
    wall_s: float = math.nan
    tuning: TuningResult | StateSpaceTuning | None = field(default=None, repr=False)
    calibrated_prex_opd_m: np.ndarray | None = field(default=None, repr=False)
    calibration: dict | None = field(default=None, repr=False)

    @property
    def settled_frames(self) -> np.ndarray:
        """Boolean mask of the AO frames after ``settle_s``."""
        return self.frame_time_s >= self.settle_s

    def prex_coherence(self, f_lo: float, f_hi: float, against: Literal["true", "ft"] = "true") -> np.ndarray:
        """Mean coherence per baseline over ``[f_lo, f_hi]`` Hz between the P-REx OPD and the
        true OPD (``"true"``) or the FT-measured OPD (``"ft"``, only meaningful in ``"open"``
        mode, where the FT measures the OPD itself; resampled to the AO frames), after ``settle_s``."""
        sel = self.settled_frames
        p = self.prex_opd_m[sel]
        if against == "true":
            x = self.frame_true_opd_m[sel]
        else:
            x = np.stack([np.interp(self.frame_time_s[sel], self.ft_time_s, self.ft_opd_m[:, b])
                          for b in range(self.ft_opd_m.shape[1])], axis=1)
        rate = 1.0 / float(np.median(np.diff(self.frame_time_s)))
        out = []
        for b in range(p.shape[1]):
            f, c = coherence(x[:, b], p[:, b], rate)
            out.append(band_mean(f, c, f_lo, f_hi))
        return np.array(out)


def chain_latency_s(config: PlantConfig) -> float:
    """Latency of the woofer loop, s: FT latency + delay-line latency + one AO frame.

    The correction computed at an FT measurement leaves with the next AO frame's setpoints
    (up to one frame later) and the delay line then waits its own latency.
    """
    return config.fringe_tracker.latency_s + config.delay_line.latency_s + 1.0 / config.ao.frame_rate_hz


def plant_geometry(plant: HILPlant | StreamPlant) -> AOGeometry:
    """The plant's AO geometry, as the RTC's static data would give it to the controller node.

    Build the controller's pipeline with :func:`prex_ctrl.runtime.assembly.make_pipeline`
    on it, as the node does on the static data.
    """
    cfg = plant.config
    return AOGeometry(interaction_matrix=plant.interaction_matrix, subap_mask=plant.subap_mask,
                      subap_pitch_m=plant.pupil.pitch_m, loop_delay_frames=cfg.ao.loop_delay_frames,
                      frame_rate_hz=cfg.ao.frame_rate_hz, diameter_m=cfg.telescope.diameter_m,
                      central_obstruction_m=cfg.telescope.central_obstruction_m)


def _settle_default(pipeline: PrexPipeline, fade_time_s: float) -> float:
    return (pipeline.window_frames + pipeline.every_frames + pipeline.fit_delay_frames) * pipeline.dt + fade_time_s


def _prewhitened_csd(x: np.ndarray, y: np.ndarray, rate: float, nperseg: int) -> tuple[np.ndarray, np.ndarray]:
    """Cross spectrum per column of two series, estimated on their first differences.

    Atmospheric OPD spectra fall faster than the Hann window's sidelobes (f^-8/3 to
    f^-17/3 against f^-3), so a direct Welch estimate is dominated by leakage above
    ~1 Hz and overstates the servo residual by ~1.6x. The difference operator
    D(f) = 1 - exp(-2 pi i f / rate) whitens the series first; its gain
    |D|^2 = 4 sin^2(pi f / rate) is divided out afterwards. DC dropped.
    """
    dx, dy = np.diff(x, axis=0), np.diff(y, axis=0)
    f, p = signal.csd(dx, dy, fs=rate, nperseg=nperseg, axis=0, detrend="constant")
    gain = 4.0 * np.sin(np.pi * f / rate) ** 2
    return f[1:], (p[1:] / gain[1:, None]).T


def _opd_psd(x: np.ndarray, rate: float, nperseg: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One-sided PSD per column, m^2/Hz, by prewhitened Welch (:func:`_prewhitened_csd`)."""
    nperseg = nperseg or min(x.shape[0] - 1, int(4 * rate))
    f, p = _prewhitened_csd(x, x, rate, nperseg)
    return f, p.real


def _record_psd(x: np.ndarray, rate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r"""The whole record's spectrum and mean rate per column: ``(f, psd, drift_m_s)``.

    The periodogram of the first differences over the whole record, rectangular window, mean
    kept, divided by :math:`|D|^2 = 4\sin^2(\pi f/\mathrm{rate})` (DC dropped), and the mean
    rate ``mean(diff) * rate``. By Parseval the differences' power is all there: the
    velocity's slow wander, which a Welch estimate on 4-s Hann segments with their mean
    removed loses (below ~0.5 Hz and the record's mean rate), and which is what an
    integrator's residual over the record is made of (its lag follows the OPD's rate; docs:
    :mod:`prex_ctrl.design.residual_budget`, "Drift"). Differencing flattens the spectrum, so
    the rectangular window's leakage is harmless.
    """
    dx = np.diff(x, axis=0)
    f, p = signal.periodogram(dx, fs=rate, window="boxcar", detrend=False, axis=0, scaling="density")
    gain = 4.0 * np.sin(np.pi * f / rate) ** 2
    return f[1:], (p[1:] / gain[1:, None]).T, dx.mean(axis=0) * rate


def tune_from_open_loop(config: PlantConfig, open_result: ClosedLoopResult, prex: bool,
                        noise_rms_m: float) -> TuningResult:
    """Tune the woofer (and with ``prex`` the crossover) on an open-loop run's spectra.

    The OPD PSD is that of the true OPD at the AO frames after ``settle_s`` (per baseline); with
    ``prex`` the P-REx OPD's PSD and its cross-spectrum with the true OPD enter the exact
    woofer-input model of :func:`prex_ctrl.design.residual_budget.woofer_input_psd`. The
    woofer alone is tuned on the record's whole spectrum and its mean rate
    (:func:`_record_psd`), which the residual over the record depends on; with ``prex`` the
    spectra are Welch estimates on 4-s segments (their cross-spectrum needs the averaging).
    """
    sel = open_result.settled_frames
    rate = config.ao.frame_rate_hz
    x = open_result.frame_true_opd_m[sel]
    # The woofer's least-squares map keeps only the closure-consistent part of the
    # measurements, which averages the redundant baselines' independent noise.
    noise_rms_m *= np.sqrt(BaselineToDelayLines(len(config.array.telescopes)).noise_variance_factor)
    kwargs = dict(rate_hz=config.fringe_tracker.rate_hz, latency_s=chain_latency_s(config), ao_rate_hz=rate)
    if not prex:
        f, px, drift = _record_psd(x, rate)
        return tune(px, f, noise_rms_m, drift_m_s=drift, **kwargs)
    f, px = _opd_psd(x, rate)
    p = open_result.prex_opd_m[sel]
    nperseg = min(x.shape[0] - 1, int(4 * rate))
    _, pp = _opd_psd(p, rate, nperseg)
    _, pxp = _prewhitened_csd(x, p, rate, nperseg)
    return tune(px, f, noise_rms_m, prex_psd=pp, cross_psd=pxp,
                crossovers_hz=TUNING_CROSSOVERS_HZ, **kwargs)



def tune_state_space_from_open_loop(config: PlantConfig, open_result: ClosedLoopResult, prex: bool,
                                    noise_rms_m: float) -> StateSpaceTuning:
    """The state-space woofer's turbulence gain, tuned on an open-loop run's spectra.

    The PSD is the true OPD's at the AO frames after ``settle_s`` (with ``prex``, what P-REx
    leaves of it: true minus P-REx OPD), per baseline; the noise is the FT's after the
    least-squares map (:func:`prex_ctrl.design.state_space_tuning.tune_state_space`).
    """
    sel = open_result.settled_frames
    rate = config.ao.frame_rate_hz
    x = open_result.frame_true_opd_m[sel]
    if prex:
        x = x - open_result.prex_opd_m[sel]
    f, px = _opd_psd(x, rate)
    noise_rms_m *= np.sqrt(BaselineToDelayLines(len(config.array.telescopes)).noise_variance_factor)
    ft = config.fringe_tracker
    hold = 1.0 / rate
    tau = estimate_age_s(ft.latency_s, ft.rate_hz, config.controller.woofer_command_delay_s, hold)
    # With the accelerometers the woofer models lines up to the commands' Nyquist frequency.
    nyquist = 0.45 / hold if config.accelerometers.enabled else 0.5 * ft.rate_hz
    return tune_state_space(px, f, noise_rms_m, ft.rate_hz, tau, hold, lines_nyquist_hz=nyquist,
                            lines_from_ft=not config.accelerometers.enabled)


def resolve_settings(config: PlantConfig, mode: str, woofer_gain: float | None, crossover_hz: float | None,
                     open_result: ClosedLoopResult | None, seed: int | None
                     ) -> tuple[float, float, TuningResult | StateSpaceTuning | None]:
    """Woofer gain, crossover (Hz) and the tuning behind them, for one closed-loop run.

    A None gain outside ``"open"`` is tuned on ``open_result`` (:func:`tune_from_open_loop`, or
    with ``controller.woofer_model = "state_space"`` :func:`tune_state_space_from_open_loop`);
    a given gain with a None crossover takes :data:`DEFAULT_CROSSOVER_HZ`.
    """
    tuning = None
    if mode != MODE_OPEN and woofer_gain is None and config.controller.woofer_model == "state_space":
        if open_result is None:
            raise ValueError("tuning the woofer needs the open-loop run of the same seed (open_result)")
        tuning = tune_state_space_from_open_loop(config, open_result, mode == MODE_PREX_WOOFER,
                                                 ft_noise_rms_m(config, seed))
        woofer_gain = tuning.gain
    if mode != MODE_OPEN and woofer_gain is None:
        if open_result is None:
            raise ValueError("tuning the woofer needs the open-loop run of the same seed (open_result)")
        tuning = tune_from_open_loop(config, open_result, mode == MODE_PREX_WOOFER, ft_noise_rms_m(config, seed))
        woofer_gain = tuning.gain
        if mode == MODE_PREX_WOOFER and crossover_hz is None:
            crossover_hz = float(tuning.crossover_hz)
    if woofer_gain is None:
        woofer_gain = 0.1  # unused in "open"
    if crossover_hz is None:
        crossover_hz = DEFAULT_CROSSOVER_HZ
    return float(woofer_gain), float(crossover_hz), tuning


def residual_statistics(tick_time_s: np.ndarray, residual_opd_m: np.ndarray, settle_s: float,
                        mode: str) -> tuple[np.ndarray, np.ndarray]:
    """Residual OPD rms (m) and fraction within lambda/4 at 2.2 um per baseline, after ``settle_s``.

    The mean is removed only in ``"open"``, where the delay lines do nothing and the OPD's
    mean is arbitrary.
    """
    r = residual_opd_m[tick_time_s >= settle_s]
    if mode == MODE_OPEN:
        r = r - r.mean(axis=0)
    return np.sqrt(np.mean(r**2, axis=0)), np.mean(np.abs(r) < LAMBDA_K_M / 4.0, axis=0)


def run_closed_loop(
    config: PlantConfig,
    mode: ControllerMode,
    seconds: float | None = None,
    woofer_gain: float | None = None,
    crossover_hz: float | None = None,
    progress: Callable[[float], None] | None = None,
    *,
    settle_s: float | None = None,
    seed: int | None = None,
    open_result: ClosedLoopResult | None = None,
    pipeline_options: dict | None = None,
    controller_options: dict | None = None,
    step_observer: Callable[[PlantStep], None] | None = None,
    record_dir: str | None = None,
    stream: StreamStore | None = None,
) -> ClosedLoopResult:
    """Run the plant with P-REx and the two-stage controller in process.

    Parameters
    ----------
    config : PlantConfig
        Plant and controller configuration (``simulation.seed`` fixes the run).
    mode : {"open", "woofer", "prex+woofer"}
        Controller mode for the whole run.
    seconds : float, optional
        Length of the run, s (default ``simulation.duration_s``).
    woofer_gain, crossover_hz : float, optional
        Woofer integrator gain and tweeter crossover (Hz). When the gain is None it is tuned on
        an open-loop run (``open_result``, else one is run first; module docstring); a given
        gain with a None crossover uses :data:`DEFAULT_CROSSOVER_HZ`.
    progress : callable, optional
        Called with the simulated time (s) once per simulated second.
    settle_s : float, optional
        Start of the statistics, s (default: wind window + one fit interval + fade time).
    seed : int, optional
        Overrides ``simulation.seed``.
    open_result : ClosedLoopResult, optional
        An open-loop run of the same configuration and seed, for the tuning.
    pipeline_options, controller_options : dict, optional
        Further arguments of :class:`PrexPipeline` and :class:`TwoStageController`.
    step_observer : callable, optional
        Called with every :class:`hil_sim.plant.PlantStep` (e.g. a
        :class:`hil_sim.recording.recorder.TelemetryRecorder`'s ``add``).
    record_dir : str, optional
        Write the run's telemetry there (NPZ per telescope), as :func:`run_over_links` does.
    stream : StreamStore, optional
        The open-loop stream of ``config`` and the seed
        (:func:`hil_sim.stream.compute.ensure_stream`): the plant is then only its closed part
        (:class:`hil_sim.stream.closed_plant.StreamPlant`), with bit-identical results.

    Returns
    -------
    ClosedLoopResult
    """
    if mode not in CONTROLLER_MODES:
        raise ValueError(f"mode must be one of {CONTROLLER_MODES}, got {mode!r}")
    seconds = float(config.simulation.duration_s if seconds is None else seconds)
    if seconds > config.simulation.duration_s + 1e-9:
        raise ValueError(f"seconds={seconds} exceeds simulation.duration_s={config.simulation.duration_s} "
                         "(load the config with a longer duration)")
    controller_options = dict(controller_options or {})
    fade = float(controller_options.get("fade_time_s", 0.5))
    if mode != MODE_OPEN and woofer_gain is None and open_result is None:
        open_result = run_closed_loop(config, MODE_OPEN, seconds, settle_s=settle_s, seed=seed,
                                      pipeline_options=pipeline_options, stream=stream)
    woofer_gain, crossover_hz, tuning = resolve_settings(config, mode, woofer_gain, crossover_hz,
                                                         open_result, seed)
    commanded_crossover = crossover_hz if mode == MODE_PREX_WOOFER else math.nan

    plant = HILPlant(config, seed=seed) if stream is None else StreamPlant(config, stream, seed=seed)
    # As the controller node: the accelerometers feed the state-space woofer only.
    accelerometers = (plant_models.accelerometers(config, plant.seed)
                      if config.controller.woofer_model == "state_space" else None)
    acc_every = (0 if accelerometers is None else
                 int(round(config.simulation.clock_rate_hz / config.accelerometers.rate_hz)))
    recorder = None if record_dir is None else TelemetryRecorder(plant)
    pipeline = make_pipeline(config, plant_geometry(plant), **(pipeline_options or {}))
    ctrl = make_controller(config, mode, woofer_gain, crossover_hz, **controller_options)
    loop = woofer_loop("integrator", min(woofer_gain, 2.0), config.fringe_tracker.rate_hz, chain_latency_s(config))
    # The state-space woofer acts on the pseudo-open-loop OPD: no feedback margins to quote.
    margins = ((math.nan, math.nan) if config.controller.woofer_model == "state_space"
               else (loop.gain_margin, loop.phase_margin_deg))
    settle = _settle_default(pipeline, fade) if settle_s is None else float(settle_s)

    n_ticks = int(round(seconds * config.simulation.clock_rate_hz))
    if n_ticks > plant.n_ticks:
        raise ValueError(f"seconds={seconds} exceeds simulation.duration_s={config.simulation.duration_s}")
    n_bl = plant.geometry.n_baselines
    n_tel = len(plant.names)
    tick_time = np.empty(n_ticks)
    residual = np.empty((n_ticks, n_bl))
    true_opd = np.empty((n_ticks, n_bl))
    n_frames_max = n_ticks // plant.ticks_per_frame + 1
    frame_time = np.empty(n_frames_max)
    setpoints_log = np.empty((n_frames_max, n_tel))
    prex_opd = np.empty((n_frames_max, n_bl))
    calibration = ctrl.calibration if mode == MODE_PREX_WOOFER else None
    calibrated_opd = None if calibration is None else np.empty((n_frames_max, n_bl))
    frame_true = np.empty((n_frames_max, n_bl))
    gate = np.zeros(n_frames_max)
    step_dur = np.empty(n_frames_max)
    ft_t: list[float] = []
    ft_m: list[np.ndarray] = []
    incidence = _incidence(plant)
    prex_on = mode == MODE_PREX_WOOFER
    setpoints = None
    n_frames = 0
    ticks_per_s = int(round(config.simulation.clock_rate_hz))
    t_wall = time.perf_counter()
    for tick in range(n_ticks):
        step = plant.step(setpoints)
        setpoints = None
        if step_observer is not None:
            step_observer(step)
        if recorder is not None:
            recorder.add(step)
        if accelerometers is not None and tick % acc_every == 0 and mode != MODE_OPEN:
            ctrl.on_accelerometers(accelerometers.acceleration_m_s2(), accelerometers.time_s)
            accelerometers.step()
        for m in step.fringe_measurements:
            ctrl.on_fringe_measurement(m.opd_m, m.time_s, locked=m.locked)
            ft_t.append(m.time_s)
            ft_m.append(m.opd_m)
        if step.ao_frames:
            frames = step.ao_frames
            res = np.stack([f.residual_slopes for f in frames])
            cmd = np.stack([f.commands for f in frames])
            t = step.time_s
            t0 = time.perf_counter()
            out = pipeline.on_frames(res, cmd, t)
            if prex_on:
                sp = ctrl.on_ao_frame(out.pistons, quality=out.quality, wind_state=out.wind_state, now_s=t)
            else:
                sp = ctrl.on_ao_frame(None, now_s=t)
            step_dur[n_frames] = time.perf_counter() - t0
            setpoints = sp
            frame_time[n_frames] = t
            setpoints_log[n_frames] = sp
            prex_opd[n_frames] = incidence @ out.pistons
            if calibrated_opd is not None:
                calibrated_opd[n_frames] = incidence @ calibration.corrected_pistons
            frame_true[n_frames] = step.true_opd_m
            gate[n_frames] = ctrl.gate.weight if prex_on else 0.0
            n_frames += 1
        tick_time[tick] = step.time_s
        residual[tick] = step.residual_opd_m
        true_opd[tick] = step.true_opd_m
        if progress is not None and (tick + 1) % ticks_per_s == 0:
            progress((tick + 1) / config.simulation.clock_rate_hz)
    wall = time.perf_counter() - t_wall
    if recorder is not None:
        recorder.write(record_dir, formats=("npz",), overwrite=True)

    rms, within = residual_statistics(tick_time, residual, settle, mode)
    return ClosedLoopResult(
        mode=mode, baselines=[b.name for b in plant.geometry.baselines], rms_m=rms,
        within_quarter_wave=within, woofer_gain=float(woofer_gain), crossover_hz=float(commanded_crossover),
        margins=margins, settle_s=settle, seconds=seconds,
        tick_time_s=tick_time, residual_opd_m=residual, true_opd_m=true_opd,
        setpoints_m=setpoints_log[:n_frames], frame_time_s=frame_time[:n_frames],
        prex_opd_m=prex_opd[:n_frames], frame_true_opd_m=frame_true[:n_frames], gate_weight=gate[:n_frames],
        ft_time_s=np.array(ft_t), ft_opd_m=np.array(ft_m).reshape(-1, n_bl),
        stroke_m=ctrl.limiter.stroke_m.copy(), max_step_m=ctrl.limiter.max_step_m.copy(),
        counters=ctrl.counters, wind_fits=pipeline.fit_history, fit_durations_s=pipeline.fit_durations_s,
        step_durations_s=step_dur[:n_frames], wall_s=wall, tuning=tuning,
        calibrated_prex_opd_m=None if calibrated_opd is None else calibrated_opd[:n_frames],
        calibration=None if calibration is None else calibration.status(),
    )


def _incidence(plant: HILPlant | StreamPlant) -> np.ndarray:
    """(n_baselines, n_telescopes) matrix giving the plant's baseline OPDs from per-telescope pistons."""
    n = len(plant.names)
    eye = np.eye(n)
    return np.stack([plant.geometry.opd_m(eye[:, j]) for j in range(n)], axis=1)


def ft_noise_rms_m(config: PlantConfig, seed: int | None) -> float:
    """FT noise per measurement, m rms, as the plant's fringe tracker is configured."""
    ft = config.fringe_tracker
    noise = getattr(ft, "noise_rms_m", None)
    if noise is not None:
        return float(noise)
    from hil_sim.interferometer.fringe_tracker import photon_noise_opd_m
    return photon_noise_opd_m(ft.photons_per_exposure, ft.visibility, ft.wavelength_m)


def compare_modes(config: PlantConfig, seconds: float | None = None, *, seed: int | None = None,
                  progress: Callable[[str, float], None] | None = None,
                  open_step_observer: Callable[[PlantStep], None] | None = None,
                  runner: Callable[..., ClosedLoopResult] | None = None,
                  **options) -> list[ClosedLoopResult]:
    """Open loop, FT only and P-REx + FT on the same configuration and seed.

    The open-loop run comes first; the two closed-loop modes are tuned on it
    (:func:`tune_from_open_loop`) unless ``woofer_gain`` is in ``options``.
    ``open_step_observer`` sees every plant step of the open-loop run (to record its
    telemetry for ``prex replay``). ``runner`` runs one mode (default :func:`run_closed_loop`, in
    process; :func:`prex_ctrl.hil.over_links.run_over_links` runs it over the real-time links).
    """
    run = run_closed_loop if runner is None else runner

    def prog(mode):
        return None if progress is None else (lambda t: progress(mode, t))

    open_r = run(config, MODE_OPEN, seconds, seed=seed, progress=prog(MODE_OPEN),
                 step_observer=open_step_observer, **options)
    out = [open_r]
    out.append(run(config, MODE_WOOFER, seconds, seed=seed, open_result=open_r,
                   progress=prog(MODE_WOOFER), **options))
    # With the tweeter faded out the woofer falls back to the FT-only design.
    prex_options = dict(options)
    prex_options["controller_options"] = {
        "woofer_gain_alone": out[-1].woofer_gain, **(options.get("controller_options") or {}),
    }
    out.append(run(config, MODE_PREX_WOOFER, seconds, seed=seed, open_result=open_r,
                   progress=prog(MODE_PREX_WOOFER), **prex_options))
    return out


def format_table(results: list[ClosedLoopResult]) -> str:
    """Per baseline: residual OPD rms (nm) and fraction within lambda/4 at 2.2 um, one column per mode."""
    base = results[0].baselines
    head = f"{'baseline':<9}" + "".join(f"{r.mode:>22}" for r in results)
    sub = f"{'':<9}" + "".join(f"{'rms nm':>12}{'<l/4 %':>10}" for _ in results)
    lines = [head, sub]
    for b, name in enumerate(base):
        lines.append(f"{name:<9}" + "".join(
            f"{r.rms_m[b] * 1e9:>12.0f}{r.within_quarter_wave[b] * 100:>10.1f}" for r in results))
    lines.append(f"{'mean':<9}" + "".join(
        f"{np.sqrt(np.mean(r.rms_m**2)) * 1e9:>12.0f}{np.mean(r.within_quarter_wave) * 100:>10.1f}"
        for r in results))
    notes = []
    for r in results:
        if r.mode == MODE_OPEN:
            notes.append("open: delay lines held (rms about the mean)")
        else:
            xo = "" if math.isnan(r.crossover_hz) else f", crossover {r.crossover_hz:.3g} Hz"
            cal = "" if r.calibration is None else (
                f", P-REx gains {', '.join(f'{g:.3g}' for g in r.calibration['gains'])} (windows accepted "
                f"{r.calibration['accepted']}, rejected {r.calibration['rejected']})")
            notes.append(f"{r.mode}: gain {r.woofer_gain:.3g}{xo}, GM {r.margins[0]:.2f}, "
                         f"PM {r.margins[1]:.0f} deg{cal}")
    lines.append(f"statistics after {results[0].settle_s:g} s of {results[0].seconds:g} s; " + "; ".join(notes))
    return "\n".join(lines)
