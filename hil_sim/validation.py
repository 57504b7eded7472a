"""Checks of scalar arguments shared by the plant's models, with messages that name them.

The plant keeps its own (it may not use the controller's internals, ``docs/conventions.md``).
"""

from __future__ import annotations

import math


def positive_finite(value: float, name: str, unit: str) -> float:
    """``float(value)`` if it is finite and > 0, else ValueError naming ``name`` and ``unit``."""
    number = float(value)
    if not (math.isfinite(number) and number > 0.0):
        raise ValueError(f"{name} must be finite and > 0 {unit}, got {value!r}")
    return number
