"""Parameter sweeps and Monte-Carlo studies of the simulation, and fitting to the human data.

A sweep is a design over formulation parameters (a grid or random samples) x gravities x
seeds. Every run is plain data (formulation name, parameters, gravity, seed), so workers
rebuild the CasADi objects themselves; the engine is local processes (loky, as joblib uses)
by default or a dask.distributed cluster (``scheduler=ADDRESS``). Seeds: run ``i`` of the
enumeration uses ``SeedSequence(seed).spawn(n_runs)[i]`` (the enumeration is deterministic,
so a resumed run gets the same seed).

The output folder is a store that is written run by run and resumed:

``spec.json``
    The spec and the ocbounce version, written once when the store is created and never
    rewritten. A different spec (any field: parameters, design, gravities, replicates,
    impacts, drop_first, seed, formulation, build options, feedback) or another ocbounce
    version in the same folder is refused with :class:`~ocbounce.errors.OutputError`
    (``overwrite=True`` / ``--overwrite`` replaces the folder whole); so is a folder holding
    anything else.
``runs/RUN_ID.json``
    One file per finished run, written atomically (a temporary file moved into place): the
    store itself. The run id hashes everything that determines the run: its parameters,
    gravity, replicate and seed spawn key, and the spec's impacts, drop_first, seed,
    formulation, build options, feedback and the ocbounce version. A damaged file is
    dropped (with a warning) and its run is recomputed.
``runs.csv``
    The same rows as one table, regenerated from ``runs/`` atomically when a sweep starts and
    ends, and appended to (one whole line per write) as runs finish. A damaged ``runs.csv``
    (a cut last line, a truncated row, an unreadable file) is detected, reported and rebuilt
    from the store; it never causes a run to be redone or a row to be glued.
``summary.csv``, ``report.md``, ``PARAMETER.png``, ``manifest.json``
    Regenerated (atomically) at the end of each sweep; the manifest lists every file with its
    SHA-256.

Resuming redoes nothing already finished; runs that ended in ``error`` or ``worker_died`` (a
worker process that died, e.g. killed or out of memory; the sweep goes on with a fresh one)
are retried. Everything that can be checked is checked before the first run: the spec's
fields, that each parameter is one the formulation's ``build`` accepts and each value (every
grid value, both bounds of a random range) builds at every gravity, distinct grid values and
gravities, the folder, and the scheduler.

:func:`fit_noise` fits the free noise parameters (``n_vel``, and optionally ``n_pos`` and the
signal-dependent noise ``c``) to Table 3 by minimizing the discrepancy

.. math:: D(\\theta) = \\sum_{\\text{conditions}} \\left[\\log\\frac{SD\\,HE_{model}(\\theta)}
    {SD\\,HE_{human}}\\right]^2 + \\left[\\log\\frac{SD\\,T_{model}(\\theta)}{SD\\,T_{human}}
    \\right]^2

with common random numbers (one seed per fit, so ``D`` is deterministic in ``theta``), repeated
over several seeds for the uncertainty.
"""

from __future__ import annotations

import csv
import hashlib
import io
import itertools
import json
import math
import os
import time as _time
import warnings
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ocbounce import progress as _progress
from ocbounce._version import __version__
from ocbounce.errors import OutputError, ProblemError
from ocbounce.outputs import (
    MANIFEST,
    OutputWarning,
    append_line,
    canonical,
    open_store,
    write_csv,
    write_figure,
    write_json,
    write_manifest,
    write_text,
)
from ocbounce.results.metrics import metric_names, registered_metrics
from ocbounce.statement.formulation import get_formulation, trial_problem

__all__ = ["SweepSpec", "load_spec", "check_spec", "runs_of", "sweep", "read_runs",
           "to_xarray", "fit_noise", "FitResult", "RETRIED"]



def __getattr__(name: str) -> Any:
    # METRICS: the registered metrics now (ocbounce.results.metrics.metric_names), the columns of a
    # sweep's measures
    if name == "METRICS":
        return metric_names()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


RETRIED = ("error", "worker_died")
"""Statuses of runs that a resumed sweep runs again."""

_STORE = "runs"
_RUN_FORMAT = "ocbounce-sweep-run/1"
_SCHEDULER_TIMEOUT_S = 10


def _some(names: Sequence[str], n: int = 4) -> str:
    return ", ".join(names[:n]) + (f" and {len(names) - n} more" if len(names) > n else "")


def _is_real(x: Any) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(
        x, (bool, np.bool_))


def _is_list(x: Any) -> bool:
    """A list, tuple or 1-D array (not a string)."""
    if isinstance(x, np.ndarray):
        return x.ndim == 1
    return isinstance(x, Sequence) and not isinstance(x, (str, bytes))


def _is_int(x: Any) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


MAX_COUNT = {"samples": 100_000, "replicates": 10_000, "impacts": 1_000_000}
"""Largest sample count, replicates per set and impacts per run a sweep accepts (a design
past them is refused before any run: its enumeration alone would take minutes)."""


