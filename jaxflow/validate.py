"""Checks of configuration values, shared by every frozen config and settings class.

Each check takes the field's name and value, raises ``ValueError`` (or the class
given as ``error``) with one line naming the field, the allowed values and what was
given, and returns the value in its plain Python type, so that numpy scalars
(``np.float32(500)``, ``np.int64(24)``) are accepted where Python numbers are and the
stored value hashes and serialises like a Python one. A bool is never a number here,
and a string is never a bool (``limiter="no"`` is refused, not taken as true).
"""

from __future__ import annotations

import math
from collections.abc import Collection

import numpy as np


def is_number(x) -> bool:
    """A real number (Python or numpy), not a bool."""
    return isinstance(x, int | float | np.integer | np.floating) and not isinstance(
        x, bool | np.bool_
    )


def integer(name, value, *, minimum=None, error=ValueError) -> int:
    """An integer (numpy integers too; not a bool, not a float) ``>= minimum``."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer):
        low = "" if minimum is None else f" >= {minimum}"
        raise error(f"{name} must be an integer{low}, got {value!r}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise error(f"{name} must be >= {minimum}, got {value}")
    return value


def number(
    name,
    value,
    *,
    low=None,
    low_open=False,
    high=None,
    high_open=False,
    error=ValueError,
) -> float:
    """A finite real number in the given range, returned as a Python float."""
    ok = is_number(value) and math.isfinite(float(value))
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if not ok:
        lo = "" if low is None else (f" > {low}" if low_open else f" >= {low}")
        hi = "" if high is None else (f" < {high}" if high_open else f" <= {high}")
        raise error(f"{name} must be a finite number{lo}{hi}, got {value!r}")
    return float(value)


def boolean(name, value, *, error=ValueError) -> bool:
    """``True`` or ``False`` (numpy bools too); a string or a number is refused."""
    if not isinstance(value, bool | np.bool_):
        raise error(f"{name} must be True or False, got {value!r}")
    return bool(value)


def choice(name, value, choices: Collection, *, error=ValueError):
    """One of ``choices``."""
    if not isinstance(value, str | int | type(None)) or value not in choices:
        raise error(f"{name} must be one of {sorted(map(str, choices))}, got {value!r}")
    return value
