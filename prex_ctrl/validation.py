"""Checks of scalar arguments shared by the controller core, with messages that name them."""

from __future__ import annotations

import math


def positive_finite(value: object, name: str, unit: str) -> float:
    """``float(value)`` if it is finite and > 0, else ValueError naming ``name`` and ``unit``."""
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a finite number > 0 {unit}, got {value!r}") from exc
    if not (math.isfinite(number) and number > 0.0):
        raise ValueError(f"{name} must be a finite number > 0 {unit}, got {value!r}")
    return number
