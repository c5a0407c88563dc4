"""The outcome of one simulated trial: the impact table, the sampled series and what produced
them; saving, loading and xarray export with units."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd

from ocbounce._validate import file_path, option_bool
from ocbounce.errors import OutputError, ProblemError
from ocbounce.outputs import (
    MANIFEST,
    OutputFolder,
    Stage,
    atomic_path,
    read_manifest,
    require_module,
    verify_manifest,
    write_csv,
    write_text,
)
from ocbounce.results.integrity import BYPASS, READ_ERRORS, read_json, read_npz
from ocbounce.results.metrics import summarize
from ocbounce.results.trial_plot import plot_trial, trial_repr

__all__ = ["Trial"]


@dataclass
class Trial:
    """The outcome of one simulated trial.

    Attributes
    ----------
    impacts
        One row per impact: ``impact`` (index), ``time`` (s), ``period`` (s since the previous
        impact), ``ball_position``, ``ball_velocity_before``, ``ball_velocity_after``,
        ``racket_position``, ``racket_velocity``, ``racket_force``, ``planned_time``
        (planned impact time, s), ``target_position``, ``target_velocity`` (the plan's
        ``r_des``, ``r_dot_des``), ``apex`` (of the flight that follows, Eq 2),
        ``height_error`` (``apex - target_apex``, m), ``replans``; with a sensory channel
        also the brain's estimate of the racket state when the impact's plan was made (the
        last plan of the flight: at the previous impact, or at the last re-plan), the state
        the discrete layer planned from: ``plan_racket_position``, ``plan_racket_velocity``,
        ``plan_racket_force``.
    series
        Sampled time series on the control grid: ``time``, ``r``, ``r_dot``, ``f``, ``u``,
        ``ball`` (empty if not recorded); with a sensory channel also the brain's estimate of
        each state at the step starts (``r_hat``, ``r_dot_hat``, ``f_hat``: the state the
        step's command acts on).
    gravity, seed, options, parameters
        What produced it (``seed`` as given: ``None`` when none was).
    entropy
        The entropy of the root ``numpy.random.SeedSequence`` of the trial's draws: the seed
        itself for a whole-number seed, that of a ``SeedSequence`` seed (whose spawn key is in
        ``seed``), the entropy drawn from the operating system when no seed was given
        (``None`` for a ``Generator`` given as the seed, or a trial saved before it was
        recorded). ``simulate(..., seed=trial.entropy)`` replays a trial
        simulated without a seed bit for bit.
    status, message
        ``"completed"``, ``"ball_lost"`` (no impact could be planned for the ball) or
        ``"solver_failed"`` (the planner's solver broke down or refused), and why.
    steps, wall_time
        Simulated grid steps and the wall-clock time of the loop.
    signal_units
        The unit of each of the plant's states and inputs, by name (the statement's
        :attr:`~ocbounce.statement.problem.CycleProblem.signal_units`): the units of the
        series' columns and of the impact table's ``racket_<state>`` columns in
        :meth:`to_xarray` (default: those of the racket of Eqs 8-9, ``r, r_dot, f, u``).
    """

    impacts: pd.DataFrame
    series: pd.DataFrame
    gravity: float
    seed: Any
    options: Mapping[str, Any]
    parameters: Mapping[str, float]
    status: str = "completed"
    message: str = ""
    steps: int = 0
    wall_time: float = 0.0
    signal_units: Mapping[str, str] = field(default_factory=dict)
    entropy: int | None = None

    @property
    def steps_per_second(self) -> float:
        return self.steps / self.wall_time if self.wall_time > 0 else float("nan")

    @property
    def impacts_per_second(self) -> float:
        return len(self.impacts) / self.wall_time if self.wall_time > 0 else float("nan")

    def metrics(self, drop_first: int = 6) -> dict[str, float]:
        """The paper's measures of this trial (see :func:`ocbounce.results.metrics.summarize`)."""
        return summarize(self, drop_first=drop_first)

    def save(self, directory: Any, table: Literal["csv", "parquet"] = "csv", *,
             overwrite: bool = False) -> Path:
        """Write the impact table (``impacts.csv`` or ``impacts.parquet``), ``series.npz``,
        ``trial.json`` (what produced it) and ``manifest.json`` into ``directory``.

        The folder is written whole or not at all (see :mod:`ocbounce.outputs`): the files go
        to a hidden sibling folder that replaces ``directory`` when complete. A folder holding
        another run's files is refused (:class:`~ocbounce.errors.OutputError`) unless
        ``overwrite=True``, which replaces it whole; the same trial saved again replaces it.
        ``directory`` may also be an :class:`ocbounce.outputs.Stage` of a larger run.
        Parquet needs ``pyarrow`` (``pip install "ocbounce[parquet]"``).
        """
        if table not in ("csv", "parquet"):
            raise ProblemError("table", table, "must be 'csv' or 'parquet'")
        needs = [_PARQUET_NEED] if table == "parquet" else []
        if isinstance(directory, Stage):
            if needs:
                require_module(*_PARQUET_NEED)
            self._write(directory.path, table)
            return directory.final
        spec = {**{k: v for k, v in self._meta().items() if k not in _OUTCOME}, "table": table}
        folder = OutputFolder(directory, "trial", spec, seed=spec["seed"],
                              overwrite=overwrite, needs=needs)
        with folder.write() as stage:
            self._write(stage.path, table)
        return folder.path

    def _write(self, d: Path, table: str) -> None:
        if table == "parquet":
            with atomic_path(d / "impacts.parquet") as tmp:
                self.impacts.to_parquet(tmp, index=False)
        else:
            write_csv(d / "impacts.csv", self.impacts)
        with atomic_path(d / "series.npz") as tmp:
            np.savez_compressed(tmp, **{c: self.series[c].to_numpy()
                                        for c in self.series.columns})
        write_text(d / "trial.json", json.dumps(self._meta(), indent=2))

    def _meta(self) -> dict[str, Any]:
        meta = dict(gravity=self.gravity, seed=_jsonable(self.seed), entropy=self.entropy,
                    status=self.status,
                    message=self.message, steps=self.steps, wall_time=self.wall_time,
                    options=_jsonable(dict(self.options)),
                    parameters=dict(self.parameters))
        if self.signal_units:  # absent for the racket's (and from older folders)
            meta["signal_units"] = dict(self.signal_units)
        return meta

    @classmethod
    def load(cls, directory: str | Path, *, verify: bool = True) -> Trial:
        """Read a trial written by :meth:`save` (either table format).

        Parameters
        ----------
        directory
            The trial's folder.
        verify
            Check every file against the SHA-256 its ``manifest.json`` records; the manifest
            must list ``trial.json``, ``series.npz`` and the impact table. A folder without a
            readable manifest (written by an older version, or damaged) needs
            ``verify=False``, and must then hold one impact table. The contents (types,
            columns, series lengths) are checked either way.

        Raises
        ------
        OutputError
            When the manifest is missing or unreadable, a file is missing, changed since it
            was written or damaged, or the folder holds two impact tables and no manifest
            says which is this trial's (the message names the file, and how to bypass the
            hash check).
        """
        d = file_path("directory", directory)
        verify = option_bool("verify", verify)
        if not d.is_dir():
            raise OutputError(f"{d} is not a folder: a trial is loaded from the folder "
                              "Trial.save wrote")
        doc = read_manifest(d)
        if verify:
            tables = _verified_files(d, doc)
        elif doc is not None:
            tables = [n for n in _TABLES if n in doc["files"]]
        else:
            tables = [n for n in _TABLES if (d / n).is_file()]
        if len(tables) != 1 or not (d / "trial.json").is_file():
            raise OutputError(f"{d} must hold trial.json, series.npz and one impact table "
                              f"(found {tables or 'none'}): a folder written by Trial.save; "
                              "a folder holding two tables mixes two runs")
        meta = _read_meta(d / "trial.json")
        impacts = _read_table(d / tables[0])
        series = pd.DataFrame(_read_series(d / "series.npz"))
        return cls(impacts=impacts, series=series, gravity=meta["gravity"], seed=meta["seed"],
                   options=meta["options"], parameters=meta["parameters"],
                   status=meta["status"], message=meta["message"], steps=meta["steps"],
                   wall_time=meta["wall_time"], signal_units=meta.get("signal_units", {}),
                   entropy=meta.get("entropy"))

    def to_xarray(self):
        """The trial as an :class:`xarray.Dataset`.

        Two dimensions: ``impact`` (the columns of :attr:`impacts`, with ``time`` renamed
        ``impact_time``) and ``time`` (the columns of :attr:`series`, if recorded). Every variable
        carries ``units`` and ``long_name``; the dataset's attributes hold the gravity, seed,
        status and message, the parameters (``param_<name>``) and the options (as JSON).
        """
        import xarray as xr

        imp = self.impacts.set_index("impact").rename(columns={"time": "impact_time"})
        units = self.signal_units
        data = {c: ("impact", imp[c].to_numpy(), _attrs(c, units)) for c in imp.columns}
        coords: dict[str, Any] = {"impact": ("impact", imp.index.to_numpy(),
                                             {"long_name": "impact index"})}
        if len(self.series):
            coords["time"] = ("time", self.series["time"].to_numpy(), _attrs("series_time"))
            for c in self.series.columns:
                if c != "time":
                    data[c] = ("time", self.series[c].to_numpy(), _attrs(f"series_{c}", units))
        meta = self._meta()
        attrs = {"gravity": self.gravity, "seed": json.dumps(meta["seed"]),
                 "entropy": json.dumps(meta["entropy"]),
                 "status": self.status, "message": self.message, "steps": self.steps,
                 "options": json.dumps(meta["options"]),
                 **{f"param_{k}": float(v) for k, v in self.parameters.items()}}
        return xr.Dataset(data, coords=coords, attrs=attrs)

    def plot(self, **kwargs: Any) -> Any:
        """A matplotlib figure of the trial: the last cycles of a long trial by default
        (``window=``), into a given ``fig=`` or ``axes=`` (three), saved to ``path=``; returns
        the figure (see :func:`ocbounce.results.trial_plot.plot_trial`)."""
        return plot_trial(self, **kwargs)

    def __repr__(self) -> str:
        return trial_repr(self)


_VARIABLES = {
    "impact_time": ("s", "impact time"),
    "period": ("s", "cycle period T (time since the previous impact)"),
    "ball_position": ("m", "ball height at impact"),
    "ball_velocity_before": ("m/s", "ball velocity just before impact"),
    "ball_velocity_after": ("m/s", "ball velocity just after impact (Eq 3)"),
    "racket_position": ("m", "racket position at impact"),
    "racket_velocity": ("m/s", "racket velocity at impact"),
    "racket_force": ("N", "racket force f at impact"),
    "planned_time": ("s", "impact time planned by the discrete layer"),
    "target_position": ("m", "desired racket position at impact r_des"),
    "target_velocity": ("m/s", "desired racket velocity at impact r_dot_des (Eq 6)"),
    "apex": ("m", "apex of the following flight (Eq 2)"),
    "height_error": ("m", "height error HE = apex - target apex"),
    "replans": ("1", "re-plans during the flight before this impact"),
    "series_time": ("s", "time"),
    "series_r": ("m", "racket position r"),
    "series_r_dot": ("m/s", "racket velocity r_dot"),
    "series_f": ("N", "racket force f"),
    "series_u": ("N", "control input u"),
    "series_ball": ("m", "ball height b"),
}


def _variable(name: str, signal_units: Mapping[str, str]) -> tuple[str, str] | None:
    """``(units, long_name)`` of a column: a state or input of the plant (``series_<name>``,
    ``racket_<name>`` at impact) in the unit the statement gives, else :data:`_VARIABLES`."""
    for prefix, what in (("series_", "{}"), ("racket_", "racket {} at impact")):
        state = name[len(prefix):]
        if name.startswith(prefix) and state in signal_units:
            long_name = _VARIABLES.get(name, ("", what.format(state)))[1]
            return signal_units[state], long_name
    return _VARIABLES.get(name)


def _attrs(name: str, signal_units: Mapping[str, str] | None = None) -> dict[str, str]:
    signal_units = signal_units or {}
    if name.startswith("series_") and name.endswith("_hat"):
        found = _variable(name[:-4], signal_units)
        if found is not None:  # the estimate of a state, in its units
            return {"units": found[0],
                    "long_name": f"estimate of the {found[1]} (sensory channel)"}
    if name.startswith("plan_"):
        found = _variable(name[5:], signal_units)
        if found is not None:
            return {"units": found[0], "long_name": "estimate of the " + found[1].replace(
                " at impact", "") + " the impact's plan was made from (sensory channel)"}
    units, long_name = _variable(name, signal_units) or ("", name)
    return {"units": units, "long_name": long_name}


_PARQUET_NEED = ("pyarrow", "parquet tables", 'pip install pyarrow (or "ocbounce[parquet]"), '
                 'or use table="csv"')
_OUTCOME = ("status", "message", "steps", "wall_time")  # results, not what produced them


_TABLES = ("impacts.parquet", "impacts.csv")
_META_TYPES: dict[str, tuple[type, ...]] = {
    "gravity": (int, float), "status": (str,), "message": (str,), "steps": (int,),
    "wall_time": (int, float), "options": (dict,), "parameters": (dict,)}


def _verified_files(d: Path, doc: Mapping[str, Any] | None) -> list[str]:
    """The impact tables the manifest lists, every listed file checked against its SHA-256."""
    if doc is None:
        raise OutputError(f"{d / MANIFEST} is missing or unreadable, so the trial's files "
                          f"cannot be verified (a folder written by an older version, or "
                          f"damaged); {BYPASS}")
    problems = verify_manifest(d, complete=False)
    unlisted = [n for n in ("trial.json", "series.npz") if n not in doc["files"]]
    if not any(n in doc["files"] for n in _TABLES):
        unlisted.append("an impact table")
    problems += [f"{n} is not listed in {MANIFEST}" for n in unlisted]
    if problems:
        raise OutputError(f"{d} does not hold the trial its manifest lists: "
                          f"{'; '.join(problems)}; {BYPASS}")
    return [n for n in _TABLES if n in doc["files"]]


def _damaged(p: Path, why: str) -> OutputError:
    return OutputError(f"{p} is damaged or was not written by Trial.save: {why}")


def _read_meta(p: Path) -> dict[str, Any]:
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise OutputError(f"cannot read {p}: {e.strerror or e}") from None
    meta = read_json(raw, str(p))
    if not isinstance(meta, dict):
        raise _damaged(p, "not a JSON object")
    for key, types in _META_TYPES.items():
        v = meta.get(key)
        if not isinstance(v, types) or isinstance(v, bool):
            raise _damaged(p, f"{key}={v!r} is not a {' or '.join(t.__name__ for t in types)}")
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool)
               for v in meta["parameters"].values()):
        raise _damaged(p, "the parameters must be numbers")
    units = meta.get("signal_units", {})
    if not isinstance(units, dict) or not all(isinstance(v, str) for v in units.values()):
        raise _damaged(p, f"signal_units={units!r} must map names to units")
    return meta


