"""Reproduce the paper's results: Table 3 and Figs 5-10, model beside the human data.

:func:`reproduce` simulates every gravity condition (846 impacts, the first 6 dropped, as in
the paper) with the full model and with the open-loop ablation (constant desired impact state,
V/HE forced to zero), in parallel processes, and writes into a folder:

``summary.csv``
    One row per gravity: ``gravity`` and every registered metric (by default ``mean_he_mm,
    sd_he_mm, mean_period_ms, sd_period_ms, vhe_gain, vhe_gain_eq13, ac1, ra_cm, ap_pct``;
    see :func:`ocbounce.results.metrics.register_metric`).
``comparison.csv``
    The model's measures beside the formulation's reference data (Table 3 for ronsse2010:
    human means and SDs) with the relative differences; the model's alone for a formulation
    without reference data.
``ablation.csv``
    The open-loop ablation per gravity, beside the full model.
``fig5_sd_he.png`` .. ``fig10_sd_velocity.png``
    Figures like Figs 5-10 (human data drawn wherever the paper gives numbers).
``report.md``, ``checks.json``
    The tables, the formulation's fidelity checks (those needing reference data skipped, with
    a note, when it has none), the options that produced the numbers, and timings.
``manifest.json``
    The options, seed, versions and every file with its SHA-256.

The folder is replaced whole when the run is complete, never mixed with an earlier run's
files (see :mod:`ocbounce.outputs`).

Workers receive plain data (formulation name, gravity, options, seed) and rebuild the CasADi
objects themselves.
"""

from __future__ import annotations

import heapq
import json
import logging
import multiprocessing
import queue
import time as _time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ocbounce import progress as _progress
from ocbounce import registry
from ocbounce._tables import markdown_table
from ocbounce.backends.lqg import LQGController
from ocbounce.errors import ProblemError
from ocbounce.numerics.discretize import one_blas_thread
from ocbounce.outputs import OutputFolder, write_csv, write_text
from ocbounce.results import figures as F
from ocbounce.results import metrics as M
from ocbounce.results.metrics import metric_names, metric_units
from ocbounce.simulation.driver import simulate
from ocbounce.statement.formulation import (
    Formulation,
    ablation_target,
    get_formulation,
    select_conditions,
    trial_problem,
)
from ocbounce.studies.engines import check_reach, prepare
from ocbounce.studies.uncertainty import bootstrap_intervals, sampling_warnings

__all__ = ["reproduce", "Reproduction", "run_condition", "summary_columns",
           "evaluate_targets", "SUMMARY_COLUMNS"]

log = logging.getLogger(__name__)


def summary_columns() -> list[str]:
    """The columns of ``summary.csv``: ``gravity`` and every registered metric."""
    return ["gravity", *metric_names()]


SUMMARY_COLUMNS = summary_columns()
"""The columns of ``summary.csv`` with the metrics registered when ocbounce is imported."""


def run_condition(formulation: str, gravity: float, impacts: int, seed_entropy: Any,
                  spawn_key: Sequence[int], build_options: Mapping[str, Any],
                  drop_first: int = 6, feedback: str = "full",
                  open_loop_target: tuple[float, float] | None = None,
                  n_bins: int = 500, controller: str | None = None) -> dict[str, Any]:
    """Simulate one gravity condition and reduce it to plain data (runs in a worker).

    Returns the metrics and timings; for the full model (``feedback="full"``) also the 95 %
    bootstrap intervals of the measures (``"ci"``), the mean and SD time-normalized profiles
    of the racket position and rescaled velocity (Figs 7, 10) and the gains of the steady
    cycle (Fig 9), which the report and the figures draw from. BLAS
    runs on one thread meanwhile (the runs are the parallel units), so the numbers and the
    speed do not depend on the machine's BLAS settings. ``controller``: the backend whose
    controller plans the cycles (default: :func:`ocbounce.simulate`'s).
    """
    with one_blas_thread():
        return _run_condition(formulation, gravity, impacts, seed_entropy, spawn_key,
                              build_options, drop_first, feedback, open_loop_target, n_bins,
                              controller)


