"""Formulations as plug-ins: the :class:`Formulation` protocol, its registry, and trial problems.

A formulation is a problem statement built on :mod:`ocbounce` together with what a
reproduction, a fit or a sweep needs to know about it: its named gravity conditions, its
reference (human) data if it has any, its fidelity targets, its figure annotations and report
text, and how to build the problem of a trial.

A module that defines ``build(gravity=..., **options) -> CycleProblem`` is a formulation,
declared by an entry point of the group ``ocbounce.formulations`` (the built-in ones in
ocbounce's ``pyproject.toml``: ``ronsse2010 = "formulations.ronsse2010"``), found by that name
and wrapped by :class:`ModuleFormulation`, which reads the module-level names it defines (all
optional but ``build``):

- ``GRAVITY_CONDITIONS``: ``{name: m/s^2}``, the named conditions (default: none);
- ``HUMAN_DATA``: ``{condition: {measure: value}}``, the reference data (default: none);
- ``PARAMETERS``: ``{name: object with .value and .unit}`` (a fit's start values and units);
- ``FIDELITY_TARGETS``: ``{name: {"text": ..., "kind": ..., ...}}`` (the kinds:
  :func:`ocbounce.studies.reproduce.evaluate_targets`);
- ``FIGURE_ANNOTATIONS``: ``{metric: [{"condition", "value", "marker", "label"}, ...]}`` or
  ``{metric: note}`` (see :mod:`ocbounce.results.figures`);
- ``QUALITATIVE_RESULTS``: results the text states in words or single numbers;
- ``REFERENCE_COMPARISON``: ``[(measure, rel_diff_column or None), ...]``, the measures
  compared with the reference data;
- ``REPORT``: ``{"title", "comparison", "reference_label", "ablation"}``, text of the
  reproduction report and figures;
- ``TRIAL``: ``{"default_drop": m}``, the option a trial may move (see
  :meth:`ModuleFormulation.trial_problem`);
- ``REFERENCE``: the citation; ``gravity_value(number or name) -> m/s^2``.

So adding a formulation is one new file plus its entry-point line; a module or an object that
implements the protocol itself can also be registered with :func:`register_formulation`
(which a parallel study's workers see through its ``plugins``, :mod:`ocbounce.registry`).
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Mapping, Sequence
from types import ModuleType
from typing import Any, Protocol, runtime_checkable

from ocbounce import _validate as V
from ocbounce import registry
from ocbounce.errors import ProblemError
from ocbounce.statement.ball import desired_racket_velocity
from ocbounce.statement.problem import CycleProblem

__all__ = ["Formulation", "ModuleFormulation", "register_formulation", "available_formulations",
           "formulation_origin",
           "get_formulation", "load_formulation", "trial_problem", "select_conditions",
           "ablation_target"]

DEFAULT_COMPARISON: tuple[tuple[str, str | None], ...] = (
    ("mean_period_ms", "period_rel_diff"), ("sd_he_mm", "sd_he_rel_diff"),
    ("mean_he_mm", None), ("sd_period_ms", "sd_period_rel_diff"))
"""The measures of a reference-data comparison and the name of their relative difference."""


@runtime_checkable
class Formulation(Protocol):
    """What ``reproduce``, ``figures``, ``fit``, ``sweep`` and the CLI need of a formulation."""

    name: str
    conditions: Mapping[str, float]
    """Named gravity conditions (m/s^2), in the order of the reproduction."""
    reference: Mapping[str, Mapping[str, float]] | None
    """Reference (human) data per condition, or ``None``."""
    fidelity_targets: Mapping[str, Mapping[str, Any]]
    """Declarative fidelity targets (see :func:`ocbounce.studies.reproduce.evaluate_targets`)."""
    figure_annotations: Mapping[str, Sequence[Mapping[str, Any]]]
    """Reference points to draw on the figure of a metric."""
    qualitative_results: Mapping[str, Any]
    comparison: Sequence[tuple[str, str | None]]
    report: Mapping[str, str]

    def build(self, **params: Any) -> CycleProblem:
        """The cycle problem for these options and parameters."""

    def trial_problem(self, build: Mapping[str, Any]) -> CycleProblem:
        """The problem a trial starts from (parameters only; see :func:`trial_problem`)."""

    def steady_problem(self, problem: CycleProblem, impact_height: float,
                       build: Mapping[str, Any]) -> CycleProblem:
        """The cycle of ``problem`` that starts after a steady-state impact at
        ``impact_height``."""

    def gravity_value(self, gravity: Any) -> float:
        """A gravity (m/s^2) from a number or a condition name."""

    def parameter(self, name: str) -> tuple[float, str]:
        """Default value and unit of a parameter of ``build``."""


class ModuleFormulation:
    """A :class:`Formulation` read from a module's names (see the module docstring)."""

    def __init__(self, module: ModuleType, name: str | None = None) -> None:
        if not callable(getattr(module, "build", None)):
            raise ProblemError("formulation", getattr(module, "__name__", module),
                               "has no build() function")
        self.module = module
        self.name = name or module.__name__.rsplit(".", 1)[-1]
        self.conditions: Mapping[str, float] = dict(getattr(module, "GRAVITY_CONDITIONS", {}))
        human = getattr(module, "HUMAN_DATA", None)
        self.reference = dict(human) if human else None
        self.fidelity_targets = dict(getattr(module, "FIDELITY_TARGETS", {}))
        self.figure_annotations = dict(getattr(module, "FIGURE_ANNOTATIONS", {}))
        self.qualitative_results = dict(getattr(module, "QUALITATIVE_RESULTS", {}))
        self.comparison = tuple(getattr(module, "REFERENCE_COMPARISON", DEFAULT_COMPARISON))
        self.report = {"title": f"Reproduction of the {self.name} formulation", "ablation": "",
                       **dict(getattr(module, "REPORT", {}))}
        self.trial = dict(getattr(module, "TRIAL", {}))
        self.citation = str(getattr(module, "REFERENCE", ""))

    def __repr__(self) -> str:
        return f"<Formulation {self.name!r} ({len(self.conditions)} conditions)>"

    def build(self, **params: Any) -> CycleProblem:
        return self.module.build(**params)

    def gravity_value(self, gravity: Any) -> float:
        """A gravity (m/s^2): the module's ``gravity_value`` or a condition name / number."""
        fn = getattr(self.module, "gravity_value", None)
        if callable(fn):
            return float(fn(gravity))
        if isinstance(gravity, str):
            if gravity in self.conditions:
                return float(self.conditions[gravity])
            raise ProblemError("gravity", gravity, "must be a number (m/s^2) or one of "
                               f"{', '.join(self.conditions) or '(no named conditions)'}")
        g = V.real("gravity", gravity)
        V.gravity(g)
        return g

    def parameter(self, name: str) -> tuple[float, str]:
        """``(default value, unit)`` of a parameter of the module's ``PARAMETERS`` table."""
        p = getattr(self.module, "PARAMETERS", {}).get(name)
        if p is None:
            known = ", ".join(sorted(getattr(self.module, "PARAMETERS", {})))
            raise ProblemError("parameter", name, f"is not a parameter of {self.name}",
                               f"known parameters: {known}" if known else None)
        return float(getattr(p, "value", p)), str(getattr(p, "unit", ""))

    def trial_problem(self, build: Mapping[str, Any]) -> CycleProblem:
        """``build(**build)`` for a trial: the problem supplies parameters only.

        A trial starts from the drop, not from the problem's ball state. When the module
        declares ``TRIAL = {"default_drop": ...}`` and the default ball state does not fit the
        parameters (a target apex lower than the default drop puts it below the ground), the
        default state is moved half-way between the ground and the target instead of refusing
        the trial. An explicit ``ball`` or ``default_drop`` is never changed.
        """
        try:
            return self.build(**build)
        except ProblemError as e:
            option = "default_drop" if "default_drop" in self.trial else None
            if option is None or e.parameter != option or "ball" in build or option in build:
                raise
            apex = V.real("target_apex",
                          build.get("target_apex", self._default("target_apex")))
            floor = V.real("lowest_impact_height",
                           build.get("lowest_impact_height",
                                     self._default("lowest_impact_height", 0.0)))
            if not apex > floor:
                raise
            return self.build(**build, **{option: 0.5 * (apex - floor)})

    def _default(self, name: str, fallback: Any = None) -> Any:
        p = getattr(self.module, "PARAMETERS", {}).get(name)
        return fallback if p is None else getattr(p, "value", p)

    def steady_problem(self, problem: CycleProblem, impact_height: float,
                       build: Mapping[str, Any]) -> CycleProblem:
        """The cycle of ``problem`` after a steady-state impact at ``impact_height`` (the
        ball leaves it at the speed that brings it to the target apex, Eq 2)."""
        g = problem["gravity"]
        v = math.sqrt(2 * g * (problem["target_apex"] - impact_height))
        return self.build(gravity=g, ball=(impact_height, v), **build)


