r"""Fitting the model to a user's own recordings: a per-impact table in, parameters with
bootstrap confidence intervals and a goodness of fit out.

The data
--------
One row per impact, in the column format of ``Trial.impacts`` (``time``, ``height_error`` or
``apex``, optionally ``racket_velocity``, ``period``, and ``condition`` or ``gravity`` when the
file holds several conditions), or any other names mapped onto these with ``columns=``
(``{"impact_time": "t_imp", "apex": "peak"}``; ``impact_time`` is an alias of ``time``). With
only ``period`` (the interval since the previous impact), the impact times are its running
sum. A recorded ``apex`` becomes ``height_error = apex - target_apex`` with the formulation's
target apex (or ``target_apex=`` of the build options). A mapped column declares its unit
(``{"impact_time": "t_imp[ms]"}`` or ``units={"impact_time": "ms"}``; default SI), and every
condition's values are checked against the ball's physics before the fit
(:mod:`ocbounce.studies.impact_data`).

The measures
------------
Cycle ``k`` is the flight after impact ``k``: its height error :math:`HE_k`, its period
:math:`T_k = t_{k+1} - t_k`, the racket velocity at the next impact :math:`V_{k+1}` and the next
height error :math:`HE_{k+1}`. From these cycle rows (of the data, and of each simulation):
``sd_he_mm``, ``mean_period_ms``, ``sd_period_ms``, ``vhe_gain`` (slope of :math:`V_{k+1}` on
:math:`HE_k`, only with a ``racket_velocity`` column) and ``ac1`` (correlation of
:math:`HE_k` and :math:`HE_{k+1}`), per condition.

The objective
-------------
.. math:: J(\theta) = \frac{1}{n}\sum_{c}\sum_{m} w_m
    \left(\frac{s_{cm}(\theta) - d_{cm}}{\sigma_{cm}}\right)^2

over conditions :math:`c` and measures :math:`m` (:math:`n` terms): :math:`d_{cm}` the data's
measure, :math:`s_{cm}(\theta)` the model's (a simulation of ``impacts`` impacts, its first
``drop_first`` dropped), :math:`\sigma_{cm}` the bootstrap SD of :math:`d_{cm}` (the measures'
sampling errors put them on one scale) and :math:`w_m` the weights (default 1). Every
evaluation simulates with the same seeds (common random numbers), so :math:`J` is a
deterministic function of :math:`\theta`. The parameters (positive) are fitted in
:math:`\log\theta` by Nelder-Mead from ``start`` (default: the formulation's values).

The confidence intervals
------------------------
``bootstrap`` replicates, each with its own :class:`numpy.random.Generator` stream (spawned from
``seed``): the data's cycles resampled in moving blocks (block length
:math:`\lceil n^{1/3}\rceil` unless given, so serial dependence within a block is kept), and the
model simulated with a fresh seed (the model's own sampling error enters the interval too).
Each replicate is refitted: ``refit="linear"`` (default) minimizes the objective with the
simulated measures linearized around the estimate (their Jacobian in :math:`\log\theta` by
central differences, step ``fd_step``, with the fit's seeds) — one simulation per replicate;
``refit="full"`` re-runs Nelder-Mead from the estimate. The interval is the percentile interval
of the replicates' estimates.

The goodness of fit
-------------------
``gof_replicates`` data sets of the data's size simulated at the estimate score the data
against the model's own variability (:mod:`ocbounce.studies.fit_gof`); a p-value below
``alpha`` makes the fit a ``"misfit"``. ``max_time`` bounds the wall time (``"time_limit"``).
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from ocbounce import progress as _progress
from ocbounce.errors import ProblemError
from ocbounce.numerics.discretize import one_blas_thread
from ocbounce.simulation.driver import simulate
from ocbounce.statement.formulation import Formulation, get_formulation, trial_problem
from ocbounce.studies.fit_gof import GoodnessOfFit, check_gof_options, goodness_of_fit
from ocbounce.studies.impact_data import COLUMN_NAMES, UNITS, Cycles, cycles_of, read_impacts
from ocbounce.studies.reproduce import pin_blas

__all__ = ["MEASURES", "Cycles", "read_impacts", "cycles_of", "fit_data", "DataFit",
           "FITTABLE_ALIASES", "COLUMN_NAMES", "UNITS"]

log = logging.getLogger(__name__)

FITTABLE_ALIASES = {"c": "signal_noise"}
"""Short names of fittable parameters."""

IMPACTS_CAP = 20_000
"""The largest default of ``impacts``, and the largest goodness-of-fit replicate (a larger
data set's replicates are scaled, see :mod:`ocbounce.studies.fit_gof`)."""

GOF_STREAM = 1 << 20
"""Goodness-of-fit replicate ``r`` simulates with stream ``GOF_STREAM + r`` (the fit: stream
0, bootstrap replicate ``b``: ``b + 1``)."""


def _sd(x: NDArray) -> float:
    return float(np.std(x, ddof=1))


def _slope(x: NDArray, y: NDArray) -> float:
    xc = x - x.mean()
    den = float(np.dot(xc, xc))
    return float(np.dot(xc, y - y.mean()) / den) if den > 0 else float("nan")


def _corr(x: NDArray, y: NDArray) -> float:
    sx, sy = np.std(x), np.std(y)
    if not (sx > 0 and sy > 0):
        return float("nan")
    return float(np.mean((x - x.mean()) * (y - y.mean())) / (sx * sy))


MEASURES: Mapping[str, tuple[str, Callable[[Cycles], float]]] = {
    "sd_he_mm": ("mm", lambda c: 1e3 * _sd(c.he)),
    "mean_period_ms": ("ms", lambda c: 1e3 * float(np.mean(c.period))),
    "sd_period_ms": ("ms", lambda c: 1e3 * _sd(c.period)),
    "vhe_gain": ("1/s", lambda c: float("nan") if c.v_next is None
                 else _slope(c.he, c.v_next)),
    "ac1": ("1", lambda c: _corr(c.he, c.he_next)),
}
"""The summary measures of the objective: ``name -> (unit, function of the cycles)``."""


def _measure(cycles: Cycles, names: Sequence[str]) -> NDArray:
    return np.array([MEASURES[n][1](cycles) for n in names])


# --------------------------------------------------------------------------------------------
# The model's measures
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Model:
    """What a simulation of the measures needs (plain data, for worker processes)."""

    formulation: str
    gravities: tuple[float, ...]
    parameters: tuple[str, ...]
    measures: tuple[str, ...]
    impacts: int
    drop_first: int
    build: Mapping[str, Any]
    seed: int


def _simulate(model: _Model, log_theta: NDArray, stream: int,
              impacts: Sequence[int] | None = None) -> NDArray:
    """The measures (conditions x measures) at ``exp(log_theta)``, seeds of stream ``stream``
    (the same stream: common random numbers), ``impacts`` per condition (default
    ``model.impacts``); NaN for a run that did not complete."""
    values = dict(zip(model.parameters, np.exp(log_theta).tolist(), strict=True))
    out = np.full((len(model.gravities), len(model.measures)), np.nan)
    with one_blas_thread():
        for i, g in enumerate(model.gravities):
            seed = np.random.SeedSequence(model.seed, spawn_key=(stream, i))
            problem = trial_problem(model.formulation, {**dict(model.build), **values,
                                                        "gravity": g})
            tr = simulate(problem, impacts=model.impacts if impacts is None else impacts[i],
                          seed=seed, record_series=False, progress=False)
            if tr.status != "completed" or len(tr.impacts) < model.drop_first + 5:
                continue
            cyc = cycles_of(tr.impacts.iloc[model.drop_first:].reset_index(drop=True))
            out[i] = _measure(cyc, model.measures)
    return out


def _task(args: tuple) -> NDArray:
    return _simulate(*args)


class _OutOfTime(Exception):
    """The fit's wall-time limit passed; the argument names the stage."""


@dataclass(frozen=True)
class _Deadline:
    """``max_time`` seconds from ``start`` (``time.monotonic``, one clock for the forked
    workers too)."""

    max_time: float | None
    start: float = field(default_factory=time.monotonic)

    def check(self, stage: str) -> None:
        if self.max_time is not None and time.monotonic() - self.start > self.max_time:
            raise _OutOfTime(stage)


def _refit_task(args: tuple[_Fitter, NDArray, NDArray, int]) -> NDArray:
    """One replicate's full refit from the estimate (log parameters; NaN when it failed)."""
    fit, d, x, stream = args
    est = fit.run(d, x, stream=stream, bar=_progress.NoBar())
    return est.x if est.x is not None and est.status == "fitted" else np.full(x.size, np.nan)


class _Pool:
    """``map`` over simulations: here (one job) or in worker processes: forked on Linux (they
    inherit the compiled kernels loaded by the first simulation here), fresh interpreters
    elsewhere (they load the kernels from the disk cache)."""

    def __init__(self, n_jobs: int, start_method: str | None = None) -> None:
        self.pool = None
        if n_jobs > 1 and not mp.current_process().daemon:  # a daemon may have no children
            method = start_method or ("fork" if sys.platform.startswith("linux") else "spawn")
            self.pool = mp.get_context(method).Pool(n_jobs, initializer=pin_blas)

    def map(self, fn: Callable[[Any], NDArray], tasks: Sequence[Any], bar: Any,
            deadline: _Deadline | None = None, stage: str = "") -> list[NDArray]:
        """``[fn(t) for t in tasks]``; :class:`_OutOfTime` once ``deadline`` has passed."""
        check = deadline.check if deadline is not None else (lambda _: None)
        if self.pool is None:
            out = []
            for t in tasks:
                check(stage)
                out.append(fn(t))
                bar.update(1)
            return out
        results = []
        for r in self.pool.imap(fn, tasks):
            results.append(r)
            bar.update(1)
            check(stage)
        return results

    def close(self) -> None:
        if self.pool is not None:
            self.pool.terminate()
            self.pool.join()


# --------------------------------------------------------------------------------------------
# The fit
# --------------------------------------------------------------------------------------------


@dataclass
class DataFit:
    """The result of :func:`fit_data`.

    Attributes
    ----------
    table
        One row per parameter: ``parameter, estimate, ci_low, ci_high, start, unit``.
    measures
        One row per condition and measure: the data's value and bootstrap SD, the model's at
        the estimate, the weight, and against the goodness-of-fit replicates: their mean
        (``null_mean``) and SD (``null_sd``) of the measure and the data's standardized
        residual ``z``.
    bootstrap
        One row per replicate: its estimates (NaN for a replicate whose refit failed).
    objective
        ``J`` at the estimate.
    evaluations
        Objective evaluations of the fit.
    status, message
        ``"fitted"``; ``"misfit"`` (fitted, but the data lie outside the model's own data sets
        at the estimate: goodness-of-fit p-value below ``alpha``); ``"time_limit"`` (the
        wall-time limit ``max_time`` passed: the best estimate so far, intervals only if they
        were complete); ``"failed"`` (the model lost the ball at the estimate, the optimizer
        did not converge, ...); and why.
    settings
        What produced it (seeds, impacts, refit, block length, confidence, units, ...).
    gof
        The goodness of fit (:class:`~ocbounce.studies.fit_gof.GoodnessOfFit`; None when not
        run: ``gof_replicates=0``, or the fit did not succeed).
    """

    table: pd.DataFrame
    measures: pd.DataFrame
    bootstrap: pd.DataFrame
    objective: float
    evaluations: int
    status: str = "fitted"
    message: str = ""
    settings: dict[str, Any] = field(default_factory=dict)
    gof: GoodnessOfFit | None = None

    @property
    def success(self) -> bool:
        """True for a fit that passed its goodness-of-fit check (status ``"fitted"``)."""
        return self.status == "fitted"

    def __repr__(self) -> str:
        rows = ", ".join(f"{r.parameter}={r.estimate:.4g} [{r.ci_low:.4g}, {r.ci_high:.4g}]"
                         for r in self.table.itertuples())
        p = f", p={self.gof.p_value:.3g}" if self.gof is not None else ""
        return f"<DataFit {self.status}: {rows}; J={self.objective:.3g}{p}>"


def _check_int(name: str, v: Any, lo: int) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ProblemError(name, v, f"must be a whole number >= {lo}")
    return int(v)


def _parameters(form: Formulation, parameters: Sequence[str], start: Mapping[str, float] | None,
                build: Mapping[str, Any]
                ) -> tuple[tuple[str, ...], NDArray, list[str], list[float]]:
    """The fitted parameters' names, log start values, units and start values, checked
    (none of them also a fixed option in ``build``)."""
    if isinstance(parameters, str) or not len(parameters):
        raise ProblemError("parameters", parameters, "must be a non-empty list of names")
    names = tuple(FITTABLE_ALIASES.get(p, p) for p in parameters)
    if len(set(names)) != len(names):
        raise ProblemError("parameters", list(parameters), "name a parameter twice")
    clash = sorted(set(names) & set(build))
    if clash:
        raise ProblemError("build_options", clash, "are also fitted parameters")
    start = {FITTABLE_ALIASES.get(k, k): v for k, v in (start or {}).items()}
    unknown = sorted(set(start) - set(names))
    if unknown:
        raise ProblemError("start", unknown, "are not among the fitted parameters")
    x0, units, starts = [], [], []
    for p in names:
        value, unit = form.parameter(p)
        value = start.get(p, value)
        if isinstance(value, bool) or not (isinstance(value, (int, float, np.integer,
                                                              np.floating))
                                            and math.isfinite(value) and value > 0):
            raise ProblemError(f"start.{p}", value, "must be a finite number > 0 (the fit "
                               "works in log parameter)")
        x0.append(math.log(value))
        units.append(unit)
        starts.append(float(value))
    return names, np.array(x0), units, starts


def _weights(weights: Mapping[str, float] | None, measures: Sequence[str]) -> NDArray:
    w = {m: 1.0 for m in measures}
    for k, v in (weights or {}).items():
        if k not in w:
            raise ProblemError("weights", k, f"is not a fitted measure ({', '.join(measures)})")
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v)
                                       and v >= 0):
            raise ProblemError(f"weights.{k}", v, "must be a finite number >= 0")
        w[k] = float(v)
    return np.array([w[m] for m in measures])


