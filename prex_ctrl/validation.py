"""Checks of scalar arguments shared by the controller core, with messages that name them.

Each check returns the value converted (``float`` or ``int``) or raises ``ValueError`` whose
message names the argument and its unit, so a bad keyword is found without a traceback hunt.
"""

from __future__ import annotations

import math
import numbers


def _as_float(value: object, name: str, requirement: str) -> float:
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be {requirement}, got {value!r}") from exc


def positive_finite(value: object, name: str, unit: str, *, allow_inf: bool = False) -> float:
    """``float(value)`` if it is > 0 and finite (or +inf where ``allow_inf``), else ValueError.

    Parameters
    ----------
    value : object
        The argument as given.
    name, unit : str
        The argument's name and unit, for the message (``unit`` may be ``""``).
    allow_inf : bool
        Accept +inf (e.g. "no limit").
    """
    requirement = f"a {'number' if allow_inf else 'finite number'} > 0 {unit}".rstrip()
    number = _as_float(value, name, requirement)
    if not (number > 0.0 and (math.isfinite(number) or (allow_inf and number == math.inf))):
        raise ValueError(f"{name} must be {requirement}, got {value!r}")
    return number


def non_negative_finite(value: object, name: str, unit: str) -> float:
    """``float(value)`` if it is finite and >= 0, else ValueError naming ``name`` and ``unit``."""
    requirement = f"a finite number >= 0 {unit}".rstrip()
    number = _as_float(value, name, requirement)
    if not (math.isfinite(number) and number >= 0.0):
        raise ValueError(f"{name} must be {requirement}, got {value!r}")
    return number


def integer_at_least(value: object, name: str, minimum: int) -> int:
    """``int(value)`` if it is an integer (not a bool) >= ``minimum``, else ValueError."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or int(value) < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)
