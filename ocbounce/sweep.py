"""Parameter sweeps and Monte-Carlo studies of the simulation, and fitting to the human data.

A sweep is a design over formulation parameters (a grid or random samples) x gravities x
seeds. Every run is plain data (formulation name, parameters, gravity, seed), so workers
rebuild the CasADi objects themselves; the engine is local processes (joblib/loky) by default
or a dask.distributed cluster (``scheduler=ADDRESS``). Results stream to ``runs.csv`` as they
finish, one row per run, keyed by a stable run id: an interrupted sweep resumes without redoing
or losing finished runs. Seeds: run ``i`` of the enumeration uses
``SeedSequence(seed).spawn(n_runs)[i]`` (the enumeration is deterministic, so a resumed run gets
the same seed).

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
import itertools
import json
import math
import time as _time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .errors import ProblemError
from .formulation import load_formulation

__all__ = ["SweepSpec", "load_spec", "runs_of", "sweep", "to_xarray", "fit_noise",
           "FitResult"]

METRICS = ["mean_he_mm", "sd_he_mm", "mean_period_ms", "sd_period_ms", "vhe_gain",
           "vhe_gain_eq13", "ac1", "ra_cm", "ap_pct"]


@dataclass(frozen=True)
class SweepSpec:
    """A sweep design.

    Parameters
    ----------
    parameters
        ``name -> list of values`` (grid design) or ``name -> {"uniform": [lo, hi]}`` /
        ``{"loguniform": [lo, hi]}`` (random design).
    design
        ``"grid"`` (every combination) or ``"random"`` (``samples`` draws).
    samples
        Number of random parameter sets.
    gravities
        Gravity conditions (names ``g1``..``g7`` or m/s^2).
    replicates
        Seeds per parameter set and gravity.
    impacts, drop_first
        Simulation length and the impacts discarded.
    seed
        Root seed of the sweep.
    formulation
        Module of the ``formulations`` package.
    build_options
        Fixed options of the formulation's ``build`` (readings, other parameters).
    feedback
        ``"full"`` or ``"open_loop"``.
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
        if not self.parameters:
            raise ProblemError("parameters", self.parameters, "must name at least one")
        for k, v in self.parameters.items():
            if self.design == "grid" and not (isinstance(v, (list, tuple)) and len(v)):
                raise ProblemError(f"parameters.{k}", v, "must be a non-empty list (grid)")
            if self.design == "random" and not (isinstance(v, Mapping) and len(v) == 1
                                                and next(iter(v)) in ("uniform", "loguniform")):
                raise ProblemError(f"parameters.{k}", v,
                                   'must be {"uniform": [lo, hi]} or {"loguniform": [lo, hi]}')
        if self.replicates < 1 or self.impacts <= self.drop_first + 3:
            raise ProblemError("replicates/impacts", (self.replicates, self.impacts),
                               "need >= 1 replicate and impacts > drop_first + 3")


def load_spec(path: str | Path) -> SweepSpec:
    """Read a sweep design from a TOML file (the fields of :class:`SweepSpec`; parameters in a
    ``[parameters]`` table, fixed build options in ``[build_options]``)."""
    try:
        import tomllib
    except ImportError:  # pragma: no cover - Python 3.10
        import tomli as tomllib
    with open(path, "rb") as f:
        data = tomllib.load(f)
    unknown = set(data) - {f for f in SweepSpec.__dataclass_fields__}
    if unknown:
        raise ProblemError("sweep config", sorted(unknown), "are not fields of a sweep",
                           f"fields: {', '.join(SweepSpec.__dataclass_fields__)}")
    return SweepSpec(**data)


def _run_id(params: Mapping[str, float], gravity: float, replicate: int) -> str:
    key = json.dumps({"p": {k: float(v) for k, v in sorted(params.items())},
                      "g": float(gravity), "r": int(replicate)}, sort_keys=True)
    return hashlib.sha1(key.encode()).hexdigest()[:16]


