"""Small input checks shared by the physics, problem and formulation modules (internal).

Every check takes the *name* of the parameter it checks, so that the
:class:`~ocbounce.errors.ProblemError` it raises names the input the caller gave (not the
argument of some helper deeper down). Scalars of the built-in types take a fast path of a few
type and comparison tests; arrays and NumPy scalars go through NumPy.

What counts as a number: a real ``int``/``float`` or a NumPy integer/floating scalar or
array. ``bool`` (Python or NumPy) is never a number, and a string is never a number (the
command line parses text before it calls the library).
"""

from __future__ import annotations

import math
import numbers
import os
import re
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ocbounce.errors import ProblemError

__all__ = [
    "is_symbolic",
    "finite",
    "positive",
    "nonnegative",
    "gravity",
    "restitution",
    "as_float",
    "real",
    "flag",
    "pair",
    "finite_result",
]

_FAST = (float, int, np.float64)  # exact types of the fast scalar path (bool is excluded)


def is_symbolic(*values: Any) -> bool:
    """True if any value is a CasADi symbol or expression (checks are then skipped)."""
    try:
        import casadi as ca
    except ImportError:  # pragma: no cover - casadi is a hard dependency
        return False
    return any(isinstance(v, (ca.SX, ca.MX)) for v in values)


def _kind_error(name: str, value: Any) -> ProblemError:
    if isinstance(value, (bool, np.bool_)):
        return ProblemError(name, value, "must be a number, not a boolean")
    if isinstance(value, (str, bytes)):
        return ProblemError(name, value, "must be a number, not a string",
                            "pass a float, e.g. 0.5 rather than '0.5'")
    return ProblemError(name, value, "must be a real number")


def _array(name: str, value: Any) -> np.ndarray:
    """``value`` as a float array, refusing booleans, strings and other non-numbers."""
    if isinstance(value, (bool, np.bool_, str, bytes)) or value is None:
        raise _kind_error(name, value)
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError):  # ragged sequences
        raise _kind_error(name, value) from None
    if arr.dtype.kind not in "fiu":
        raise _kind_error(name, value)
    return arr.astype(float, copy=False)


def finite(name: str, value: Any) -> None:
    """Raise :class:`ProblemError` unless ``value`` is a finite number (or array of them)."""
    t = type(value)
    if t is float or t is int or t is np.float64:  # fast path for scalars
        if not math.isfinite(value):
            raise ProblemError(name, value, "must be a finite number")
        return
    if not np.all(np.isfinite(_array(name, value))):
        raise ProblemError(name, value, "must be a finite number")


def positive(name: str, value: Any) -> None:
    """A finite number (or array) > 0."""
    t = type(value)
    if t is float or t is int or t is np.float64:
        if not (math.isfinite(value) and value > 0):
            raise ProblemError(name, value, "must be a finite number > 0")
        return
    arr = _array(name, value)
    if not np.all(np.isfinite(arr) & (arr > 0)):
        raise ProblemError(name, value, "must be a finite number > 0")


def nonnegative(name: str, value: Any) -> None:
    """A finite number (or array) >= 0."""
    t = type(value)
    if t is float or t is int or t is np.float64:
        if not (math.isfinite(value) and value >= 0):
            raise ProblemError(name, value, "must be a finite number >= 0")
        return
    arr = _array(name, value)
    if not np.all(np.isfinite(arr) & (arr >= 0)):
        raise ProblemError(name, value, "must be a finite number >= 0")


def gravity(value: Any, name: str = "gravity") -> None:
    """Gravity: a finite magnitude > 0 (m/s^2)."""
    t = type(value)
    if t is float or t is int or t is np.float64:
        ok = math.isfinite(value) and value > 0
    else:
        arr = _array(name, value)
        ok = bool(np.all(np.isfinite(arr) & (arr > 0)))
    if not ok:
        raise ProblemError(
            name, value, "must be a finite gravity > 0 (m/s^2, acting downwards)",
            "give the magnitude, e.g. 9.81; the sign convention is fixed by Eq 1",
        )


def restitution(value: Any, name: str = "restitution") -> None:
    """Coefficient of restitution in [0, 1] (Eq 3)."""
    t = type(value)
    if t is float or t is int or t is np.float64:
        if not (math.isfinite(value) and 0 <= value <= 1):
            raise ProblemError(name, value, "must lie in [0, 1]")
        return
    v = _array(name, value)
    if not np.all(np.isfinite(v) & (v >= 0) & (v <= 1)):
        raise ProblemError(name, value, "must lie in [0, 1]")


