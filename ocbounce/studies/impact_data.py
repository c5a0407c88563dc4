r"""A lab's per-impact table read for the fit: columns mapped onto the package's names, units
declared and converted to SI, values checked against the ball's physics, cycles per condition.

The package's own columns are those of ``Trial.impacts`` in the units a trial declares
(``Trial.to_xarray``): ``time`` and ``period`` in s, ``height_error`` and ``apex`` in m,
``racket_velocity`` in m/s. A mapped column states its unit (``columns={"impact_time":
"t[ms]"}`` or ``units={"impact_time": "ms"}``; without one it is read in these SI units).

Plausibility
------------
Each condition's values are checked before they are fitted, so that a column in another unit,
or two columns swapped, are refused by name (:class:`~ocbounce.errors.DataError`) instead of
fitted: with :math:`g` the condition's gravity and :math:`b^*` the target apex, a flight from
the ground to the apex lasts :math:`T_0 = 2\sqrt{2 b^*/g}`; the mean period must lie in
:math:`[T_0/4, 2 T_0]`, the RMS height error in :math:`[10^{-4} b^*, b^*/2]` with no apex
below the ground (:math:`HE > -b^*`), a recorded mean apex in :math:`[b^*/2, 2 b^*]`, and the
RMS racket velocity below twice the ball's landing speed :math:`\sqrt{2 g b^*}`. Periods and
apexes must be positive, impact times increasing, every value finite.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from ocbounce.errors import DataError, ProblemError
from ocbounce.results.trial import Trial
from ocbounce.statement.formulation import Formulation, get_formulation

__all__ = ["COLUMN_NAMES", "UNITS", "Cycles", "cycles_of", "read_impacts"]

COLUMN_NAMES = ("time", "impact_time", "height_error", "apex", "period", "racket_velocity",
                "condition", "gravity")
"""The names a data column can be mapped onto (``impact_time`` is ``time``)."""

_DIMENSION = {"time": "time", "period": "time", "height_error": "length", "apex": "length",
              "racket_velocity": "velocity", "gravity": "acceleration"}

UNITS: Mapping[str, Mapping[str, float]] = {
    "time": {"s": 1.0, "second": 1.0, "seconds": 1.0, "ms": 1e-3, "millisecond": 1e-3,
             "milliseconds": 1e-3},
    "length": {"m": 1.0, "meter": 1.0, "metre": 1.0, "cm": 1e-2, "centimeter": 1e-2,
               "centimetre": 1e-2, "mm": 1e-3, "millimeter": 1e-3, "millimetre": 1e-3},
    "velocity": {"m/s": 1.0, "cm/s": 1e-2, "mm/s": 1e-3},
    "acceleration": {"m/s^2": 1.0, "m/s**2": 1.0},
}
"""The units a column may be declared in, per dimension: ``name -> factor to SI`` (pint's
spellings)."""

_SHOWN = {"time": ("s", "ms"), "length": ("m", "cm", "mm"), "velocity": ("m/s", "cm/s", "mm/s")}


@dataclass(frozen=True)
class Cycles:
    """The cycle rows of one condition: ``he`` (m), ``period`` (s), ``he_next`` (m) and
    ``v_next`` (m/s, the racket velocity at the impact that ends the cycle; None without
    it)."""

    he: NDArray
    period: NDArray
    he_next: NDArray
    v_next: NDArray | None

    def __len__(self) -> int:
        return int(self.he.size)

    def take(self, rows: NDArray) -> Cycles:
        """The cycles ``rows`` (a resample)."""
        return Cycles(self.he[rows], self.period[rows], self.he_next[rows],
                      None if self.v_next is None else self.v_next[rows])


def cycles_of(impacts: pd.DataFrame, target_apex: float | None = None) -> Cycles:
    """The cycle rows of a per-impact table (columns ``time`` or ``period``, ``height_error``
    or ``apex``; optional ``racket_velocity``), in SI units.

    Raises
    ------
    ProblemError
        A missing column, non-finite values, impact times that do not increase, fewer than 5
        impacts.
    """
    t = _times(impacts)
    if "height_error" in impacts:
        he = _floats(impacts, "height_error")
    elif "apex" in impacts:
        if target_apex is None:
            raise ProblemError("target_apex", None, "is needed to turn apex into height error")
        he = _floats(impacts, "apex") - float(target_apex)
    else:
        raise ProblemError("data", list(impacts.columns), "have neither a height error nor an "
                           "apex column", "map one with columns={'apex': NAME}")
    if t.size < 5:
        raise ProblemError("data", t.size, "must have at least 5 impacts per condition")
    _increasing(t)
    v = _floats(impacts, "racket_velocity") if "racket_velocity" in impacts else None
    return Cycles(he=he[:-1], period=np.diff(t), he_next=he[1:],
                  v_next=None if v is None else v[1:])


def _times(impacts: pd.DataFrame) -> NDArray:
    """The impact times: the ``time`` column, or the running sum of ``period``."""
    if "time" in impacts:
        return _floats(impacts, "time")
    if "period" in impacts:
        p = _floats(impacts, "period", allow_first_nan=True)
        return np.concatenate([[0.0], np.cumsum(p[1:])])
    raise ProblemError("data", list(impacts.columns), "have neither an impact time nor a "
                       "period column", "map one with columns={'impact_time': NAME}")


def _increasing(t: NDArray, hint: str | None = None) -> None:
    step = np.diff(t) <= 0
    if step.any():
        k = int(np.flatnonzero(step)[0]) + 1
        raise DataError("data.time", float(t[k]), f"must increase (row {k} is not after "
                        "the one before it)", hint)


def _floats(df: pd.DataFrame, name: str, allow_first_nan: bool = False) -> NDArray:
    x = pd.to_numeric(df[name], errors="coerce").to_numpy(dtype=float)
    check = x[1:] if allow_first_nan else x
    bad = ~np.isfinite(check)
    if bad.any():
        k = int(np.flatnonzero(bad)[0]) + (1 if allow_first_nan else 0)
        raise ProblemError(f"data.{name}", df[name].iloc[k], f"must be a finite number (row {k})")
    return x


def read_impacts(data: pd.DataFrame | Trial | str | Path, columns: Mapping[str, str] | None = None,
                 *, units: Mapping[str, str] | None = None,
                 formulation: str | Formulation = "ronsse2010", gravity: Any = None,
                 target_apex: float | None = None) -> dict[str, tuple[float, Cycles]]:
    """The cycles of a per-impact table, per condition: ``{name: (gravity, Cycles)}``, in SI
    units, each condition checked against the ball's physics (see the module docstring).

    Parameters
    ----------
    data
        A DataFrame or a CSV file (comma, semicolon, tab or ``|`` separated, detected; with
        ``;`` a decimal comma is read too) or a Parquet file (``.parquet``); or a
        :class:`~ocbounce.results.trial.Trial` or the folder its ``save`` wrote (its impact
        table, at its gravity unless ``gravity`` is given).
    columns
        ``{package name: data column}``, e.g. ``{"impact_time": "t_imp"}`` (names:
        :data:`COLUMN_NAMES`); a column may carry its unit, ``{"impact_time": "t_imp[ms]"}``.
    units
        ``{package name: unit}``, e.g. ``{"impact_time": "ms", "apex": "cm"}`` (:data:`UNITS`;
        default SI: s, m, m/s).
    formulation
        Gives the condition names and the target apex.
    gravity
        The condition of the whole table (a name or m/s^2) when it has no ``condition`` or
        ``gravity`` column.
    target_apex
        For an ``apex`` column and the checks (default: the formulation's).

    Raises
    ------
    DataError
        A column whose values the ball cannot have produced in its declared unit (the message
        names the column, what was seen and expected, and the unit that would fit), a
        duplicated column, two names mapped onto one column.
    ProblemError
        A missing column, an unknown name or unit, non-finite values, too few impacts.
    """
    form = get_formulation(formulation)
    if isinstance(data, (str, Path)) and Path(data).is_dir():
        data = Trial.load(data)
    if isinstance(data, Trial):
        gravity = data.gravity if gravity is None else gravity
        data = data.impacts
    df = _read_table(data)
    specs = {k: _split_unit(v, df.columns) for k, v in _mapping(columns).items()}
    declared = _declared_units(specs, units or {})
    df, sources = _mapped(df, {k: v[0] for k, v in specs.items()})
    df = _in_si(df, declared)
    apex = target_apex
    if apex is None:
        try:
            apex = form.parameter("target_apex")[0]
        except ProblemError:  # a formulation without a target apex: apex columns need one
            apex = None
    groups = _conditions(df, form, gravity)
    out = {}
    for name, (g, sub) in groups.items():
        sub = sub.reset_index(drop=True)
        if apex is not None:
            _Checks(sub, g, apex, name, declared, sources).run()
        out[name] = (g, cycles_of(sub, apex))
    return out


def _read_table(data: pd.DataFrame | str | Path) -> pd.DataFrame:
    if isinstance(data, pd.DataFrame):
        dup = data.columns[data.columns.duplicated()]
        if len(dup):
            raise DataError("data", list(map(str, data.columns)), f"name the column "
                            f"{dup[0]!r} twice", "rename or drop one of them")
        return data
    if not isinstance(data, (str, Path)):
        raise ProblemError("data", type(data).__name__, "must be a DataFrame or a file path")
    p = Path(data)
    if not p.is_file():
        raise ProblemError("data", str(p), "is not a file")
    try:
        return pd.read_parquet(p) if p.suffix == ".parquet" else _read_csv(p)
    except (OSError, ValueError, ImportError, csv.Error, UnicodeDecodeError) as e:
        if isinstance(e, DataError):
            raise
        raise ProblemError("data", str(p), f"cannot be read as a table: {e}") from None


def _read_csv(p: Path) -> pd.DataFrame:
    """A CSV file, its separator detected on its first lines (``csv.Sniffer``), its header
    checked for duplicated names (which pandas would rename ``x.1``)."""
    with p.open(newline="", encoding="utf-8-sig") as f:
        sample = "".join(line for _, line in zip(range(50), f, strict=False))
    try:
        sep = csv.Sniffer().sniff(sample, delimiters=",;\t|").delimiter
    except csv.Error:
        sep = ","
    header = next(csv.reader(io.StringIO(sample), delimiter=sep), [])
    seen: dict[str, int] = {}
    for i, name in enumerate(header):
        if name in seen:
            raise DataError("data", str(p), f"has the column {name!r} twice (columns "
                            f"{seen[name] + 1} and {i + 1} of the header)",
                            "rename or drop one of them")
        seen[name] = i
    decimal = "," if sep == ";" and re.search(r"\d,\d", sample) else "."
    return pd.read_csv(p, sep=sep, decimal=decimal)


def _mapping(columns: Any) -> Mapping[str, Any]:
    if columns is None:
        return {}
    if not isinstance(columns, Mapping):
        raise ProblemError("columns", columns, "must map package names to data columns")
    return columns


def _split_unit(spec: Any, names: Any) -> tuple[Any, str | None]:
    """``"t[ms]" -> ("t", "ms")``; a name without brackets, or a column of the data
    (``names``) as it is, has no unit."""
    if spec in names:
        return spec, None
    m = re.fullmatch(r"\s*(.*?)\s*\[\s*([^\[\]]+?)\s*\]\s*", spec) if isinstance(spec, str) \
        else None
    return (m.group(1), m.group(2)) if m else (spec, None)


def _declared_units(specs: Mapping[str, tuple[Any, str | None]], units: Mapping[str, str]
                    ) -> dict[str, tuple[str, float]]:
    """``{package name (time for impact_time): (unit, factor to SI)}`` of the declared
    units (``specs``: ``{package name: (column, unit or None)}`` of the mapping), checked."""
    if not isinstance(units, Mapping):
        raise ProblemError("units", units, "must map package names to units, e.g. "
                           "{'impact_time': 'ms'}")
    given: dict[str, tuple[str, str]] = {}
    for ours, (_, unit) in specs.items():
        if unit is not None:
            given[ours] = (unit, f"columns.{ours}")
    for ours, unit in units.items():
        if ours in given and given[ours][0] != unit:
            raise ProblemError(f"units.{ours}", unit, f"contradicts the unit "
                               f"{given[ours][0]!r} of columns.{ours}")
        given[ours] = (unit, f"units.{ours}")
    out = {}
    for ours, (unit, where) in given.items():
        if ours not in _DIMENSION and ours != "impact_time":
            raise ProblemError(where, ours, "has no unit: units apply to "
                               f"{', '.join(n for n in COLUMN_NAMES if n in _DIMENSION)}")
        table = UNITS[_DIMENSION.get(ours, "time")]
        if not isinstance(unit, str) or unit.strip() not in table:
            raise ProblemError(where, unit, f"is not a unit of {ours}: "
                               f"{', '.join(table)}")
        out["time" if ours == "impact_time" else ours] = (unit.strip(), table[unit.strip()])
    if "time" in out and "impact_time" in units and "time" in units:
        raise ProblemError("units", dict(units), "give impact_time and time (one column)")
    return out


def _in_si(df: pd.DataFrame, declared: Mapping[str, tuple[str, float]]) -> pd.DataFrame:
    """The declared columns converted to SI (columns without a declared unit as they are)."""
    scaled = {k: pd.to_numeric(df[k], errors="coerce") * f for k, (_, f) in declared.items()
              if k in df and f != 1.0}
    return df.assign(**scaled) if scaled else df


def _mapped(df: pd.DataFrame, columns: Mapping[str, Any]) -> tuple[pd.DataFrame, dict[str, str]]:
    """The table with its columns renamed to the package's names, and ``{package name: data
    column}`` of the renamed ones. Two names onto one column, or a name the data already
    have under another column, are refused by name."""
    rename: dict[Any, str] = {}
    sources: dict[str, str] = {}
    for ours, theirs in columns.items():
        if ours not in COLUMN_NAMES:
            raise ProblemError("columns", ours, f"is not a column name of the package: "
                               f"{', '.join(COLUMN_NAMES)}")
        if theirs not in df.columns:
            raise ProblemError(f"columns.{ours}", theirs, "is not a column of the data",
                               f"columns: {', '.join(map(str, df.columns))}")
        target = "time" if ours == "impact_time" else ours
        if theirs in rename or target in sources:
            first = next(k for k, v in columns.items() if k != ours and (
                v == theirs or ("time" if k == "impact_time" else k) == target))
            raise DataError(f"columns.{ours}", theirs, f"maps a second name onto one column "
                            f"(columns.{first} = {columns[first]!r})",
                            "each package name takes its own data column")
        rename[theirs] = target
        sources[target] = str(theirs)
    out = df.rename(columns=rename)
    if "impact_time" in out and "time" not in out:
        out = out.rename(columns={"impact_time": "time"})
        sources.setdefault("time", "impact_time")
    dup = out.columns[out.columns.duplicated()]
    if len(dup):
        ours = dup[0]
        raise DataError(f"columns.{'impact_time' if ours == 'time' else ours}",
                        sources.get(ours), f"becomes the column {ours!r}, which the data "
                        "already have", f"map the data's own {ours!r} column elsewhere or "
                        "drop it")
    return out, sources


class _Checks:
    """The plausibility checks of one condition's table (SI units; see the module docstring):
    each failure a :class:`DataError` naming the column, what was seen, what was expected,
    and the unit (or the other column) the values would fit."""

    def __init__(self, df: pd.DataFrame, g: float, apex: float, condition: str,
                 declared: Mapping[str, tuple[str, float]], sources: Mapping[str, str]) -> None:
        self.df, self.g, self.apex, self.condition = df, g, apex, condition
        self.declared, self.sources = declared, sources
        self.t0 = 2.0 * math.sqrt(2.0 * apex / g)
        self.v_ball = math.sqrt(2.0 * g * apex)
        # name -> (statistic of the values, low, high, typical, what the statistic is)
        self.ranges: dict[str, tuple[Callable[[NDArray], float], float, float, float, str]] = {
            "time": (lambda t: float(np.mean(np.diff(t))), self.t0 / 4, 2 * self.t0, self.t0,
                     "mean period"),
            "period": (lambda p: float(np.mean(p[1:])), self.t0 / 4, 2 * self.t0, self.t0,
                       "mean period"),
            "height_error": (_rms, 1e-4 * apex, apex / 2, 0.04 * apex, "RMS height error"),
            "apex": (lambda a: float(np.mean(a)), apex / 2, 2 * apex, apex, "mean apex"),
            "racket_velocity": (_rms, 0.0, 2 * self.v_ball, self.v_ball / 4,
                                "RMS racket velocity"),
        }
        self.expected = {
            "time": f"a flight from the ground to the {apex:g} m apex at gravity g = {g:g} m/s^2 "
                    f"lasts {self.t0:.3g} s",
            "height_error": f"the target apex is {apex:g} m",
            "racket_velocity": f"the ball lands at about {self.v_ball:.3g} m/s",
        }
        self.expected["period"] = self.expected["time"]
        self.expected["apex"] = self.expected["height_error"]

    def run(self) -> None:
        present = [k for k in self.ranges if k in self.df]
        values = {k: _floats(self.df, k, allow_first_nan=k == "period") for k in present}
        if any(v.size < 5 for v in values.values()):
            return  # cycles_of refuses it by name
        if "time" in values and np.any(np.diff(values["time"]) <= 0):
            _increasing(values["time"], self._swap_hint("time", values))
        for k in ("period", "apex"):
            x = values.get(k)
            bad = np.flatnonzero(~(x[1:] > 0)) + 1 if k == "period" and x is not None else (
                np.flatnonzero(~(x > 0)) if x is not None else [])
            if len(bad):
                raise DataError(f"data.{k}", float(x[bad[0]]), f"must be > 0 (row {bad[0]}"
                                f"{self._where()})", self._swap_hint(k, values))
        for k in present:
            self._in_range(k, values)
        he = values.get("height_error")
        if he is not None and he.min() <= -self.apex:
            k = int(np.argmin(he))
            raise DataError("data.height_error", float(he[k]), f"puts the apex below the "
                            f"ground (row {k}{self._where()}): {self.expected['height_error']}")

    def _where(self) -> str:
        return f", condition {self.condition}"

    def _ok(self, name: str, x: NDArray) -> bool:
        stat, lo, hi, _, _ = self.ranges[name]
        if name == "time" and np.any(np.diff(x) <= 0):
            return False
        if name in ("period", "apex") and not np.all(x[1:] > 0 if name == "period" else x > 0):
            return False
        return lo <= stat(x) <= hi

    def _in_range(self, name: str, values: Mapping[str, NDArray]) -> None:
        stat, lo, hi, _, what = self.ranges[name]
        x = values[name]
        seen = stat(x)
        if lo <= seen <= hi or (name == "height_error" and seen == 0):
            return
        unit = self.declared.get(name, (_SHOWN[_DIMENSION[name]][0], 1.0))[0]
        si = _SHOWN[_DIMENSION[name]][0]
        shown = seen / self.declared.get(name, ("", 1.0))[1]
        col = self.sources.get(name, name)
        raise DataError(f"data.{name}", float(f"{seen:.5g}"),
                        f"the {what} of column {col!r} read in {unit} is {seen:.5g} {si} at "
                        f"condition {self.condition}; expected {lo:.3g} to {hi:.3g} {si} "
                        f"({self.expected[name]})",
                        self._unit_hint(name, shown) or self._swap_hint(name, values))

    def _unit_hint(self, name: str, raw: float) -> str | None:
        """The unit in which the column's statistic (``raw``, in the declared unit) would be
        plausible, the nearest the typical value."""
        _, lo, hi, typical, _ = self.ranges[name]
        dim = _DIMENSION[name]
        fits = [(abs(math.log(max(raw * UNITS[dim][u], 1e-300) / typical)), u)
                for u in _SHOWN[dim] if lo <= raw * UNITS[dim][u] <= hi]
        if not fits:
            return None
        u = min(fits)[1]
        ours = "impact_time" if name == "time" else name
        col = self.sources.get(name, name)
        return (f"looks like {u}: declare it with --column {ours}={col}[{u}] or "
                f"units={{'{ours}': '{u}'}}")

    def _swap_hint(self, name: str, values: Mapping[str, NDArray]) -> str | None:
        """Which other column of the table these values would fit (two columns swapped)."""
        x = values[name]
        for other in self.ranges:
            if other != name and other in values and self._ok(other, x) \
                    and not self._ok(other, values[other]):
                return (f"the values look like a {other} column and the {other} column's do "
                        "not: are two columns swapped?")
        return None


def _rms(x: NDArray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def _conditions(df: pd.DataFrame, form: Formulation, gravity: Any
                ) -> dict[str, tuple[float, pd.DataFrame]]:
    key = "condition" if "condition" in df else "gravity" if "gravity" in df else None
    if key is None:
        if gravity is None:
            raise ProblemError("gravity", None, "is needed: the data have no condition or "
                               "gravity column", "pass the gravity of the recording")
        g = form.gravity_value(gravity)
        name = gravity if isinstance(gravity, str) else _name(form, g)
        return {name: (g, df)}
    if gravity is not None:
        raise ProblemError("gravity", gravity, f"is also given by the data's {key!r} column")
    out = {}
    for value, sub in df.groupby(key, sort=False):
        try:
            g = form.gravity_value(value.item() if isinstance(value, np.generic) else value)
        except ProblemError as e:
            raise ProblemError(f"data.{key}", value, e.requirement, e.hint) from None
        out[str(value) if key == "condition" else _name(form, g)] = (g, sub)
    return out


def _name(form: Formulation, g: float) -> str:
    return next((c for c, v in form.conditions.items() if math.isclose(v, g, rel_tol=1e-9)),
                f"g={g:g}")
