"""``prex survey DIR``: wind, layers and a usable/unusable verdict for every telemetry source.

The paper's sec. 4.2 ran the wind estimator over 576 CIAO data sets and sorted them into
a single dominant layer (usable by P-REx), multiple strong layers and very slow layers
(unusable), and compared the winds with the site monitor's (its figure 10). This command
does that for every telemetry source under a folder - project ``.npz``, AOT FITS and raw
ESO loop-data folders - one CSV row each, and a summary. Sources are analysed in local
processes (``--jobs``) or on a Dask distributed cluster (``--scheduler``); the results do
not depend on where they ran.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import statistics
import sys
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from prex_ctrl.cli import options as flags

#: Columns of the CSV, in order.
COLUMNS = (
    "path", "kind", "telescope", "n_frames", "frame_rate_hz", "speed_m_s", "direction_deg",
    "speed_err_m_s", "direction_err_deg", "quality", "n_layers", "classification", "usable",
    "reason", "site_speed_m_s", "site_from_deg", "speed_minus_site_m_s",
    "direction_minus_site_deg", "aot_out",
)

REASON_OK = "ok"
REASON_SLOW = "peak too central (slow layer)"
REASON_MULTIPLE = "multiple strong layers"
REASON_UNREADABLE = "unreadable"


@dataclass(frozen=True)
class SurveyOptions:
    """What every source's analysis shares (sent to the workers).

    Attributes
    ----------
    start_s, duration_s : float, float or None
        The analysed block, s from the start (None: to the end).
    on_grid : bool
        Locate the subapertures at their grid positions, not at their lit-area centroids.
    all_subapertures : bool
        Track the layers with the partly lit edge subapertures too (as ``prex layers``;
        default the fully lit ones).
    sky_rotation_deg : float
        WFS +x to North-through-East, deg, for the direction comparison with the site monitor.
    aot_out : str or None
        Folder for the AOT files with P-REx's estimates written back (None: none written).
    """

    start_s: float = 0.0
    duration_s: float | None = None
    on_grid: bool = False
    all_subapertures: bool = False
    sky_rotation_deg: float = 0.0
    aot_out: str | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.start_s) and self.start_s >= 0):
            raise ValueError(f"--start-s: expected a non-negative number, got {self.start_s}")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"--duration-s: expected a positive number, got {self.duration_s}")
        if not math.isfinite(self.sky_rotation_deg):
            raise ValueError(f"--sky-rotation-deg: expected a number, got {self.sky_rotation_deg}")


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``survey`` sub-command."""
    parser = commands.add_parser(
        "survey",
        help="wind, layers and a usable/unusable verdict for every telemetry file under a folder",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "For every telemetry source under DIR (project .npz, AOT FITS, raw ESO CIAO loop-data\n"
            "folders, translated with aotpy) fit the wind of the dominant layer, detect the\n"
            "turbulent layers and say whether P-REx can use the data (Perera et al. 2021, sec. 4.2:\n"
            "one dominant layer is usable; multiple strong layers or a layer too slow to measure\n"
            "are not). Where the data carry the site monitor's wind (ESO TEL AMBI WINDSP/WINDDIR)\n"
            "the P-REx wind is compared with it (the paper's figure 10). A source that cannot be\n"
            "read is a row with its reason; the survey goes on."
        ),
        epilog=(
            "output:\n"
            "  a CSV, one row per source (on stdout, or DIR/survey.csv with --report DIR, which\n"
            "  also writes survey.json), then a summary on stderr: counts, the share of\n"
            "  single-layer data, the median |P-REx - site| speed.\n"
            "  --json prints one object {rows, summary, options} instead.\n"
            "reasons:\n"
            f"  {REASON_OK!r}, {REASON_MULTIPLE!r}, {REASON_SLOW!r},\n"
            "  'no peak', 'peak at edge', 'fit failed', 'low signal' (each followed by the reason\n"
            "  the data give, e.g. 'no peak: every residual slope ... is NaN'), 'unreadable: ...'\n"
            "examples:\n"
            "  prex survey nights/2018-06-27 --report survey\n"
            "  prex survey nights --jobs 4 --json > survey.json\n"
            "  prex survey nights --scheduler tcp://10.0.0.5:8786 --write-aot estimates/\n"
        ),
    )
    parser.add_argument("directory", metavar="FOLDER", help="folder searched recursively for telemetry")
    flags.add_json(parser, "one JSON object {rows, summary, options}")
    flags.add_quiet(parser)
    flags.add_report(parser, "survey.csv and survey.json (rows, summary, options)")
    parser.add_argument("--csv", metavar="FILE",
                        help="write the CSV to FILE instead of stdout (older spelling; --report DIR is the "
                             "same for every command)")
    parser.add_argument("--jobs", type=flags.int_at_least(1), default=None,
                        help="local worker processes (default: the CPU count, at most the sources)")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="run on the Dask distributed cluster at ADDRESS (e.g. tcp://host:8786)")
    parser.add_argument("--scheduler-timeout-s", type=flags.positive_float, default=10.0,
                        help="how long to try to reach the scheduler, s (default 10)")
    flags.add_window(parser)
    flags.add_subaperture_flags(parser, layers=True)
    flags.add_sky_rotation(parser, "the site comparison")
    flags.add_write_aot(parser, "P-REx's estimates")
    parser.set_defaults(run=run)


