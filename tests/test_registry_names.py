"""Names the configuration accepts are those of the registries that implement them."""

import typing

import pytest

from drivers.actuators import BACKEND_NAMES, BACKENDS
from prex_ctrl import config
from prex_ctrl.control.modes import CONTROLLER_MODES, ControllerMode
from prex_ctrl.estimation.wind_fit_runner import FIT_RUNNERS


def test_config_accepts_exactly_the_registered_actuator_backends():
    # The controller core may not import drivers, so the config declares the names itself.
    assert config.ACTUATOR_BACKENDS == BACKEND_NAMES == tuple(BACKENDS)


def test_config_checks_modes_and_runners_against_their_registries():
    assert config.CONTROLLER_MODES is CONTROLLER_MODES
    for runner in FIT_RUNNERS:
        assert config.load_config(overrides={"controller.wind_fit_runner": runner}).controller.wind_fit_runner == runner
    with pytest.raises(config.ConfigError, match="wind_fit_runner"):
        config.load_config(overrides={"controller.wind_fit_runner": "threads"})


def test_the_mode_annotation_names_the_registered_modes():
    assert typing.get_args(ControllerMode) == CONTROLLER_MODES
