"""Bad inputs for the loaders, the estimator's options and the data fit (tests/fuzz_inputs.py).

* ``loaders``: :meth:`CycleSolution.load`, :meth:`Trial.load`, :func:`read_impacts` and the
  sweep store (:func:`read_runs`, and a sweep resumed over a damaged store), given damaged
  or odd files (the damage of tests/test_file_integrity.py: flipped bytes, truncations,
  members re-zipped with valid CRCs, fields forged with matching hashes) or odd arguments.
  A verified load must be refused with a library error naming the file (or the argument),
  or give back what was saved; a table must be refused naming its column, or read finite.
* ``estimation``: the sensory channel of the formulation (``sensory_delay``,
  ``sensory_noise``) and the estimator's options of the ``lqg`` backend.
* ``fit``: the options of :func:`ocbounce.studies.fitting.fit_data`.
"""

from __future__ import annotations

import io
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import fuzz_inputs as F
import numpy as np
import pandas as pd
import test_file_integrity as FI
from hypothesis import strategies as st

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.results.solution import CycleSolution
from ocbounce.results.trial import Trial

#: the pristine files every loader case damages a copy of (made once, before the forks)
_FILES: dict[str, Any] = {}

SENSORY = dict(sensory_delay=0.02, sensory_noise=0.01)


def pristine() -> dict[str, Any]:
    """A saved lqg solution, a saved trial and a finished sweep's folder (made once)."""
    if _FILES:
        return _FILES
    from ocbounce.studies.sweep import SweepSpec, sweep

    d = Path(tempfile.mkdtemp(prefix="ocbounce-fuzz-"))
    sol = ocbounce.solve(F.base_problem(), "lqg")
    path = sol.save(d / "sol")
    trial = ocbounce.simulate("ronsse2010", gravity="g7", impacts=12, seed=2, progress=False)
    tdir = trial.save(d / "trial")
    spec = SweepSpec(parameters={"n_vel": [0.08]}, gravities=("g7",), impacts=12,
                     drop_first=2)
    sweep(spec, d / "sweep", n_jobs=1, progress=False, report=False)
    _FILES.update(dir=d, sol=sol, sol_path=path, trial=trial, trial_dir=tdir, spec=spec,
                  sweep_dir=d / "sweep")
    return _FILES


def _copy(src: Path, into: Path) -> Path:
    dst = into / src.name
    (shutil.copytree if src.is_dir() else shutil.copyfile)(src, dst)
    return dst


def judge_loaded_solution(back: Any) -> tuple[str, str]:
    """A verified load of a damaged file: refused, or exactly the solution saved."""
    if FI._identical(back, pristine()["sol"]):
        return "finite_success", ""
    return "nan_success", "a damaged file loaded as a different solution"


def judge_loaded_trial(verify: bool) -> Callable[[Any], tuple[str, str]]:
    def judge(back: Any) -> tuple[str, str]:
        if verify and not FI._trial_same(back, pristine()["trial"]):
            return "nan_success", "a damaged trial folder loaded (verified) as another trial"
        return F.judge_trial(back)

    return judge


def judge_frame(df: Any) -> tuple[str, str]:
    if not isinstance(df, pd.DataFrame):
        return "leak", f"returned a {type(df).__name__}"
    done = df[df["status"] == "completed"] if "status" in df else df
    nums = done.drop(columns=[c for c in ("status", "message") if c in done])
    return F.judge_value(nums)


def judge_cycles(out: Any) -> tuple[str, str]:
    """read_impacts: ``{name: (gravity, Cycles)}`` with finite numbers."""
    return F.judge_value([(g, np.asarray(c.he, float), np.asarray(c.period, float))
                          for g, c in out.values()])