def _run_condition(formulation: str, gravity: float, impacts: int, seed_entropy: Any,
                   spawn_key: Sequence[int], build_options: Mapping[str, Any],
                   drop_first: int, feedback: str,
                   open_loop_target: tuple[float, float] | None,
                   n_bins: int, controller: str | None) -> dict[str, Any]:
    form = get_formulation(formulation)
    problem = trial_problem(form, dict(build_options, gravity=gravity))
    seed = np.random.SeedSequence(seed_entropy, spawn_key=tuple(spawn_key))
    chosen = {} if controller is None else {"controller": controller}
    tr = simulate(problem, impacts=impacts, seed=seed, feedback=feedback,
                  open_loop_target=open_loop_target, progress=False, **chosen)
    out: dict[str, Any] = {"gravity": gravity, "feedback": feedback, "status": tr.status,
                           "message": tr.message, "steps": tr.steps, "wall_time": tr.wall_time,
                           "impacts": len(tr.impacts)}
    if len(tr.impacts) < drop_first + MIN_KEPT:  # a trial cut short: no measures
        if feedback == "full":
            out["ablation_target"] = None
        return out
    out["metrics"] = tr.metrics(drop_first=drop_first)
    d = tr.impacts.iloc[drop_first:]
    out["mean_impact_height"] = float(d["ball_position"].mean())
    if feedback != "full":  # the ablation: its measures only (ablation.csv)
        return out
    td = M.TrialData.of(tr, drop_first)
    out["ci"] = bootstrap_intervals(td.height_errors, td.periods, np.random.SeedSequence(
        seed_entropy, spawn_key=(*tuple(spawn_key), BOOTSTRAP_KEY)))
    ti = d["time"].to_numpy()
    s = tr.series
    t = s["time"].to_numpy()
    pos = M.time_normalized(t, s["r"].to_numpy(), ti, n_bins)
    vel = M.time_normalized(t, M.rescale_velocity(s["r_dot"].to_numpy(), gravity), ti, n_bins)
    out["profiles"] = {"position_mean": pos.mean(0), "velocity_mean": vel.mean(0),
                       "position_sd": M.sd_profile(pos), "velocity_sd": M.sd_profile(vel)}
    out["steady_target"] = None
    if out["mean_impact_height"] < problem["target_apex"]:
        # Fig 9: the gains of the noiseless steady cycle (the grid plan of the lqg backend,
        # as solve(steady, "lqg", refine=False) gives them), time-normalized
        steady = form.steady_problem(problem, out["mean_impact_height"], build_options)
        sp = steady.parameters
        plan = LQGController(steady).plan(
            sp["ball_position"], sp["ball_velocity"], np.asarray(steady.initial_state))
        L = plan.gains
        tt = np.linspace(0, 1, L.shape[0])
        grid = np.linspace(0, 1, n_bins)
        out["gains"] = np.stack([np.interp(grid, tt, L[:, i]) for i in range(L.shape[1])])
    out["ablation_target"] = ablation_target(problem, out["mean_impact_height"])
    return out


@dataclass
class Reproduction:
    """What :func:`reproduce` produced."""

    summary: pd.DataFrame
    comparison: pd.DataFrame
    ablation: pd.DataFrame
    checks: dict[str, tuple[bool, str]]
    out: Path
    figures: list[Path] = field(default_factory=list)
    runs: list[dict[str, Any]] = field(default_factory=list)
    wall_time: float = 0.0
    skipped: dict[str, str] = field(default_factory=dict)
    """Fidelity targets not checked, and why (e.g. no reference data)."""
    warnings: dict[str, str] = field(default_factory=dict)
    """Fidelity targets whose verdict needs more impacts than were run (see
    :func:`ocbounce.studies.uncertainty.sampling_warnings`)."""

    @property
    def ok(self) -> bool:
        """True when every fidelity target that was checked is met."""
        return all(v[0] for v in self.checks.values())


def _conditions(gravity: Any, conditions: Mapping[str, float]) -> list[tuple[str, float]]:
    """:func:`ocbounce.statement.formulation.select_conditions` (kept for its callers)."""
    return select_conditions(conditions, gravity)


