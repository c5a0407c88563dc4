"""The design of a sweep: :class:`SweepSpec`, its TOML file, its checks and its runs.

Every run is plain data (formulation name, parameters, gravity, seed spawn key) with an id
that hashes everything that determines it (see :mod:`ocbounce.studies.sweep`).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

try:
    import tomllib
except ImportError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

import numpy as np

from ocbounce import registry
from ocbounce._validate import _is_real
from ocbounce._version import __version__
from ocbounce.backends.base import DEFAULT_BACKEND, get_backend
from ocbounce.errors import BackendNotFound, ProblemError, UnknownParameter
from ocbounce.outputs import canonical
from ocbounce.statement.formulation import get_formulation, trial_problem

__all__ = ["SweepSpec", "load_spec", "check_spec", "runs_of", "MAX_COUNT", "spec_key",
           "spec_record"]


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
    controller
        The backend whose controller plans the cycles (see :func:`ocbounce.simulate`).
    plugins
        Modules every worker imports before its first run (and this process before the
        checks): where the formulation, the controller's backend or a metric the sweep uses is
        registered, when it is not ocbounce's own nor an entry point's (see
        :mod:`ocbounce.registry`).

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
    controller: str = DEFAULT_BACKEND
    plugins: Sequence[str] = ()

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
        if not (isinstance(self.controller, str) and self.controller):
            raise ProblemError("controller", self.controller, "must be a backend name")
        object.__setattr__(self, "plugins", registry.check_plugins(self.plugins))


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
    ``[parameters]`` table, fixed build options in ``[build_options]``, plug-in modules as
    ``plugins = ["my_metrics"]``)."""
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except OSError as e:
        raise ProblemError("sweep config", str(path), f"cannot be read: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise ProblemError("sweep config", str(path), f"is not valid TOML: {e}") from None
    unknown = set(data) - {f for f in SweepSpec.__dataclass_fields__}
    if unknown:
        first = sorted(unknown)[0]
        raise ProblemError(first, data[first], f"{sorted(unknown)} are not fields of a "
                           f"sweep (sweep config {path})",
                           f"fields: {', '.join(SweepSpec.__dataclass_fields__)}")
    if "parameters" not in data:
        raise ProblemError("sweep config", str(path), "has no [parameters] table")
    return SweepSpec(**data)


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


def spec_key(obj: Any) -> str:
    return hashlib.sha256(json.dumps(canonical(obj), sort_keys=True).encode()).hexdigest()


def spec_record(spec: SweepSpec) -> dict[str, Any]:
    """What determines every result of a sweep: the spec and the model's version."""

    data = asdict(spec)
    # the fields added later, at their defaults, leave the record (and the store) as it was
    for name, default in _LATER_FIELDS.items():
        if data[name] == default:
            del data[name]
    return {"spec": canonical(data), "ocbounce": __version__}


_LATER_FIELDS: dict[str, Any] = {"controller": DEFAULT_BACKEND, "plugins": ()}


def _run_id(spec: SweepSpec, params: Mapping[str, float], gravity: float, replicate: int,
            spawn_key: Sequence[int]) -> str:

    what = {"formulation": spec.formulation, "impacts": spec.impacts,
            "drop_first": spec.drop_first, "seed": spec.seed,
            "build_options": dict(spec.build_options), "feedback": spec.feedback,
            "ocbounce": __version__, "params": {k: float(v) for k, v in params.items()},
            "gravity": float(gravity), "replicate": int(replicate),
            "spawn_key": [int(k) for k in spawn_key]}
    if spec.controller != _LATER_FIELDS["controller"]:
        what["controller"] = spec.controller
    return spec_key(what)[:16]


def runs_of(spec: SweepSpec) -> list[dict[str, Any]]:
    """The runs of a design, in a deterministic order, each with its seed's spawn key and a
    run id that hashes everything that determines the run (the spec's plug-ins imported
    first)."""
    registry.import_plugins(spec.plugins)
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
        Naming the offending field, e.g. ``parameters.n_vel``, and its value; a plug-in
        module that cannot be imported (``plugins``).
    """
    registry.import_plugins(spec.plugins)
    form = get_formulation(spec.formulation)
    gravities = _gravities(spec, form)
    _check_controller(spec.controller)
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


def _check_controller(name: str) -> None:
    try:
        backend = get_backend(name)
    except BackendNotFound as e:
        raise ProblemError("controller", name, str(e)) from None
    if not backend.capabilities.controller:
        raise ProblemError("controller", name, "is a backend without a closed-loop controller",
                           "`ocbounce backends` lists those with one")


def _check_value(spec: SweepSpec, form: Any, name: str, value: Any, gravity: float) -> None:
    try:
        trial_problem(form, {**dict(spec.build_options), "gravity": gravity, name: value})
    except ProblemError as e:
        if isinstance(e, UnknownParameter):
            raise ProblemError(f"parameters.{name}", value, "is not a parameter that "
                               f"{spec.formulation}.build accepts", e.hint) from None
        raise ProblemError(f"parameters.{name}", value, f"is refused by {spec.formulation}"
                           f".build at g={gravity:g}: {e}") from None
    except (TypeError, ValueError) as e:
        raise ProblemError(f"parameters.{name}", value, "is not accepted by "
                           f"{spec.formulation}.build: {e}") from None