@st.composite
def loader_case(draw: st.DrawFn) -> F.Case:
    files = pristine()
    which = draw(st.sampled_from(["solution", "solution", "trial", "trial", "impacts",
                                  "runs", "store", "arguments"]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if which == "solution":
        how = draw(st.sampled_from(["bytes", "members", "field"]))
        key, value = "", None
        if how == "field":
            key = draw(st.sampled_from(sorted(FI._FIELDS)))
            value = draw(F.values())

        def load_solution() -> Any:
            with tempfile.TemporaryDirectory() as t:
                p = _copy(files["sol_path"], Path(t))
                if how == "bytes":
                    p.write_bytes(FI._damage(p.read_bytes(), rng))
                elif how == "members":
                    p.write_bytes(FI._damage_members(rng)(p.read_bytes()))
                else:
                    FI._forge(p, edit_meta=lambda m: m.__setitem__(key, _jsonable(value)))
                return CycleSolution.load(p)

        names = (files["sol_path"].name,) + ((key,) if key else ())
        # a forged field whose hashes match is another file: refused or loaded as it says
        return F.Case("CycleSolution.load", names, load_solution,
                      F.judge_solution if how == "field" else judge_loaded_solution,
                      f"{how} {key}={value!r}" if key else how)
    if which == "trial":
        name = draw(st.sampled_from(["impacts.csv", "series.npz", "trial.json",
                                     "manifest.json"]))
        verify = draw(st.booleans())
        cell = draw(st.one_of(F.values(), st.sampled_from(["", "x", "1e999", ",,"])))
        edit = name == "impacts.csv" and draw(st.booleans())

        def load_trial() -> Any:
            with tempfile.TemporaryDirectory() as t:
                d = _copy(files["trial_dir"], Path(t))
                f = d / name
                if edit:
                    df = pd.read_csv(f)
                    col = df.columns[int(rng.integers(len(df.columns)))]
                    df[col] = df[col].astype(object)
                    df.iloc[int(rng.integers(len(df))), df.columns.get_loc(col)] = cell
                    df.to_csv(f, index=False)
                else:
                    f.write_bytes(FI._damage(f.read_bytes(), rng))
                return Trial.load(d, verify=verify)

        return F.Case("Trial.load", (name,), load_trial, judge_loaded_trial(verify),
                      f"{name} {'cell=' + repr(cell) if edit else 'damaged'} verify={verify}")
    if which == "impacts":
        return _impacts_case(draw, files, rng)
    if which == "runs":
        def read() -> Any:
            from ocbounce.studies.sweep_store import read_runs

            with tempfile.TemporaryDirectory() as t:
                p = _copy(files["sweep_dir"] / "runs.csv", Path(t))
                p.write_bytes(FI._damage(p.read_bytes(), rng))
                return read_runs(p)

        return F.Case("read_runs", ("runs.csv",), read, judge_frame, "runs.csv damaged")
    if which == "store":
        def resume() -> Any:
            from ocbounce.studies.sweep import sweep

            with tempfile.TemporaryDirectory() as t:
                d = _copy(files["sweep_dir"], Path(t))
                stored = sorted(p for p in d.rglob("*") if p.is_file())
                victim = stored[int(rng.integers(len(stored)))]
                victim.write_bytes(FI._damage(victim.read_bytes(), rng))
                return sweep(files["spec"], d, n_jobs=1, progress=False, report=False)

        return F.Case("sweep resume", ("store", "runs", "manifest", "sweep"), resume,
                      judge_frame, "a store file damaged")
    # the loaders' own arguments
    target = draw(st.sampled_from(["CycleSolution.load", "Trial.load"]))
    arg = draw(st.sampled_from(["path", "verify"]))
    v = draw(st.one_of(F.values(), st.sampled_from(["", ".", "/", "/nonexistent/x.npz"])))

    def call_args() -> Any:
        src = files["sol_path"] if target == "CycleSolution.load" else files["trial_dir"]
        fn = CycleSolution.load if target == "CycleSolution.load" else Trial.load
        return fn(v) if arg == "path" else fn(src, verify=v)

    judge = judge_loaded_solution if target == "CycleSolution.load" else \
        judge_loaded_trial(True)
    names = ("path", "directory", "verify", str(v)) if arg == "path" else ("verify",)
    return F.Case(f"{target} args", names, call_args, judge, f"{arg}={v!r}")


def _jsonable(v: Any) -> Any:
    """A drawn value as the saved metadata can hold it (non-numbers as their repr)."""
    if isinstance(v, (bool, int, float, str)) or v is None:
        return v
    if isinstance(v, (list, tuple)) and all(isinstance(x, float) for x in v):
        return list(v)
    return repr(v)


def _impacts_case(draw: st.DrawFn, files: dict[str, Any], rng: np.random.Generator
                  ) -> F.Case:
    from ocbounce.studies.impact_data import read_impacts

    table = files["trial"].impacts
    how = draw(st.sampled_from(["cell", "csv", "columns", "units", "gravity"]))
    v = draw(st.one_of(F.values(), st.sampled_from(
        ["ms", "cm", "impact_time", "apex[ms]", "no_column", "period"])))
    col = str(table.columns[int(rng.integers(len(table.columns)))])
    key = draw(st.sampled_from(["impact_time", "apex", "period", "racket_velocity",
                                "no_such_name"]))

    def call() -> Any:
        kw: dict[str, Any] = {"gravity": "g7"}
        df = table.copy()
        if how == "cell":
            df[col] = df[col].astype(object)
            df.iloc[int(rng.integers(len(df))), df.columns.get_loc(col)] = v
        elif how in ("columns", "units"):
            kw[how] = {key: v}
        elif how == "gravity":
            kw["gravity"] = v
        else:
            with tempfile.TemporaryDirectory() as t:
                p = Path(t) / "impacts.csv"
                buf = io.StringIO()
                table.to_csv(buf, index=False)
                p.write_bytes(FI._damage(buf.getvalue().encode(), rng))
                return read_impacts(p, **kw)
        return read_impacts(df, **kw)

    names = {"cell": (col,), "csv": ("impacts.csv", *map(str, table.columns)),
             "columns": ("columns", key), "units": ("units", key),
             "gravity": ("gravity",)}[how]
    label = {"cell": f"{col} cell={v!r}", "csv": "csv damaged"}.get(how, f"{how}={v!r}")
    return F.Case("read_impacts", names, call, judge_cycles, label)


@st.composite
def estimation_case(draw: st.DrawFn) -> F.Case:
    """The sensory channel of build, or one option of the lqg estimator given it."""
    mode = draw(st.sampled_from(["channel", "option", "option"]))
    if mode == "channel":
        name = draw(st.sampled_from(["sensory_delay", "sensory_noise"]))
        v = draw(F.values())
        if name == "sensory_noise" and draw(st.booleans()):
            v = {draw(st.sampled_from(["position", "velocity", "force", "x"])): v}
        kw = {**SENSORY, name: v}
        names: tuple[str, ...] = (name,) + (tuple(v) if isinstance(v, dict) else ())
        return F.Case("estimation channel", names,
                      lambda: ocbounce.solve(R.build("g7", **kw), "lqg", max_time=20.0),
                      F.judge_solution, f"{name}={v!r}")
    name = draw(st.sampled_from(["estimation_tol", "estimation_max_iter", "estimation_starts",
                                 "max_time", "memory_limit", "estimator",
                                 "estimation_search"]))
    v = draw(st.one_of(F.values(), st.sampled_from(["current", "predictor", "bound", "scan",
                                                     1, 2, 3])))
    extra = {} if name == "max_time" else {"max_time": 20.0}
    return F.Case("estimation option", (name,),
                  lambda: ocbounce.solve(R.build("g7", **SENSORY), "lqg",
                                         **{**extra, name: v}),
                  F.judge_solution, f"{name}={v!r}")


FIT_ARGS: dict[str, Any] = dict(gravity="g7", bootstrap=2, gof_replicates=0, impacts=30,
                                maxiter=2, drop_first=2, n_jobs=1, progress=False,
                                max_time=20.0, alpha=0.01, units=None, columns=None)


def judge_fit(fit: Any) -> tuple[str, str]:
    if fit.status not in ("fitted", "misfit"):
        return ("failed_status", fit.status) if fit.message else ("no_message", fit.status)
    return F.judge_value((fit.objective, fit.table.select_dtypes("number")))


@st.composite
def fit_case(draw: st.DrawFn) -> F.Case:
    from ocbounce.studies.fitting import fit_data

    name = draw(st.sampled_from(["units", "columns", "gof_replicates", "alpha", "max_time"]))
    v = draw(F.values())
    names: tuple[str, ...] = (name,)
    if name in ("units", "columns") and draw(st.booleans()):
        key = draw(st.sampled_from(["impact_time", "apex", "period", "nope"]))
        v = {key: draw(st.one_of(F.values(), st.sampled_from(["ms", "cm", "apex", "t[ms]"])))}
        names = (name, key)
    kw = {**FIT_ARGS, name: v}
    table = pristine()["trial"].impacts
    return F.Case("fit_data", names, lambda: fit_data(table, **kw), judge_fit,
                  f"{name}={v!r}")


def warm_up() -> None:
    """The files, and a solve with a sensory channel (its kernels compile once)."""
    pristine()
    ocbounce.solve(R.build("g7", **SENSORY), "lqg")


#: family -> (strategy, relative weight, per-call deadline in s), added to F.FAMILIES
MORE_FAMILIES: dict[str, tuple[Callable[[], st.SearchStrategy[F.Case]], int, float]] = {
    "loaders": (loader_case, 2, 30.0),
    "estimation": (estimation_case, 1, 60.0),
    "fit": (fit_case, 1, 60.0),
}