def reproduce(out: str | Path, *, gravity: Any = "all", impacts: int = 846, drop_first: int = 6,
              seed: int = 2010, n_jobs: int | None = None, progress: bool | None = None,
              ablation: bool = True, figures: bool = True,
              figure_formats: Sequence[str] = ("png",),
              formulation: str | Formulation = "ronsse2010",
              overwrite: bool = False, plugins: Sequence[str] = (),
              **build_options: Any) -> Reproduction:
    """Reproduce Table 3 and Figs 5-10 and write them into ``out``.

    The folder is written whole when every run is done (see :mod:`ocbounce.outputs`): the
    files go to a hidden sibling folder that replaces ``out`` when complete, with a
    ``manifest.json`` (the options, seed, versions, every file's SHA-256). A run that fails
    or is killed leaves ``out`` as it was.

    Parameters
    ----------
    out
        Output folder (created). A folder holding another run's files (another reproduction,
        other options, anything else) is refused with
        :class:`~ocbounce.errors.OutputError` before any simulation; the same reproduction
        again replaces it whole.
    gravity
        ``"all"`` (the seven conditions of Table 1), a condition name, a number, or a list.
    impacts
        Impacts per condition (the paper: 846).
    drop_first
        Impacts discarded at the start (the paper: 6).
    seed
        Root seed; condition ``i`` uses ``SeedSequence(seed).spawn(n)[i]``, for the full model
        and its ablation alike (common random numbers).
    n_jobs
        Runs at once (default: the number of cores, at most the number of runs): one in this
        process, the others in worker processes.
    progress
        Show a progress bar over the runs (default: when stderr is a terminal).
    ablation
        Also run the open-loop ablation.
    figures
        Write the figures.
    figure_formats
        Formats of the figures, e.g. ``("png", "pdf")`` (PNG, SVG, PDF, EPS); the report links
        the first.
    overwrite
        Replace a folder that holds another run's files, whole.
    plugins
        Modules imported here and by every worker before its first run: where the
        formulation or a metric is registered when it is not ocbounce's own nor an entry
        point's (see :mod:`ocbounce.registry`). Workers forked from this process (Linux) know
        this process's registrations anyway; fresh ones (elsewhere) know only these, and a
        registration they would not make is refused before the first run.
    formulation, **build_options
        The formulation (a name, e.g. ``"ronsse2010"``, or a
        :class:`~ocbounce.statement.formulation.Formulation`) and its ``build`` options (parameters,
        ambiguous readings). Its conditions, reference data, fidelity targets, figure
        annotations and report text come from it; without reference data the tables have no
        human columns and the targets that need them are skipped with a note.
    """
    plugins = registry.check_plugins(plugins)
    _check_counts(impacts, drop_first)
    registry.import_plugins(plugins)
    form = get_formulation(formulation)
    conds = select_conditions(form, gravity)
    n_jobs = _n_jobs(n_jobs, 2 * len(conds) if ablation else len(conds))
    if n_jobs > 1 and not _can_fork():  # pragma: no cover - fresh workers (no fork)
        check_reach(form.name, plugins)
    if figures:
        figure_formats = F.check_formats(figure_formats)  # before hours of simulation
    outdir = Path(out)
    spec = {"gravity": [[c, g] for c, g in conds], "impacts": impacts,
            "drop_first": drop_first, "seed": seed, "ablation": ablation, "figures": figures,
            "figure_formats": list(figure_formats) if figures else [],
            "formulation": form.name, "build_options": build_options,
            **({"plugins": list(plugins)} if plugins else {})}
    folder = OutputFolder(outdir, "reproduce", spec, seed=seed, overwrite=overwrite)
    t0 = _time.perf_counter()
    log.info("reproducing %s at %s: %d impacts per condition, seed %s, %d job(s)%s", form.name,
             ", ".join(c for c, _ in conds), impacts, seed, n_jobs,
             ", with the open-loop ablation" if ablation else "")
    args = _run_args(form, conds, impacts, seed, build_options, drop_first)
    with folder.write() as stage:
        # the figures are drawn as soon as the full model's runs are done, beside the
        # ablation's runs that remain, by processes forked after matplotlib is loaded here
        draw = None
        if figures:
            F.warm_up()
            draw = _figure_tasks(conds, form, stage.path, figure_formats)
        work = _run(args, ablation, n_jobs, _progress.wanted(progress), plugins, draw)
        wall = work.runs_done - t0
        log.info("%d trials in %.1f s", len(work.full) + len(work.ablation), wall)
        rep = _tables(conds, work.full, work.ablation, form, stage.path)
        rep.wall_time = wall
        rep.runs = work.full + work.ablation
        rep.figures = [outdir / p.name for p in work.figures]
        _report(rep, conds, form, build_options, impacts, drop_first, seed, stage.path)
    rep.out = outdir
    return rep


def _check_counts(impacts: Any, drop_first: Any) -> None:
    """``drop_first`` a whole number >= 0, and ``impacts`` enough to leave the measures the
    four impacts they need after it (a period and an autocorrelation of the height error)."""
    whole = (int, np.integer)
    if not isinstance(drop_first, whole) or isinstance(drop_first, bool) or drop_first < 0:
        raise ProblemError("drop_first", drop_first, "must be a whole number >= 0")
    if not isinstance(impacts, whole) or isinstance(impacts, bool) or \
            impacts < drop_first + MIN_KEPT:
        raise ProblemError("impacts", impacts, f"must be a whole number of at least "
                           f"drop_first + {MIN_KEPT} = {drop_first + MIN_KEPT} (the measures "
                           f"need {MIN_KEPT} impacts after the first {drop_first} are dropped)")


MIN_KEPT = 4
"""Impacts the measures need after ``drop_first`` (a trial with fewer has none)."""


def _run_args(form: Formulation, conds: Sequence[tuple[str, float]], impacts: int, seed: int,
              build_options: Mapping[str, Any], drop_first: int) -> list[tuple]:
    """The arguments of :func:`run_condition` for each condition: condition ``i`` uses
    ``SeedSequence(seed).spawn(n)[i]``."""
    root = np.random.SeedSequence(seed)
    # one stream per condition, shared by the full model and its ablation (common random
    # numbers: their difference is the feedback's, not the noise draw's)
    children = root.spawn(len(conds))
    return [(form.name, g, impacts, root.entropy, children[i].spawn_key, build_options,
             drop_first) for i, (_, g) in enumerate(conds)]


