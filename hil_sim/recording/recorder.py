"""Recording a plant run as telemetry files, one per telescope.

A run is written in the formats of docs/conventions.md: the project's NPZ (with the
simulator's truth) and the community's AOT FITS through aotpy, with the
simulated atmosphere and the telescope described in it, so later tools (or
other AO software) can replay it.

Fringe-tracker data go into the files of telescopes 2..n as the FT OPD of the
baseline (first telescope, this telescope), i.e. P_1 - P_i: a per-telescope
file has room for one FT series, and this choice makes every baseline with
the first telescope replayable from two files.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from drivers.files.aot_write import write_aot
from drivers.files.npz import write_npz
from drivers.files.record import TelemetryRecord
from hil_sim.plant import HILPlant, PlantStep


class TelemetryRecorder:
    """Collects a plant's AO frames and truth, and builds telemetry records.

    Parameters
    ----------
    plant : HILPlant
        The plant being recorded (for its static data and description).
    """

    def __init__(self, plant: HILPlant) -> None:
        self.plant = plant
        n = len(plant.names)
        self._slopes: list[list[np.ndarray]] = [[] for _ in range(n)]
        self._commands: list[list[np.ndarray]] = [[] for _ in range(n)]
        self._counters: list[list[int]] = [[] for _ in range(n)]
        self._times: list[list[float]] = [[] for _ in range(n)]
        self._pistons: list[list[float]] = [[] for _ in range(n)]
        self._ft_time: list[float] = []
        self._ft_opd: list[np.ndarray] = []

    def add(self, step: PlantStep) -> None:
        """Record one clock tick's AO frames and fringe-tracker measurements."""
        for index, frame in enumerate(step.ao_frames):
            self._slopes[index].append(frame.residual_slopes)
            self._commands[index].append(frame.commands)
            self._counters[index].append(frame.counter)
            self._times[index].append(frame.time_s)
            self._pistons[index].append(frame.true_piston_m)
        for measurement in step.fringe_measurements:
            self._ft_time.append(measurement.time_s)
            self._ft_opd.append(measurement.opd_m)

    def records(self) -> list[TelemetryRecord]:
        """One :class:`~drivers.files.record.TelemetryRecord` per telescope."""
        plant, cfg = self.plant, self.plant.config
        layers = cfg.atmosphere.layers
        ft_opd = np.array(self._ft_opd).reshape(len(self._ft_time), plant.geometry.n_baselines)
        records = []
        interaction_matrix = np.asarray(plant.interaction_matrix)  # the same for every telescope
        for index, name in enumerate(plant.names):
            ft = {}
            if index > 0 and self._ft_time:
                baseline = next(
                    k for k, b in enumerate(plant.geometry.baselines)
                    if b.first == 0 and b.second == index
                )
                ft = {"ft_opd_m": ft_opd[:, baseline], "ft_time_s": np.array(self._ft_time)}
            records.append(
                TelemetryRecord(
                    frame_rate_hz=cfg.ao.frame_rate_hz,
                    subap_pitch_m=plant.pupil.pitch_m,
                    subap_mask=plant.subap_mask.copy(),
                    residual_slopes=np.array(self._slopes[index]),
                    dm_commands=np.array(self._commands[index]),
                    interaction_matrix=interaction_matrix.copy(),
                    loop_delay_frames=cfg.ao.loop_delay_frames,
                    frame_counter=np.array(self._counters[index], dtype=np.int64),
                    timestamp_s=np.array(self._times[index]),
                    true_piston_m=np.array(self._pistons[index]),
                    telescope=name,
                    telescope_diameter_m=cfg.telescope.diameter_m,
                    central_obstruction_m=cfg.telescope.central_obstruction_m,
                    wfs_wavelength_m=cfg.wfs.wavelength_m,
                    pixel_scale_arcsec=cfg.wfs.pixel_scale_arcsec,
                    r0_m=cfg.atmosphere.r0_m,
                    L0_m=cfg.atmosphere.L0_m,
                    layer_altitudes_m=np.array([l.altitude_m for l in layers]),
                    layer_weights=np.array([l.cn2_fraction for l in layers]),
                    layer_wind_speeds_m_s=np.array([l.wind_speed_m_s for l in layers]),
                    layer_wind_directions_deg=np.array([l.wind_direction_deg for l in layers]),
                    **ft,
                )
            )
        return records

    def write(
        self, directory: str | Path, formats: Iterable[str] = ("npz", "aot"), overwrite: bool = False
    ) -> list[Path]:
        """Write every telescope's record; returns the paths written.

        Files are named ``<config name>_<telescope>.npz`` and ``..._aot.fits``.
        """
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        formats = tuple(formats)
        unknown = set(formats) - {"npz", "aot"}
        if unknown:
            raise ValueError(f"formats: unknown {sorted(unknown)}; allowed 'npz', 'aot'")
        stem = self.plant.config.name or "run"
        tip_tilt = 2 if self.plant.config.dm.tip_tilt_mirror else 0
        paths = []
        for record in self.records():
            base = directory / f"{stem}_{record.telescope}"
            if "npz" in formats:
                paths.append(base.with_suffix(".npz"))
                write_npz(record, paths[-1], overwrite=overwrite)
            if "aot" in formats:
                paths.append(base.with_name(base.name + "_aot.fits"))
                write_aot(record, paths[-1], tip_tilt_columns=tip_tilt, overwrite=overwrite)
        return paths


def record_run(
    plant: HILPlant,
    seconds: float | None = None,
    setpoints: Callable[[PlantStep], np.ndarray | None] | None = None,
    progress: Callable[[float], None] | None = None,
) -> TelemetryRecorder:
    """Run the plant and record it.

    Parameters
    ----------
    plant : HILPlant
        A fresh (or reset) plant.
    seconds : float, optional
        Simulated time, s; defaults to the configured duration.
    setpoints : callable, optional
        ``setpoints(step) -> delay-line setpoints or None``, called after each
        tick (a controller); None keeps the delay lines at home.
    progress : callable, optional
        Called with the fraction done about every simulated second.

    Returns
    -------
    TelemetryRecorder
        With the whole run recorded.
    """
    recorder = TelemetryRecorder(plant)
    seconds = plant.config.simulation.duration_s if seconds is None else seconds
    n_ticks = min(plant.n_ticks - plant.tick, int(round(seconds / plant.dt_s)))
    every = max(1, int(round(1.0 / plant.dt_s)))
    command = None
    for tick in range(n_ticks):
        step = plant.step(command)
        recorder.add(step)
        command = setpoints(step) if setpoints is not None else None
        if progress is not None and (tick + 1) % every == 0:
            progress((tick + 1) / n_ticks)
    return recorder