def runs_of(spec: SweepSpec) -> list[dict[str, Any]]:
    """The runs of a design, in a deterministic order, each with its seed's spawn key."""
    form = load_formulation(spec.formulation)
    gravities = [form.gravity_value(g) if hasattr(form, "gravity_value") else float(g)
                 for g in spec.gravities]
    names = list(spec.parameters)
    if spec.design == "grid":
        sets = [dict(zip(names, combo, strict=True))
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
    runs = []
    for params in sets:
        for g in gravities:
            for r in range(spec.replicates):
                runs.append({"run_id": _run_id(params, g, r), "params": params,
                             "gravity": g, "replicate": r})
    children = np.random.SeedSequence(spec.seed).spawn(len(runs))
    for run, ch in zip(runs, children, strict=True):
        run["spawn_key"] = list(ch.spawn_key)
    return runs


def _execute(spec_data: Mapping[str, Any], run: Mapping[str, Any]) -> dict[str, Any]:
    """One run (in a worker): simulate and reduce to the paper's measures."""
    from .reproduce import run_condition

    t0 = _time.perf_counter()
    opts = {**dict(spec_data["build_options"]), **dict(run["params"])}
    try:
        res = run_condition(spec_data["formulation"], run["gravity"], spec_data["impacts"],
                            spec_data["seed"], run["spawn_key"], opts,
                            spec_data["drop_first"], spec_data["feedback"])
        status, message, m = res["status"], res["message"], res.get("metrics", {})
    except Exception as e:  # a bad parameter set is a row with its reason, not a crash
        status, message, m = "error", f"{type(e).__name__}: {e}", {}
    row = {"run_id": run["run_id"], "gravity": run["gravity"], "replicate": run["replicate"],
           **{f"param_{k}": v for k, v in run["params"].items()}, "status": status,
           "message": message, "wall_time": _time.perf_counter() - t0}
    row.update({k: m.get(k, float("nan")) for k in METRICS})
    return row


def _done(path: Path) -> set[str]:
    if not path.is_file():
        return set()
    try:
        return set(pd.read_csv(path, usecols=["run_id"])["run_id"].astype(str))
    except (ValueError, pd.errors.EmptyDataError):
        return set()


def sweep(spec: SweepSpec, out: str | Path, *, scheduler: str | Any | None = None,
          n_jobs: int | None = None, progress: bool | None = None,
          report: bool = True) -> pd.DataFrame:
    """Run a sweep, streaming one row per finished run to ``out/runs.csv``.

    Parameters
    ----------
    spec
        The design.
    out
        Output folder; an existing ``runs.csv`` there is resumed (finished runs are skipped).
    scheduler
        ``None``: local processes (joblib/loky); an address (``"tcp://host:8786"``) or a
        :class:`distributed.Client`: the runs go to that dask.distributed cluster.
    n_jobs
        Local worker processes (default: the number of cores).
    progress
        Progress bar (default: when stderr is a terminal).
    report
        Write ``report.md`` and figures (metric against each parameter, per gravity).

    Returns
    -------
    pandas.DataFrame
        Every finished run (this call's and earlier ones').
    """
    outdir = Path(out)
    outdir.mkdir(parents=True, exist_ok=True)
    (outdir / "spec.json").write_text(json.dumps(asdict(spec), indent=2, default=list))
    path = outdir / "runs.csv"
    runs = runs_of(spec)
    done = _done(path)
    todo = [r for r in runs if r["run_id"] not in done]
    spec_data = {"formulation": spec.formulation, "impacts": spec.impacts,
                 "drop_first": spec.drop_first, "feedback": spec.feedback, "seed": spec.seed,
                 "build_options": dict(spec.build_options)}
    from .reproduce import _tty

    show = progress if progress is not None else _tty()
    bar = None
    if show:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(runs), initial=len(runs) - len(todo), desc="sweep", unit="run")
    columns = None
    if path.is_file() and done:
        columns = list(pd.read_csv(path, nrows=0).columns)
    for row in _engine(todo, spec_data, scheduler, n_jobs):
        new = not path.is_file() or path.stat().st_size == 0
        if columns is None:
            columns = list(row)
        with open(path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)
            f.flush()
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    df = pd.read_csv(path) if path.is_file() else pd.DataFrame()
    if report and len(df):
        _report(spec, df, outdir)
    return df


