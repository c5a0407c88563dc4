r"""The paper's measures (Ronsse, Wei & Sternad 2010, METHODS "Dependent variables"), on arrays.

Every function takes plain arrays, so it applies to model output and to a user's recorded data
alike. Conventions: impact ``k`` happens at ``impact_times[k]``; the *cycle* ``k`` is the
flight that follows it; the height error of cycle ``k`` is its apex minus the target height.

========================  =================================================================
``height_error``          HE = apex - target (signed)
``periods``               T = interval between successive impacts
``racket_amplitude``      RA = max - min racket position within a cycle
``activity_period``       AP = % of the cycle with |racket velocity| > 5 % of its peak
``vhe_gain``              V/HE = slope of the racket velocity at impact k+1 on HE_k
``lag1_autocorrelation``  AC-1 of the HE sequence
``time_normalized``       500 equally time-spaced samples between successive impacts
``rescale_velocity``      velocity profiles brought to a common scale across gravities
``sd_profile``            SD across cycles of time-normalized profiles (Figs 7, 10)
========================  =================================================================

The summary measures of a trial are a registry (:func:`register_metric`): one function of
:class:`TrialData` and one entry each, read by :func:`summarize`, the reproduction's
``summary.csv``, sweeps, :func:`ocbounce.studies.sweep.to_xarray` and the reports.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Literal

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray

from ocbounce import registry
from ocbounce._validate import option_int
from ocbounce.errors import ProblemError
from ocbounce.statement.ball import vhe_gain_optimal

__all__ = [
    "height_error",
    "periods",
    "racket_amplitude",
    "activity_period",
    "vhe_gain",
    "lag1_autocorrelation",
    "time_normalized",
    "rescale_velocity",
    "sd_profile",
    "summarize",
    "Metric",
    "TrialData",
    "register_metric",
    "unregister_metric",
    "registered_metrics",
    "metric_names",
    "metric_units",
    "metric_origins",
]


def _arr(name: str, x: ArrayLike) -> NDArray:
    a = np.asarray(x, dtype=float)
    if a.ndim != 1:
        raise ProblemError(name, a.shape, "must be a one-dimensional array")
    return a


def height_error(apex: ArrayLike, target: float) -> NDArray:
    """HE: signed difference between the apex of each cycle and the target height (m)."""
    return _arr("apex", apex) - float(target)


def periods(impact_times: ArrayLike) -> NDArray:
    """T: the intervals between successive impacts (s); one fewer than the impacts."""
    t = _arr("impact_times", impact_times)
    if np.any(np.diff(t) <= 0):
        raise ProblemError("impact_times", "not increasing", "must be strictly increasing")
    return np.diff(t)


def _cycles(time: NDArray, impact_times: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """The complete cycles (between successive impacts, at least two samples): the sample
    ranges ``[a, b)`` and the impact ``t_end`` that ends each."""
    edges = np.searchsorted(time, impact_times)
    a, b = edges[:-1], edges[1:]
    keep = (b - a) >= 2
    return a[keep], b[keep], impact_times[1:][keep]


def _per_cycle(x: NDArray, a: NDArray, b: NDArray, ufunc: np.ufunc) -> NDArray:
    """``ufunc.reduce(x[a_i:b_i])`` for each cycle, in one ``reduceat`` call."""
    idx = np.empty(2 * a.size, dtype=np.intp)
    idx[0::2], idx[1::2] = a, b
    padded = np.append(x, x[:1])  # reduceat wants every index below the length
    return ufunc.reduceat(padded, idx)[0::2]


def racket_amplitude(time: ArrayLike, position: ArrayLike, impact_times: ArrayLike) -> NDArray:
    """RA: highest minus lowest racket position within each cycle (m)."""
    t, r, ti = _arr("time", time), _arr("position", position), _arr("impact_times",
                                                                     impact_times)
    a, b, _ = _cycles(t, ti)
    if a.size == 0:
        return np.empty(0)
    return _per_cycle(r, a, b, np.maximum) - _per_cycle(r, a, b, np.minimum)


def activity_period(time: ArrayLike, velocity: ArrayLike, impact_times: ArrayLike,
                    threshold: float = 0.05) -> NDArray:
    """AP: percentage of each cycle during which |racket velocity| exceeds ``threshold`` (5 %)
    of its peak in that cycle (time-weighted on the samples: each sample holds until the next,
    the last one until the impact)."""
    t, v, ti = _arr("time", time), _arr("velocity", velocity), _arr("impact_times",
                                                                     impact_times)
    a, b, t_end = _cycles(t, ti)
    if a.size == 0:
        return np.empty(0)
    w = np.abs(v)
    lengths = b - a
    starts = np.cumsum(lengths) - lengths  # where each cycle begins among the samples
    j = np.arange(lengths.sum()) + np.repeat(a - starts, lengths)  # the cycles' samples
    tj = t[j]
    dur = np.empty_like(tj)
    dur[:-1] = tj[1:] - tj[:-1]
    ends = starts + lengths - 1
    dur[ends] = t_end - tj[ends]
    peak = _per_cycle(w, a, b, np.maximum)
    active = w[j] > np.repeat(threshold * peak, lengths)
    return 100.0 * (np.add.reduceat(np.where(active, dur, 0.0), starts)
                    / np.add.reduceat(dur, starts))


def vhe_gain(height_errors: ArrayLike, racket_velocity_at_next_impact: ArrayLike) -> float:
    """V/HE: least-squares slope of the racket velocity at impact ``k+1`` on ``HE_k`` (1/s).

    Parameters
    ----------
    height_errors
        ``HE_k`` for cycles ``k = 0..n-1``.
    racket_velocity_at_next_impact
        Racket velocity at the impact that ends each cycle, same length.
    """
    he = _arr("height_errors", height_errors)
    rv = _arr("racket_velocity_at_next_impact", racket_velocity_at_next_impact)
    if he.size != rv.size or he.size < 3:
        raise ProblemError("height_errors", he.size, "needs >= 3 values, as many as velocities")
    x = he - he.mean()
    return float(np.dot(x, rv - rv.mean()) / np.dot(x, x))


def lag1_autocorrelation(x: ArrayLike) -> float:
    """AC-1: the correlation coefficient between successive values of a sequence."""
    a = _arr("x", x)
    if a.size < 3:
        raise ProblemError("x", a.size, "needs >= 3 values")
    return float(np.corrcoef(a[:-1], a[1:])[0, 1])


def time_normalized(time: ArrayLike, signal: ArrayLike, impact_times: ArrayLike,
                    n: int = 500) -> NDArray:
    """Each cycle resampled at ``n`` equally time-spaced samples between its two impacts.

    Cycles not covered by ``time`` are left out. One :func:`numpy.interp` call serves every
    cycle (the sample times of all cycles at once).

    Returns
    -------
    ndarray
        ``(n_cycles, n)``; sample ``j`` of a cycle lies at ``t_k + j (t_{k+1} - t_k)/(n-1)``
        (linear interpolation of the signal).
    """
    t, y, ti = _arr("time", time), _arr("signal", signal), _arr("impact_times", impact_times)
    n = option_int("n", n, minimum=1)
    if t.size != y.size:
        raise ProblemError("signal", y.size, f"must have as many samples as time ({t.size})")
    if t.size == 0 or ti.size < 2:
        return np.empty((0, int(n)))
    start, end = ti[:-1], ti[1:]
    keep = (start >= t[0]) & (end <= t[-1])
    grid = np.linspace(start[keep], end[keep], int(n), axis=-1)  # (n_cycles, n)
    return np.interp(grid.ravel(), t, y).reshape(-1, int(n))


def rescale_velocity(velocity: ArrayLike, gravity: float, reference: float = 9.81,
                     mode: Literal["gravity", "period", "peak"] = "period") -> NDArray:
    r"""Velocity profiles brought to a common scale across gravity conditions (Figs 7, 10).

    The paper rescales the velocity traces "by the factor :math:`g_i/g_7` such that the
    velocity peaks are the same"; multiplying slower conditions by :math:`g_i/g_7 < 1` cannot
    equalize the peaks. The default reads it as the velocity per normalized time, which is what
    the time normalization implies and what brings the peaks closest together:

    ``"period"`` (default)
        :math:`v \cdot T_i/T_7 = v\sqrt{g_7/g_i}` (Eq 5);
    ``"gravity"``
        :math:`v \cdot g_7/g_i` (the paper's factor read as a division);
    ``"peak"``
        :math:`v / \max|v|` (each profile to a unit peak).
    """
    v = np.asarray(velocity, dtype=float)
    if not gravity > 0:
        raise ProblemError("gravity", gravity, "must be > 0")
    if mode == "gravity":
        return v * reference / gravity
    if mode == "period":
        return v * np.sqrt(reference / gravity)
    if mode == "peak":
        m = np.max(np.abs(v))
        return v / m if m > 0 else v
    raise ProblemError("mode", mode, "must be 'gravity', 'period' or 'peak'")


def sd_profile(profiles: ArrayLike) -> NDArray:
    """SD across cycles of time-normalized profiles, per time bin (Fig 10)."""
    P = np.asarray(profiles, dtype=float)
    if P.ndim != 2 or P.shape[0] < 2:
        raise ProblemError("profiles", P.shape, "must be (n_cycles >= 2, n_bins)")
    return P.std(axis=0, ddof=1)


# --------------------------------------------------------------------------------------------
# The registry of a trial's summary measures
# --------------------------------------------------------------------------------------------


@dataclass
class TrialData:
    """What a metric reads: a trial's impacts after the dropped ones, its series, its gravity
    and parameters (a simulated :class:`~ocbounce.results.trial.Trial` or a user's recording,
    see :meth:`of`).

    Attributes
    ----------
    impacts
        One row per impact (the columns of ``Trial.impacts``; at least ``time`` and
        ``height_error``).
    series
        The sampled time series (``time``, ``r``, ``r_dot``, ...), possibly empty.
    gravity
        m/s^2.
    parameters
        The formulation's parameters (``target_apex``, ``restitution``, ...).
    """

    impacts: pd.DataFrame
    series: pd.DataFrame
    gravity: float
    parameters: Mapping[str, float]

    @classmethod
    def of(cls, trial: Any, drop_first: int = 6) -> TrialData:
        """The data of a trial (anything with ``impacts``, ``series``, ``gravity`` and
        ``parameters``), without its first ``drop_first`` impacts."""
        drop_first = option_int("drop_first", drop_first, minimum=0)
        d = trial.impacts.iloc[drop_first:]
        if len(d) < 4:
            raise ProblemError("trial", len(trial.impacts), f"has too few impacts after "
                               f"dropping {drop_first}", "at least 4 are needed")
        series = getattr(trial, "series", None)
        return cls(impacts=d, series=series if series is not None else pd.DataFrame(),
                   gravity=float(trial.gravity), parameters=dict(trial.parameters))

    @cached_property
    def height_errors(self) -> NDArray:
        """HE of each cycle (m)."""
        return self.impacts["height_error"].to_numpy(dtype=float)

    @cached_property
    def impact_times(self) -> NDArray:
        """s."""
        return self.impacts["time"].to_numpy(dtype=float)

    @cached_property
    def periods(self) -> NDArray:
        """T between successive impacts (s)."""
        return periods(self.impact_times)

    @cached_property
    def mean_impact_height(self) -> float:
        """Mean ball height at impact (m); NaN without a ``ball_position`` column."""
        if "ball_position" not in self.impacts:
            return float("nan")
        return float(self.impacts["ball_position"].mean())

    def column(self, name: str) -> NDArray:
        """An impact column as floats (a missing column is named in the error)."""
        if name not in self.impacts:
            raise ProblemError("impacts", list(self.impacts.columns), f"have no {name!r} column")
        return self.impacts[name].to_numpy(dtype=float)


@dataclass(frozen=True)
class Metric:
    """One summary measure of a trial: a row of the registry.

    Attributes
    ----------
    name
        Column name in ``summarize``, ``summary.csv``, sweeps and xarray output.
    unit
        Its unit (``"1"`` for dimensionless).
    description
        One line for reports and docs.
    function
        ``function(data: TrialData) -> float``.
    """

    name: str
    unit: str
    description: str
    function: Callable[[TrialData], float]


_REGISTRY: dict[str, Metric] = {}
_ORIGIN: dict[str, str] = {}
"""The module that registered each metric (:data:`ocbounce.registry.ENTRY_POINT` for one of
an entry point)."""
_ENTRY_POINTS_LOADED = False


def register_metric(name: str, unit: str, description: str
                    ) -> Callable[[Callable[[TrialData], float]], Callable[[TrialData], float]]:
    """Decorator: register ``function(data: TrialData) -> float`` as the metric ``name``.

    It then appears in :func:`summarize`, the reproduction's ``summary.csv``, a sweep's runs
    and summary, and :func:`ocbounce.studies.sweep.to_xarray` (with its unit). A name already taken
    is refused (:func:`unregister_metric` first). A metric registered in a script reaches the
    workers of a parallel study through its ``plugins``; an installed one declares an entry
    point in the group ``ocbounce.metrics`` (see :mod:`ocbounce.registry`).
    """
    origin = registry.caller_module()
    if not (isinstance(name, str) and name.isidentifier()):
        raise ProblemError("name", name, "must be an identifier (a column name)")
    if name in _REGISTRY:
        raise ProblemError("name", name, "is already a registered metric",
                           "unregister_metric(name) first to replace it")
    for what, v in (("unit", unit), ("description", description)):
        if not isinstance(v, str):
            raise ProblemError(what, v, "must be a string")

    def deco(function: Callable[[TrialData], float]) -> Callable[[TrialData], float]:
        if not callable(function):
            raise ProblemError("function", function, "must be callable")
        _REGISTRY[name] = Metric(name, unit, description, function)
        _ORIGIN[name] = origin
        return function

    return deco


def _load_entry_points() -> None:
    """Load the metrics of the group ``ocbounce.metrics`` (once): each entry point is a
    function decorated with :func:`register_metric` (importing it registers it) or a
    :class:`Metric`."""
    global _ENTRY_POINTS_LOADED
    if _ENTRY_POINTS_LOADED:
        return
    _ENTRY_POINTS_LOADED = True
    for name in registry.entry_points("metric"):
        if name not in _REGISTRY:
            obj = registry.load_entry_point("metric", name)
            if isinstance(obj, Metric) and obj.name not in _REGISTRY:
                _REGISTRY[obj.name] = obj
        if name not in _REGISTRY:
            raise ProblemError("metric", name, "is declared by an entry point that registers "
                               "no metric of that name", "point it at a function decorated "
                               f"with register_metric({name!r}, ...) or at a Metric")
        _ORIGIN[name] = registry.ENTRY_POINT


def unregister_metric(name: str) -> Metric:
    """Remove a metric from the registry (and return it)."""
    _load_entry_points()
    if name not in _REGISTRY:
        raise ProblemError("name", name, "is not a registered metric",
                           f"registered: {', '.join(_REGISTRY)}")
    _ORIGIN.pop(name, None)
    return _REGISTRY.pop(name)


def registered_metrics() -> dict[str, Metric]:
    """The registry, in its order: ``name -> Metric`` (the entry points' loaded first)."""
    _load_entry_points()
    return dict(_REGISTRY)


def metric_origins() -> dict[str, str]:
    """``name -> module`` that registered each metric (see :func:`ocbounce.registry.reach`)."""
    _load_entry_points()
    return {k: _ORIGIN.get(k, registry.ENTRY_POINT) for k in _REGISTRY}


def metric_names() -> list[str]:
    """Names of the registered metrics, in order."""
    return list(registered_metrics())


def metric_units() -> dict[str, str]:
    """``name -> unit`` of the registered metrics."""
    return {k: m.unit for k, m in registered_metrics().items()}


def _in_thousandths(values: str, sd: bool) -> Callable[[TrialData], float]:
    """The metric ``1000 x`` the mean (``sd``: the SD, ``ddof=1``) of ``TrialData.<values>``
    (m -> mm, s -> ms)."""

    def metric(d: TrialData) -> float:
        x = getattr(d, values)
        return float(1e3 * (x.std(ddof=1) if sd else x.mean()))

    return metric


for _name, _unit, _values, _sd, _text in (
        ("mean_he_mm", "mm", "height_errors", False,
         "mean height error HE = apex - target (Table 3)"),
        ("sd_he_mm", "mm", "height_errors", True, "SD of the height error (Table 3, Fig 5)"),
        ("mean_period_ms", "ms", "periods", False, "mean period T between impacts (Table 3)"),
        ("sd_period_ms", "ms", "periods", True, "SD of the period (Table 3)")):
    register_metric(_name, _unit, _text)(_in_thousandths(_values, _sd))


@register_metric("vhe_gain", "1/s", "V/HE: slope of the racket velocity at impact k+1 on HE_k")
def _vhe(d: TrialData) -> float:
    return vhe_gain(d.height_errors[:-1], d.column("racket_velocity")[1:])


@register_metric("vhe_gain_eq13", "1/s", "V/HE of the optimal deterministic controller (Eq 13)")
def _vhe_eq13(d: TrialData) -> float:
    # Eq 13 needs the mean impact below the target apex (a degenerate trial may not be)
    drop = d.parameters["target_apex"] - d.mean_impact_height
    return float(vhe_gain_optimal(d.gravity, d.parameters["restitution"], drop)) \
        if drop > 0 else float("nan")


@register_metric("ac1", "1", "lag-1 autocorrelation of HE (Fig 6B)")
def _ac1(d: TrialData) -> float:
    return lag1_autocorrelation(d.height_errors)


@register_metric("ra_cm", "cm", "racket amplitude RA: max - min position per cycle (Fig 8A)")
def _ra(d: TrialData) -> float:
    s = d.series
    if not len(s):
        return float("nan")
    return 100.0 * float(np.mean(racket_amplitude(s["time"].to_numpy(), s["r"].to_numpy(),
                                                  d.impact_times)))


@register_metric("ap_pct", "%", "activity period AP: % of the cycle with |r_dot| > 5 % of "
                 "its peak (Fig 8B)")
def _ap(d: TrialData) -> float:
    s = d.series
    if not len(s):
        return float("nan")
    return float(np.mean(activity_period(s["time"].to_numpy(), s["r_dot"].to_numpy(),
                                         d.impact_times)))


def summarize(trial: Any, drop_first: int = 6) -> dict[str, float]:
    """The registered measures of a simulated :class:`~ocbounce.results.trial.Trial`.

    The first ``drop_first`` impacts are discarded (the paper drops 6 of 846). Returns plain
    Python numbers: ``n_impacts`` (an ``int``), every registered metric as a ``float`` (by
    default the columns of ``summary.csv``: ``mean_he_mm, sd_he_mm, mean_period_ms,
    sd_period_ms, vhe_gain, vhe_gain_eq13, ac1, ra_cm, ap_pct``; see :func:`register_metric`)
    and ``mean_impact_height`` (a ``float``, m).
    """
    d = TrialData.of(trial, drop_first)
    out: dict[str, float] = {"n_impacts": int(len(d.impacts))}
    for name, m in registered_metrics().items():
        out[name] = _plain_float(name, m.function(d))
    out["mean_impact_height"] = float(d.mean_impact_height)
    return out


def _plain_float(name: str, value: Any) -> float:
    """A metric's value as a Python ``float`` (a NumPy scalar or 0-d array becomes one; the
    value is unchanged); anything that is not one real number is refused by the metric's
    name."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number,
                                                                     np.ndarray)):
        raise ProblemError(f"metric {name!r}", value, "must return one real number (a float)")
    a = np.asarray(value)
    if a.shape != () or not np.isrealobj(a):
        raise ProblemError(f"metric {name!r}", value, "must return one real number (a float)")
    return float(a)
