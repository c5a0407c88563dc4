"""Fitting the free noise parameters to the reference SDs of HE and T (Table 3).

:func:`fit_noise` fits ``n_vel`` (and optionally ``n_pos`` and the signal-dependent noise
``c``) by minimizing the discrepancy

.. math:: D(\\theta) = \\sum_{\\text{conditions}} \\left[\\log\\frac{SD\\,HE_{model}(\\theta)}
    {SD\\,HE_{human}}\\right]^2 + \\left[\\log\\frac{SD\\,T_{model}(\\theta)}{SD\\,T_{human}}
    \\right]^2

with common random numbers (one seed per fit, so ``D`` is deterministic in ``theta``), repeated
over several seeds for the uncertainty.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from ocbounce import progress as _progress
from ocbounce.errors import ProblemError
from ocbounce.statement.formulation import get_formulation
from ocbounce.studies.engines import check_jobs
from ocbounce.studies.reproduce import run_condition

__all__ = ["fit_noise", "FitResult", "discrepancy"]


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
    human, gravities = _targets(form, parameters, human, gravities)
    defaults = {p: form.parameter(p) for p in parameters}
    x0 = {p: (start or {}).get(p, defaults[p][0]) for p in parameters}
    check_jobs(n_jobs)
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
    return FitResult(table=_table(fits, parameters, defaults), fits=fits)


def _table(fits: pd.DataFrame, parameters: Sequence[str],
           defaults: Mapping[str, tuple[float, str]]) -> pd.DataFrame:
    """One row per parameter: the mean and SD of its fits across seeds, its Table 2 value."""
    return pd.DataFrame([{"parameter": p, "fitted_mean": fits[p].mean(),
                          "fitted_sd_across_seeds": fits[p].std(ddof=1) if len(fits) > 1
                          else float("nan"), "table2": defaults[p][0],
                          "unit": defaults[p][1]} for p in parameters])


def _targets(form: Any, parameters: Sequence[str], human: Mapping | None,
             gravities: Sequence[str] | None) -> tuple[Mapping, tuple[str, ...]]:
    """The target data and the conditions fitted, checked (with the parameters)."""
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
    return human, gravities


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
