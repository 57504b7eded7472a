"""``prex replay FILE...``: P-REx applied offline to recorded telemetry of several telescopes.

One telemetry file per telescope (project NPZ or AOT FITS). Each file is streamed frame by
frame through :class:`prex_ctrl.estimation.pipeline.PrexPipeline` exactly as the controller runs in
``prex hil`` with the default ``controller`` settings (POL slopes, wind fit every second on the
last 2 s from the fully illuminated subapertures, applied ``wind_fit_delay_s`` = 0.1 s after
its window ends, Kalman filter, piston integration), one pipeline per telescope so that
telescopes with different interaction matrices can be mixed; the pipelines share no state,
so this gives the pistons of one multi-telescope pipeline. The P-REx OPD of baseline (i, j)
is ``P_i - P_j`` for every pair of files given, in the order given.

It is compared (Perera et al. 2021, figures 11-13 and the rms-at-1-Hz table) with

- the truth, ``true_piston`` differences, when every file of the pair has it (simulations);
- the fringe tracker's OPD when recorded: :mod:`hil_sim.recording.recorder` stores the FT OPD of
  baseline (first telescope, telescope i) in the file of telescope i, so these are the
  baselines with the first file. The FT series is compared on its own time grid (the P-REx
  OPD interpolated to it): a 100 Hz FT has nothing to say above 50 Hz.

Statistics start after the wind window, one fit interval, the fit's delay and the tweeter's
fade-in (3.6 s with the defaults), as in ``prex hil``, so a replay of the open-loop telemetry that
``prex hil --report`` writes gives the P-REx residual of the run.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from prex_ctrl.cli import options
from prex_ctrl.runtime.status import json_safe

__all__ = ["ReplayResult", "compare_replay", "check_matching", "register", "replay", "run"]

#: Fade-in of the tweeter gate in ``prex hil``, s: part of the default statistics start.
FADE_S = 0.5


@dataclass
class ReplayResult:
    """P-REx run offline on recorded telemetry.

    Attributes
    ----------
    files : list of str
        The telemetry files, one per telescope, in the order given.
    telescopes : list of str
        Telescope names (from the files, else the file stems).
    pairs : list of (int, int)
        Baselines as (first, second) telescope indices, i < j.
    baselines : list of str
        Baseline names, e.g. ``"U1U2"``.
    frame_rate_hz : float
        AO frame rate, Hz.
    time_s : ndarray, shape (T,)
        Frame times from the first frame, s.
    pistons_m : ndarray, shape (T, n_telescopes)
        Cumulative P-REx piston per telescope, m.
    prex_opd_m : ndarray, shape (T, n_baselines)
        P-REx OPD ``P_i - P_j`` per baseline, m.
    true_opd_m : ndarray or None, shape (T, n_baselines)
        True OPD from ``true_piston`` (NaN for baselines without it), m; None when no file has it.
    ft_time_s : ndarray or None, shape (K,)
        Fringe-tracker sample times from the first AO frame, s.
    ft_opd_m : ndarray or None, shape (K, n_baselines)
        Recorded FT OPD (NaN for baselines not recorded), m.
    start_s : float
        Statistics start, s.
    fit_history : list
        Per wind update: (time, per-telescope WindEstimate, per-telescope WindState or None).
    true_wind : (float, float) or None
        Speed (m/s) and direction (deg) of the strongest recorded layer, when the files say.
    """

    files: list[str]
    telescopes: list[str]
    pairs: list[tuple[int, int]]
    baselines: list[str]
    frame_rate_hz: float
    time_s: np.ndarray = field(repr=False)
    pistons_m: np.ndarray = field(repr=False)
    prex_opd_m: np.ndarray = field(repr=False)
    true_opd_m: np.ndarray | None = field(repr=False)
    ft_time_s: np.ndarray | None = field(repr=False)
    ft_opd_m: np.ndarray | None = field(repr=False)
    start_s: float
    fit_history: list = field(repr=False)
    true_wind: tuple[float, float] | None = None


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``replay`` sub-command."""
    parser = commands.add_parser(
        "replay",
        help="P-REx offline on recorded telemetry: OPD per baseline vs the FT and the truth",
        description=(
            "Run P-REx offline on one telemetry file per telescope (project .npz or AOT FITS): "
            "wind from the covariance maps of each telescope's POL slopes, pistons by "
            "dP = -(tip vx + tilt vy) dt, OPD P_i - P_j for every pair of files. Compares it "
            "with the recorded truth (true_piston, simulations) and the recorded fringe-tracker "
            "OPD (baselines with the first file) as in Perera et al. 2021, figures 11-13: PSD with "
            "the f^-17/3 trend, reverse cumulative rms, coherence; prints the rms above 1 Hz of the "
            "OPD, the P-REx OPD and the residual, and the turnover frequency, per baseline. The "
            "files must share frame rate, length and start time."
        ),
        epilog=(
            "examples:\n"
            "  prex replay run/vlti_gravity_U1.npz run/vlti_gravity_U2.npz\n"
            "  prex replay run/*_U?.npz --report replay_figures --json\n"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("files", nargs="+", metavar="FILE",
                        help="telemetry files, one per telescope (the first is the FT reference)")
    options.add_json(parser)
    options.add_quiet(parser)
    options.add_report(parser, "the figures (PNG) and replay.json")
    options.add_window(parser)
    parser.add_argument("--stats-start-s", type=options.non_negative_float, default=None,
                        help="start of the statistics, s from the start of the analysed data "
                             "(default: wind window + one fit interval + fit delay + 0.5 s fade, 3.6 s)")
    parser.add_argument("--fit-delay-s", type=options.non_negative_float, default=None,
                        help="delay from the end of a wind window to the use of its fit, s, as "
                             "controller.wind_fit_delay_s of the recorded run (default 0.1)")
    parser.set_defaults(run=run)


def check_matching(records: Sequence, files: Sequence[str]) -> None:
    """Raise ValueError naming the files unless the records share frame rate, length and start.

    Parameters
    ----------
    records : sequence of TelemetryRecord
        One per telescope.
    files : sequence of str
        Their file names, for the message.
    """
    first, name = records[0], files[0]
    for rec, other in zip(records[1:], files[1:]):
        if not math.isclose(rec.frame_rate_hz, first.frame_rate_hz, rel_tol=1e-9):
            raise ValueError(f"{other}: frame rate {rec.frame_rate_hz:g} Hz, but {name} has "
                             f"{first.frame_rate_hz:g} Hz (replay needs concurrent recordings)")
        if rec.n_frames != first.n_frames:
            raise ValueError(f"{other}: {rec.n_frames} frames, but {name} has {first.n_frames} "
                             f"(replay needs recordings of the same length)")
        if rec.timestamp_s is not None and first.timestamp_s is not None \
                and abs(rec.timestamp_s[0] - first.timestamp_s[0]) > 0.5 / first.frame_rate_hz:
            raise ValueError(f"{other}: starts at {rec.timestamp_s[0]:.6g} s, but {name} at "
                             f"{first.timestamp_s[0]:.6g} s (replay needs concurrent recordings)")
        if rec.frame_counter is not None and first.frame_counter is not None \
                and rec.frame_counter[0] != first.frame_counter[0]:
            raise ValueError(f"{other}: first frame counter {rec.frame_counter[0]}, but {name} has "
                             f"{first.frame_counter[0]} (replay needs concurrent recordings)")


def _pipeline_inputs(record) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(residual slopes, commands, interaction matrix, delay) of a record; POL-only records
    are fed as residual slopes with one zero command (POL = residual)."""
    if record.has_loop_data:
        return (record.residual_slopes, record.dm_commands, record.interaction_matrix,
                record.loop_delay_frames)
    n_frames = record.n_frames
    return record.pol_slopes, np.zeros((n_frames, 1)), np.zeros((2 * record.n_valid, 1)), 0


def replay(
    records: Sequence,
    files: Sequence[str],
    *,
    start_s: float | None = None,
    pipeline_options: dict | None = None,
    progress: Callable[[float], None] | None = None,
) -> ReplayResult:
    """Run P-REx offline on concurrent telemetry records (module docstring).

    Parameters
    ----------
    records : sequence of TelemetryRecord
        One per telescope (:func:`drivers.files.reader.read_telemetry`).
    files : sequence of str
        Their file names (messages, output).
    start_s : float, optional
        Statistics start, s from the first frame (default: wind window + one fit
        interval + fit delay + :data:`FADE_S`).
    pipeline_options : dict, optional
        Arguments of :class:`~prex_ctrl.estimation.pipeline.PrexPipeline` over those of the default
        ``controller`` section (window, fit interval, fit delay), which ``prex hil`` uses.
    progress : callable, optional
        Called with the fraction done, about once per second of data.

    Returns
    -------
    ReplayResult
    """
    from prex_ctrl.runtime.assembly import pipeline_settings
    from prex_ctrl.config import ControllerConfig
    from prex_ctrl.estimation.pipeline import PrexPipeline  # filterpy and scipy.stats: ~1 s, only when replaying
    from prex_ctrl.estimation.subapertures import wind_fit_inputs

    if len(records) != len(files) or not records:
        raise ValueError("replay: expected one file name per record, at least one")
    check_matching(records, files)
    rate = records[0].frame_rate_hz
    n_frames = records[0].n_frames
    pipelines, inputs = [], []
    for rec in records:
        res, cmd, im, delay = _pipeline_inputs(rec)
        options = {**pipeline_settings(ControllerConfig()), **(pipeline_options or {})}
        options["wind_options"] = {**wind_fit_inputs(rec.subap_mask, rec.telescope_diameter_m,
                                                     rec.central_obstruction_m), **options.get("wind_options", {})}
        pipelines.append(PrexPipeline(1, im, rec.subap_mask, delay, rate, rec.subap_pitch_m, **options))
        inputs.append((res, cmd))
    window = pipelines[0].window_frames
    if n_frames <= window:
        raise ValueError(f"{files[0]}: {n_frames} frames ({n_frames / rate:.3g} s) are too few: the wind "
                         f"fit needs {window} ({window / rate:.3g} s) and P-REx some more after it")
    first = records[0]
    t_abs = first.timestamp_s if first.timestamp_s is not None else np.arange(n_frames) / rate
    t0 = float(t_abs[0])
    time_s = np.asarray(t_abs, dtype=float) - t0
    n_tel = len(records)
    pistons = np.empty((n_frames, n_tel))
    every = max(1, int(round(rate)))
    for n in range(n_frames):
        for i, (pipe, (res, cmd)) in enumerate(zip(pipelines, inputs)):
            pistons[n, i] = pipe.on_frames(res[n][None], cmd[n][None], float(t_abs[n])).pistons[0]
        if progress is not None and (n + 1) % every == 0:
            progress((n + 1) / n_frames)

    pairs = [(i, j) for i in range(n_tel) for j in range(i + 1, n_tel)]
    names = [rec.telescope or Path(f).stem for rec, f in zip(records, files)]
    baselines = [f"{names[i]}{names[j]}" for i, j in pairs]
    prex_opd = np.stack([pistons[:, i] - pistons[:, j] for i, j in pairs], axis=1) if pairs \
        else np.empty((n_frames, 0))
    true_opd = None
    if any(rec.true_piston_m is not None for rec in records) and pairs:
        true_opd = np.full((n_frames, len(pairs)), np.nan)
        for b, (i, j) in enumerate(pairs):
            if records[i].true_piston_m is not None and records[j].true_piston_m is not None:
                true_opd[:, b] = records[i].true_piston_m - records[j].true_piston_m
    ft_time = ft_opd = None
    with_ft = [j for j in range(1, n_tel) if records[j].ft_opd_m is not None]
    if with_ft:
        ft_time = records[with_ft[0]].ft_time_s - t0
        ft_opd = np.full((ft_time.size, len(pairs)), np.nan)
        for j in with_ft:
            rec = records[j]
            ft_opd[:, pairs.index((0, j))] = np.interp(ft_time, rec.ft_time_s - t0, rec.ft_opd_m)
    history = []
    for k, (t_fit, _, _) in enumerate(pipelines[0].fit_history):
        estimates = [p.fit_history[k][1][0] for p in pipelines]
        states = [p.fit_history[k][2] for p in pipelines]
        history.append((t_fit - t0, estimates, states))
    default_start = (window + pipelines[0].every_frames + pipelines[0].fit_delay_frames) / rate + FADE_S
    start = default_start if start_s is None else float(start_s)
    if not 0.0 <= start < time_s[-1]:
        if start_s is None:
            raise ValueError(f"{files[0]}: the {time_s[-1]:.3g} s analysed end before the statistics start "
                             f"at {start:.3g} s (wind window, one fit interval, the fit delay and the "
                             f"{FADE_S:g} s fade-in); give more data or --stats-start-s")
        raise ValueError(f"--stats-start-s {start:g}: outside the {time_s[-1]:.3g} s analysed "
                         f"(allowed [0, {time_s[-1]:.3g}) s)")
    true_wind = None
    if first.layer_wind_speeds_m_s is not None and first.layer_weights is not None:
        k = int(np.argmax(first.layer_weights))
        true_wind = (float(first.layer_wind_speeds_m_s[k]), float(first.layer_wind_directions_deg[k]))
    return ReplayResult(
        files=[str(f) for f in files], telescopes=names, pairs=pairs, baselines=baselines,
        frame_rate_hz=rate, time_s=time_s, pistons_m=pistons, prex_opd_m=prex_opd, true_opd_m=true_opd,
        ft_time_s=ft_time, ft_opd_m=ft_opd, start_s=start, fit_history=history, true_wind=true_wind,
    )


def compare_replay(result: ReplayResult) -> dict:
    """The :class:`~prex_ctrl.reporting.replay_plots.PrexComparison` of each available reference.

    Returns
    -------
    dict
        ``{"true": comparison, "ft": comparison}``, only the references recorded; each over
        the baselines that have it, from ``result.start_s``.
    """
    from prex_ctrl.reporting.replay_plots import compare_prex

    out = {}
    sel = result.time_s >= result.start_s
    if result.true_opd_m is not None:
        cols = [b for b in range(len(result.pairs)) if np.isfinite(result.true_opd_m[:, b]).all()]
        if cols:
            out["true"] = compare_prex(result.true_opd_m[sel][:, cols], result.prex_opd_m[sel][:, cols],
                                       result.frame_rate_hz, [result.baselines[b] for b in cols], "true")
    if result.ft_opd_m is not None:
        cols = [b for b in range(len(result.pairs)) if np.isfinite(result.ft_opd_m[:, b]).all()]
        keep = result.ft_time_s >= result.start_s
        t = result.ft_time_s[keep]
        if cols and t.size:
            rate = 1.0 / float(np.median(np.diff(result.ft_time_s)))
            prex = np.stack([np.interp(t, result.time_s, result.prex_opd_m[:, b]) for b in cols], axis=1)
            out["ft"] = compare_prex(result.ft_opd_m[keep][:, cols], prex, rate,
                                     [result.baselines[b] for b in cols], "ft")
    return out


def write_figures(result: ReplayResult, comparisons: dict, directory: str | Path) -> list[Path]:
    """The replay's figures in ``directory``: per reference PSD, reverse cumulative rms,
    coherence and time series (``prex_<kind>_<reference>.png``) and ``wind_fits.png``."""
    from prex_ctrl.reporting import replay_plots as rp

    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for ref, comp in comparisons.items():
        paths.append(rp.plot_prex_psd(comp, out / f"prex_psd_{ref}.png"))
        paths.append(rp.plot_reverse_cumulative(comp, out / f"prex_reverse_cumulative_{ref}.png"))
        paths.append(rp.plot_coherence(comp, out / f"prex_coherence_{ref}.png"))
        cols = [result.baselines.index(b) for b in comp.baselines]
        if ref == "true":
            t, x = result.time_s, result.true_opd_m[:, cols]
            p = result.prex_opd_m[:, cols]
        else:
            t, x = result.ft_time_s, result.ft_opd_m[:, cols]
            p = np.stack([np.interp(t, result.time_s, result.prex_opd_m[:, b]) for b in cols], axis=1)
        paths.append(rp.plot_prex_time_series(t, x, p, comp.baselines, out / f"prex_time_series_{ref}.png",
                                              reference=ref, start_s=result.start_s))
    if result.fit_history:
        paths.append(rp.plot_wind_history(result.fit_history, result.telescopes, out / "wind_fits.png",
                                          true_wind=result.true_wind))
    return paths


def wind_fits_dict(result: ReplayResult) -> list[dict]:
    """The wind updates as plain dicts: time and, per telescope, the fit and the filtered wind."""
    out = []
    for t, estimates, states in result.fit_history:
        tels = []
        for name, est, st in zip(result.telescopes, estimates, states):
            tels.append({
                "telescope": name, "quality": est.quality, "speed_m_s": est.speed_m_s,
                "direction_deg": est.direction_deg, "speed_err_m_s": est.speed_err_m_s,
                "direction_err_deg": est.direction_err_deg,
                "filtered_speed_m_s": None if st is None else st.speed,
                "filtered_direction_deg": None if st is None else st.direction_deg,
            })
        out.append({"time_s": t, "telescopes": tels})
    return out


def replay_dict(result: ReplayResult, comparisons: dict, figures: Sequence[Path] = ()) -> dict:
    """The ``--json`` object (also ``replay.json`` of ``--report``)."""
    return json_safe({
        "files": result.files,
        "telescopes": result.telescopes,
        "baselines": result.baselines,
        "frame_rate_hz": result.frame_rate_hz,
        "n_frames": int(result.time_s.size),
        "start_s": result.start_s,  # the statistics start (--stats-start-s), s
        "wind_fits": wind_fits_dict(result),
        "comparisons": {ref: comp.to_dict() for ref, comp in comparisons.items()},
        "figures": [str(p) for p in figures],
    })


def format_report(result: ReplayResult, comparisons: dict) -> str:
    """Human-readable: the last wind per telescope, then one rms table per reference."""
    from prex_ctrl.reporting.replay_plots import format_rms_table

    seconds = result.time_s.size / result.frame_rate_hz
    lines = [f"replayed {len(result.files)} telescope(s), {seconds:.3g} s at {result.frame_rate_hz:g} Hz, "
             f"{len(result.fit_history)} wind fits; statistics from {result.start_s:.3g} s"]
    if result.fit_history:
        _, estimates, states = result.fit_history[-1]
        for name, est, st in zip(result.telescopes, estimates, states):
            filt = "" if st is None else f"; filtered {st.speed:.2f} m/s at {st.direction_deg:.1f} deg"
            lines.append(f"  {name}: last fit {est.speed_m_s:.2f} m/s at {est.direction_deg:.1f} deg "
                         f"({est.quality}){filt}")
    if not comparisons:
        lines.append("no reference OPD recorded (neither true_piston nor ft_opd): nothing to compare")
    for comp in comparisons.values():
        lines.append("")
        lines.append(format_rms_table(comp))
    return "\n".join(lines)


def _progress(label: str) -> Callable[[float], None]:
    def report(fraction: float) -> None:
        done = int(round(30 * fraction))
        print(f"\r{label} [{'#' * done}{'.' * (30 - done)}] {fraction * 100:3.0f} %", end="",
              file=sys.stderr, flush=True)
    return report


def run(args: argparse.Namespace) -> int:
    from drivers.files.reader import read_telemetry

    if len(set(args.files)) != len(args.files):
        raise ValueError(f"FILE: a file is given twice: {' '.join(args.files)}")
    report_dir = options.prepare_report_dir(args.report)
    records = []
    for f in args.files:
        record = read_telemetry(f)
        window = options.data_window(record.n_frames, record.frame_rate_hz, args.start_s, args.duration_s)
        records.append(options.window_record(record, window))
    settings = {} if args.fit_delay_s is None else {"fit_delay_s": args.fit_delay_s}
    result = replay(records, args.files, start_s=args.stats_start_s, pipeline_options=settings,
                    progress=None if args.quiet else _progress("replay"))
    if not args.quiet:
        print(file=sys.stderr)
    comparisons = compare_replay(result)
    figures: list[Path] = []
    if report_dir is not None:
        figures = write_figures(result, comparisons, report_dir)
        (report_dir / "replay.json").write_text(json.dumps(replay_dict(result, comparisons, figures), indent=2))
    if args.json:
        print(json.dumps(replay_dict(result, comparisons, figures), indent=2))
    else:
        print(format_report(result, comparisons))
        for p in figures:
            print(f"figure: {p}")
    return 0
