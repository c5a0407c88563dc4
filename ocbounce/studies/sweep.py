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
    formulation, build options, feedback and the ocbounce version. Each file records the
    spec's hash and the SHA-256 of its row; a damaged file (unreadable, of another spec, or
    whose row no longer matches its SHA-256) is dropped (with a warning) and its run is
    recomputed, never carried. A symbolic link anywhere in the folder is refused.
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

:func:`fit_noise` (:mod:`ocbounce.studies.noise_fit`) fits the free noise parameters to
Table 3. The design and its checks are :mod:`ocbounce.studies.sweep_spec`, the store's tables
:mod:`ocbounce.studies.sweep_store`, the engines :mod:`ocbounce.studies.engines`.

Plug-ins: a formulation, controller backend or metric registered outside ocbounce reaches
the workers through an entry point or the spec's ``plugins`` (modules each worker imports
before its first run); one a worker could not see (registered in the ``__main__`` script)
is refused before the first run, naming it (:mod:`ocbounce.registry`).
"""

from __future__ import annotations

import logging
import os
import re
import time as _time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ocbounce import progress as _progress
from ocbounce.errors import OcbounceError, OutputError, ProblemError
from ocbounce.outputs import (
    MANIFEST,
    OutputWarning,
    append_line,
    open_store,
    write_csv,
    write_figure,
    write_json,
    write_manifest,
    write_text,
)
from ocbounce.results.metrics import metric_names, registered_metrics
from ocbounce.results.plot_layout import panel_axes, unit_label
from ocbounce.statement.formulation import get_formulation
from ocbounce.studies import engines
from ocbounce.studies.engines import check_jobs, check_reach
from ocbounce.studies.noise_fit import FitResult, discrepancy, fit_noise
from ocbounce.studies.reproduce import run_condition
from ocbounce.studies.sweep_spec import (
    MAX_COUNT,
    SweepSpec,
    check_spec,
    load_spec,
    runs_of,
    spec_key,
    spec_record,
)
from ocbounce.studies.sweep_store import (
    RUN_FORMAT,
    csv_line,
    load_store,
    read_runs,
    row_sha256,
    runs_frame,
    strict_csv,
)

__all__ = ["SweepSpec", "load_spec", "check_spec", "runs_of", "sweep", "read_runs",
           "to_xarray", "fit_noise", "FitResult", "discrepancy", "RETRIED", "MAX_COUNT"]

log = logging.getLogger(__name__)


def __getattr__(name: str) -> Any:
    # METRICS: the registered metrics now (ocbounce.results.metrics.metric_names), the columns of a
    # sweep's measures
    if name == "METRICS":
        return metric_names()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


RETRIED = ("error", "worker_died")
"""Statuses of runs that a resumed sweep runs again."""


_STORE = "runs"


def _some(names: Sequence[str], n: int = 4) -> str:
    return ", ".join(names[:n]) + (f" and {len(names) - n} more" if len(names) > n else "")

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
    """One run (in a worker, the spec's plug-ins imported first): simulate and reduce to the
    paper's measures."""
    t0 = _time.perf_counter()
    opts = {**dict(spec_data["build_options"]), **dict(run["params"])}
    try:
        engines.prepare(spec_data.get("plugins", ()))
        missing = engines.missing_metrics(spec_data.get("metrics", ()))
        if missing:  # never a run that says completed with NaN measures
            raise ProblemError("metric", missing[0], "is not registered in the worker "
                               "process", "name its module in plugins or declare an entry "
                               "point (ocbounce.registry)")
        res = run_condition(spec_data["formulation"], run["gravity"], spec_data["impacts"],
                            spec_data["seed"], run["spawn_key"], opts,
                            spec_data["drop_first"], spec_data["feedback"],
                            controller=spec_data.get("controller"))
        status, message, m = res["status"], res["message"], res.get("metrics", {})
    except Exception as e:  # a bad parameter set is a row with its reason, not a crash
        status, message, m = "error", f"{type(e).__name__}: {e}", {}
    return _row(run, status, message, _time.perf_counter() - t0, m)


def _failed(run: Mapping[str, Any], status: str, e: BaseException) -> dict[str, Any]:
    """The row of a run that the engine lost: ``worker_died`` or ``error``, with the named
    exception (the long explanations of loky and dask cut to their facts)."""
    text = _one_line(e)
    if status == "worker_died":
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
               {"format": RUN_FORMAT, "spec_hash": spec_hash, "row": dict(row),
                "sha256": row_sha256(row)})


