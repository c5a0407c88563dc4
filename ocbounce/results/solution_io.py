"""Saving, loading, xarray conversion and plots of a solution
(:class:`~ocbounce.results.solution.CycleSolution`).

The functions read a solution by its attributes only (this module sits below
:mod:`ocbounce.results.solution`); :func:`load_solution_fields` returns the fields a
:class:`~ocbounce.results.solution.CycleSolution` is built from
(:meth:`~ocbounce.results.solution.CycleSolution.load`). Every state and input is written under
the statement's name with its unit (:attr:`CycleSolution.state_names`, ``signal_units``), for a
plant of any size.

A solution is saved as one ``.npz`` file: every array (trajectory, gains, the Q(T) landscape,
collocation nodes, covariances — any NumPy array among the typed fields and ``extras``) under
its own key, and the rest of the metadata as one JSON document, so a loaded solution equals the
saved one field by field (the problem statement itself is not saved: CasADi expressions do not
serialize; :meth:`CycleSolution.check` then needs it passed in). The file is written to a
temporary name and moved into place when complete.

The file proves its content: the metadata records the SHA-256 of every array and the entry
``meta_sha256`` that of the metadata. :func:`load_solution_fields` reads the archive without
unpickling (:func:`~ocbounce.results.integrity.read_npz`), checks the hashes (``verify``) and
the fields (:func:`~ocbounce.results.saved_fields.check_fields`), and raises
:class:`~ocbounce.errors.OutputError` for anything else.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ocbounce._validate import file_path, option_bool
from ocbounce.errors import OutputError
from ocbounce.outputs import atomic_path, write_figure
from ocbounce.results.integrity import BYPASS, READ_ERRORS, array_sha256, read_json, read_npz
from ocbounce.results.saved_fields import check_fields
from ocbounce.results.status import CheckTolerances, SolutionCheck

__all__ = ["save_solution", "load_solution_fields", "solution_to_xarray", "plot_solution",
           "trajectory_table", "FORMAT_VERSION"]

CycleSolution = Any
"""A :class:`~ocbounce.results.solution.CycleSolution` (read here by its attributes)."""

FORMAT_VERSION = 1
"""Version of the saved layout (stored in the file, checked on load)."""

_ARRAY_FIELDS = ("time", "states", "inputs", "target", "nodes")
_SCALAR_FIELDS = ("backend", "message", "impact_time", "cost", "setup_time", "solve_time",
                  "problem_name", "dt", "grid_only", "refined", "grid_impact_time", "on_bound",
                  "iterations")
_SIGNAL_FIELDS = ("state_names", "input_names", "signal_units")  # absent from older files
_META_HASH = "meta_sha256"
_WHAT = "saved CycleSolution"


def _encode(value: Any, arrays: dict[str, np.ndarray], key: str) -> Any:
    """JSON-able form of ``value``; arrays are moved into ``arrays`` and referenced."""
    if isinstance(value, np.ndarray):
        if value.dtype == object:
            return [_encode(v, arrays, f"{key}.{i}") for i, v in enumerate(value)]
        arrays[key] = value
        return {"__array__": key}
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, float):
        return value if np.isfinite(value) else {"__float__": repr(value)}
    if isinstance(value, Mapping):
        return {"__map__": [[str(k), _encode(v, arrays, f"{key}.{k}")]
                            for k, v in value.items()]}
    if isinstance(value, (list, tuple)):
        return {"__seq__": [_encode(v, arrays, f"{key}.{i}") for i, v in enumerate(value)],
                "tuple": isinstance(value, tuple)}
    if value is None or isinstance(value, (bool, int, str)):
        return value
    return {"__repr__": repr(value)}  # anything else is kept as its text


def _decode(value: Any, arrays: Mapping[str, np.ndarray]) -> Any:
    if isinstance(value, dict):
        if "__array__" in value:
            return arrays[value["__array__"]]
        if "__float__" in value:
            return float(value["__float__"])
        if "__map__" in value:
            return {k: _decode(v, arrays) for k, v in value["__map__"]}
        if "__seq__" in value:
            seq = [_decode(v, arrays) for v in value["__seq__"]]
            return tuple(seq) if value.get("tuple") else seq
        if "__repr__" in value:
            return value["__repr__"]
    if isinstance(value, list):
        return [_decode(v, arrays) for v in value]
    return value


def save_solution(sol: CycleSolution, path: str | os.PathLike) -> Path:
    """Save ``sol`` to ``path`` (``.npz`` is appended if missing); returns the path.

    The file proves its content: the metadata records the SHA-256 of every array
    (:func:`~ocbounce.results.integrity.array_sha256`) and the entry ``meta_sha256`` that of
    the metadata itself, checked by :func:`load_solution_fields`.

    Raises
    ------
    OutputError
        If the folder cannot be written (nothing is left behind).
    """
    p = Path(path)
    if p.suffix != ".npz":
        p = p.with_name(p.name + ".npz")
    if not p.parent.is_dir():
        raise OutputError(f"cannot save the solution to {p}: the folder {p.parent} does not "
                          "exist")
    arrays: dict[str, np.ndarray] = {}
    meta: dict[str, Any] = {"format": FORMAT_VERSION, "status": sol.status.name}
    for f in (*_SCALAR_FIELDS, *_SIGNAL_FIELDS):
        meta[f] = _encode(getattr(sol, f), arrays, f)
    for f in _ARRAY_FIELDS:
        v = getattr(sol, f)
        meta[f] = None if v is None else _encode(np.asarray(v), arrays, f)
    meta["cost_terms"] = _encode(dict(sol.cost_terms), arrays, "cost_terms")
    meta["landscape"] = None if sol.landscape is None else _encode(
        tuple(np.asarray(a) for a in sol.landscape), arrays, "landscape")
    meta["impact_time_range"] = _encode(sol.impact_time_range, arrays, "impact_time_range")
    meta["extras"] = _encode(dict(sol.extras), arrays, "extras")
    meta["residuals"] = None if sol.residuals is None else {
        **{k: _encode(v, arrays, f"residuals.{k}") for k, v in
           dataclasses.asdict(sol.residuals).items() if k != "tolerances"},
        "tolerances": dataclasses.asdict(sol.residuals.tolerances)}
    meta["sha256"] = {k: array_sha256(v) for k, v in arrays.items()}
    text = json.dumps(meta).encode()
    payload = {f"a/{k}": v for k, v in arrays.items()}
    payload["meta"] = np.frombuffer(text, dtype=np.uint8)
    payload[_META_HASH] = np.frombuffer(hashlib.sha256(text).hexdigest().encode(), np.uint8)
    try:
        with atomic_path(p) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **payload)
    except OSError as e:
        raise OutputError(f"cannot save the solution to {p}: {e}") from e
    return p


def load_solution_fields(path: str | os.PathLike, *, verify: bool = True) -> dict[str, Any]:
    """The fields of a solution saved by :func:`save_solution`, by name (the keyword arguments
    of :class:`~ocbounce.results.solution.CycleSolution`).

    Parameters
    ----------
    path
        The ``.npz`` file.
    verify
        Check the SHA-256 of the metadata and of every array against those the file records
        (a file written before they were recorded needs ``verify=False``). The fields are
        checked either way (:func:`check_fields`).

    Raises
    ------
    OutputError
        If the file is not a saved solution (or of a newer format), is damaged or changed
        since it was written, or holds fields a solution cannot have; the message names the
        file and the array or field.
    """
    p = file_path("path", path)
    verify = option_bool("verify", verify)
    entries = read_npz(p, _WHAT)
    raw = entries.get("meta")
    if raw is None or raw.dtype != np.uint8 or raw.ndim != 1:
        raise OutputError(f"{p} is not a {_WHAT} (no metadata entry)")
    meta = read_json(raw.tobytes(), f"{p} (metadata)")
    if not isinstance(meta, dict):
        raise OutputError(f"{p} is not a {_WHAT} (its metadata is not a JSON object)")
    if meta.get("format") != FORMAT_VERSION:
        raise OutputError(f"{p} has format {meta.get('format')!r}; this version reads format "
                          f"{FORMAT_VERSION}")
    arrays = {k[2:]: v for k, v in entries.items() if k.startswith("a/")}
    if verify:
        _verify(p, entries, raw, meta, arrays)
    try:
        kw = _fields(meta, arrays)
    except OutputError:
        raise
    except READ_ERRORS as e:
        raise OutputError(f"{p} is not a {_WHAT}: its metadata cannot be decoded "
                          f"({type(e).__name__}: {str(e)[:120]})") from None
    check_fields(kw, p)
    return kw


def _verify(p: Path, entries: Mapping[str, np.ndarray], raw: np.ndarray,
            meta: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> None:
    """Refuse a file whose metadata or arrays do not match the SHA-256 it records."""
    stored = entries.get(_META_HASH)
    hashes = meta.get("sha256")
    if stored is None or not isinstance(hashes, dict):
        raise OutputError(f"{p} records no content hashes (written by an older version of "
                          f"ocbounce, or not by ocbounce): its content cannot be verified; "
                          f"{BYPASS}")
    if stored.tobytes() != hashlib.sha256(raw.tobytes()).hexdigest().encode():
        raise OutputError(f"{p}: its metadata changed since it was written (SHA-256 "
                          f"mismatch); {BYPASS}")
    extra = sorted(set(entries) - {"meta", _META_HASH} - {f"a/{k}" for k in arrays})
    unlisted = sorted(set(arrays) - set(hashes)) + extra
    if unlisted:
        raise OutputError(f"{p}: array {unlisted[0]!r} is not listed among the file's hashes "
                          f"(added after it was written); {BYPASS}")
    for key, digest in hashes.items():
        if key not in arrays:
            raise OutputError(f"{p}: array {key!r} is missing (removed after the file was "
                              f"written); {BYPASS}")
        if array_sha256(arrays[key]) != digest:
            raise OutputError(f"{p}: array {key!r} changed since it was written (SHA-256 "
                              f"mismatch); {BYPASS}")


def _fields(meta: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """The solution's fields decoded from the metadata (raises on a damaged document)."""
    kw: dict[str, Any] = {f: _decode(meta[f], arrays) for f in _SCALAR_FIELDS}
    kw.update({f: _decode(meta[f], arrays) for f in _SIGNAL_FIELDS if f in meta})
    for f in _ARRAY_FIELDS:
        kw[f] = None if meta[f] is None else _decode(meta[f], arrays)
    kw["status"] = meta["status"]
    kw["cost_terms"] = _decode(meta["cost_terms"], arrays)
    land = meta["landscape"]
    kw["landscape"] = None if land is None else tuple(_decode(land, arrays))
    rng = _decode(meta["impact_time_range"], arrays)
    kw["impact_time_range"] = None if rng is None else tuple(rng)
    kw["extras"] = _decode(meta["extras"], arrays)
    res = meta["residuals"]
    if res is not None:
        kw["residuals"] = SolutionCheck(
            dynamics=_decode(res["dynamics"], arrays),
            constraints=_decode(res["constraints"], arrays), target=_decode(res["target"],
                                                                               arrays),
            admissible=res["admissible"], tolerances=CheckTolerances(**res["tolerances"]))
    return kw