@dataclass(frozen=True)
class SweepSpec:
    """A sweep design.

    Parameters
    ----------
    parameters
        ``name -> list of values`` (grid design) or ``name -> {"uniform": [lo, hi]}`` /
        ``{"loguniform": [lo, hi]}`` (random design). Values are finite numbers; grid values
        are distinct; ``lo < hi`` (and ``lo > 0`` for loguniform).
    design
        ``"grid"`` (every combination) or ``"random"`` (``samples`` draws).
    samples
        Number of random parameter sets.
    gravities
        Gravity conditions (names ``g1``..``g7`` or m/s^2), distinct.
    replicates
        Seeds per parameter set and gravity.
    impacts, drop_first
        Simulation length and the impacts discarded.
    seed
        Root seed of the sweep (an integer >= 0).
    formulation
        Module of the ``formulations`` package.
    build_options
        Fixed options of the formulation's ``build`` (readings, other parameters).
    feedback
        ``"full"`` or ``"open_loop"``.

    Raises
    ------
    ProblemError
        Naming the field (``parameters.NAME`` for a parameter) and its value. What needs the
        formulation (parameter names, values in range, gravities) is checked by
        :func:`check_spec`, which :func:`sweep` calls before the first run.
    """

    parameters: Mapping[str, Any]
    design: str = "grid"
    samples: int = 10
    gravities: Sequence[Any] = ("g1", "g4", "g7")
    replicates: int = 1
    impacts: int = 846
    drop_first: int = 6
    seed: int = 0
    formulation: str = "ronsse2010"
    build_options: Mapping[str, Any] = field(default_factory=dict)
    feedback: str = "full"

    def __post_init__(self) -> None:
        if self.design not in ("grid", "random"):
            raise ProblemError("design", self.design, "must be 'grid' or 'random'")
        if not isinstance(self.parameters, Mapping) or not self.parameters:
            raise ProblemError("parameters", self.parameters,
                               "must map at least one parameter name to its values")
        for k, v in self.parameters.items():
            _check_parameter(self.design, k, v)
        for name in ("samples", "replicates", "impacts"):
            v = getattr(self, name)
            if not (_is_int(v) and v >= 1):
                raise ProblemError(name, v, "must be an integer >= 1")
            if v > MAX_COUNT[name]:
                raise ProblemError(name, v, f"must be at most {MAX_COUNT[name]:,}",
                                   "split the study into several sweeps")
        if not (_is_int(self.drop_first) and self.drop_first >= 0):
            raise ProblemError("drop_first", self.drop_first, "must be an integer >= 0")
        if self.impacts <= self.drop_first + 3:
            raise ProblemError("impacts", self.impacts,
                               f"must exceed drop_first + 3 = {self.drop_first + 3}")
        if not (_is_int(self.seed) and self.seed >= 0):
            raise ProblemError("seed", self.seed, "must be an integer >= 0")
        if not _is_list(self.gravities) or not len(self.gravities):
            raise ProblemError("gravities", self.gravities,
                               "must be a non-empty list of condition names or m/s^2")
        for g in self.gravities:
            if not (isinstance(g, str) or _is_real(g)):
                raise ProblemError("gravities", g, "must be a condition name or a number (m/s^2)")
        if not isinstance(self.formulation, str):
            raise ProblemError("formulation", self.formulation, "must be a module name")
        if not isinstance(self.build_options, Mapping) or not all(
                isinstance(k, str) for k in self.build_options):
            raise ProblemError("build_options", self.build_options,
                               "must map option names to values")
        if self.feedback not in ("full", "open_loop"):
            raise ProblemError("feedback", self.feedback, "must be 'full' or 'open_loop'")


def _check_parameter(design: str, name: Any, values: Any) -> None:
    if not (isinstance(name, str) and name):
        raise ProblemError("parameters", name, "must be named by non-empty strings")
    where = f"parameters.{name}"
    if design == "grid":
        if not _is_list(values) or not len(values):
            raise ProblemError(where, values, "must be a non-empty list of numbers (grid)")
        for v in values:
            if not (_is_real(v) and math.isfinite(v)):
                raise ProblemError(where, v, "must be a finite number (every grid value)")
        seen: set[float] = set()
        dup = sorted({float(v) for v in values if float(v) in seen or seen.add(float(v))})
        if dup:
            raise ProblemError(where, list(values), f"repeats {dup}: each grid value must be "
                               "distinct (a repeat would be the same run twice)")
        return
    if not (isinstance(values, Mapping) and len(values) == 1
            and next(iter(values)) in ("uniform", "loguniform")):
        raise ProblemError(where, values,
                           'must be {"uniform": [lo, hi]} or {"loguniform": [lo, hi]}')
    kind, bounds = next(iter(values.items()))
    if not (isinstance(bounds, Sequence) and not isinstance(bounds, str) and len(bounds) == 2
            and all(_is_real(b) and math.isfinite(b) for b in bounds)
            and bounds[0] < bounds[1] and (kind == "uniform" or bounds[0] > 0)):
        need = "0 < lo < hi" if kind == "loguniform" else "lo < hi"
        raise ProblemError(where, values, f"{kind} bounds must be two finite numbers, {need}")