def real(name: str, value: Any, *, allow_inf: bool = False) -> float:
    """``value`` as a Python float: a real scalar, not a bool or a string; finite unless
    ``allow_inf`` (NaN is refused always)."""
    t = type(value)
    if t is float or t is int or t is np.float64:
        out = float(value)
    elif isinstance(value, (np.integer, np.floating)):
        out = float(value)
    elif isinstance(value, np.ndarray) and value.shape == () and value.dtype.kind in "fiu":
        out = float(value)
    else:
        raise _kind_error(name, value)
    if math.isnan(out) or (not allow_inf and math.isinf(out)):
        raise ProblemError(name, value, "must be a finite number" if not allow_inf
                           else "must be a number (not NaN)")
    return out


def as_float(name: str, value: Any) -> float:
    """A finite real scalar as a float (see :func:`real`)."""
    return real(name, value)


def flag(name: str, value: Any) -> bool:
    """A real boolean (Python or NumPy); anything else is refused."""
    if value is True or value is False:
        return value
    if isinstance(value, np.bool_):
        return bool(value)
    raise ProblemError(name, value, "must be True or False")


def pair(name: str, value: Any, n: int = 2, *, allow_inf: bool = False) -> tuple[float, ...]:
    """A sequence of ``n`` real numbers as a tuple of floats."""
    if isinstance(value, (str, bytes)) or not isinstance(value, (Sequence, np.ndarray)) or \
            (isinstance(value, np.ndarray) and value.ndim != 1):
        raise ProblemError(name, value, f"must be a sequence of {n} numbers")
    if len(value) != n:
        raise ProblemError(name, value, f"must be a sequence of {n} numbers, not {len(value)}")
    out = []
    for v in value:
        try:
            out.append(real(name, v, allow_inf=allow_inf))
        except ProblemError as e:
            raise ProblemError(name, value, f"must hold {n} numbers: {e.requirement}") from None
    return tuple(out)


def finite_result(result: Any, inputs: dict[str, Any]) -> Any:
    """Return ``result`` if every number in it is finite; else raise a :class:`ProblemError`
    naming the input of largest magnitude (the one that made the computation overflow)."""
    if type(result) is float:
        if math.isfinite(result):
            return result
    elif isinstance(result, tuple):
        for r in result:
            finite_result(r, inputs)
        return result
    elif np.all(np.isfinite(result)):
        return result
    name, value = _extreme(inputs)
    raise ProblemError(name, value, "is too large or too small in magnitude: the result "
                       "overflows", "use values of physical size (SI units)")


def _extreme(inputs: dict[str, Any]) -> tuple[str, Any]:
    """The input farthest from 1 in orders of magnitude (zeros do not count)."""
    def size(v: Any) -> float:
        try:
            a = np.abs(np.asarray(v, dtype=float)).ravel()
        except (TypeError, ValueError):
            return 0.0
        a = a[a > 0]
        if a.size == 0:
            return 0.0
        with np.errstate(all="ignore"):
            return float(np.max(np.abs(np.log10(a))))

    return max(inputs.items(), key=lambda kv: size(kv[1]))


# Options of backends and controllers: checked by name in ``__post_init__``