def _allowed(spec: SweepSpec) -> Callable[[str], bool]:
    top = {"spec.json", MANIFEST, "runs.csv", "summary.csv", "report.md",
           *(f"{p}.png" for p in spec.parameters)}

    def ok(name: str) -> bool:
        if name in top:
            return True
        head, _, tail = name.partition("/")
        return head == _STORE and "/" not in tail and tail.endswith(".json")

    return ok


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
        An invalid spec, parameter, value, gravity, ``n_jobs`` or scheduler, a plug-in module
        that cannot be imported, or a registration the workers would not make (before any
        run; see :mod:`ocbounce.registry`).
    OutputError
        The folder holds something else, cannot be written, or a run cannot be stored (the
        runs stored so far are kept; rerun to resume).
    """
    if not isinstance(spec, SweepSpec):
        raise ProblemError("spec", type(spec).__name__, "must be a SweepSpec (see load_spec)")
    check_jobs(n_jobs)
    runs = check_spec(spec)
    engines.check_scheduler(scheduler)
    if scheduler is not None or (len(runs) > 1 and (n_jobs or os.cpu_count() or 1) > 1):
        # the workers are fresh interpreters: what they cannot register is refused now
        check_reach(spec.formulation, spec.plugins, (spec.controller,))
    outdir = Path(out)
    record = spec_record(spec)
    client, opened = engines.connect(scheduler)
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
    spec_hash = spec_key(record)
    columns = _columns(spec)
    rows, damaged = load_store(store, runs, spec_hash, columns)
    if damaged:
        warnings.warn(f"{store}: {len(damaged)} damaged run file(s) dropped and their runs "
                      f"redone ({_some(damaged)})", OutputWarning, stacklevel=3)
    path = outdir / "runs.csv"
    if path.exists():
        _, problems = strict_csv(path, columns)
        if problems:
            warnings.warn(f"{path} was damaged ({'; '.join(problems)}); rebuilt from the "
                          f"{len(rows)} runs in {store}", OutputWarning, stacklevel=3)
    todo = [r for r in runs if r["run_id"] not in rows or rows[r["run_id"]]["status"] in RETRIED]
    redo = {r["run_id"] for r in todo}
    write_csv(path, runs_frame({k: v for k, v in rows.items() if k not in redo}, runs, columns))
    spec_data = {"formulation": spec.formulation, "impacts": spec.impacts,
                 "drop_first": spec.drop_first, "feedback": spec.feedback, "seed": spec.seed,
                 "build_options": dict(spec.build_options), "controller": spec.controller,
                 "plugins": list(spec.plugins), "metrics": metric_names()}
    log.info("sweep into %s: %d runs, %d to run (%d stored)", outdir, len(runs), len(todo),
             len(runs) - len(todo))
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
            log.info("run %s: %s (%.2f s)", row["run_id"], row["status"],
                     float(row.get("wall_time", float("nan"))))
            append_line(path, csv_line(row, columns))
            bar.update(1)
    finally:
        bar.close()
    df = runs_frame(rows, runs, columns)
    df.attrs.update(ran=len(todo), resumed=len(runs) - len(todo), damaged=len(damaged))
    write_csv(path, df)
    if report and len(df):
        _report(spec, df, outdir, len(runs))
    write_manifest(outdir, "sweep", record, seed=spec.seed)
    log.info("sweep done: %d runs in %s", len(df), outdir)
    return df


def _engine(todo: Sequence[dict[str, Any]], spec_data: Mapping[str, Any], client: Any,
            n_jobs: int | None, fn: Callable[..., dict[str, Any]] | None = None
            ) -> Iterator[dict[str, Any]]:
    """Rows of the runs ``todo`` as they finish (in any order)."""
    if not todo:
        return
    if client is not None:
        yield from engines.dask_engine(todo, spec_data, client, fn or _execute, _failed)
        return
    jobs = n_jobs or min(os.cpu_count() or 1, len(todo))
    if jobs == 1:
        for r in todo:  # in this process (looked up at call time)
            yield (fn or _execute)(spec_data, r)
        return
    yield from engines.local_engine(todo, spec_data, jobs, fn or _execute, _failed)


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


SWEEP_MEASURES = ("sd_he_mm", "mean_period_ms", "vhe_gain")
"""The measures a sweep's figure draws against each parameter."""