_REGISTRY: dict[str, Formulation] = {}
_ORIGIN: dict[str, str] = {}
"""The module that registered each formulation (:data:`ocbounce.registry.ENTRY_POINT` for
one loaded from an entry point)."""


def register_formulation(formulation: Formulation | ModuleType, name: str | None = None
                         ) -> Formulation:
    """Register a formulation (a :class:`Formulation` or a module with ``build``) by name.

    A formulation registered in a script reaches the workers of a parallel study only through
    its ``plugins`` (see :mod:`ocbounce.registry`); an installed one declares an entry point
    in the group ``ocbounce.formulations``.
    """
    return _register(formulation, name, registry.caller_module())


def _register(formulation: Formulation | ModuleType, name: str | None, origin: str
              ) -> Formulation:
    form = formulation if not isinstance(formulation, ModuleType) else ModuleFormulation(
        formulation, name)
    if not isinstance(form, Formulation):
        raise ProblemError("formulation", formulation, "does not implement the Formulation "
                           "protocol (name, conditions, reference, build, ...)")
    key = name or form.name
    if not (isinstance(key, str) and key.isidentifier()):
        raise ProblemError("name", key, "must be an identifier")
    _REGISTRY[key] = form
    _ORIGIN[key] = origin
    return form


def formulation_origin(name: str) -> str:
    """The module that registered the formulation ``name`` (looked up first)."""
    get_formulation(name)
    return _ORIGIN[name]


