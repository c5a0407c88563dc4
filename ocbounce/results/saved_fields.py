"""The checks a loaded solution passes before it is built: every field of the right type, the
arrays of the right shapes and dtypes, and the numbers consistent with the status.

:func:`check_fields` reads the keyword arguments of a
:class:`~ocbounce.results.solution.CycleSolution` as :func:`ocbounce.results.solution_io.\
load_solution_fields` decoded them from a file; whatever the file holds, the outcome is the
fields (``status`` turned into a :class:`~ocbounce.results.status.Status`) or
:class:`~ocbounce.errors.OutputError` naming the file, the field and its value.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ocbounce.errors import OutputError
from ocbounce.results.status import SolutionCheck, Status

__all__ = ["check_fields"]

_TEXT = ("backend", "message", "problem_name")
_FLAGS = ("grid_only", "refined", "on_bound")
_REALS = ("impact_time", "cost", "setup_time", "solve_time", "grid_impact_time")


def _refuse(path: Path, field: str, value: Any, requirement: str) -> OutputError:
    shown = repr(value)
    if len(shown) > 80:
        shown = shown[:77] + "..."
    return OutputError(f"{path} does not hold a valid solution: {field}={shown} {requirement} "
                       "(the file is damaged or was not written by CycleSolution.save)")


def _is_real(x: Any) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(
        x, (bool, np.bool_))


def _real_array(path: Path, field: str, a: Any, ndim: int) -> np.ndarray:
    if not isinstance(a, np.ndarray) or a.ndim != ndim or a.dtype.kind not in "iuf":
        shape = getattr(a, "shape", None)
        dtype = getattr(a, "dtype", type(a).__name__)
        raise _refuse(path, field, f"<{dtype} {shape}>", f"must be a {ndim}-D real array")
    return a


def _check_scalars(kw: Mapping[str, Any], path: Path) -> None:
    for f in _TEXT:
        if not isinstance(kw[f], str):
            raise _refuse(path, f, kw[f], "must be text")
    for f in _FLAGS:
        if not isinstance(kw[f], bool):
            raise _refuse(path, f, kw[f], "must be true or false")
    for f in _REALS:
        if not _is_real(kw[f]):
            raise _refuse(path, f, kw[f], "must be a real number")
    if kw["dt"] is not None and not (_is_real(kw["dt"]) and kw["dt"] > 0):
        raise _refuse(path, "dt", kw["dt"], "must be a positive number or null")
    it = kw["iterations"]
    if it is not None and (not isinstance(it, int) or isinstance(it, bool) or it < 0):
        raise _refuse(path, "iterations", it, "must be a count or null")
    terms = kw["cost_terms"]
    if not isinstance(terms, Mapping) or not all(
            isinstance(k, str) and _is_real(v) for k, v in terms.items()):
        raise _refuse(path, "cost_terms", terms, "must map term names to numbers")
    rng = kw["impact_time_range"]
    if rng is not None and not (len(rng) == 2 and all(_is_real(v) for v in rng)):
        raise _refuse(path, "impact_time_range", rng, "must be two numbers or null")
    if not isinstance(kw["extras"], Mapping):
        raise _refuse(path, "extras", kw["extras"], "must be a mapping")
    if kw.get("residuals") is not None:
        res = kw["residuals"]
        tol = res.tolerances
        if not isinstance(res, SolutionCheck) or not isinstance(res.admissible, bool) or \
                not _is_real(res.dynamics) or not _is_real(res.target) or \
                not isinstance(res.constraints, Mapping) or \
                not all(_is_real(v) for v in res.constraints.values()) or \
                not all(_is_real(getattr(tol, f)) for f in ("dynamics", "constraints",
                                                            "target")):
            raise _refuse(path, "residuals", res, "must be numbers and a flag")


def _check_signals(kw: Mapping[str, Any], path: Path, n_x: int, n_u: int) -> None:
    for f, n in (("state_names", n_x), ("input_names", n_u)):
        if f not in kw:
            continue  # a file written before the names were saved
        names = kw[f]
        if not isinstance(names, tuple) or len(names) != n or not all(
                isinstance(v, str) for v in names):
            raise _refuse(path, f, names, f"must be {n} names (one per row of the "
                          f"{'states' if f == 'state_names' else 'inputs'})")
    units = kw.get("signal_units", {})
    if not isinstance(units, Mapping) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in units.items()):
        raise _refuse(path, "signal_units", units, "must map signal names to units")


def _check_arrays(kw: Mapping[str, Any], path: Path) -> tuple[int, int]:
    t = _real_array(path, "time", kw["time"], 1)
    X = _real_array(path, "states", kw["states"], 2)
    U = _real_array(path, "inputs", kw["inputs"], 2)
    if X.shape[1] != t.size:
        raise _refuse(path, "states", f"<shape {X.shape}>",
                      f"must have one column per time node ({t.size})")
    if U.shape[1] != max(t.size - 1, 0):
        raise _refuse(path, "inputs", f"<shape {U.shape}>",
                      f"must have one column per step ({max(t.size - 1, 0)})")
    if t.size > 1 and not np.all(np.diff(t[np.isfinite(t)]) > 0):
        raise _refuse(path, "time", "<array>", "must increase strictly")
    for f in ("target", "nodes"):
        if kw[f] is not None:
            _real_array(path, f, kw[f], 1)
    land = kw["landscape"]
    if land is not None:
        if len(land) != 2:
            raise _refuse(path, "landscape", f"<{len(land)} arrays>",
                          "must be (impact_times, costs)")
        Ts, Q = (_real_array(path, "landscape", a, 1) for a in land)
        if Ts.shape != Q.shape:
            raise _refuse(path, "landscape", f"<shapes {Ts.shape}, {Q.shape}>",
                          "must pair each impact time with one cost")
    return X.shape[0], U.shape[0]


def _check_status(kw: Mapping[str, Any], path: Path) -> Status:
    name = kw["status"]
    if not isinstance(name, str) or name not in Status.__members__:
        raise _refuse(path, "status", name, f"must be one of {', '.join(Status.__members__)}")
    status = Status[name]
    if not status.success:
        return status
    for f in ("impact_time", "cost"):
        if not math.isfinite(kw[f]):
            raise _refuse(path, f, kw[f], f"must be finite for a {name} solution")
    if not all(math.isfinite(v) for v in kw["cost_terms"].values()):
        raise _refuse(path, "cost_terms", kw["cost_terms"],
                      f"must be finite for a {name} solution")
    if kw["time"].size < 2:
        raise _refuse(path, "time", f"<{kw['time'].size} nodes>",
                      f"must hold a trajectory for a {name} solution")
    for f in ("time", "states", "inputs"):
        if not np.all(np.isfinite(kw[f])):
            raise _refuse(path, f, "<array with NaN or infinity>",
                          f"must be finite for a {name} solution")
    return status


def check_fields(kw: dict[str, Any], path: str | Path) -> dict[str, Any]:
    """Check the decoded fields of a saved solution in place (``status`` becomes a
    :class:`~ocbounce.results.status.Status`) and return them.

    Raises
    ------
    OutputError
        A field of the wrong type (``impact_time="abc"``), an array of the wrong dimension,
        dtype or shape (states that do not match the time grid, inputs not one per step), an
        unknown status, or a success status with a non-finite cost or trajectory.
    """
    p = Path(path)
    _check_scalars(kw, p)
    n_x, n_u = _check_arrays(kw, p)
    _check_signals(kw, p, n_x, n_u)
    kw["status"] = _check_status(kw, p)
    return kw
