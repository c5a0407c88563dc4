"""Small input checks shared by the physics and problem modules (internal)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .errors import ProblemError


def is_symbolic(*values: Any) -> bool:
    """True if any value is a CasADi symbol or expression (checks are then skipped)."""
    try:
        import casadi as ca
    except ImportError:  # pragma: no cover - casadi is a hard dependency
        return False
    return any(isinstance(v, (ca.SX, ca.MX)) for v in values)


def finite(name: str, value: Any) -> None:
    """Raise :class:`ProblemError` unless ``value`` is a finite number (or array of them)."""
    if type(value) is float or type(value) is int:  # fast path for scalars
        if not math.isfinite(value):
            raise ProblemError(name, value, "must be a finite number")
        return
    arr = np.asarray(value, dtype=float) if not isinstance(value, bool) else np.asarray(value)
    if arr.dtype.kind not in "fiu" or not np.all(np.isfinite(arr)):
        raise ProblemError(name, value, "must be a finite number")


def positive(name: str, value: Any) -> None:
    finite(name, value)
    if not np.all(np.asarray(value, dtype=float) > 0):
        raise ProblemError(name, value, "must be > 0")


def nonnegative(name: str, value: Any) -> None:
    finite(name, value)
    if not np.all(np.asarray(value, dtype=float) >= 0):
        raise ProblemError(name, value, "must be >= 0")


def gravity(value: Any) -> None:
    if type(value) is float or type(value) is int:
        if not (math.isfinite(value) and value > 0):
            raise ProblemError(
                "gravity", value, "must be > 0 (m/s^2, acting downwards)",
                "give the magnitude, e.g. 9.81; the sign convention is fixed by Eq 1",
            )
        return
    finite("gravity", value)
    if not np.all(np.asarray(value, dtype=float) > 0):
        raise ProblemError(
            "gravity", value, "must be > 0 (m/s^2, acting downwards)",
            "give the magnitude, e.g. 9.81; the sign convention is fixed by Eq 1",
        )


def restitution(value: Any) -> None:
    if type(value) is float or type(value) is int:
        if not (math.isfinite(value) and 0 <= value <= 1):
            raise ProblemError("restitution", value, "must lie in [0, 1]")
        return
    finite("restitution", value)
    v = np.asarray(value, dtype=float)
    if not np.all((v >= 0) & (v <= 1)):
        raise ProblemError("restitution", value, "must lie in [0, 1]")


def as_float(name: str, value: Any) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ProblemError(name, value, "must be a real number") from None
    if not math.isfinite(out):
        raise ProblemError(name, value, "must be a finite number")
    return out