def _read_table(p: Path) -> pd.DataFrame:
    if p.suffix == ".parquet":
        _need_parquet()
    try:
        df = pd.read_parquet(p) if p.suffix == ".parquet" else pd.read_csv(p)
    except READ_ERRORS as e:
        raise _damaged(p, f"{type(e).__name__}: {str(e)[:120]}") from None
    bad = [c for c in df.columns if df[c].dtype.kind not in "biuf"]
    if bad or "impact" not in df.columns:
        raise _damaged(p, f"column {(bad or ['impact'])[0]!r} is missing or not numeric")
    inf = [c for c in df.columns if df[c].dtype.kind == "f" and np.isinf(df[c]).any()]
    if inf:
        raise _damaged(p, f"column {inf[0]!r} holds an infinite value")
    return df


def _read_series(p: Path) -> dict[str, np.ndarray]:
    series = read_npz(p, "trial's series file")
    lengths = {a.shape for a in series.values()}
    if any(a.ndim != 1 or a.dtype.kind not in "biuf" for a in series.values()) or \
            len(lengths) > 1:
        raise _damaged(p, "its series must be 1-D numeric arrays of one length")
    return series


def _need_parquet() -> None:
    import importlib.util

    if importlib.util.find_spec("pyarrow") is None:
        raise ProblemError("table", "parquet", "needs pyarrow",
                           'pip install pyarrow (or "ocbounce[parquet]"), or use table="csv"')


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.integer, np.floating)):
        return x.item()
    if isinstance(x, (int, float, str, bool)) or x is None:
        return x
    return repr(x)