# --------------------------------------------------------------------------- one source


def _reason(quality: str, classification: str) -> tuple[bool, str]:
    """Usable?, and why (module docstring)."""
    from prex_ctrl.estimation.layers import CLASS_MULTIPLE
    from prex_ctrl.estimation.wind_fit import QUALITY_MULTIPLE_LAYERS, QUALITY_OK, QUALITY_TOO_CENTRAL

    if quality == QUALITY_TOO_CENTRAL:
        return False, REASON_SLOW
    if quality == QUALITY_MULTIPLE_LAYERS or (quality == QUALITY_OK and classification == CLASS_MULTIPLE):
        return False, REASON_MULTIPLE
    if quality == QUALITY_OK:
        return True, REASON_OK
    return False, quality


def survey_source(path: str, options: SurveyOptions = SurveyOptions()) -> dict[str, Any]:
    """Analyse one telemetry source; never raises for bad data (the row says why).

    Parameters
    ----------
    path : str
        File or ESO folder.
    options : SurveyOptions
        Shared settings.

    Returns
    -------
    dict
        One row, keys :data:`COLUMNS`.
    """
    import warnings

    from drivers.files.reader import read_telemetry_source
    import numpy as np

    from prex_ctrl.cli.data_checks import telemetry_problems, verdict_reason
    from prex_ctrl.cli.wind_command import pol_slopes_of
    from prex_ctrl.estimation.layers import classify_wind, detect_layers
    from prex_ctrl.estimation.site_wind import site_comparison
    from prex_ctrl.estimation.subapertures import fully_illuminated_mask, wind_fit_inputs
    from prex_ctrl.estimation.wind_fit import estimate_wind
    from prex_ctrl.reporting.aot_estimates import write_estimate_aot

    row: dict[str, Any] = {key: None for key in COLUMNS}
    row.update(path=path, usable=False)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # reading notes are not the survey's business
            source = read_telemetry_source(path)
        record = source.record
        row.update(kind=source.kind, telescope=record.telescope, n_frames=record.n_frames,
                   frame_rate_hz=record.frame_rate_hz, site_speed_m_s=source.site_wind_speed_m_s,
                   site_from_deg=source.site_wind_from_deg)
        pol = pol_slopes_of(record)
        window = flags.data_window(pol.shape[0], record.frame_rate_hz, options.start_s, options.duration_s)
        problems = telemetry_problems(record, window, pol)
        block = pol[window]
        geometry = wind_fit_inputs(record.subap_mask, record.telescope_diameter_m or None,
                                   record.central_obstruction_m, on_grid=options.on_grid)
        try:
            estimate = estimate_wind(block, record.subap_mask, record.frame_rate_hz,
                                     record.subap_pitch_m, **geometry)
            mask = record.subap_mask
            if not options.all_subapertures:  # the layers as prex layers tracks them
                diameter = record.telescope_diameter_m
                mask = fully_illuminated_mask(mask, diameter, record.central_obstruction_m if diameter else None)
            report = detect_layers(np.where(mask, block, np.nan), mask, record.frame_rate_hz,
                                   record.subap_pitch_m)
        except ValueError as exc:
            raise ValueError("; ".join(problems) or str(exc)) from None
        estimate = classify_wind(estimate, report)
    except (ValueError, OSError) as exc:
        row["reason"] = f"{REASON_UNREADABLE}: {exc}"
        return row
    usable, reason = _reason(estimate.quality, report.classification)
    explained = verdict_reason(estimate.quality, problems)
    if not usable and explained and reason not in (REASON_SLOW, REASON_MULTIPLE):
        reason = f"{reason}: {explained}"
    row.update(speed_m_s=estimate.speed_m_s, direction_deg=estimate.direction_deg,
               speed_err_m_s=estimate.speed_err_m_s, direction_err_deg=estimate.direction_err_deg,
               quality=estimate.quality, n_layers=len(report.layers),
               classification=report.classification, usable=usable, reason=reason)
    site = site_comparison(estimate, source.site_wind_speed_m_s, source.site_wind_from_deg, options.sky_rotation_deg)
    row.update(speed_minus_site_m_s=site["speed_minus_site_m_s"],
               direction_minus_site_deg=site["direction_minus_site_deg"])
    if options.aot_out is not None and math.isfinite(estimate.speed_m_s):
        try:
            row["aot_out"] = str(write_estimate_aot(source, estimate, options.aot_out, options.sky_rotation_deg))
        except (ValueError, OSError) as exc:
            row["reason"] = f"{reason}; AOT not written: {exc}"
    return row