def _measure_label(metric: str) -> str:
    """``meaning (unit)`` of a registered metric (its description up to the first
    parenthesis or colon)."""
    m = registered_metrics().get(metric)
    if m is None:
        return metric
    return f"{m.description.split(' (')[0].split(':')[0]} ({m.unit or '1'})"


def _parameter_label(formulation: str, name: str) -> str:
    """``name (unit)`` of a formulation parameter (``(1)`` when its table gives none)."""
    try:
        unit = get_formulation(formulation).parameter(name)[1]
    except OcbounceError:
        unit = ""
    return unit_label(name, unit)


def plot_sweep(df: pd.DataFrame, parameter: str, *, formulation: str = "ronsse2010",
               fig: Any = None, axes: Any = None) -> Any:
    """The measures of :data:`SWEEP_MEASURES` against one swept ``parameter`` (mean and SD
    over the replicates, one line per gravity), names and units on every axis.

    Parameters
    ----------
    df
        The sweep's runs (``runs.csv``: ``param_<name>`` columns, ``gravity``, the measures);
        only completed runs are drawn.
    parameter
        The swept parameter, with or without its ``param_`` prefix.
    formulation
        Whose ``PARAMETERS`` table gives the parameter's unit.
    fig, axes
        A Figure or SubFigure to lay the three panels out in, or three Axes to draw into.

    Returns
    -------
    matplotlib.figure.Figure
    """
    pc = parameter if parameter.startswith("param_") else f"param_{parameter}"
    if pc not in df.columns:
        raise ProblemError("parameter", parameter, "must be a swept parameter: " + ", ".join(
            c.removeprefix("param_") for c in df.columns if c.startswith("param_")))
    ok = df[df.status == "completed"] if "status" in df.columns else df
    root, axs, _ = panel_axes(len(SWEEP_MEASURES), fig=fig, axes=axes, panel_size=(4.2, 3.3))
    for ax, metric in zip(axs, SWEEP_MEASURES, strict=True):
        for g, sub in ok.groupby("gravity"):
            st = sub.groupby(pc)[metric].agg(["mean", "std"]).reset_index()
            ax.errorbar(st[pc], st["mean"], yerr=st["std"].fillna(0), fmt="o-",
                        label=f"g = {g:g} m/s$^2$", capsize=2)
        ax.set(xlabel=_parameter_label(formulation, pc.removeprefix("param_")),
               ylabel=_measure_label(metric))
    if len(ok):
        axs[0].legend(fontsize=7)
    return root


def _report(spec: SweepSpec, df: pd.DataFrame, outdir: Path, n_runs: int) -> None:
    pcols = [c for c in df.columns if c.startswith("param_")]
    ok = df[df.status == "completed"]
    agg = ok.groupby(pcols + ["gravity"])[metric_names()].agg(["mean", "std"]).reset_index()
    agg.columns = [" ".join(c).strip() if isinstance(c, tuple) else c for c in agg.columns]
    write_csv(outdir / "summary.csv", agg)
    figs = []
    for pc in pcols:
        fig = plot_sweep(df, pc, formulation=spec.formulation)
        name = f"{pc.removeprefix('param_')}.png"
        write_figure(outdir / name, fig, dpi=120)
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
