"""Configuration: the loader and the controller's schema.

- :mod:`prex_ctrl.config.loader`: TOML layers (packaged preset, the user's file, overrides) into
  typed, validated dataclasses; errors name the dotted key and the allowed range.
- :mod:`prex_ctrl.config.schema`: the sections the controller reads (instrument, controller,
  actuator limits, links) and their composite :class:`Config`.

The plant's sections are the plant's schema (``hil_sim.config.PlantConfig``, a :class:`Config`
with the plant's models added), loaded through the same loader.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from prex_ctrl.config.loader import (
    DEFAULT_PRESET,
    ConfigError,
    bounded,
    build,
    load_schema,
    non_negative,
    own_sections,
    positive,
    preset_names,
    read_layers,
)
from prex_ctrl.config.schema import (
    ACTUATOR_BACKENDS,
    CONTROLLER_MODES,
    ActuatorLimitsConfig,
    AOLoopConfig,
    ArrayConfig,
    CanBusConfig,
    Config,
    ControllerConfig,
    FringeTrackerConfig,
    LinksConfig,
    SecurityConfig,
    StationConfig,
    TelescopeConfig,
)

__all__ = [
    "ACTUATOR_BACKENDS", "CONTROLLER_MODES", "DEFAULT_PRESET",
    "AOLoopConfig", "ActuatorLimitsConfig", "ArrayConfig", "CanBusConfig", "Config", "ConfigError",
    "ControllerConfig", "FringeTrackerConfig", "LinksConfig", "SecurityConfig", "StationConfig",
    "TelescopeConfig", "bounded", "build", "config_from_mapping", "load_config", "load_schema",
    "non_negative", "own_sections", "positive", "preset_names", "read_layers",
]


def load_config(source: str | Path | None = None,
                overrides: Mapping[str, Any] | None = None) -> Config:
    """Load and validate the controller's sections of a configuration.

    Sections the controller's schema does not declare (the plant's) are left to the schema that
    does (``hil_sim.config.load_plant_config`` checks the whole file).

    Parameters
    ----------
    source : str or Path, optional
        A preset name or a TOML file laid over its ``base`` (default: the packaged
        ``vlti_gravity``).
    overrides : mapping, optional
        Dotted keys and values applied last, e.g. ``{"controller.woofer_gain": 0.4}``.

    Raises
    ------
    ConfigError
        Naming the key (and the file) of any unknown, missing, mistyped or out-of-range value.
    """
    return load_schema(Config, source, overrides, other_sections=True)


def config_from_mapping(table: Mapping[str, Any]) -> Config:
    """Validate the controller's sections given as nested mappings (others are left out)."""
    return build(Config, own_sections(Config, table), "")