def _n_jobs(n_jobs: Any, n_runs: int) -> int:
    """Parallel runs: ``n_jobs`` checked, default the number of cores, at most ``n_runs``."""
    import os

    if n_jobs is None:
        return max(1, min(os.cpu_count() or 1, n_runs))
    if isinstance(n_jobs, bool) or not isinstance(n_jobs, (int, np.integer)) or n_jobs < 1:
        raise ProblemError("n_jobs", n_jobs, "must be a positive whole number of parallel runs")
    return int(min(n_jobs, n_runs))


FigureTasks = Callable[[list[dict[str, Any]]], list[tuple[Callable[..., Path], tuple]]]
"""The figures of the full model's runs, as ``(function, arguments)`` that write each."""


@dataclass
class _Work:
    """What :func:`_run` did: the runs in the order of the conditions, the figures' paths in
    the report's order, and when the last run ended (``time.perf_counter``)."""

    full: list[dict[str, Any]]
    ablation: list[dict[str, Any]]
    figures: list[Path] = field(default_factory=list)
    runs_done: float = 0.0


def _run(args: Sequence[tuple], ablation: bool, n_jobs: int, show: bool,
         plugins: Sequence[str] = (), figures: FigureTasks | None = None) -> _Work:
    """Run every condition, and its ablation once the full run has given its target; draw
    the figures once every full run is done.

    ``n_jobs`` tasks go at once: one in a thread of this process, the others in
    ``n_jobs - 1`` worker processes (``n_jobs = 1``: all here, in turn). On Linux the workers
    are forked from this process after it has made the lightest run itself (which loads the
    compiled kernels and the imports), so they start at once with everything loaded;
    elsewhere they are joblib's loky workers. Then the full model's runs go first, the
    heaviest (lowest gravity: longest cycles) first; then the figures, which need them all,
    beside the ablation's runs (the heaviest first).
    """
    if multiprocessing.current_process().daemon:  # a daemonic worker may not have children
        n_jobs = 1
    n = len(args)
    work = _Work([None] * n, [None] * (n if ablation else 0))  # type: ignore[list-item]
    # ready tasks: (rank, order, key, function, arguments); the lowest rank first
    ready: list[tuple[Any, ...]] = [((0, a[1]), i, (i, "full"), run_condition, (*a, "full"))
                                    for i, a in enumerate(args)]
    heapq.heapify(ready)
    done: queue.Queue = queue.Queue()
    if n_jobs > 1 and _can_fork():
        _lightest_here(ready, done)
    workers = _Workers(n_jobs - 1, done, plugins) if n_jobs > 1 else None
    local = None
    if workers is not None:  # a thread only after the fork
        local = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ocbounce-run")
    bar = _progress.bar(n + len(work.ablation), show, "runs", "run")
    busy = [done.qsize(), 0]  # tasks running here, in the workers
    paths: dict[int, Path] = {}
    try:
        while ready or sum(busy):
            while ready and (busy[0] < 1 or (workers and busy[1] < n_jobs - 1)):
                here = busy[0] < 1
                _start_next(ready, done, local, workers, here=here)
                busy[0 if here else 1] += 1
            (i, kind), result, error, here = done.get()
            busy[0 if here else 1] -= 1
            if error is not None:
                raise error
            if kind == "figure":
                paths[i] = result
                continue
            bar.update(1)
            work.runs_done = _time.perf_counter()
            _record(i, kind, result, work, ready, args, ablation, figures)
    finally:
        bar.close()
        if local is not None:
            local.shutdown(wait=True, cancel_futures=True)
        if workers is not None:
            workers.close()
    work.figures = [paths[i] for i in sorted(paths)]
    return work


def _record(i: int, feedback: str, result: dict[str, Any], work: _Work, ready: list,
            args: Sequence[tuple], ablation: bool, figures: FigureTasks | None) -> None:
    """Keep a finished run; a full run makes its ablation ready (with the target it gave),
    the last one the figures."""
    log.info("condition g = %g m/s^2 (%s feedback): %s", args[i][1],
             feedback.replace("_", "-"), result.get("status", "done"))
    if feedback != "full":
        work.ablation[i] = result
        return
    work.full[i] = result
    n = len(args)
    if ablation:
        heapq.heappush(ready, ((2, args[i][1]), n + i, (i, "open_loop"), run_condition,
                               (*args[i], "open_loop", result["ablation_target"])))
    if figures is not None and all(r is not None for r in work.full):
        for j, (fn, fargs) in enumerate(figures(work.full)):
            heapq.heappush(ready, ((1, j), 2 * n + j, (j, "figure"), fn, fargs))


def _lightest_here(ready: list, done: Any) -> None:
    """Run the lightest ready run here, first: it loads the compiled kernels and the imports,
    which the workers forked next inherit."""
    light = max(ready)
    ready.remove(light)
    heapq.heapify(ready)
    _, _, key, fn, fargs = light
    done.put((key, fn(*fargs), None, True))