def available_formulations() -> list[str]:
    """Names of the registered formulations and of the entry points of the group
    ``ocbounce.formulations`` (the built-in ones are declared there)."""
    return sorted(set(_REGISTRY) | set(registry.entry_points("formulation")))


def _unknown(name: str) -> ProblemError:
    names = available_formulations()
    close = difflib.get_close_matches(name, names, n=1)
    hint = f"did you mean {close[0]!r}? " if close else ""
    return ProblemError("formulation", name, "is not a known formulation",
                        f"{hint}known formulations: {', '.join(names)}")


def get_formulation(formulation: str | ModuleType | Formulation) -> Formulation:
    """The formulation named ``formulation`` (or the object itself, a module wrapped).

    A name is looked up among the registered formulations, then among the entry points of the
    group ``ocbounce.formulations`` (a module with ``build``, whose ``FORMULATION`` is used
    when it defines one, or a :class:`Formulation`).

    Raises
    ------
    ProblemError
        For an unknown name (with the closest known name), an entry point that cannot be
        loaded or has no ``build``, or anything else.
    """
    if isinstance(formulation, str):
        if formulation in _REGISTRY:
            return _REGISTRY[formulation]
        if formulation not in registry.entry_points("formulation"):
            raise _unknown(formulation)
        obj = registry.load_entry_point("formulation", formulation)
        if isinstance(obj, ModuleType):
            if not callable(getattr(obj, "build", None)):
                raise ProblemError("formulation", formulation, "has no build() function")
            form = getattr(obj, "FORMULATION", None)
            obj = form if isinstance(form, Formulation) else obj
        return _register(obj, formulation, registry.ENTRY_POINT)
    if isinstance(formulation, ModuleType):
        return ModuleFormulation(formulation)
    if isinstance(formulation, Formulation):
        return formulation
    raise ProblemError("formulation", formulation,
                       "must be a formulation name, a Formulation or a module with build()")


load_formulation = get_formulation
"""Alias of :func:`get_formulation`."""


def trial_problem(formulation: str | ModuleType | Formulation, build: Mapping[str, Any]
                  ) -> CycleProblem:
    """The problem of a trial: the formulation's ``trial_problem(build)`` (see
    :meth:`ModuleFormulation.trial_problem`)."""
    form = get_formulation(formulation)
    if not isinstance(build, Mapping) or not all(isinstance(k, str) for k in build):
        raise ProblemError("build", build, "must be a mapping of option names to values")
    return form.trial_problem(build)


def select_conditions(formulation: str | ModuleType | Formulation | Mapping[str, float],
                      gravity: Any) -> list[tuple[str, float]]:
    """``[(name, m/s^2), ...]`` for ``"all"`` (every named condition), a condition name, a
    number, a comma-separated string or a list of these; the conditions are the
    formulation's (or a mapping ``{name: m/s^2}``).

    Raises
    ------
    ProblemError
        Naming ``gravity`` and the offending entry.
    """
    conditions = formulation if isinstance(formulation, Mapping) else get_formulation(
        formulation).conditions
    if gravity is None or gravity == "all":
        if not conditions:
            raise ProblemError("gravity", gravity, "selects no condition: the formulation "
                               "names none", "pass gravities in m/s^2")
        return list(conditions.items())
    items = gravity if isinstance(gravity, (list, tuple)) else str(gravity).split(",")
    out = []
    for g in items:
        g = str(g).strip()
        if g in conditions:
            out.append((g, float(conditions[g])))
            continue
        try:
            v = float(g)
        except ValueError:
            v = float("nan")
        if not (math.isfinite(v) and v > 0):
            raise ProblemError("gravity", g, "must be 'all', a condition name "
                               f"({', '.join(conditions)}) or a positive number (m/s^2)")
        name = next((c for c, x in conditions.items() if math.isclose(x, v, rel_tol=1e-9)),
                    f"g={v:g}")
        out.append((name, v))
    if not out:
        raise ProblemError("gravity", gravity, "selects no condition")
    return out


def ablation_target(problem: CycleProblem, impact_height: float
                     ) -> tuple[float, float] | None:
    """The open-loop ablation's constant desired impact state for an impact height ``b``:
    ``(b, r_dot)`` with ``r_dot`` the steady-state racket velocity of Eq 6 there; ``None``
    when ``b`` is not below the target apex (no steady state)."""
    p = problem.parameters
    b = float(impact_height)
    if not b < p["target_apex"]:
        return None
    g = p["gravity"]
    v = -math.sqrt(2 * g * (p["target_apex"] - b))
    return (b, float(desired_racket_velocity(b, v, g, p["restitution"], p["target_apex"])))
