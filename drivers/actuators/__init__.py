"""Piston-actuator backends, chosen by name (see the registry in this package).

The registry maps a configuration name to ``(module, class)`` and imports the module only
when that backend is opened, so that choosing ``"virtual"`` needs neither python-can nor
pyzmq at import time (the pattern of python-can's ``can/interfaces/__init__.py``).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from drivers.actuators.base import ActuatorBackend

__all__ = ["BACKENDS", "BACKEND_NAMES", "open_actuator"]

#: Backend name -> (module, class name).
BACKENDS: dict[str, tuple[str, str]] = {
    "virtual": ("drivers.actuators.virtual", "VirtualActuator"),
    "can": ("drivers.actuators.can_backend", "CanActuator"),
    "zmq": ("drivers.actuators.zmq_backend", "ZmqActuator"),
}
#: The backend names ``open_actuator`` accepts (``links.actuator``), in registry order.
BACKEND_NAMES: tuple[str, ...] = tuple(BACKENDS)


def open_actuator(name: str, **options: Any) -> ActuatorBackend:
    """Open the actuator backend called ``name``.

    Parameters
    ----------
    name : str
        One of :data:`BACKEND_NAMES` (the keys of :data:`BACKENDS`).
    **options
        Keyword arguments of the backend's constructor (``lines``, ``stroke_m``,
        ``max_step_m``, ... and the backend's own, e.g. ``interface`` and ``channel`` for
        CAN, ``command_endpoint`` and ``status_endpoint`` for ZeroMQ).

    Returns
    -------
    ActuatorBackend

    Raises
    ------
    ValueError
        For an unknown name (the message lists the known ones).
    """
    try:
        module_name, class_name = BACKENDS[name]
    except (KeyError, TypeError):
        known = ", ".join(repr(k) for k in BACKEND_NAMES)
        raise ValueError(f"unknown actuator backend {name!r}; known backends: {known}") from None
    cls = getattr(importlib.import_module(module_name), class_name)
    return cls(**options)