def _start_next(ready: list, done: Any, local: Any, workers: Any, here: bool) -> None:
    """Start the next ready task: in this process (in turn without a thread), in its thread
    when ``here``, else in a worker; its result goes to ``done``."""
    _, _, key, fn, fargs = heapq.heappop(ready)
    if local is None:
        done.put((key, fn(*fargs), None, True))
    elif here:
        fut = local.submit(fn, *fargs)
        fut.add_done_callback(lambda f, key=key: done.put(
            (key, None if f.exception() else f.result(), f.exception(), True)))
    else:
        workers.submit(key, fn, fargs)


def _figure_tasks(conds: Sequence[tuple[str, float]], form: Formulation, outdir: Path,
                  formats: Sequence[str]) -> FigureTasks:
    """The figures of a reproduction, each written by :func:`_draw_figure` into ``outdir``."""
    def tasks(full: list[dict[str, Any]]) -> list[tuple[Callable[..., Path], tuple]]:
        return [(_draw_figure, (name, conds, full, form.name, outdir, tuple(formats)))
                for name in F.reproduction_figure_names(conds, full)]

    return tasks


def _draw_figure(name: str, conds: Sequence[tuple[str, float]], runs: list[dict[str, Any]],
                formulation: str, outdir: Path, formats: Sequence[str]) -> Path:
    """Write the figure ``name`` of a reproduction (runs in a worker; see
    :func:`ocbounce.results.figures.write_reproduction_figure`)."""
    return F.write_reproduction_figure(name, conds, runs, get_formulation(formulation),
                                       outdir, formats)


class _Workers:
    """Worker processes that put ``(key, result, error, False)`` into ``done`` as each run
    ends."""

    def __init__(self, n_jobs: int, done: Any, plugins: Sequence[str] = ()) -> None:
        import multiprocessing as mp

        self.done = done
        self.pool: Any = None
        self.loky: Any = None
        if _can_fork():
            import gc

            gc.freeze()  # the collector then leaves the inherited objects (and pages) alone
            try:
                self.pool = mp.get_context("fork").Pool(n_jobs, initializer=_start_worker,
                                                        initargs=(tuple(plugins),))
            finally:
                gc.unfreeze()
        else:  # pragma: no cover - no fork: fresh interpreters
            from joblib.externals.loky import get_reusable_executor

            self.loky = get_reusable_executor(max_workers=n_jobs, initializer=_start_worker,
                                              initargs=(tuple(plugins),))

    def submit(self, key: Any, fn: Callable[..., Any], task: tuple) -> None:
        if self.pool is not None:
            self.pool.apply_async(fn, task,
                                  callback=lambda r: self.done.put((key, r, None, False)),
                                  error_callback=lambda e: self.done.put((key, None, e, False)))
            return
        fut = self.loky.submit(fn, *task)  # pragma: no cover - no fork

        def put(f: Any) -> None:  # pragma: no cover
            e = f.exception()
            self.done.put((key, None if e else f.result(), e, False))

        fut.add_done_callback(put)  # pragma: no cover

    def close(self) -> None:
        if self.pool is not None:
            self.pool.terminate()
            self.pool.join()


def pin_blas() -> None:
    """Worker initializer: BLAS and LAPACK on one thread for the worker's life (the runs are
    the parallel units; see :func:`ocbounce.numerics.discretize.one_blas_thread`)."""
    global _BLAS_LIMIT
    from threadpoolctl import threadpool_limits

    _BLAS_LIMIT = threadpool_limits(limits=1, user_api="blas")


_BLAS_LIMIT: Any = None


def _start_worker(plugins: Sequence[str]) -> None:
    """Worker initializer: :func:`pin_blas`, and the study's plug-in modules imported."""
    pin_blas()
    prepare(plugins)


def _can_fork() -> bool:
    """Workers are forked on Linux (elsewhere fork is unsafe or missing)."""
    import sys

    return sys.platform.startswith("linux")



BOOTSTRAP_KEY = 0x5EEDB007
"""The last entry of the spawn key of a condition's bootstrap seed (the condition's own key
before it): the intervals are seeded by the root seed, apart from the trial's streams."""


def _comparison_row(name: str, g: float, m: Mapping[str, float], form: Formulation
                    ) -> dict[str, Any]:
    """The model's measures of one condition beside the formulation's reference data."""
    row: dict[str, Any] = {"condition": name, "gravity": g}
    row.update({f"model_{k}": m[k] for k, _ in form.comparison if k in m})
    h = (form.reference or {}).get(name)
    if h:
        row.update({f"human_{k}": h[k] for k, _ in form.comparison if k in h})
        row.update({rel: m[k] / h[k] - 1 for k, rel in form.comparison
                    if rel is not None and k in h and k in m})
    return row


def _ablation_row(g: float, a: Mapping[str, float], r: Mapping[str, float]) -> dict[str, Any]:
    return {"gravity": g, "sd_he_mm": a["sd_he_mm"], "ac1": a["ac1"], "vhe_gain": a["vhe_gain"],
            "mean_period_ms": a["mean_period_ms"], "full_sd_he_mm": r["sd_he_mm"],
            "full_ac1": r["ac1"], "sd_he_increase_pct": 100 * (a["sd_he_mm"] / r["sd_he_mm"] - 1)}