def _engine(todo: list[dict[str, Any]], spec_data: Mapping[str, Any], scheduler: Any,
            n_jobs: int | None) -> Iterable[dict[str, Any]]:
    if not todo:
        return
    if scheduler is None:
        import os

        from joblib import Parallel, delayed

        jobs = n_jobs or min(os.cpu_count() or 1, len(todo))
        yield from Parallel(n_jobs=jobs, return_as="generator_unordered")(
            delayed(_execute)(spec_data, r) for r in todo)
        return
    from distributed import Client, as_completed

    client = scheduler if isinstance(scheduler, Client) else Client(scheduler)
    try:
        futures = client.map(_execute, [spec_data] * len(todo), todo, pure=False)
        for fut in as_completed(futures):
            yield fut.result()
    finally:
        if not isinstance(scheduler, Client):
            client.close()


def to_xarray(runs: pd.DataFrame | str | Path):
    """The runs of a sweep (the frame :func:`sweep` returns, or its ``runs.csv``) as an
    :class:`xarray.Dataset` of the paper's measures.

    A grid design becomes one dimension per swept parameter (named without the ``param_``
    prefix) plus ``gravity`` and ``replicate``; a random design (its parameter sets are not a
    grid) becomes ``sample x gravity x replicate`` with each parameter as a coordinate along
    ``sample``. Runs that did not complete are NaN; ``status`` says why.
    """
    import xarray  # noqa: F401  (pandas.DataFrame.to_xarray needs it)

    df = pd.read_csv(runs) if isinstance(runs, (str, Path)) else runs.copy()
    if not len(df):
        raise ProblemError("runs", "empty", "has no runs to convert")
    pcols = [c for c in df.columns if c.startswith("param_")]
    names = {c: c.removeprefix("param_") for c in pcols}
    df = df.rename(columns=names)
    params = list(names.values())
    keep = [c for c in [*METRICS, "status", "wall_time"] if c in df.columns]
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
    for m in METRICS:
        if m in ds:
            ds[m].attrs.update(units=_METRIC_UNITS.get(m, ""))
    ds["gravity"].attrs.update(units="m/s^2")
    return ds


_METRIC_UNITS = {"mean_he_mm": "mm", "sd_he_mm": "mm", "mean_period_ms": "ms",
                 "sd_period_ms": "ms", "vhe_gain": "1/s", "vhe_gain_eq13": "1/s", "ac1": "1",
                 "ra_cm": "cm", "ap_pct": "%"}


