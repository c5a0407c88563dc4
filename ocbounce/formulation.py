"""Finding a formulation by name and building the problem a trial needs from it.

A formulation is a module of the ``formulations`` package (e.g. ``formulations.ronsse2010``)
with a ``build(gravity=..., **options) -> CycleProblem`` function.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from types import ModuleType
from typing import Any

from . import _validate as V
from .errors import ProblemError
from .problem import CycleProblem

__all__ = ["load_formulation", "trial_problem"]


def load_formulation(formulation: str | ModuleType) -> ModuleType:
    """The formulation module: ``"ronsse2010"`` -> ``formulations.ronsse2010``; a module is
    returned as it is."""
    if not isinstance(formulation, str):
        if not callable(getattr(formulation, "build", None)):
            raise ProblemError("formulation", formulation,
                               "must be a formulation name or a module with a build() function")
        return formulation
    if not formulation.isidentifier():
        raise ProblemError("formulation", formulation,
                           "is not a module of the formulations package")
    try:
        module = importlib.import_module(f"formulations.{formulation}")
    except ImportError:
        raise ProblemError("formulation", formulation,
                           "is not a module of the formulations package") from None
    if not callable(getattr(module, "build", None)):
        raise ProblemError("formulation", formulation, "has no build() function")
    return module


def trial_problem(formulation: str | ModuleType, build: Mapping[str, Any]) -> CycleProblem:
    """``build(**build)`` of the formulation, for a trial: the problem supplies parameters only.

    A trial starts from the drop, not from the problem's ball state; so when the formulation's
    default ball state does not fit the parameters (a target apex lower than the default drop
    puts it below the ground), the default state is moved half-way between the ground and the
    target instead of refusing the trial. An explicit ``ball`` or ``default_drop`` is never
    changed.
    """
    form = load_formulation(formulation)
    if not isinstance(build, Mapping) or not all(isinstance(k, str) for k in build):
        raise ProblemError("build", build, "must be a mapping of option names to values")
    try:
        return form.build(**build)
    except ProblemError as e:
        if e.parameter != "default_drop" or "ball" in build or "default_drop" in build:
            raise
        defaults = {k: getattr(v, "value", v) for k, v in getattr(form, "PARAMETERS", {}).items()}
        apex = V.real("target_apex", build.get("target_apex", defaults.get("target_apex")))
        floor = V.real("lowest_impact_height",
                       build.get("lowest_impact_height",
                                 defaults.get("lowest_impact_height", 0.0)))
        if not apex > floor:
            raise
        return form.build(**build, default_drop=0.5 * (apex - floor))