def _tables(conds, runs, abl_runs, form: Formulation, outdir: Path) -> Reproduction:
    columns = summary_columns()
    rows, comp, abl = [], [], []
    for (name, g), r in zip(conds, runs, strict=True):
        m = r.get("metrics")
        rows.append({"gravity": g, **{c: np.nan if m is None else m[c] for c in columns[1:]}})
        if m is not None:
            comp.append(_comparison_row(name, g, m, form))
    for (_name, g), r, a in zip(conds, runs, abl_runs or [{}] * len(conds), strict=True):
        if "metrics" in a and "metrics" in r:
            abl.append(_ablation_row(g, a["metrics"], r["metrics"]))
    summary = pd.DataFrame(rows, columns=columns)
    comparison = pd.DataFrame(comp)
    ablation = pd.DataFrame(abl)
    write_csv(outdir / "summary.csv", summary)
    write_csv(outdir / "comparison.csv", comparison)
    if len(ablation):
        write_csv(outdir / "ablation.csv", ablation)
    checks, skipped = evaluate_targets(form.fidelity_targets, conds, summary, comparison,
                                       ablation)
    return Reproduction(summary=summary, comparison=comparison, ablation=ablation,
                        checks=checks, out=outdir, skipped=skipped)


def _worst(x: pd.Series) -> tuple[float, str]:
    """Largest value and its label (NaN, "none" when there is no data)."""
    x = x.dropna()
    return (float(x.max()), str(x.idxmax())) if len(x) else (float("nan"), "no data")


def _rel_to_reference(c: pd.DataFrame, measure: str) -> pd.Series | None:
    """model / reference - 1 per condition, or None without the reference column."""
    if f"human_{measure}" not in c or f"model_{measure}" not in c:
        return None
    return c[f"model_{measure}"] / c[f"human_{measure}"] - 1


def _in(x: Any, bounds: Sequence[float | None]) -> Any:
    lo, hi = bounds
    return (x >= lo if lo is not None else True) & (x <= hi if hi is not None else True)


def _check_reference(t: Mapping[str, Any], s: pd.DataFrame, c: pd.DataFrame
                     ) -> tuple[bool, str] | str:
    rel = _rel_to_reference(c, t["measure"])
    if rel is None:
        return f"no reference data for {t['measure']}"
    where = [n for n in t.get("conditions", ()) if n in c.index]
    if "conditions" in t:
        if not where:
            return f"none of {', '.join(t['conditions'])} was run"
        rel = rel.loc[where]
    d = rel.abs()
    w, at = _worst(d)
    ok = bool((d <= t["tolerance"]).all())
    fields = {"worst": 100 * w, "at": at, "trend": ""}
    if t.get("falls_with_gravity"):
        order = s.sort_values("gravity")[t["measure"]].to_numpy()
        falls = bool(np.all(np.diff(order) < 0)) if len(order) > 1 else True
        ok = ok and falls
        fields["trend"] = "rises" if falls else "does not rise monotonically"
    if "conditions" in t:
        fields["where"] = f"{t['conditions'][0]}-{t['conditions'][-1]}"
        default = "max |rel diff| at {where} {worst:.1f} % ({at}); {trend} as g falls" if \
            t.get("falls_with_gravity") else "max |rel diff| at {where} {worst:.1f} % ({at})"
    else:
        default = "max |rel diff| {worst:.1f} % ({at})"
    return ok, t.get("format", default).format(**fields)


def _check_relative(t: Mapping[str, Any], s: pd.DataFrame) -> tuple[bool, str]:
    rel = (s[t["measure"]] / s[t["to"]] - 1).abs()
    w, at = _worst(rel)
    return (bool((rel <= t["tolerance"]).all()),
            t.get("format", "max |rel diff| {worst:.1f} % ({at})").format(worst=100 * w, at=at))


def _check_abs_below(t: Mapping[str, Any], s: pd.DataFrame) -> tuple[bool, str]:
    x = s[t["measure"]].abs()
    w, at = _worst(x)
    label = t.get("label", t["measure"])
    return (bool((x < t["limit"]).all()),
            t.get("format", "max |{label}| {worst:.3f} ({at})").format(label=label, worst=w,
                                                                         at=at))


def _check_at_conditions(t: Mapping[str, Any], s: pd.DataFrame) -> tuple[bool, str] | str:
    bounds = t["bounds"]
    if not all(n in s.index for n in bounds):
        return f"needs the conditions {', '.join(bounds)}"
    x = {n: float(s.loc[n, t["measure"]]) for n in bounds}
    ok = all(bool(_in(x[n], b)) for n, b in bounds.items())
    label, unit = t.get("label", t["measure"]), metric_units().get(t["measure"], "")
    text = t.get("format") or f"{label} " + ", ".join(f"{n} {{{n}:.1f}} {unit}" for n in bounds)
    return ok, text.format(**x)


