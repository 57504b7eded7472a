"""Open any supported telemetry by its content: project NPZ, AOT FITS or an ESO recording.

`read_telemetry` reads one file (NPZ or AOT FITS, by magic bytes). `read_telemetry_source`
also takes a raw ESO loop-data folder (`drivers.files.eso`) and returns a
`TelemetrySource`: the record with the site monitor's wind when the data carry it (an ESO
folder, or an AOT file written from one) and the AOT system, so that estimates can be
written back (`TelemetrySource.aosystem`). `find_telemetry_sources` lists every source
under a folder.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivers.files.record import TelemetryRecord

__all__ = ["read_telemetry", "read_telemetry_source", "find_telemetry_sources", "TelemetrySource",
           "telemetry_kind"]

_ZIP_MAGIC = b"PK\x03\x04"
_FITS_MAGIC = b"SIMPLE  ="


def read_telemetry(path: str | os.PathLike) -> TelemetryRecord:
    """Read one telescope's telemetry, whatever its format.

    Parameters
    ----------
    path : str or path-like
        A version-1 project ``.npz`` file, an AOT FITS file or a raw ESO loop-data folder
        (`drivers.files.eso`; files are read exactly as before folders were supported).

    Returns
    -------
    TelemetryRecord

    Raises
    ------
    ValueError
        Naming the file when it is missing, empty or of no supported format.
    """
    path = Path(path)
    if path.is_dir():
        from drivers.files.eso import read_eso_recording

        return read_eso_recording(path).record
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    with path.open("rb") as handle:
        head = handle.read(len(_FITS_MAGIC))
    if head.startswith(_ZIP_MAGIC):
        from drivers.files.npz import read_npz

        return read_npz(path)
    if head == _FITS_MAGIC:
        from drivers.files.aot_read import read_aot

        return read_aot(path)
    raise ValueError(
        f"{path}: not a telemetry file (expected a project .npz or an AOT FITS file)"
    )



@dataclass(eq=False)
class TelemetrySource:
    """One telescope's telemetry with where it came from.

    Attributes
    ----------
    path : Path
        The file or ESO folder.
    kind : str
        ``"npz"``, ``"aot"`` or the ESO instrument (``"CIAO"``).
    record : TelemetryRecord
        The telemetry, SI units.
    site_wind_speed_m_s : float or None
        Site monitor's wind speed, m/s, when the data carry it.
    site_wind_from_deg : float or None
        The direction it blows from, deg North through East.
    system : aotpy.AOSystem or None
        The AOT system read or translated (None for NPZ until `aosystem` builds one).
    """

    path: Path
    kind: str
    record: TelemetryRecord
    site_wind_speed_m_s: float | None = None
    site_wind_from_deg: float | None = None
    system: Any = None

    def aosystem(self):
        """The AOT system of this source: as read, as translated, or built from an NPZ record."""
        if self.system is None:
            from drivers.files.aot_write import build_aosystem

            self.system = build_aosystem(self.record)
        return self.system


def telemetry_kind(path: str | os.PathLike) -> str | None:
    """``"npz"``, ``"aot"``, an ESO instrument name, or None when ``path`` holds no telemetry.

    Files are told by their first bytes, folders by `drivers.files.eso.detect_eso_recording`.
    """
    path = Path(path)
    if path.is_dir():
        from drivers.files.eso import detect_eso_recording

        return detect_eso_recording(path)
    if not path.is_file():
        return None
    with path.open("rb") as handle:
        head = handle.read(len(_FITS_MAGIC))
    if head.startswith(_ZIP_MAGIC):
        return "npz"
    if head == _FITS_MAGIC:
        return "aot"
    return None


def read_telemetry_source(path: str | os.PathLike) -> TelemetrySource:
    """Read a telemetry file or a raw ESO loop-data folder.

    Parameters
    ----------
    path : str or path-like
        A project ``.npz``, an AOT FITS file or an ESO loop-data folder (CIAO).

    Returns
    -------
    TelemetrySource

    Raises
    ------
    ValueError
        Naming the path when it is missing, of no supported format, or unreadable.
    """
    path = Path(path)
    if path.is_dir():
        from drivers.files.eso import read_eso_recording

        eso = read_eso_recording(path)
        return TelemetrySource(path, eso.instrument, eso.record, eso.site_wind_speed_m_s,
                               eso.site_wind_from_deg, eso.system)
    kind = telemetry_kind(path)
    if kind == "aot":
        from drivers.files.eso import site_wind_of
        from drivers.files.aot_read import read_aosystem, record_from_aosystem

        system = read_aosystem(path)
        speed, origin = site_wind_of(system)
        return TelemetrySource(path, "aot", record_from_aosystem(system, source=path),
                               speed, origin, system)
    return TelemetrySource(path, kind or "npz", read_telemetry(path))


def find_telemetry_sources(directory: str | os.PathLike) -> list[Path]:
    """Every telemetry source under ``directory``, sorted.

    Files count when their content is NPZ or FITS (a corrupt file with a telemetry suffix,
    ``.npz``, ``.fits``, ``.fit``, ``.fts``, counts too, so that it is reported rather than
    silently skipped); a folder that is an ESO recording counts as one source and is not
    descended into.

    Raises
    ------
    ValueError
        When ``directory`` is not a folder.
    """
    root = Path(directory)
    if not root.is_dir():
        raise ValueError(f"{root}: no such folder")
    from drivers.files.eso import detect_eso_recording

    if detect_eso_recording(root) is not None:
        return [root]
    found: list[Path] = []
    for current, dirs, files in os.walk(root):
        here = Path(current)
        for name in sorted(dirs):
            if detect_eso_recording(here / name) is not None:
                found.append(here / name)
        dirs[:] = [d for d in sorted(dirs) if here / d not in found and not d.startswith(".")]
        for name in sorted(files):
            file = here / name
            if file.suffix.lower() in _TELEMETRY_SUFFIXES or telemetry_kind(file) is not None:
                found.append(file)
    return sorted(found)


_TELEMETRY_SUFFIXES = {".npz", ".fits", ".fit", ".fts"}