_LONG_NAMES = {"r": "racket position r", "r_dot": "racket velocity r_dot",
               "f": "muscle force f", "a": "muscle activation a", "u": "control input u"}
"""Long names of the signals of the formulations that ship (others are named by their symbol;
the input ``u`` is the neural command of Eq 9 for the paper's racket, the force on the mass
for the point mass)."""


def _series(sol: CycleSolution) -> dict[str, np.ndarray]:
    """``time``, every state and every input over the nodes (an input NaN at the last node,
    the impact: it is held over the steps before it)."""
    t = np.asarray(sol.time, float)
    X = np.asarray(sol.states, float).reshape(len(sol.state_names), t.size)
    U = np.asarray(sol.inputs, float).reshape(len(sol.input_names), -1)
    out = {"time": t, **{n: X[i] for i, n in enumerate(sol.state_names)}}
    for i, n in enumerate(sol.input_names):
        u = np.full(t.size, np.nan)
        if t.size:
            u[:-1] = U[i, :t.size - 1]
        out[n] = u
    return out


def trajectory_table(sol: CycleSolution):
    """The trajectory as a :class:`pandas.DataFrame`: ``time`` (s since the last impact), then
    one column per state and per input under the statement's names (``time, r, r_dot, f, u``
    for the racket of Eqs 8-9, ``time, r, r_dot, f, a, u`` for ``muscle2005``, ...). An input
    is NaN at the last sample. The units are in ``DataFrame.attrs["units"]``
    (:func:`trajectory_units`)."""
    import pandas as pd

    df = pd.DataFrame(_series(sol))
    df.attrs["units"] = trajectory_units(sol)
    return df