def _check_ratio(t: Mapping[str, Any], s: pd.DataFrame) -> tuple[bool, str] | str:
    a, b = t["conditions"]
    if not (a in s.index and b in s.index):
        return f"needs the conditions {a} and {b}"
    ratio = s.loc[a, t["measure"]] / s.loc[b, t["measure"]]
    label = t.get("label", t["measure"])
    text = t.get("format", "{label}({a})/{label}({b}) = {ratio:.2f}")
    return bool(_in(ratio, t["range"])), text.format(label=label, a=a, b=b, ratio=ratio)


def _check_ablation(t: Mapping[str, Any], ablation: pd.DataFrame) -> tuple[bool, str] | str:
    if not len(ablation):
        return "no ablation was run"
    x = ablation[t["measure"]]
    text = t.get("format", "{label} {min:.3g} to {max:.3g}")
    return (bool(_in(x, t["range"]).all()),
            text.format(label=t.get("label", t["measure"]), min=x.min(), max=x.max()))


_CHECKS: dict[str, Any] = {
    "reference": lambda t, s, c, a: _check_reference(t, s, c),
    "relative": lambda t, s, c, a: _check_relative(t, s),
    "abs_below": lambda t, s, c, a: _check_abs_below(t, s),
    "at_conditions": lambda t, s, c, a: _check_at_conditions(t, s),
    "ratio": lambda t, s, c, a: _check_ratio(t, s),
    "ablation": lambda t, s, c, a: _check_ablation(t, a),
}
"""The check of each kind of fidelity target: ``(target, summary, comparison, ablation)``."""


def evaluate_targets(targets: Mapping[str, Mapping[str, Any]], conds: Sequence[tuple[str, float]],
                     summary: pd.DataFrame, comparison: pd.DataFrame, ablation: pd.DataFrame
                     ) -> tuple[dict[str, tuple[bool, str]], dict[str, str]]:
    """Evaluate a formulation's declarative fidelity targets.

    Each target is ``{"text": ..., "kind": ..., "measure": metric, ...}``; the kinds:

    ``reference``
        ``|model / reference - 1| <= tolerance`` at every condition (or at ``conditions``);
        with ``falls_with_gravity``, the measure must also fall monotonically with gravity.
    ``relative``
        ``|measure / to - 1| <= tolerance`` at every condition (``to``: another metric).
    ``abs_below``
        ``|measure| < limit`` at every condition.
    ``at_conditions``
        ``bounds = {condition: (lo or None, hi or None)}``.
    ``ratio``
        ``measure(a) / measure(b)`` in ``range`` for ``conditions = (a, b)``.
    ``ablation``
        the open-loop ablation's ``measure`` (a column of ``ablation.csv``) in ``range``.

    An optional ``label`` names the measure and ``format`` the message.

    Returns
    -------
    (checks, skipped)
        ``name -> (met, measured)`` and ``name -> why it was not checked`` (no reference data,
        a condition not run, no ablation).
    """
    s = summary.set_index(pd.Index([c for c, _ in conds]))
    c = comparison.set_index("condition") if len(comparison) else comparison
    checks: dict[str, tuple[bool, str]] = {}
    skipped: dict[str, str] = {}
    for name, t in targets.items():
        kind = t.get("kind")
        needed = [t[k] for k in ("measure", "to") if k in t]
        missing = [m for m in needed if kind not in ("reference", "ablation")
                   and m not in s.columns]
        if missing:
            skipped[name] = f"the summary has no {', '.join(missing)}"
            continue
        if kind not in _CHECKS:
            raise ProblemError(f"fidelity_targets.{name}.kind", kind, "must be one of "
                               "reference, relative, abs_below, at_conditions, ratio, ablation")
        res = _CHECKS[kind](t, s, c, ablation)
        if isinstance(res, str):
            skipped[name] = res
        else:
            checks[name] = res
    return checks, skipped