def _is_real(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def option_float(name: str, value: Any, *, positive: bool = False, nonnegative: bool = False,
                 minimum: float | None = None, maximum: float | None = None,
                 allow_none: bool = False, finite: bool = True) -> float | None:
    """A real option value, checked; ``bool`` and strings are refused.

    Raises
    ------
    ProblemError
        Naming ``name`` and the value.
    """
    if value is None and allow_none:
        return None
    if not _is_real(value):
        raise ProblemError(name, value, "must be a real number"
                           + (" or None" if allow_none else ""))
    v = float(value)
    if math.isnan(v) or (finite and math.isinf(v)):
        raise ProblemError(name, value, "must be a finite number")
    if positive and not v > 0:
        raise ProblemError(name, value, "must be > 0")
    if nonnegative and not v >= 0:
        raise ProblemError(name, value, "must be >= 0")
    if minimum is not None and v < minimum:
        raise ProblemError(name, value, f"must be >= {minimum:g}")
    if maximum is not None and v > maximum:
        raise ProblemError(name, value, f"must be <= {maximum:g}")
    return v


def option_int(name: str, value: Any, *, minimum: int = 1, maximum: int | None = None,
               allow_none: bool = False) -> int | None:
    """An integer option value (``bool`` and floats refused), within ``[minimum, maximum]``."""
    if value is None and allow_none:
        return None
    if not isinstance(value, numbers.Integral) or isinstance(value, (bool, np.bool_)):
        raise ProblemError(name, value, "must be an integer" + (" or None" if allow_none else ""))
    v = int(value)
    if v < minimum:
        raise ProblemError(name, value, f"must be >= {minimum}")
    if maximum is not None and v > maximum:
        raise ProblemError(name, value, f"must be <= {maximum}")
    return v


def file_path(name: str, value: Any) -> Path:
    """A path argument: a ``str`` or ``os.PathLike`` (not empty), as a :class:`Path`."""
    if isinstance(value, (str, os.PathLike)) and str(value) != "":
        return Path(value)
    raise ProblemError(name, value, "must be a file path (a str or os.PathLike)")


def option_bool(name: str, value: Any) -> bool:
    """A flag: only ``True`` or ``False`` (a numpy bool too); no truthy objects."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise ProblemError(name, value, "must be True or False")


def option_choice(name: str, value: Any, choices: Collection[str]) -> str:
    """One of the named ``choices``."""
    if not isinstance(value, str) or value not in choices:
        raise ProblemError(name, value, f"must be one of {', '.join(map(repr, choices))}")
    return value


def option_interval(name: str, value: Any, *, allow_none: bool = True
                    ) -> tuple[float, float] | None:
    """A finite increasing pair ``(lower, upper)``."""
    if value is None and allow_none:
        return None
    try:
        lo, hi = value
    except (TypeError, ValueError):
        raise ProblemError(name, value, "must be a pair (lower, upper)") from None
    if not (_is_real(lo) and _is_real(hi) and math.isfinite(lo) and math.isfinite(hi)
            and lo < hi):
        raise ProblemError(name, value, "must be a finite increasing pair (lower, upper)")
    return float(lo), float(hi)


def option_mapping(name: str, value: Any, *, known: Collection[str] | None = None,
                   forbidden: Collection[str] | Mapping[str, str | None] = ()
                   ) -> dict[str, Any]:
    """A mapping of further solver settings with string keys, each known (when ``known`` is
    given) and none of ``forbidden`` (settings the backend owns). ``forbidden`` may map each
    setting to the backend option that sets it (``None``: the backend fixes it), so that the
    refusal names options that exist."""
    if not isinstance(value, Mapping):
        raise ProblemError(name, value, "must be a mapping of setting names to values")
    out = dict(value)
    bad = [k for k in out if not isinstance(k, str)]
    if bad:
        raise ProblemError(name, bad, "keys must be setting names (strings)")
    if known is not None:
        unknown = sorted(k for k in out if k not in known)
        if unknown:
            raise ProblemError(name, unknown, "are not known settings",
                               f"known: {', '.join(sorted(known))}")
    owned = sorted(k for k in out if k in forbidden)
    if not owned:
        return out
    if not isinstance(forbidden, Mapping):
        raise ProblemError(name, owned, "are set through the backend's own options",
                           f"use the options {', '.join(owned)} instead")
    options = sorted({forbidden[k] for k in owned if forbidden[k] is not None})
    fixed = [k for k in owned if forbidden[k] is None]
    hint = "; ".join(([f"use the option{'s' if len(options) > 1 else ''} "
                       f"{', '.join(options)} instead"] if options else [])
                     + ([f"{', '.join(fixed)} {'is' if len(fixed) == 1 else 'are'} fixed by "
                         "the backend"] if fixed else []))
    raise ProblemError(name, owned, "are set by the backend", hint)


# --------------------------------------------------------------------------------------------
# Impact times
# --------------------------------------------------------------------------------------------

# --------------------------------------------------------------------------------------------
# Blame
# --------------------------------------------------------------------------------------------


def blamed(e: ProblemError, overrides: Mapping[str, Any], passed: Collection[str] = ()
            ) -> ProblemError:
    """``e`` under the name of a parameter the caller set: a check of a derived value (a
    cost term's weight, the ball state) or of a relation (``target_apex`` above the racket)
    whose message names one of ``overrides`` is reported as that parameter's error (unless
    it already blames an argument the caller ``passed``)."""
    param = str(e.parameter)
    if param in passed or param.split(".")[0].split("[")[0] in passed or not overrides:
        return e
    if param == "ball state" and {"ball_position", "ball_velocity"} & set(overrides):
        return e  # the ball state is (ball_position, ball_velocity)
    text = f"{e.requirement} {e.hint or ''}"
    hits = [(m.start(), k) for k in overrides
            if (m := re.search(rf"\b{re.escape(k)}=", text)) is not None]
    if not hits:
        return e
    name = min(hits)[1]
    return type(e)(name, overrides[name], f"makes {param}={e.value!r} invalid: "
                   f"{e.requirement}", e.hint)