def trajectory_units(sol: CycleSolution) -> dict[str, str]:
    """``column -> unit`` of :func:`trajectory_table` (``time`` in s)."""
    units = dict(sol.signal_units)
    return {"time": "s", **{n: units.get(n, "") for n in (*sol.state_names,
                                                          *sol.input_names)}}


def solution_to_xarray(sol: CycleSolution):
    """The trajectory as an :class:`xarray.Dataset`: every state and input under the
    statement's name and with its unit (``r``, ``r_dot``, ``f``, ``u`` for the racket of Eqs
    8-9) over ``time`` (s since the last impact; an input is NaN at the impact sample), the
    Q(T) landscape over ``candidate_impact_time`` and the gains (when the backend has them)
    over ``step`` x ``gain_entry``; status, T*, the cost and its terms as attributes."""
    import xarray as xr

    series = _series(sol)
    t = series.pop("time")
    units = trajectory_units(sol)
    data = {n: ("time", v, {"units": units[n], "long_name": _LONG_NAMES.get(n, n)})
            for n, v in series.items()}
    coords: dict[str, Any] = {"time": ("time", t, {"units": "s",
                                                   "long_name": "time since the last impact"})}
    if sol.landscape is not None:
        Ts, Q = (np.asarray(a, float) for a in sol.landscape)
        coords["candidate_impact_time"] = ("candidate_impact_time", Ts, {"units": "s"})
        data["landscape_cost"] = ("candidate_impact_time", Q, {"units": "1",
                                                               "long_name": "cost Q(T)"})
    gains = sol.extras.get("gains")
    if isinstance(gains, np.ndarray) and gains.ndim == 2:
        labels = list(sol.extras.get("gain_labels", range(gains.shape[1])))
        data["gains"] = (("step", "gain_entry"), gains, {"long_name": "L_t of Eq 11"})
        coords["gain_entry"] = ("gain_entry", [str(x) for x in labels])
    attrs = {"backend": sol.backend, "status": sol.status.name, "message": sol.message,
             "impact_time_s": float(sol.impact_time), "cost": float(sol.cost),
             "problem": sol.problem_name,
             **{f"cost[{k}]": float(v) for k, v in sol.cost_terms.items()}}
    if sol.dt is not None:
        attrs["dt_s"] = float(sol.dt)
    return xr.Dataset(data, coords=coords, attrs=attrs)


def plot_solution(sol: CycleSolution, path: str | os.PathLike | None = None, **kw: Any):
    """The figure of :meth:`CycleSolution.plot` (drawn by
    :func:`ocbounce.results.solution_plot.plot_solution`; ``fig=``, ``axes=``, ``landscape=``
    passed on), saved to ``path`` when given. Returns the figure."""
    fig = sol.plot(**kw)
    if path is not None:
        write_figure(path, fig, dpi=150)
        if not kw.get("fig") and kw.get("axes") is None:  # made here: not left open
            import matplotlib.pyplot as plt

            plt.close(fig)
    return fig