def _report(rep: Reproduction, conds, form: Formulation, build_options, impacts, drop_first,
            seed, outdir: Path) -> None:
    steps = sum(r.get("steps", 0) for r in rep.runs)
    cpu = sum(r.get("wall_time", 0.0) for r in rep.runs)
    n_imp = sum(r.get("impacts", 0) for r in rep.runs)
    p = trial_problem(form, dict(build_options, gravity=conds[0][1]))
    text = form.report
    lines = [
        f"# {text.get('title', 'Reproduction of ' + form.name)}",
        "",
        f"{len(conds)} gravity condition(s) x {impacts} impacts (first {drop_first} dropped), "
        f"root seed {seed}.",
        "",
        "## Options that produced these numbers",
        "",
        "| option | value |",
        "|---|---|",
    ]
    for k, v in p.options.items():
        lines.append(f"| {k} | {v} |")
    for k, v in build_options.items():
        lines.append(f"| {k} (override) | {v} |")
    lines += ["| controller | lqg (dt = 2 ms, per-step cost rule, grid plans) |",
              "| re-plan rule | horizon_end, impact within 50 ms |", ""]
    heading = (text.get("comparison", "The model beside the reference data")
               if form.reference else "The model's measures (no reference data)")
    lines += [f"## {heading}", "",
              markdown_table(rep.comparison.round(4)) if len(rep.comparison) else "(no runs)", "",
              "## Summary (summary.csv)", "", markdown_table(rep.summary), ""]
    units = metric_units()
    lines += ["Units: " + ", ".join(f"{k} {u}" for k, u in units.items()) + ".", ""]
    if len(rep.ablation):
        lines += ["## Open-loop ablation (ablation.csv)", "",
                  "Constant desired impact state (the full model's mean impact height and the "
                  "steady-state velocity of Eq 6), V/HE forced to zero. "
                  + text.get("ablation", ""), "", markdown_table(rep.ablation), ""]
    targets = form.fidelity_targets
    rep.warnings = sampling_warnings(targets, rep.summary, impacts - drop_first)
    lines += _interval_lines(rep, conds)
    lines += _check_lines(rep, targets)
    lines += ["", "## Timings", "",
              f"{steps:,} simulated 2-ms steps, {n_imp:,} impacts; wall time {rep.wall_time:.1f}"
              f" s; in the workers {cpu:.1f} s: {steps / cpu if cpu else float('nan'):,.0f} "
              f"steps/s and {n_imp / cpu if cpu else float('nan'):,.0f} impacts/s per process.",
              "", "## Figures", ""]
    for f in rep.figures:
        lines.append(f"![{f.stem}]({f.name})")
    statuses = [f"{r['gravity']:g} ({r['feedback']}): {r['status']} {r['message']}"
                for r in rep.runs if r.get("status") != "completed"]
    if statuses:
        lines += ["", "## Runs that did not complete", ""] + [f"- {s}" for s in statuses]
    write_text(outdir / "report.md", "\n".join(lines) + "\n")
    _write_checks(rep, targets, outdir)


def _check_lines(rep: Reproduction, targets: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The report's table of the fidelity checks (met, not met, skipped)."""
    lines = ["## Fidelity checks", "", "| target | met | measured |", "|---|---|---|"]
    for k, (ok, msg) in rep.checks.items():
        target = targets.get(k, {}).get("text", k).replace("|", "\\|")
        met = ("yes" if ok else "NO") + (" (too few impacts)" if k in rep.warnings else "")
        lines.append(f"| {target} | {met} | {msg.replace('|', chr(92) + '|')} |")
    if not targets:
        lines.append("| (the formulation declares no fidelity targets) | | |")
    for k, why in rep.skipped.items():
        lines.append(f"| {targets[k].get('text', k).replace('|', chr(92) + '|')} | skipped | "
                     f"{why} |")
    if rep.warnings:
        lines += ["", "**Warning: too few impacts for some verdicts.** Rule: a verdict within "
                  "a relative tolerance needs the 95 % sampling half-width of the measure at "
                  "most half the tolerance (an SD of n impacts: 1.96/sqrt(2(n-1)); a mean: "
                  "1.96 CV/sqrt(n); see `ocbounce.studies.uncertainty`).", ""]
        lines += [f"- {targets[k].get('text', k)}: {w}" for k, w in rep.warnings.items()]
    return lines


def _interval_lines(rep: Reproduction, conds: Sequence[tuple[str, float]]) -> list[str]:
    """The report's table of the model's measures with their 95 % bootstrap intervals."""
    rows = [(c, r) for (c, _), r in zip(conds, rep.runs, strict=False) if "ci" in r]
    if not rows:
        return []
    measures = list(rows[0][1]["ci"])
    lines = ["## Uncertainty of the model's measures", "",
             "95 % percentile-bootstrap intervals over the impacts of each trial (2000 "
             "resamples, seeded by the root seed): the measure [low, high].", "",
             "| condition | " + " | ".join(measures) + " |",
             "|---|" + "---|" * len(measures)]
    for c, r in rows:
        cells = [f"{r['metrics'][m]:.4g} [{lo:.4g}, {hi:.4g}]" for m, (lo, hi) in
                 r["ci"].items()]
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    return lines + [""]


def _write_checks(rep: Reproduction, targets: Mapping[str, Mapping[str, Any]],
                  outdir: Path) -> None:
    """``checks.json``: every fidelity target, met or not or skipped (and why)."""
    checks = {k: {"met": ok, "measured": msg, "target": targets.get(k, {}).get("text", k)}
              for k, (ok, msg) in rep.checks.items()}
    checks.update({k: {"met": None, "skipped": why, "target": targets[k].get("text", k)}
                   for k, why in rep.skipped.items()})
    for k, w in rep.warnings.items():
        if k in checks:
            checks[k]["warning"] = w
    write_text(outdir / "checks.json", json.dumps(checks, indent=2))