def _block_rows(rng: np.random.Generator, n: int, block: int) -> NDArray:
    """Indices of a moving-block resample of ``n`` rows."""
    starts = rng.integers(0, n - block + 1, size=-(-n // block))
    return (starts[:, None] + np.arange(block)).ravel()[:n]


def fit_data(data: pd.DataFrame | str | Path | Mapping[str, tuple[float, Cycles]],
             parameters: Sequence[str] = ("n_vel",), *,
             formulation: str | Formulation = "ronsse2010",
             columns: Mapping[str, str] | None = None, gravity: Any = None,
             measures: Sequence[str] | None = None, weights: Mapping[str, float] | None = None,
             start: Mapping[str, float] | None = None, impacts: int | None = None,
             drop_first: int = 6, bootstrap: int = 200, block: int | None = None,
             confidence: float = 0.95, refit: str = "linear", fd_step: float = 0.1,
             seed: int = 0, n_jobs: int | None = 1, progress: bool | None = None,
             maxiter: int | None = None, build_options: Mapping[str, Any] | None = None,
             units: Mapping[str, str] | None = None, gof_replicates: int = 199,
             alpha: float = 0.01, max_time: float | None = None) -> DataFit:
    """Fit model parameters to a user's per-impact recordings (see the module docstring).

    Parameters
    ----------
    data
        A per-impact table (DataFrame or CSV/Parquet path; see :func:`read_impacts`) or the
        result of :func:`read_impacts`.
    parameters
        Positive parameters of the formulation's ``build`` to fit, e.g. ``("n_vel", "n_pos",
        "c")`` (``c`` = ``signal_noise``) or cost weights (``w_energy``,
        ``w_rest_coefficient``, ...).
    formulation
        The model (a name or a :class:`~ocbounce.statement.formulation.Formulation`).
    columns, units, gravity
        Column mapping (a column may carry its unit, ``{"impact_time": "t[ms]"}``), units
        (``{"apex": "cm"}``; default SI) and the recording's gravity (:func:`read_impacts`).
    measures, weights
        Measures of the objective (:data:`MEASURES`; default all of them, ``vhe_gain`` only
        with a racket velocity column) and ``{measure: w_m}`` (default 1).
    start
        Start values (default: the formulation's).
    impacts
        Impacts per simulated condition (default: twice the data's cycles plus
        ``drop_first``, at least 200, at most :data:`IMPACTS_CAP`).
    drop_first, bootstrap
        Simulated impacts discarded at the start (the paper: 6); replicates for the intervals
        and the objective's scales (at least 2).
    block, confidence
        Block length of the moving-block resample (default ``ceil(n^(1/3))``), level of the
        percentile intervals.
    refit, fd_step
        ``"linear"`` or ``"full"`` (see the module docstring); step in log parameter of the
        Jacobian (``refit="linear"``).
    seed
        Root seed: the fit's simulations use its stream 0, replicate ``b`` its streams
        ``b + 1`` (model) and a Generator spawned from it (resampling).
    n_jobs, progress, maxiter
        Processes for the simulations of the Jacobian and the replicates; progress bars
        (default: when stderr is a terminal); Nelder-Mead iterations (default ``60 *
        len(parameters)``).
    build_options
        Further fixed options of the formulation's ``build``.
    gof_replicates, alpha
        Data sets simulated at the estimate for the goodness of fit (at least ``1 / alpha``;
        0: no check; see :mod:`ocbounce.studies.fit_gof`) and its level: a p-value below it
        makes the fit a ``"misfit"``.
    max_time
        Wall-time limit (s), checked between simulations (past it: status ``"time_limit"``).

    Returns
    -------
    DataFit

    Raises
    ------
    DataError
        Data the model cannot have produced in their declared units (:func:`read_impacts`).
    ProblemError
        Bad data (named column and row), parameters, options.
    """
    form = get_formulation(formulation)
    build = dict(build_options or {})
    deadline = _Deadline(_check_time(max_time))
    conds = data if isinstance(data, Mapping) else read_impacts(
        data, columns, units=units, formulation=form, gravity=gravity,
        target_apex=build.get("target_apex"))
    names, x0, punits, starts = _parameters(form, parameters, start, build)
    measures = _measure_names(measures, conds)
    o = _FitSettings.checked(conds, len(names), drop_first=drop_first, bootstrap=bootstrap,
                             impacts=impacts, confidence=confidence, refit=refit,
                             fd_step=fd_step, seed=seed, n_jobs=n_jobs, maxiter=maxiter,
                             gof=(gof_replicates, alpha), max_time=deadline.max_time)
    f = _Frame(names, starts, punits, conds, measures, _weights(weights, measures), o, {
        "formulation": form.name, "parameters": list(names), "measures": list(measures),
        **o.record(None), "conditions": {k: len(c) for k, (_, c) in conds.items()},
        "build_options": build, "columns": dict(columns or {}), "units": dict(units or {})})
    log.info("fitting %s of %s to %d condition(s) (%s) on %s", ", ".join(names), form.name,
             len(conds), ", ".join(conds), ", ".join(measures))
    try:
        d, d_boot, f.settings["block"] = _resampled_measures(conds, measures, o.bootstrap, block,
                                                             o.seed, deadline)
    except _OutOfTime as e:
        log.info("fit time_limit before the first simulation: %s", e)
        return f.late(str(e))
    model = _Model(form.name, tuple(float(g) for g, _ in conds.values()), names, measures,
                   o.impacts, o.drop_first, build, o.seed)
    return _estimate(f, model, d, d_boot, x0, _progress.wanted(progress), deadline)


def _estimate(f: _Frame, model: _Model, d: NDArray, d_boot: NDArray, x0: NDArray, show: bool,
              deadline: _Deadline) -> DataFit:
    """The estimate of ``model``'s parameters from the measures ``d`` (their bootstrap
    replicates ``d_boot``), its goodness of fit and its bootstrap intervals."""
    o = f.o
    sigma = _sigmas(d, d_boot, f.conds, f.measures)
    fit = _Fitter(model, d, sigma, f.w, x0, o.maxiter, show, deadline)
    est = fit.run()
    log.info("estimate after %d evaluations: %s (objective %.6g)", fit.evaluations,
             est.status, est.fun)
    gof, boot = _after_fit(fit, est, f.conds, d_boot, o)
    out = f.result(d, sigma, est, boot, gof, fit.evaluations)
    log.info("fit %s%s", out.status, f": {out.message}" if out.message else "")
    return out


@dataclass(frozen=True)
class _Frame:
    """What every outcome of a fit reports beside its estimate."""

    names: tuple[str, ...]
    starts: Sequence[float]
    punits: Sequence[str]
    conds: Mapping[str, tuple[float, Cycles]]
    measures: tuple[str, ...]
    w: NDArray
    o: _FitSettings
    settings: dict[str, Any]

    def late(self, stage: str) -> DataFit:
        """The :class:`DataFit` of a fit that ran out of time before it began."""
        nan = np.full((len(self.conds), len(self.measures)), np.nan)
        return self.result(nan, nan, _Estimate(None, float("nan"), None, "time_limit",
                                               _late(self.o, stage)), None, None, 0)

    def result(self, d: NDArray, sigma: NDArray, est: _Estimate, boot: NDArray | None,
               gof: GoodnessOfFit | None, evaluations: int) -> DataFit:
        """The :class:`DataFit` of the estimate ``est`` (``boot=None``: no replicates)."""
        if boot is None:
            boot = np.full((self.o.bootstrap, len(self.names)), np.nan)
        return DataFit(
            table=_parameter_table(self.names, est, boot, self.o.confidence, self.starts,
                                   self.punits),
            measures=_measure_table(self.conds, self.measures, d, sigma, est, self.w, gof),
            bootstrap=pd.DataFrame(np.exp(boot), columns=list(self.names)),
            objective=est.fun, evaluations=evaluations, status=est.status,
            message=est.message, settings=self.settings, gof=gof)


def _check_time(max_time: Any) -> float | None:
    if max_time is None:
        return None
    if isinstance(max_time, bool) or not (isinstance(max_time, (int, float))
                                          and 0 < max_time < math.inf):
        raise ProblemError("max_time", max_time, "must be a number of seconds > 0 (or None)")
    return float(max_time)


def _late(o: _FitSettings, stage: str) -> str:
    return (f"wall-time limit of {o.max_time:g} s reached during {stage}; raise max_time, or "
            "lower impacts, bootstrap or gof_replicates")


def _after_fit(fit: _Fitter, est: _Estimate, conds: Mapping[str, tuple[float, Cycles]],
               d_boot: NDArray, o: _FitSettings) -> tuple[GoodnessOfFit | None, NDArray]:
    """The goodness of fit and the bootstrap estimates (log parameters; NaN rows for
    replicates not refitted) of a fit; ``est``'s status and message updated (a misfit, the
    time limit, replicates that could not be refitted)."""
    boot = np.full((o.bootstrap, len(fit.model.parameters)), np.nan)
    gof = None
    if est.status != "fitted":
        return gof, boot
    pool = _Pool(min(o.n_jobs, max(o.bootstrap, o.gof_replicates)))
    try:
        gof = _goodness(fit, est, conds, o, pool)
        boot = _bootstrap(fit, est.x, d_boot, o.refit, o.fd_step, pool)
    except _OutOfTime as e:
        est.status, est.message = "time_limit", _late(o, str(e))
        return gof, boot
    finally:
        pool.close()
    notes = []
    if gof is not None and not gof.passed:
        est.status = "misfit"
        notes.append("the data lie outside the model's own data sets at the estimate: "
                     + gof.verdict(list(conds), fit.model.measures))
    elif gof is not None and not gof.null.size:
        notes.append("no goodness-of-fit replicate completed at the estimate")
    n_bad = int((~np.isfinite(boot).all(axis=1)).sum())
    if n_bad:
        notes.append(f"{n_bad} of {o.bootstrap} replicates could not be refitted")
    est.message = "; ".join(notes)
    return gof, boot


def _goodness(fit: _Fitter, est: _Estimate, conds: Mapping[str, tuple[float, Cycles]],
              o: _FitSettings, pool: _Pool) -> GoodnessOfFit | None:
    """The goodness of fit at the estimate (None for ``gof_replicates=0``): replicate ``r``
    simulated with stream ``GOF_STREAM + r``, as many impacts per condition as the data
    (at most :data:`IMPACTS_CAP`, then scaled)."""
    if o.gof_replicates == 0:
        return None
    n = np.array([len(c) for _, c in conds.values()])
    m = np.minimum(n, IMPACTS_CAP)
    sizes = tuple(int(k) + 1 + o.drop_first for k in m)
    tasks = [(fit.model, est.x, GOF_STREAM + r, sizes) for r in range(o.gof_replicates)]
    bar = _progress.bar(len(tasks), fit.show, "goodness of fit", "simulation")
    try:
        sims = np.array(pool.map(_task, tasks, bar, fit.deadline, "the goodness of fit"))
    finally:
        bar.close()
    scale = np.sqrt(m / n) if np.any(m < n) else None
    return goodness_of_fit(fit.objective, fit.d, sims, o.alpha, scale)


@dataclass(frozen=True)
class _FitSettings:
    """The checked numeric settings of :func:`fit_data`."""

    drop_first: int
    bootstrap: int
    impacts: int
    confidence: float
    refit: str
    fd_step: float
    seed: int
    n_jobs: int
    maxiter: int
    gof_replicates: int
    alpha: float
    max_time: float | None

    @classmethod
    def checked(cls, conds: Mapping[str, tuple[float, Cycles]], n_parameters: int, *,
                drop_first: Any, bootstrap: Any, impacts: Any, confidence: Any, refit: Any,
                fd_step: Any, seed: Any, n_jobs: Any, maxiter: Any, gof: tuple[Any, Any],
                max_time: float | None) -> _FitSettings:
        """The settings, each checked (and the defaults of ``impacts``, ``n_jobs`` and
        ``maxiter`` filled in); ``gof = (gof_replicates, alpha)``."""
        drop_first = _check_int("drop_first", drop_first, 0)
        bootstrap = _check_int("bootstrap", bootstrap, 2)
        n_max = max(len(c) for _, c in conds.values())
        impacts = _check_int("impacts", impacts, drop_first + 5) if impacts is not None else max(
            200, min(2 * n_max + drop_first, IMPACTS_CAP))
        _check_options(confidence, refit, fd_step)
        gof_replicates, alpha = check_gof_options(*gof)
        return cls(drop_first=drop_first, bootstrap=bootstrap, impacts=impacts,
                   confidence=confidence, refit=refit, fd_step=fd_step,
                   seed=_check_int("seed", seed, 0),
                   n_jobs=_check_int("n_jobs", n_jobs, 1) if n_jobs is not None else 2,
                   maxiter=_check_int("maxiter", maxiter, 1) if maxiter is not None
                   else 60 * n_parameters, gof_replicates=gof_replicates, alpha=alpha,
                   max_time=max_time)

    def record(self, block: Any) -> dict[str, Any]:
        """The settings as the fit's ``settings`` records them (with the ``block`` length)."""
        return {"impacts": self.impacts, "drop_first": self.drop_first,
                "bootstrap": self.bootstrap, "block": block, "confidence": self.confidence,
                "refit": self.refit, "fd_step": self.fd_step, "seed": self.seed,
                "gof_replicates": self.gof_replicates, "alpha": self.alpha,
                "max_time": self.max_time}


def _measure_table(conds: Mapping[str, tuple[float, Cycles]], measures: Sequence[str],
                   d: NDArray, sigma: NDArray, est: Any, w: NDArray,
                   gof: GoodnessOfFit | None) -> pd.DataFrame:
    """One row per condition and measure: the data, their bootstrap SD, the model at the
    estimate, the weight, the goodness-of-fit replicates' mean and SD and the data's z."""
    nan = np.full_like(d, np.nan)
    at_est = est.s if est.s is not None else nan
    mu, sd, z = (gof.null_mean, gof.null_sd, gof.z) if gof is not None else (nan, nan, nan)
    return pd.DataFrame([
        {"condition": k, "gravity": g, "measure": m, "unit": MEASURES[m][0], "data": d[i, j],
         "data_bootstrap_sd": sigma[i, j], "model": at_est[i, j], "weight": w[j],
         "null_mean": mu[i, j], "null_sd": sd[i, j], "z": z[i, j]}
        for i, (k, (g, _)) in enumerate(conds.items()) for j, m in enumerate(measures)])


def _measure_names(measures: Sequence[str] | None, conds: Mapping[str, tuple[float, Cycles]]
                   ) -> tuple[str, ...]:
    """The objective's measures: as given (checked) or every one the data allow."""
    has_v = all(c.v_next is not None for _, c in conds.values())
    if isinstance(measures, str):
        raise ProblemError("measures", measures, "must be a list of measure names")
    out = tuple(measures or [m for m in MEASURES if has_v or m != "vhe_gain"])
    for m in out:
        if m not in MEASURES:
            raise ProblemError("measures", m, f"must be among {', '.join(MEASURES)}")
        if m == "vhe_gain" and not has_v:
            raise ProblemError("measures", m, "needs a racket_velocity column in the data")
    if len(set(out)) != len(out):
        raise ProblemError("measures", list(out), "name a measure twice")
    return out


def _check_options(confidence: Any, refit: Any, fd_step: Any) -> None:
    if isinstance(confidence, bool) or not (isinstance(confidence, float)
                                            and 0 < confidence < 1):
        raise ProblemError("confidence", confidence, "must be a number between 0 and 1")
    if refit not in ("linear", "full"):
        raise ProblemError("refit", refit, "must be 'linear' or 'full'")
    if isinstance(fd_step, bool) or not (isinstance(fd_step, float) and 0 < fd_step < 1):
        raise ProblemError("fd_step", fd_step, "must be a step in log parameter in (0, 1)")


def _resampled_measures(conds: Mapping[str, tuple[float, Cycles]], measures: Sequence[str],
                        bootstrap: int, block: int | None, seed: int, deadline: _Deadline
                        ) -> tuple[NDArray, NDArray, dict[str, int]]:
    """The data's measures (conditions x measures), those of ``bootstrap`` moving-block
    resamples (replicate ``b`` with the Generator of ``SeedSequence(seed).spawn(...)[b + 1]``)
    and the block length per condition."""
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(bootstrap + 1)]
    d = np.array([_measure(c, measures) for _, c in conds.values()])
    blocks = {k: _block_len(block, len(c)) for k, (_, c) in conds.items()}
    d_boot = np.empty((bootstrap, *d.shape))
    for b in range(bootstrap):
        deadline.check("the data's bootstrap resamples")
        d_boot[b] = [_measure(c.take(_block_rows(rngs[b + 1], len(c), blocks[k])), measures)
                     for k, (_, c) in conds.items()]
    return d, d_boot, blocks


def _parameter_table(names: Sequence[str], est: _Estimate, boot: NDArray, confidence: float,
                     starts: Sequence[float], units: Sequence[str]) -> pd.DataFrame:
    """Estimate and percentile interval of each parameter."""
    alpha = (1 - confidence) / 2
    rows = []
    for i, p in enumerate(names):
        ok = boot[:, i][np.isfinite(boot[:, i])]
        lo, hi = (np.exp(np.quantile(ok, [alpha, 1 - alpha])) if ok.size >= 2
                  else (float("nan"), float("nan")))
        rows.append({"parameter": p, "estimate": float(np.exp(est.x[i]))
                     if est.x is not None else float("nan"), "ci_low": float(lo),
                     "ci_high": float(hi), "start": starts[i], "unit": units[i]})
    return pd.DataFrame(rows)


def _block_len(block: int | None, n: int) -> int:
    if block is None:
        return max(1, math.ceil(n ** (1 / 3)))
    return min(_check_int("block", block, 1), n)


def _sigmas(d: NDArray, d_boot: NDArray, conds: Mapping[str, Any], measures: Sequence[str]
            ) -> NDArray:
    """Bootstrap SD of each data measure (conditions x measures); where it is not positive
    the measure cannot be scaled and the fit is refused by name."""
    sigma = np.nanstd(d_boot, axis=0, ddof=1)
    bad = ~(np.isfinite(sigma) & (sigma > 0)) | ~np.isfinite(d)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise ProblemError(f"data[{list(conds)[i]}].{measures[j]}", float(d[i, j]),
                           "has no finite value with a positive bootstrap SD",
                           "leave this measure out with measures=[...]")
    return sigma


@dataclass
class _Estimate:
    x: NDArray | None
    fun: float
    s: NDArray | None
    status: str
    message: str


class _Fitter:
    """The objective of one data set and its minimization."""

    PENALTY = 1e6

    def __init__(self, model: _Model, d: NDArray, sigma: NDArray, w: NDArray, x0: NDArray,
                 maxiter: int, show: bool, deadline: _Deadline | None = None) -> None:
        self.model, self.d, self.sigma, self.w, self.x0 = model, d, sigma, w, x0
        self.maxiter, self.show = maxiter, show
        self.deadline = deadline or _Deadline(None)
        self.evaluations = 0

    def objective(self, s: NDArray, d: NDArray) -> float:
        if not np.all(np.isfinite(s)):
            return self.PENALTY
        return float(np.mean(self.w * ((s - d) / self.sigma) ** 2))

    def run(self, d: NDArray | None = None, x0: NDArray | None = None, stream: int = 0,
            bar: Any = None) -> _Estimate:
        from scipy.optimize import minimize

        d = self.d if d is None else d
        x0 = self.x0 if x0 is None else x0
        own = bar is None
        bar = _progress.bar(None, self.show, "fit", "evaluation") if own else bar
        cache: dict[bytes, NDArray] = {}
        best: list[Any] = [math.inf, None]  # the lowest J so far and its x

        def J(x: NDArray) -> float:
            self.deadline.check("the fit")
            s = _simulate(self.model, x, stream)
            cache[np.asarray(x).tobytes()] = s
            self.evaluations += 1
            if own:
                bar.update(1)
            j = self.objective(s, d)
            if j < best[0]:
                best[:] = [j, np.array(x)]
            return j

        simplex = x0 + np.vstack([np.zeros(x0.size), 0.3 * np.eye(x0.size)])
        try:
            res = minimize(J, x0, method="Nelder-Mead",
                           options={"initial_simplex": simplex, "xatol": 1e-3, "fatol": 1e-4,
                                    "maxiter": self.maxiter})
        except _OutOfTime as e:
            x = best[1] if best[0] < self.PENALTY else None
            return _Estimate(x, float(best[0]) if x is not None else float("nan"),
                             None if x is None else cache[x.tobytes()], "time_limit",
                             f"wall-time limit reached during {e}: the best of "
                             f"{self.evaluations} evaluations; raise max_time, or lower "
                             "impacts")
        finally:
            if own:
                bar.close()
        s = cache.get(np.asarray(res.x).tobytes())
        if s is None:
            s = _simulate(self.model, res.x, stream)
        if res.fun >= self.PENALTY:
            return _Estimate(None, float(res.fun), None, "failed",
                             "the model did not complete a trial at any parameter tried")
        status = "fitted" if res.success else "failed"
        return _Estimate(res.x, float(res.fun), s, status,
                         "" if res.success else f"Nelder-Mead: {res.message}")


def _bootstrap(fit: _Fitter, x: NDArray, d_boot: NDArray, refit: str, fd_step: float,
               pool: _Pool) -> NDArray:
    """The replicates' estimates (replicates x parameters, in log parameter)."""
    B, k = len(d_boot), x.size
    if refit == "full":
        return _full_refits(fit, x, d_boot, pool)
    bar = _progress.bar(2 * k + B, fit.show, "bootstrap", "simulation")
    try:
        steps = [x + fd_step * e for e in np.eye(k)] + [x - fd_step * e for e in np.eye(k)]
        tasks = [(fit.model, xs, 0) for xs in steps] + [(fit.model, x, b + 1)
                                                        for b in range(B)]
        sims = pool.map(_task, tasks, bar, fit.deadline, "the bootstrap")
    finally:
        bar.close()
    jac = np.stack([(sims[i] - sims[k + i]) / (2 * fd_step) for i in range(k)], axis=-1)
    out = np.full((B, k), np.nan)
    scale = np.sqrt(fit.w)[None, :] / fit.sigma  # conditions x measures
    A = (jac * scale[..., None]).reshape(-1, k)
    if not np.all(np.isfinite(A)):
        return out
    for b in range(B):
        r = ((d_boot[b] - sims[2 * k + b]) * scale).ravel()
        if not np.all(np.isfinite(r)):
            continue
        delta, *_ = np.linalg.lstsq(A, r, rcond=None)
        out[b] = x + np.clip(delta, -math.log(10), math.log(10))
    return out


def _full_refits(fit: _Fitter, x: NDArray, d_boot: NDArray, pool: _Pool) -> NDArray:
    bar = _progress.bar(len(d_boot), fit.show, "bootstrap", "refit")
    try:
        tasks = [(fit, d_boot[b], x, b + 1) for b in range(len(d_boot))]
        return np.array(pool.map(_refit_task, tasks, bar, fit.deadline, "the bootstrap"))
    finally:
        bar.close()
