"""The flags every ``prex`` command spells the same way, and the checks of their values.

One vocabulary across the commands:

- ``--report DIR``: every file a command writes (figures, JSON, CSV) goes into DIR, which is
  created - or refused, naming the flag - before any work starts (:func:`prepare_report_dir`);
- ``--json``: one JSON object on stdout instead of the tables;
- ``--quiet``: no progress or status lines on stderr (errors still go there);
- ``--start-s`` / ``--duration-s``: the window of the *data* analysed, s from the first frame
  (:func:`data_window`), whatever the command.

The ``type=`` functions here make argparse refuse a bad number itself, before the command
runs, with ``argument --FLAG: ...`` and the allowed range (exit code 2). This module imports
only the standard library: building the parser must stay instant (``prex --help``).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path

__all__ = [
    "add_json", "add_quiet", "add_report", "add_sky_rotation", "add_subaperture_flags", "add_window",
    "add_write_aot", "at_least", "data_window", "load_config_with_flags", "window_record",
    "finite_float", "int_at_least", "non_negative_float", "positive_float", "prepare_report_dir",
]


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def finite_float(text: str) -> float:
    """A finite number (no nan, no inf)."""
    value = _number(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def at_least(low: float, unit: str = "", why: str = "") -> Callable[[str], float]:
    """A ``type=`` for a finite number >= ``low`` (``why`` explains the bound in the message)."""
    def parse(text: str) -> float:
        value = _number(text)
        if not (math.isfinite(value) and value >= low):
            reason = f" ({why})" if why else ""
            raise argparse.ArgumentTypeError(
                f"{text!r} is out of range, allowed [{low:g}, inf){' ' + unit if unit else ''}{reason}")
        return value
    parse.__name__ = f"number >= {low:g}"  # argparse names the type in some messages
    return parse


def positive_float(text: str) -> float:
    """A finite number > 0."""
    value = _number(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text!r} is out of range, allowed (0, inf)")
    return value


def non_negative_float(text: str) -> float:
    """A finite number >= 0."""
    value = _number(text)
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"{text!r} is out of range, allowed [0, inf)")
    return value


def int_at_least(low: int) -> Callable[[str], int]:
    """A ``type=`` for an integer >= ``low``."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"{value} is out of range, allowed integers >= {low}")
        return value
    parse.__name__ = f"integer >= {low}"
    return parse


# --------------------------------------------------------------------------- the shared flags


def add_json(parser: argparse.ArgumentParser, what: str = "one JSON object") -> None:
    """``--json``."""
    parser.add_argument("--json", action="store_true", help=f"print {what} on stdout instead of tables")


def add_quiet(parser: argparse.ArgumentParser) -> None:
    """``--quiet``."""
    parser.add_argument("--quiet", action="store_true",
                        help="no progress or status lines on stderr (errors are still printed)")


def add_report(parser: argparse.ArgumentParser, what: str) -> None:
    """``--report DIR``."""
    parser.add_argument("--report", metavar="DIR", default=None,
                        help=f"write {what} into DIR (created; checked before any work starts)")


def add_window(parser: argparse.ArgumentParser) -> None:
    """``--start-s`` and ``--duration-s``: the window of the data analysed."""
    parser.add_argument("--start-s", type=non_negative_float, default=0.0,
                        help="start of the analysed data, s from the first frame (default 0)")
    parser.add_argument("--duration-s", type=positive_float, default=None,
                        help="length of the analysed data, s (default: to the end)")


def add_subaperture_flags(parser: argparse.ArgumentParser, layers: bool = True) -> None:
    """``--on-grid`` (where the wind fit puts the subapertures) and, for the commands that track
    layers, ``--all-subapertures`` (which subapertures the layer tracking uses), in one group."""
    group = parser.add_argument_group(
        "subapertures", "which subapertures the analysis uses and where it puts them (the same for every command)")
    group.add_argument("--on-grid", action="store_true",
                       help="wind fit: put the subapertures at their grid positions (the paper's method), not at "
                            "the centroids of their lit parts (CIAO's partly lit edge subapertures then bias "
                            "the speed by ~+1.3 %%)")
    if layers:
        group.add_argument("--all-subapertures", action="store_true",
                           help="layer tracking: use the partly lit edge subapertures too (default: the fully "
                                "lit ones)")


def add_write_aot(parser: argparse.ArgumentParser, what: str) -> None:
    """``--write-aot DIR``: the telemetry as AOT FITS with the estimates (a folder, as ``--report``)."""
    parser.add_argument("--write-aot", metavar="DIR", default=None,
                        help=f"also write the telemetry as AOT FITS with {what} as AtmosphericParameters into DIR")