def load_spec(path: str | Path) -> SweepSpec:
    """Read a sweep design from a TOML file (the fields of :class:`SweepSpec`; parameters in a
    ``[parameters]`` table, fixed build options in ``[build_options]``)."""
    try:
        import tomllib
    except ImportError:  # pragma: no cover - Python 3.10
        import tomli as tomllib
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except OSError as e:
        raise ProblemError("sweep config", str(path), f"cannot be read: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise ProblemError("sweep config", str(path), f"is not valid TOML: {e}") from None
    unknown = set(data) - {f for f in SweepSpec.__dataclass_fields__}
    if unknown:
        raise ProblemError("sweep config", sorted(unknown), "are not fields of a sweep",
                           f"fields: {', '.join(SweepSpec.__dataclass_fields__)}")
    if "parameters" not in data:
        raise ProblemError("sweep config", str(path), "has no [parameters] table")
    return SweepSpec(**data)


# --------------------------------------------------------------------------------------------
# The runs of a design
# --------------------------------------------------------------------------------------------


def _gravities(spec: SweepSpec, form: Any) -> list[float]:
    out = []
    for g in spec.gravities:
        try:
            v = float(form.gravity_value(g))
        except (ProblemError, TypeError, ValueError) as e:
            raise ProblemError("gravities", g, f"is not a gravity of {spec.formulation}: "
                               f"{e}") from None
        if not (math.isfinite(v) and v > 0):
            raise ProblemError("gravities", g, "must be > 0 (m/s^2)")
        if v in out:
            raise ProblemError("gravities", list(spec.gravities),
                               f"name {v:g} m/s^2 twice: each gravity must be distinct")
        out.append(v)
    return out


def _key(obj: Any) -> str:
    return hashlib.sha256(json.dumps(canonical(obj), sort_keys=True).encode()).hexdigest()


def _record(spec: SweepSpec) -> dict[str, Any]:
    """What determines every result of a sweep: the spec and the model's version."""

    return {"spec": canonical(asdict(spec)), "ocbounce": __version__}


def _run_id(spec: SweepSpec, params: Mapping[str, float], gravity: float, replicate: int,
            spawn_key: Sequence[int]) -> str:

    return _key({"formulation": spec.formulation, "impacts": spec.impacts,
                 "drop_first": spec.drop_first, "seed": spec.seed,
                 "build_options": dict(spec.build_options), "feedback": spec.feedback,
                 "ocbounce": __version__, "params": {k: float(v) for k, v in params.items()},
                 "gravity": float(gravity), "replicate": int(replicate),
                 "spawn_key": [int(k) for k in spawn_key]})[:16]


def runs_of(spec: SweepSpec) -> list[dict[str, Any]]:
    """The runs of a design, in a deterministic order, each with its seed's spawn key and a
    run id that hashes everything that determines the run."""
    form = get_formulation(spec.formulation)
    gravities = _gravities(spec, form)
    names = list(spec.parameters)
    if spec.design == "grid":
        sets = [dict(zip(names, (float(v) for v in combo), strict=True))
                for combo in itertools.product(*(spec.parameters[n] for n in names))]
    else:
        # the design's own stream, apart from the runs' streams (spawn keys (0,) .. (n-1,))
        rng = np.random.default_rng(np.random.SeedSequence(spec.seed, spawn_key=(2**32 - 1,)))
        sets = []
        for _ in range(spec.samples):
            s = {}
            for n in names:
                kind, (lo, hi) = next(iter(spec.parameters[n].items()))
                s[n] = float(rng.uniform(lo, hi) if kind == "uniform"
                             else math.exp(rng.uniform(math.log(lo), math.log(hi))))
            sets.append(s)
    runs = [{"params": params, "gravity": g, "replicate": r}
            for params in sets for g in gravities for r in range(spec.replicates)]
    children = np.random.SeedSequence(spec.seed).spawn(len(runs))
    for run, ch in zip(runs, children, strict=True):
        run["spawn_key"] = [int(k) for k in ch.spawn_key]
        run["run_id"] = _run_id(spec, run["params"], run["gravity"], run["replicate"],
                                run["spawn_key"])
    return runs


def check_spec(spec: SweepSpec) -> list[dict[str, Any]]:
    """Check a design against its formulation, before any run; return its runs.

    Every parameter must be one the formulation's ``build`` accepts (and not also a fixed
    build option or the gravity); every grid value (or both bounds of a random range) must
    build at every gravity with the fixed build options; gravities must be positive and
    distinct.

    Raises
    ------
    ProblemError
        Naming the offending field, e.g. ``parameters.n_vel``, and its value.
    """
    form = get_formulation(spec.formulation)
    gravities = _gravities(spec, form)
    for name in spec.parameters:
        if name == "gravity" or name in spec.build_options:
            raise ProblemError(f"parameters.{name}", spec.parameters[name],
                               "is also given as " + ("the gravities" if name == "gravity"
                                                      else "a fixed build option"))
    for g in gravities:
        try:
            trial_problem(form, {**dict(spec.build_options), "gravity": g})
        except (ProblemError, TypeError, ValueError) as e:
            raise ProblemError("build_options", dict(spec.build_options),
                               f"are refused by {spec.formulation}.build at g={g:g}: {e}"
                               ) from None
    for name, values in spec.parameters.items():
        vals = values if spec.design == "grid" else next(iter(values.values()))
        for v in vals:
            for g in gravities:
                _check_value(spec, form, name, v, g)
    return runs_of(spec)


def _check_value(spec: SweepSpec, form: Any, name: str, value: Any, gravity: float) -> None:
    try:
        trial_problem(form, {**dict(spec.build_options), "gravity": gravity, name: value})
    except ProblemError as e:
        if e.parameter == "overrides":
            raise ProblemError(f"parameters.{name}", value, "is not a parameter that "
                               f"{spec.formulation}.build accepts", e.hint) from None
        raise ProblemError(f"parameters.{name}", value, f"is refused by {spec.formulation}"
                           f".build at g={gravity:g}: {e}") from None
    except (TypeError, ValueError) as e:
        raise ProblemError(f"parameters.{name}", value, "is not accepted by "
                           f"{spec.formulation}.build: {e}") from None


# --------------------------------------------------------------------------------------------
# One run, and the store of finished runs
# --------------------------------------------------------------------------------------------


def _columns(spec: SweepSpec) -> list[str]:
    return ["run_id", "gravity", "replicate", *(f"param_{k}" for k in spec.parameters),
            "status", "message", "wall_time", *metric_names()]


def _one_line(text: Any) -> str:
    return " ".join(str(text).split())


def _row(run: Mapping[str, Any], status: str, message: str, wall_time: float,
         metrics: Mapping[str, Any]) -> dict[str, Any]:
    row = {"run_id": run["run_id"], "gravity": run["gravity"], "replicate": run["replicate"],
           **{f"param_{k}": v for k, v in run["params"].items()}, "status": status,
           "message": _one_line(message), "wall_time": wall_time}
    row.update({k: metrics.get(k, float("nan")) for k in metric_names()})
    return row


def _execute(spec_data: Mapping[str, Any], run: Mapping[str, Any]) -> dict[str, Any]:
    """One run (in a worker): simulate and reduce to the paper's measures."""
    from ocbounce.studies.reproduce import run_condition

    t0 = _time.perf_counter()
    opts = {**dict(spec_data["build_options"]), **dict(run["params"])}
    try:
        res = run_condition(spec_data["formulation"], run["gravity"], spec_data["impacts"],
                            spec_data["seed"], run["spawn_key"], opts,
                            spec_data["drop_first"], spec_data["feedback"])
        status, message, m = res["status"], res["message"], res.get("metrics", {})
    except Exception as e:  # a bad parameter set is a row with its reason, not a crash
        status, message, m = "error", f"{type(e).__name__}: {e}", {}
    return _row(run, status, message, _time.perf_counter() - t0, m)


def _failed(run: Mapping[str, Any], status: str, e: BaseException) -> dict[str, Any]:
    """The row of a run that the engine lost: ``worker_died`` or ``error``, with the named
    exception (the long explanations of loky and dask cut to their facts)."""
    text = _one_line(e)
    if status == "worker_died":
        import re

        codes = re.search(r"exit codes of the workers are (\{.*?\})", text)
        detail = f" (exit codes {codes.group(1)})" if codes else (
            f" ({text[:160]})" if text and "TerminatedWorker" not in type(e).__name__ else "")
        what = f"a worker process died while this run was in flight{detail}"
    else:
        what = f"the engine could not run it: {text[:300]}"
    return _row(run, status, f"{type(e).__name__}: {what}; retried when the sweep is resumed",
                float("nan"), {})


def _store_row(store: Path, row: Mapping[str, Any], spec_hash: str) -> None:
    write_json(store / f"{row['run_id']}.json",
                 {"format": _RUN_FORMAT, "spec_hash": spec_hash, "row": dict(row)})


def _from_json(value: Any, column: str) -> Any:
    if value is None and column not in ("run_id", "status", "message"):
        return float("nan")
    return value


def _load_store(store: Path, runs: Sequence[Mapping[str, Any]], spec_hash: str,
                columns: Sequence[str]) -> tuple[dict[str, dict], list[str]]:
    """The stored rows (``run_id -> row``) and the damaged files (dropped, to be redone)."""
    ids = {r["run_id"] for r in runs}
    rows: dict[str, dict] = {}
    damaged: list[str] = []
    for p in sorted(store.glob("*.json")):
        if p.stem not in ids:
            raise OutputError(f"{p} is not a run of this sweep (its id is not one of the "
                              "spec's runs); pass overwrite=True (--overwrite) to replace the "
                              "folder whole, or choose another folder")
        try:
            doc = json.loads(p.read_text(encoding="utf-8"))
            row = doc["row"]
            ok = (doc.get("format") == _RUN_FORMAT and doc.get("spec_hash") == spec_hash
                  and row.get("run_id") == p.stem and set(columns) <= set(row)
                  and isinstance(row.get("status"), str))
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            ok = False
        if not ok:
            damaged.append(p.name)
            p.unlink(missing_ok=True)
            continue
        rows[p.stem] = {c: _from_json(row[c], c) for c in columns}
    return rows, damaged


def _frame(rows: Mapping[str, dict], runs: Sequence[Mapping[str, Any]],
           columns: Sequence[str]) -> pd.DataFrame:
    return pd.DataFrame([rows[r["run_id"]] for r in runs if r["run_id"] in rows],
                        columns=list(columns))


def _csv_line(row: Mapping[str, Any], columns: Sequence[str]) -> str:
    buf = io.StringIO()
    cells = []
    for c in columns:
        v = row.get(c)
        if v is None or (isinstance(v, float) and math.isnan(v)):
            cells.append("")
        else:
            cells.append(v)
    csv.writer(buf, lineterminator="\n").writerow(cells)
    return buf.getvalue()


def _strict_csv(path: Path, columns: Sequence[str] | None = None
                ) -> tuple[pd.DataFrame | None, list[str]]:
    """The complete rows of a runs table and what was wrong with the others.

    Dropped: a last line without its line end (cut while it was written), any line with the
    wrong number of fields (truncated), and completed runs without their measures. ``None``
    when the file cannot be read at all (or its header is not a sweep's).
    """
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as e:
        return None, [f"cannot be read ({e.strerror or e})"]
    except UnicodeDecodeError:
        return None, ["is not UTF-8 text"]
    lines = text.splitlines(keepends=True)
    if not lines:
        return None, ["is empty"]
    problems = []
    if not lines[-1].endswith("\n"):
        problems.append(f"its last line is cut (no line end): {lines[-1][:40]!r}")
        lines = lines[:-1]
    if not lines:
        return None, problems
    header = next(csv.reader([lines[0]]))
    if columns is not None and header != list(columns):
        return None, problems + ["its header is not this sweep's"]
    if "run_id" not in header or "status" not in header:
        return None, problems + ["its header is not a sweep's (no run_id, status)"]
    keep = [lines[0]]
    for i, line in enumerate(lines[1:], start=2):
        try:
            fields = next(csv.reader([line]))
        except (csv.Error, StopIteration):
            fields = []
        if len(fields) != len(header):
            problems.append(f"line {i} has {len(fields)} of {len(header)} fields")
            continue
        keep.append(line)
    df = pd.read_csv(io.StringIO("".join(keep)), dtype={"run_id": str, "status": str,
                                                        "message": str})
    df["message"] = df["message"].fillna("") if "message" in df else ""
    if "sd_he_mm" in df:
        bad = (df.status == "completed") & pd.to_numeric(df.sd_he_mm, errors="coerce").isna()
        for i in np.flatnonzero(bad.to_numpy()):
            problems.append(f"run {df.run_id.iloc[i]} is completed but has no measures")
        df = df[~bad].reset_index(drop=True)
    return df, problems


def read_runs(path: str | Path) -> pd.DataFrame:
    """The complete rows of a sweep's ``runs.csv`` (or of the one in folder ``path``).

    Partial rows (a cut last line, a truncated row, a completed run without its measures)
    are dropped with a warning, never kept with NaN measures.

    Raises
    ------
    OutputError
        When the file cannot be read at all; rerunning the sweep rebuilds it from the store.
    """
    p = Path(path)
    if p.is_dir():
        p = p / "runs.csv"
    df, problems = _strict_csv(p)
    if df is None:
        raise OutputError(f"{p} {'; '.join(problems)}; rerun the sweep with the same spec "
                          "and --out to rebuild it from the store")
    if problems:
        warnings.warn(f"{p}: dropped partial rows: {'; '.join(problems)}", OutputWarning,
                      stacklevel=2)
    return df


# --------------------------------------------------------------------------------------------
# The sweep
# --------------------------------------------------------------------------------------------


def _allowed(spec: SweepSpec) -> Callable[[str], bool]:
    top = {"spec.json", MANIFEST, "runs.csv", "summary.csv", "report.md",
           *(f"{p}.png" for p in spec.parameters)}

    def ok(name: str) -> bool:
        if name in top:
            return True
        head, _, tail = name.partition("/")
        return head == _STORE and "/" not in tail and tail.endswith(".json")

    return ok


def _check_scheduler(scheduler: Any) -> None:
    """Refuse, before any work, a scheduler without dask.distributed or of the wrong type."""
    if scheduler is None:
        return
    import importlib.util

    if importlib.util.find_spec("distributed") is None:
        raise ProblemError("scheduler", scheduler, "needs dask.distributed, which is not "
                           "installed", 'pip install "ocbounce[dist]", or run without a '
                           "scheduler (local processes)")
    from distributed import Client

    if not (isinstance(scheduler, Client) or (isinstance(scheduler, str)
                                              and scheduler.strip())):
        raise ProblemError("scheduler", scheduler, "must be an address such as "
                           "'tcp://host:8786' or a distributed.Client")


def _connect(scheduler: Any) -> tuple[Any, bool]:
    """The dask client for ``scheduler`` (and whether this call opened it), or ``None``."""
    if scheduler is None:
        return None, False
    _check_scheduler(scheduler)
    from distributed import Client

    if isinstance(scheduler, Client):
        return scheduler, False
    try:
        return Client(scheduler, timeout=f"{_SCHEDULER_TIMEOUT_S}s"), True
    except (ValueError, TypeError) as e:
        raise ProblemError("scheduler", scheduler, f"is not a dask scheduler address "
                           f"({_one_line(e)[:160]})", "e.g. tcp://host:8786") from None
    except (OSError, TimeoutError) as e:
        raise ProblemError("scheduler", scheduler, f"no dask scheduler answered there within "
                           f"{_SCHEDULER_TIMEOUT_S} s ({type(e).__name__}: "
                           f"{_one_line(e)[:160]})", "start one with `dask scheduler`, or run "
                           "without a scheduler (local processes)") from None


def _check_jobs(n_jobs: Any) -> None:
    if n_jobs is not None and not (_is_int(n_jobs) and n_jobs >= 1):
        raise ProblemError("n_jobs", n_jobs, "must be an integer >= 1 or None (every core)")


def sweep(spec: SweepSpec, out: str | Path, *, scheduler: str | Any | None = None,
          n_jobs: int | None = None, progress: bool | None = None,
          report: bool = True, overwrite: bool = False) -> pd.DataFrame:
    """Run a sweep into the store ``out`` (see the module docstring), resuming one there.

    Parameters
    ----------
    spec
        The design.
    out
        Output folder. A store of the same spec is resumed: finished runs are skipped, runs in
        :data:`RETRIED` states are run again. Another spec, another ocbounce version or
        anything else in the folder is refused.
    scheduler
        ``None``: local processes (loky); an address (``"tcp://host:8786"``) or a
        :class:`distributed.Client`: the runs go to that dask.distributed cluster.
    n_jobs
        Local worker processes (default: the number of cores); 1 runs in this process.
    progress
        Progress bar (default: when stderr is a terminal).
    report
        Write ``summary.csv``, ``report.md`` and figures (metric against each parameter, per
        gravity).
    overwrite
        Replace a folder that holds another spec's store or other files, whole.

    Returns
    -------
    pandas.DataFrame
        Every stored run (this call's and earlier ones'), in the design's order; ``status``
        says which completed.

    Raises
    ------
    ProblemError
        An invalid spec, parameter, value, gravity, ``n_jobs`` or scheduler (before any run).
    OutputError
        The folder holds something else, cannot be written, or a run cannot be stored (the
        runs stored so far are kept; rerun to resume).
    """
    if not isinstance(spec, SweepSpec):
        raise ProblemError("spec", type(spec).__name__, "must be a SweepSpec (see load_spec)")
    _check_jobs(n_jobs)
    runs = check_spec(spec)
    _check_scheduler(scheduler)
    outdir = Path(out)
    record = _record(spec)
    client, opened = _connect(scheduler)
    try:
        return _sweep(spec, runs, outdir, record, client, n_jobs, progress, report, overwrite)
    finally:
        if opened:
            client.close()


def _sweep(spec: SweepSpec, runs: list[dict[str, Any]], outdir: Path, record: dict[str, Any],
           client: Any, n_jobs: int | None, progress: bool | None, report: bool,
           overwrite: bool) -> pd.DataFrame:
    open_store(outdir, "sweep", record, overwrite=overwrite, allowed=_allowed(spec))
    store = outdir / _STORE
    try:
        store.mkdir(exist_ok=True)
    except OSError as e:
        raise OutputError(f"cannot create {store}: {e.strerror}") from None
    spec_hash = _key(record)
    columns = _columns(spec)
    rows, damaged = _load_store(store, runs, spec_hash, columns)
    if damaged:
        warnings.warn(f"{store}: {len(damaged)} damaged run file(s) dropped and their runs "
                      f"redone ({_some(damaged)})", OutputWarning, stacklevel=3)
    path = outdir / "runs.csv"
    if path.exists():
        _, problems = _strict_csv(path, columns)
        if problems:
            warnings.warn(f"{path} was damaged ({'; '.join(problems)}); rebuilt from the "
                          f"{len(rows)} runs in {store}", OutputWarning, stacklevel=3)
    todo = [r for r in runs if r["run_id"] not in rows or rows[r["run_id"]]["status"] in RETRIED]
    redo = {r["run_id"] for r in todo}
    write_csv(path, _frame({k: v for k, v in rows.items() if k not in redo}, runs, columns))
    spec_data = {"formulation": spec.formulation, "impacts": spec.impacts,
                 "drop_first": spec.drop_first, "feedback": spec.feedback, "seed": spec.seed,
                 "build_options": dict(spec.build_options)}
    bar = _progress.bar(len(runs), _progress.wanted(progress), "sweep", "run",
                        initial=len(runs) - len(todo))
    try:
        for row in _engine(todo, spec_data, client, n_jobs):
            try:
                _store_row(store, row, spec_hash)
            except OutputError as e:
                raise OutputError(f"{e}; the {len(rows)} runs stored so far are kept: rerun "
                                  "the sweep to resume") from None
            rows[row["run_id"]] = row
            append_line(path, _csv_line(row, columns))
            bar.update(1)
    finally:
        bar.close()
    df = _frame(rows, runs, columns)
    df.attrs.update(ran=len(todo), resumed=len(runs) - len(todo), damaged=len(damaged))
    write_csv(path, df)
    if report and len(df):
        _report(spec, df, outdir, len(runs))
    write_manifest(outdir, "sweep", record, seed=spec.seed)
    return df


def _engine(todo: Sequence[dict[str, Any]], spec_data: Mapping[str, Any], client: Any,
            n_jobs: int | None, fn: Callable[..., dict[str, Any]] | None = None
            ) -> Iterator[dict[str, Any]]:
    """Rows of the runs ``todo`` as they finish (in any order)."""
    if not todo:
        return
    if client is not None:
        yield from _dask_engine(todo, spec_data, client, fn or _execute)
        return
    jobs = n_jobs or min(os.cpu_count() or 1, len(todo))
    if jobs == 1:
        for r in todo:  # in this process (looked up at call time)
            yield (fn or _execute)(spec_data, r)
        return
    yield from _local_engine(todo, spec_data, jobs, fn or _execute)


def _local_engine(todo: Sequence[dict[str, Any]], spec_data: Mapping[str, Any], jobs: int,
                  fn: Callable[..., dict[str, Any]]) -> Iterator[dict[str, Any]]:
    """Local processes, at most ``jobs`` runs in flight: when a worker dies, the runs in
    flight are reported as ``worker_died`` and the rest go on in a fresh pool."""
    from concurrent.futures import FIRST_COMPLETED, wait

    from joblib.externals.loky import get_reusable_executor
    from joblib.externals.loky.process_executor import BrokenProcessPool

    queue = deque(todo)
    inflight: dict[Any, dict[str, Any]] = {}
    ex = get_reusable_executor(max_workers=jobs)
    try:
        while queue or inflight:
            while queue and len(inflight) < jobs:
                r = queue.popleft()
                try:
                    fut = ex.submit(fn, spec_data, r)
                except (BrokenProcessPool, RuntimeError):
                    ex = get_reusable_executor(max_workers=jobs)
                    fut = ex.submit(fn, spec_data, r)
                inflight[fut] = r
            done, _ = wait(list(inflight), return_when=FIRST_COMPLETED)
            broken = False
            for fut in done:
                r = inflight.pop(fut)
                try:
                    row = fut.result()
                except BrokenProcessPool as e:
                    broken = True
                    row = _failed(r, "worker_died", e)
                except Exception as e:
                    row = _failed(r, "error", e)
                yield row
            if broken:
                ex = get_reusable_executor(max_workers=jobs)
    except BaseException:  # interrupted (or the consumer stopped): stop the workers too
        for fut in inflight:
            fut.cancel()
        ex.shutdown(wait=False, kill_workers=True)
        raise


def _dask_engine(todo: Sequence[dict[str, Any]], spec_data: Mapping[str, Any], client: Any,
                 fn: Callable[..., dict[str, Any]]) -> Iterator[dict[str, Any]]:
    from concurrent.futures import CancelledError

    from distributed import as_completed
    from distributed.scheduler import KilledWorker

    futures = client.map(fn, [spec_data] * len(todo), todo, pure=False)
    by_key = {f.key: r for f, r in zip(futures, todo, strict=True)}
    try:
        for fut in as_completed(futures):
            r = by_key[fut.key]
            try:
                row = fut.result()
            except KilledWorker as e:
                row = _failed(r, "worker_died", e)
            except (Exception, CancelledError) as e:
                row = _failed(r, "worker_died" if isinstance(e, (OSError, CancelledError))
                              else "error", e)
            yield row
    except BaseException:
        client.cancel(futures)
        raise


def to_xarray(runs: pd.DataFrame | str | Path):
    """The runs of a sweep (the frame :func:`sweep` returns, its ``runs.csv`` or its folder)
    as an :class:`xarray.Dataset` of the paper's measures.

    A grid design becomes one dimension per swept parameter (named without the ``param_``
    prefix) plus ``gravity`` and ``replicate``; a random design (its parameter sets are not a
    grid) becomes ``sample x gravity x replicate`` with each parameter as a coordinate along
    ``sample``. Runs that did not complete are NaN; ``status`` says why. A file is read with
    :func:`read_runs` (partial rows dropped).
    """
    import xarray  # noqa: F401  (pandas.DataFrame.to_xarray needs it)

    df = read_runs(runs) if isinstance(runs, (str, Path)) else runs.copy()
    if not len(df):
        raise ProblemError("runs", "empty", "has no runs to convert")
    pcols = [c for c in df.columns if c.startswith("param_")]
    names = {c: c.removeprefix("param_") for c in pcols}
    df = df.rename(columns=names)
    params = list(names.values())
    metrics = metric_names()
    keep = [c for c in [*metrics, "status", "wall_time"] if c in df.columns]
    combos = df[params].drop_duplicates() if params else pd.DataFrame(index=[0])
    n_grid = int(np.prod([df[p].nunique() for p in params])) if params else 1
    if len(combos) == n_grid:
        ds = df.set_index([*params, "gravity", "replicate"])[keep].to_xarray()
    else:
        combos = combos.reset_index(drop=True)
        combos["sample"] = np.arange(len(combos))
        df = df.merge(combos, on=params)
        ds = df.set_index(["sample", "gravity", "replicate"])[keep].to_xarray()
        ds = ds.assign_coords({p: ("sample", combos[p].to_numpy()) for p in params})
    registry = registered_metrics()
    for m in metrics:
        if m in ds:
            ds[m].attrs.update(units=registry[m].unit, description=registry[m].description)
    ds["gravity"].attrs.update(units="m/s^2")
    return ds


def _report(spec: SweepSpec, df: pd.DataFrame, outdir: Path, n_runs: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pcols = [c for c in df.columns if c.startswith("param_")]
    ok = df[df.status == "completed"]
    agg = ok.groupby(pcols + ["gravity"])[metric_names()].agg(["mean", "std"]).reset_index()
    agg.columns = [" ".join(c).strip() if isinstance(c, tuple) else c for c in agg.columns]
    write_csv(outdir / "summary.csv", agg)
    figs = []
    for pc in pcols:
        fig, axes = plt.subplots(1, 3, figsize=(12, 3.5))
        for ax, metric in zip(axes, ["sd_he_mm", "mean_period_ms", "vhe_gain"], strict=True):
            for g, sub in ok.groupby("gravity"):
                s = sub.groupby(pc)[metric].agg(["mean", "std"]).reset_index()
                ax.errorbar(s[pc], s["mean"], yerr=s["std"].fillna(0), fmt="o-",
                            label=f"g={g:g}", capsize=2)
            ax.set(xlabel=pc.removeprefix("param_"), ylabel=metric)
        if len(ok):
            axes[0].legend(fontsize=7)
        fig.tight_layout()
        name = f"{pc.removeprefix('param_')}.png"
        write_figure(outdir / name, fig, dpi=120)
        plt.close(fig)
        figs.append(name)
    lines = ["# Sweep", "", f"{len(df)} runs ({len(ok)} completed) of "
             f"{n_runs}; design {spec.design}, {spec.replicates} replicate(s), "
             f"{spec.impacts} impacts.", "", "Mean and SD over replicates: `summary.csv`.", "",
             "| measure | unit | meaning |", "|---|---|---|",
             *(f"| {m.name} | {m.unit} | {m.description} |"
               for m in registered_metrics().values()), ""]
    failed = df[df.status != "completed"]
    if len(failed):
        lines += ["## Runs that did not complete", ""] + [
            f"- {r.run_id} (g={r.gravity:g}): {r.status} {r.message}"
            for r in failed.itertuples()] + [""]
    lines += [f"![{f}]({f})" for f in figs]
    write_text(outdir / "report.md", "\n".join(lines) + "\n")


# --------------------------------------------------------------------------------------------
# Fitting the noise parameters to Table 3
# --------------------------------------------------------------------------------------------


@dataclass
class FitResult:
    """Fitted noise parameters.

    Attributes
    ----------
    table
        One row per parameter: the fitted mean and SD across seeds, the value of Table 2.
    fits
        One row per seed: the fitted values and the final discrepancy.
    """

    table: pd.DataFrame
    fits: pd.DataFrame


def discrepancy(values: Mapping[str, float], gravities: Sequence[str], human: Mapping,
                impacts: int, seed: int, build_options: Mapping[str, Any],
                formulation: str = "ronsse2010", drop_first: int = 6) -> float:
    """``D(theta)`` of the module docstring for one seed (common random numbers)."""
    from ocbounce.studies.reproduce import run_condition

    D = 0.0
    root = np.random.SeedSequence(seed)
    children = root.spawn(len(gravities))
    for g, ch in zip(gravities, children, strict=True):
        r = run_condition(formulation, human[g]["gravity"], impacts, root.entropy,
                          ch.spawn_key, {**dict(build_options), **dict(values)}, drop_first)
        m = r.get("metrics")
        if m is None or r["status"] != "completed":
            return 1e3  # a parameter set that loses the ball
        D += math.log(m["sd_he_mm"] / human[g]["sd_he_mm"]) ** 2
        D += math.log(m["sd_period_ms"] / human[g]["sd_period_ms"]) ** 2
    return D


def fit_noise(parameters: Sequence[str] = ("n_vel",), *,
        gravities: Sequence[str] | None = None, seeds: Sequence[int] = (0, 1, 2),
        impacts: int = 846, start: Mapping[str, float] | None = None,
        human: Mapping | None = None, build_options: Mapping[str, Any] | None = None,
        n_jobs: int | None = None, xatol: float = 0.02, maxiter: int = 60,
        formulation: str = "ronsse2010", progress: bool | None = None) -> FitResult:
    """Fit noise parameters to the reference SDs of HE and T (Table 3 for ronsse2010), per
    seed. To fit a user's own recordings, see :func:`ocbounce.studies.fitting.fit_data`.

    Parameters
    ----------
    parameters
        Which of ``n_vel``, ``n_pos``, ``signal_noise`` to fit (positive; fitted in log space by
        Nelder-Mead, or for one parameter by a log grid over a factor 3 either side of the
        start followed by a bounded Brent search).
    gravities
        Conditions in the discrepancy (default: every condition of the target data).
    seeds
        One fit per seed; the spread across seeds is the reported uncertainty.
    impacts
        Impacts per simulated condition.
    start
        Initial values (default: the formulation's, Table 2).
    human
        Target data (default: the formulation's reference data, Table 3); ``{condition:
        {"gravity", "sd_he_mm", "sd_period_ms"}}``.
    build_options
        Further fixed options of the formulation.
    n_jobs
        Fits run in parallel over seeds (local processes).
    xatol, maxiter
        Tolerance (in log parameter) and iteration cap of the optimizer.
    formulation
        The formulation whose model is fitted (and whose reference data are the default).
    progress
        A progress bar over the seeds' fits (default: when stderr is a terminal).
    """
    from joblib import Parallel, delayed

    form = get_formulation(formulation)
    allowed = {"n_vel", "n_pos", "signal_noise"}
    bad = set(parameters) - allowed
    if bad:
        raise ProblemError("parameters", sorted(bad), f"must be among {sorted(allowed)}")
    human = human or form.reference
    if not human:
        raise ProblemError("human", None, f"is needed: {form.name} has no reference data",
                           "pass human={condition: {gravity, sd_he_mm, sd_period_ms}}, or "
                           "fit recordings with ocbounce.studies.fitting.fit_data")
    gravities = tuple(human) if gravities is None else tuple(gravities)
    missing = [g for g in gravities if g not in human]
    if missing:
        raise ProblemError("gravities", missing, "are not conditions of the target data: "
                           f"{', '.join(human)}")
    defaults = {p: form.parameter(p) for p in parameters}
    x0 = {p: (start or {}).get(p, defaults[p][0]) for p in parameters}
    _check_jobs(n_jobs)
    bar = _progress.bar(len(seeds), _progress.wanted(progress), "fit", "seed")
    try:
        rows = []
        for row in Parallel(n_jobs=n_jobs or min(len(seeds), 2), return_as="generator")(
                delayed(_fit_one)(tuple(parameters), x0, tuple(gravities), human, impacts, s,
                                  dict(build_options or {}), xatol, maxiter, form.name)
                for s in seeds):
            rows.append(row)
            bar.update(1)
    finally:
        bar.close()
    fits = pd.DataFrame(rows)
    table = pd.DataFrame([{"parameter": p, "fitted_mean": fits[p].mean(),
                           "fitted_sd_across_seeds": fits[p].std(ddof=1) if len(fits) > 1
                           else float("nan"), "table2": defaults[p][0],
                           "unit": defaults[p][1]} for p in parameters])
    return FitResult(table=table, fits=fits)


def _fit_one(parameters, x0, gravities, human, impacts, seed, build_options, xatol, maxiter,
             formulation="ronsse2010"):
    from scipy.optimize import minimize, minimize_scalar

    def D(logv):
        vals = dict(zip(parameters, np.exp(np.atleast_1d(logv)), strict=True))
        return discrepancy(vals, gravities, human, impacts, seed, build_options, formulation)

    l0 = np.log([x0[p] for p in parameters])
    if len(parameters) == 1:
        # D is rough in theta (a new theta re-times the cycles, so the same random draws land
        # elsewhere): a log grid over a factor 3 either side first, then Brent around its best
        grid = l0[0] + np.log(3.0) * np.linspace(-1, 1, 9)
        vals = [D(g) for g in grid]
        k = int(np.argmin(vals))
        a, b = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
        res = minimize_scalar(D, bounds=(a, b), method="bounded",
                              options={"xatol": xatol, "maxiter": maxiter})
        best = res.x if res.fun <= vals[k] else grid[k]
        x, fun, nfev = np.atleast_1d(best), min(res.fun, vals[k]), res.nfev + len(grid)
    else:
        res = minimize(D, l0, method="Nelder-Mead",
                       options={"xatol": xatol, "fatol": 1e-3, "maxiter": maxiter})
        x, fun, nfev = res.x, res.fun, res.nfev
    return {"seed": seed, **dict(zip(parameters, np.exp(x), strict=True)),
            "discrepancy": float(fun), "evaluations": int(nfev)}