# --------------------------------------------------------------------------- many sources


class _Progress:
    """A progress bar on stderr (one line per step when stderr is not a terminal)."""

    def __init__(self, total: int, enabled: bool, stream=None) -> None:
        self.total, self.done, self.enabled = total, 0, enabled and total > 0
        self.stream = sys.stderr if stream is None else stream
        self.tty = getattr(self.stream, "isatty", lambda: False)()

    def step(self, label: str) -> None:
        self.done += 1
        if not self.enabled:
            return
        width = 30
        filled = int(width * self.done / self.total)
        bar = f"survey [{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} {label}"
        if self.tty:
            self.stream.write("\r" + bar[:120].ljust(120))
            if self.done == self.total:
                self.stream.write("\n")
        else:
            self.stream.write(bar + "\n")
        self.stream.flush()


def _run_local(paths: list[str], options: SurveyOptions, jobs: int,
               step: Callable[[str], None]) -> list[dict]:
    if jobs == 1:
        rows = []
        for path in paths:
            rows.append(survey_source(path, options))
            step(path)
        return rows
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # spawn: no forked numba/BLAS state, and the same start on every platform.
    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(survey_source, path, options): path for path in paths}
        rows = []
        for future in as_completed(futures):
            rows.append(future.result())
            step(futures[future])
    return rows


def _run_dask(paths: list[str], options: SurveyOptions, address: str,
              step: Callable[[str], None], timeout_s: float) -> list[dict]:
    try:
        from distributed import Client, as_completed
    except ImportError:  # pragma: no cover - a declared dependency
        raise ValueError("--scheduler needs dask[distributed], which is not installed") from None
    try:
        client = Client(address, timeout=f"{timeout_s}s")
    except (OSError, TimeoutError) as exc:
        raise ValueError(f"--scheduler {address}: cannot connect ({type(exc).__name__}: {exc})") from None
    try:
        # pure=False: a file may change between surveys; never reuse a cached result.
        futures = client.map(survey_source, paths, options=options, pure=False)
        where = {future.key: path for future, path in zip(futures, paths)}
        rows = []
        for future in as_completed(futures):
            rows.append(future.result())
            step(where[future.key])
        return rows
    finally:
        client.close()


def survey(paths: Iterable[str | os.PathLike], options: SurveyOptions = SurveyOptions(), *,
           jobs: int | None = None, scheduler: str | None = None,
           scheduler_timeout_s: float = 10.0,
           progress: Callable[[str], None] | None = None) -> list[dict]:
    """Analyse every source; rows in the order of ``paths``.

    Parameters
    ----------
    paths : iterable of path
        Files and ESO folders.
    options : SurveyOptions
        Shared settings.
    jobs : int, optional
        Local worker processes (1: in this process); default the CPU count, at most the
        number of sources. Ignored with ``scheduler``.
    scheduler : str, optional
        Address of a Dask distributed scheduler to run on instead.
    scheduler_timeout_s : float
        How long to try to connect to it, s.
    progress : callable, optional
        Called with each source's path as it completes.

    Returns
    -------
    list of dict
        One row per source (:func:`survey_source`).
    """
    paths = [str(p) for p in paths]
    step = progress if progress is not None else (lambda _path: None)
    if not paths:
        return []
    if scheduler is not None:
        rows = _run_dask(paths, options, scheduler, step, scheduler_timeout_s)
    else:
        if jobs is None:
            jobs = min(os.cpu_count() or 1, len(paths))
        if jobs < 1:
            raise ValueError(f"--jobs: expected at least 1, got {jobs}")
        rows = _run_local(paths, options, min(jobs, len(paths)), step)
    order = {path: i for i, path in enumerate(paths)}
    return sorted(rows, key=lambda row: order[row["path"]])