def add_sky_rotation(parser: argparse.ArgumentParser, what: str) -> None:
    """``--sky-rotation-deg``."""
    parser.add_argument("--sky-rotation-deg", type=finite_float, default=0.0,
                        help=f"WFS +x axis to North through East, deg, for {what} (default 0)")


# --------------------------------------------------------------------------- value checks


def data_window(n_frames: int, rate_hz: float, start_s: float = 0.0,
                duration_s: float | None = None) -> slice:
    """The frames of ``--start-s`` / ``--duration-s`` in a recording of ``n_frames`` at ``rate_hz``.

    Frame ``n`` is at ``n / rate_hz`` s; the window is ``[round(start_s f), round((start_s +
    duration_s) f))``.

    Raises
    ------
    ValueError
        Naming the flag when the window starts after the end of the data or runs past it.
    """
    recorded_s = n_frames / rate_hz
    first = int(round(start_s * rate_hz))
    if not 0 <= first < n_frames:
        raise ValueError(f"--start-s {start_s:g}: outside the {recorded_s:.3g} s recorded "
                         f"(allowed [0, {recorded_s:.3g}) s)")
    if duration_s is None:
        return slice(first, n_frames)
    last = first + int(round(duration_s * rate_hz))
    if last > n_frames:
        raise ValueError(f"--duration-s {duration_s:g}: only {recorded_s - first / rate_hz:.3g} s recorded after "
                         f"--start-s {start_s:g} (allowed (0, {recorded_s - first / rate_hz:.3g}] s)")
    if last <= first:
        raise ValueError(f"--duration-s {duration_s:g}: shorter than one frame ({1 / rate_hz:.3g} s)")
    return slice(first, last)


def load_config_with_flags(source: str | None, flags: dict[str, tuple[str, object]]):
    """The plant configuration of ``source`` with command-line values laid over it.

    Parameters
    ----------
    source : str or None
        Preset name or TOML file (None: the packaged default).
    flags : dict
        ``{"--seconds": ("simulation.duration_s", 10.0), ...}``: per flag given, the dotted key
        it overrides and its value.

    The file is first validated as written, so that a bad value in it (say ``duration_s = -5``)
    is an error naming its key rather than silently replaced by the flag's; an error of an
    overridden key then names the flag that set it.

    Raises
    ------
    ConfigError
    """
    from hil_sim.config import load_plant_config
    from prex_ctrl.config import ConfigError

    load_plant_config(source)
    try:
        return load_plant_config(source, overrides={key: value for key, value in flags.values()})
    except ConfigError as exc:
        for flag, (key, value) in flags.items():
            if f"{key}:" in str(exc):
                raise ConfigError(f"{flag} {value}: {exc}") from None
        raise


#: Per-frame arrays of a :class:`drivers.files.record.TelemetryRecord` (first axis: frames).
_PER_FRAME = ("residual_slopes", "dm_commands", "pol_slopes", "frame_counter", "timestamp_s", "true_piston_m")


def window_record(record, window: slice):
    """The record cut to the frames of ``window`` (:func:`data_window`); the fringe-tracker
    samples are cut to the same span of time."""
    import dataclasses

    if window == slice(0, record.n_frames):
        return record
    cut = {name: getattr(record, name)[window] for name in _PER_FRAME if getattr(record, name) is not None}
    if record.ft_time_s is not None and record.ft_opd_m is not None:
        if record.timestamp_s is not None:
            t_first, t_last = record.timestamp_s[window][[0, -1]]
        else:
            t_first, t_last = window.start / record.frame_rate_hz, (window.stop - 1) / record.frame_rate_hz
        keep = (record.ft_time_s >= t_first) & (record.ft_time_s <= t_last)
        cut.update(ft_time_s=record.ft_time_s[keep], ft_opd_m=record.ft_opd_m[keep])
    return dataclasses.replace(record, **cut)


def prepare_report_dir(path: str | None, flag: str = "--report") -> Path | None:
    """Create the output folder of ``flag`` now, so that a bad one fails before the work.

    Raises
    ------
    ValueError
        Naming the flag when ``path`` or one of its parents is a file, or cannot be created.
    """
    if path is None:
        return None
    out = Path(path)
    for part in (out, *out.parents):
        if part.exists() and not part.is_dir():
            where = "is a file" if part == out else f"is under {part}, a file"
            raise ValueError(f"{flag} {path}: {where}, not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"{flag} {path}: cannot create the folder ({exc.strerror or exc})") from None
    return out