def _report(spec: SweepSpec, df: pd.DataFrame, outdir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pcols = [c for c in df.columns if c.startswith("param_")]
    ok = df[df.status == "completed"]
    agg = ok.groupby(pcols + ["gravity"])[METRICS].agg(["mean", "std"]).reset_index()
    agg.columns = [" ".join(c).strip() if isinstance(c, tuple) else c for c in agg.columns]
    agg.to_csv(outdir / "summary.csv", index=False)
    figs = []
    for pc in pcols:
        fig, axes = plt.subplots(1, 3, figsize=(12, 3.5))
        for ax, metric in zip(axes, ["sd_he_mm", "mean_period_ms", "vhe_gain"], strict=True):
            for g, sub in ok.groupby("gravity"):
                s = sub.groupby(pc)[metric].agg(["mean", "std"]).reset_index()
                ax.errorbar(s[pc], s["mean"], yerr=s["std"].fillna(0), fmt="o-",
                            label=f"g={g:g}", capsize=2)
            ax.set(xlabel=pc.removeprefix("param_"), ylabel=metric)
        axes[0].legend(fontsize=7)
        fig.tight_layout()
        name = f"{pc.removeprefix('param_')}.png"
        fig.savefig(outdir / name, dpi=120)
        plt.close(fig)
        figs.append(name)
    lines = ["# Sweep", "", f"{len(df)} runs ({len(ok)} completed) of "
             f"{len(runs_of(spec))}; design {spec.design}, {spec.replicates} replicate(s), "
             f"{spec.impacts} impacts.", "", "Mean and SD over replicates: `summary.csv`.", ""]
    failed = df[df.status != "completed"]
    if len(failed):
        lines += ["## Runs that did not complete", ""] + [
            f"- {r.run_id} (g={r.gravity:g}): {r.status} {r.message}"
            for r in failed.itertuples()] + [""]
    lines += [f"![{f}]({f})" for f in figs]
    (outdir / "report.md").write_text("\n".join(lines) + "\n")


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
    from .reproduce import run_condition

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


def fit_noise(parameters: Sequence[str] = ("n_vel",), *, gravities: Sequence[str] = (
        "g1", "g2", "g3", "g4", "g5", "g6", "g7"), seeds: Sequence[int] = (0, 1, 2),
        impacts: int = 846, start: Mapping[str, float] | None = None,
        human: Mapping | None = None, build_options: Mapping[str, Any] | None = None,
        n_jobs: int | None = None, xatol: float = 0.02, maxiter: int = 60) -> FitResult:
    """Fit noise parameters to the human SDs of HE and T (Table 3), per seed.

    Parameters
    ----------
    parameters
        Which of ``n_vel``, ``n_pos``, ``signal_noise`` to fit (positive; fitted in log space by
        Nelder-Mead, or for one parameter by a log grid over a factor 3 either side of the
        start followed by a bounded Brent search).
    gravities
        Conditions in the discrepancy.
    seeds
        One fit per seed; the spread across seeds is the reported uncertainty.
    impacts
        Impacts per simulated condition.
    start
        Initial values (default: Table 2).
    human
        Target data (default: Table 3 of the formulation); ``{condition: {"gravity",
        "sd_he_mm", "sd_period_ms"}}``.
    build_options
        Further fixed options of the formulation.
    n_jobs
        Fits run in parallel over seeds (local processes).
    xatol, maxiter
        Tolerance (in log parameter) and iteration cap of the optimizer.
    """
    from joblib import Parallel, delayed

    from formulations import ronsse2010 as R

    allowed = {"n_vel", "n_pos", "signal_noise"}
    bad = set(parameters) - allowed
    if bad:
        raise ProblemError("parameters", sorted(bad), f"must be among {sorted(allowed)}")
    human = human or R.HUMAN_DATA
    x0 = {p: (start or {}).get(p, R.PARAMETERS[p].value) for p in parameters}
    rows = Parallel(n_jobs=n_jobs or min(len(seeds), 2))(
        delayed(_fit_one)(tuple(parameters), x0, tuple(gravities), human, impacts, s,
                          dict(build_options or {}), xatol, maxiter) for s in seeds)
    fits = pd.DataFrame(rows)
    table = pd.DataFrame([{"parameter": p, "fitted_mean": fits[p].mean(),
                           "fitted_sd_across_seeds": fits[p].std(ddof=1) if len(fits) > 1
                           else float("nan"), "table2": R.PARAMETERS[p].value,
                           "unit": R.PARAMETERS[p].unit} for p in parameters])
    return FitResult(table=table, fits=fits)


def _fit_one(parameters, x0, gravities, human, impacts, seed, build_options, xatol, maxiter):
    from scipy.optimize import minimize, minimize_scalar

    def D(logv):
        vals = dict(zip(parameters, np.exp(np.atleast_1d(logv)), strict=True))
        return discrepancy(vals, gravities, human, impacts, seed, build_options)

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