def summarise(rows: list[dict]) -> dict[str, Any]:
    """Counts and shares of a survey (the paper's sec. 4.2 figures).

    Returns
    -------
    dict
        ``n_sources``, ``n_unreadable``, ``n_usable``, ``n_unusable``, ``reasons`` (count per
        reason), ``n_single``, ``n_multiple``, ``single_share`` (single over single + multiple
        among the readable sources: the paper's ~76 %), ``usable_share`` (usable over readable:
        the paper's ~68 %), ``n_with_site_wind``, ``median_abs_speed_minus_site_m_s`` (over
        usable sources with a site wind; None without any).
    """
    readable = [r for r in rows if not str(r["reason"]).startswith(REASON_UNREADABLE)]
    usable = [r for r in readable if r["usable"]]
    single = sum(r["classification"] == "single" for r in readable)
    # A "multiple strong layers" verdict of the wind fit counts too unless the layers say single.
    multiple = sum(r["classification"] == "multiple"
                   or (r["reason"] == REASON_MULTIPLE and r["classification"] != "single")
                   for r in readable)
    diffs = [abs(r["speed_minus_site_m_s"]) for r in usable if r["speed_minus_site_m_s"] is not None]
    reasons = Counter(REASON_UNREADABLE if str(r["reason"]).startswith(REASON_UNREADABLE)
                      else r["reason"] for r in rows)
    return {
        "n_sources": len(rows),
        "n_unreadable": len(rows) - len(readable),
        "n_usable": len(usable),
        "n_unusable": len(readable) - len(usable),
        "reasons": dict(sorted(reasons.items())),
        "n_single": single,
        "n_multiple": multiple,
        "single_share": single / (single + multiple) if single + multiple else None,
        "usable_share": len(usable) / len(readable) if readable else None,
        "n_with_site_wind": sum(r["site_speed_m_s"] is not None for r in readable),
        "median_abs_speed_minus_site_m_s": statistics.median(diffs) if diffs else None,
    }


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return "" if not math.isfinite(value) else f"{value:.6g}"
    return str(value)


def to_csv(rows: list[dict]) -> str:
    """The rows as CSV text with a header line (:data:`COLUMNS`); missing values empty."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(COLUMNS)
    for row in rows:
        writer.writerow([_cell(row[key]) for key in COLUMNS])
    return buffer.getvalue()


def format_summary(summary: dict[str, Any]) -> str:
    """Human-readable summary."""
    def pct(x):
        return "n/a" if x is None else f"{100 * x:.0f} %"

    lines = [
        f"{summary['n_sources']} sources: {summary['n_usable']} usable, {summary['n_unusable']} "
        f"unusable, {summary['n_unreadable']} unreadable",
        f"single-layer share {pct(summary['single_share'])} ({summary['n_single']} single, "
        f"{summary['n_multiple']} multiple); usable share {pct(summary['usable_share'])}",
    ]
    for reason, count in summary["reasons"].items():
        lines.append(f"  {count:4d}  {reason}")
    median = summary["median_abs_speed_minus_site_m_s"]
    lines.append(f"site wind in {summary['n_with_site_wind']} sources; median |P-REx - site| speed "
                 + ("n/a" if median is None else f"{median:.2f} m/s"))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from drivers.files.reader import find_telemetry_sources
    from prex_ctrl.runtime.status import json_safe

    options = SurveyOptions(start_s=args.start_s, duration_s=args.duration_s,
                            on_grid=args.on_grid, all_subapertures=args.all_subapertures,
                            sky_rotation_deg=args.sky_rotation_deg, aot_out=args.write_aot)
    folder = Path(args.directory)
    if folder.is_file():
        raise ValueError(f"FOLDER {args.directory}: a file, not a folder (prex survey searches a folder; "
                         f"for one file use prex wind or prex layers)")
    if not folder.is_dir():
        raise ValueError(f"FOLDER {args.directory}: no such folder")
    if args.csv and args.report:
        raise ValueError("--csv and --report: give one (--report DIR writes DIR/survey.csv)")
    report_dir = flags.prepare_report_dir(args.report)
    flags.prepare_report_dir(args.write_aot, "--write-aot")
    if args.csv:
        flags.prepare_report_dir(str(Path(args.csv).parent), "--csv")
        if Path(args.csv).is_dir():
            raise ValueError(f"--csv {args.csv}: a folder, expected a file name")
    paths = find_telemetry_sources(args.directory)
    if not paths:
        raise ValueError(f"{args.directory}: no telemetry files (.npz, AOT FITS) or ESO "
                         f"loop-data folders found")
    bar = _Progress(len(paths), enabled=not args.quiet)
    rows = survey(paths, options, jobs=args.jobs, scheduler=args.scheduler,
                  scheduler_timeout_s=args.scheduler_timeout_s,
                  progress=lambda path: bar.step(Path(path).name))
    summary = summarise(rows)
    payload = json.dumps(json_safe({"rows": rows, "summary": summary, "options": asdict(options)}), indent=2)
    csv_file = report_dir / "survey.csv" if report_dir is not None else (Path(args.csv) if args.csv else None)
    if report_dir is not None:
        (report_dir / "survey.json").write_text(payload)
    if csv_file is not None:
        csv_file.write_text(to_csv(rows))
    if args.json:
        text = payload
    else:
        text = "" if csv_file is not None else to_csv(rows)
    if text:
        sys.stdout.write(text if text.endswith("\n") else text + "\n")
    if not args.json:  # the summary is a result, not progress: --quiet keeps it
        print(format_summary(summary), file=sys.stderr)
    return 0
