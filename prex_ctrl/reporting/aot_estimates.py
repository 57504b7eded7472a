"""P-REx's wind and layer estimates written back into the telemetry as AOT atmospheric parameters.

``prex wind``, ``prex layers`` and ``prex survey --write-aot DIR`` save the source (project
NPZ, AOT FITS or translated ESO folder) as an AOT file with one more
``AtmosphericParameters`` entry: P-REx's layers (speed, direction on the sky, relative weight),
or its single wind when no layer was tracked.
"""

from __future__ import annotations

import math
from pathlib import Path

from prex_ctrl.estimation.wind_fit import WindEstimate


def write_estimate_aot(source, estimate: WindEstimate, out_dir: str | Path, sky_rotation_deg: float = 0.0) -> Path:
    """Write ``source`` (a :class:`drivers.files.reader.TelemetrySource`) as AOT with ``estimate``.

    Parameters
    ----------
    source : TelemetrySource
        What was analysed (its AO system, translated or rebuilt from the record).
    estimate : WindEstimate
        The wind and, in ``estimate.layers``, the tracked layers (strongest first).
    out_dir : str or Path
        Output folder (created); the file is ``<source name>_prex.fits``.
    sky_rotation_deg : float
        WFS +x axis to North through East, deg (AOT directions are on the sky).

    Returns
    -------
    Path
        The file written.
    """
    from drivers.files.aot_write import add_atmospheric_estimate, atmospheric_estimate, write_aosystem

    layers = [layer for layer in estimate.layers if math.isfinite(layer.get("speed_m_s", math.nan))]
    if layers:
        speeds = [layer["speed_m_s"] for layer in layers]
        directions = [layer["direction_deg"] for layer in layers]
        weights = [layer.get("relative_strength", layer.get("strength", math.nan)) for layer in layers]
        weights = weights if all(math.isfinite(w) for w in weights) else None
    elif math.isfinite(estimate.speed_m_s):
        speeds, directions, weights = [estimate.speed_m_s], [estimate.direction_deg], [1.0]
    else:
        raise ValueError(f"no wind to write back ({estimate.quality})")
    system = source.aosystem()
    add_atmospheric_estimate(system, atmospheric_estimate(speeds, directions, weights,
                                                          sky_rotation_deg=sky_rotation_deg))
    folder = Path(out_dir)
    folder.mkdir(parents=True, exist_ok=True)
    name = source.path.name if source.path.is_dir() else source.path.stem
    out = folder / f"{name}_prex.fits"
    write_aosystem(system, out)
    return out
