"""The checks of a :class:`~ocbounce.statement.problem.CycleProblem`'s values at
construction: the parameters' values and ranges, the cost terms, the constraints, the symbols
every expression uses, and the scale of the ball flight over the admissible impact times. Each
raises :class:`~ocbounce.errors.ProblemError` naming the parameter and its value."""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

from ocbounce import _validate as V
from ocbounce.errors import ProblemError

__all__ = ["check_values", "check_terms", "check_constraints", "check_free_symbols",
           "check_scale"]

MAX_MAGNITUDE = 1e100
"""The largest magnitude of a parameter: products of three of them stay finite in double
precision (largest 1.8e308)."""

_POSITIVE = ("gravity",)
_NONNEGATIVE = ("impact_duration", "signal_noise", "n_pos", "n_vel")


def check_scale(problem: Any) -> None:
    """The admissible range is not empty and the target of Eq 6 is finite over it: values
    so large or small that the ball flight overflows are named here, not in a backend."""
    lo, hi = problem.admissible_impact_times()  # raises if empty
    p = problem.parameters
    _check_windows(problem, hi)
    names = ("gravity", "ball_position", "ball_velocity", "target_apex", "restitution")
    if not problem.target_is_eq6:
        try:
            problem.target_at(np.array([lo, hi]))
        except ProblemError:
            raise ProblemError(
                "target_law", problem.target_law,
                f"gives a target that is not finite at the admissible impact times "
                f"[{lo:.6g}, {hi:.6g}] s",
                "e.g. Eq 6's square root at the apex, negative by rounding: clamp the "
                "height with casadi.fmin(b, target_apex)") from None
        return
    try:
        target = problem.target_at(np.array([lo, hi]))
    except ProblemError:
        target = np.array([math.inf])
    V.finite_result(target, {k: p[k] for k in names})


def _check_windows(problem: Any, hi: float) -> None:
    """Each constraint constrains something: a finite bound, and a path constraint's window
    ``[start, T - end]`` not empty at the latest admissible impact time ``hi``."""
    for c in problem.constraints:
        if c.lower == -math.inf and c.upper == math.inf:
            raise ProblemError(f"constraint {c.name!r} bounds", (c.lower, c.upper),
                               "constrain nothing (both infinite)",
                               "give a finite lower or upper bound, or leave it out")
        if c.kind != "path":
            continue
        start = problem.impact_duration if c.start == "impact_phase" else float(c.start)
        if not start < hi - c.end:
            raise ProblemError(f"constraint {c.name!r} end", c.end,
                               f"leaves no time for it to hold: from {start:.6g} s to T - "
                               f"{c.end:g} s is empty for every admissible impact time "
                               f"(T <= {hi:.6g} s)", "use a smaller end (or start)")


def check_values(problem: Any) -> None:
    """The parameters' values: ranges, and the racket, ball and target apex in order."""
    p = problem.parameters
    for k, v in p.items():
        if isinstance(v, float) and abs(v) > MAX_MAGNITUDE:
            raise ProblemError(k, v, f"is too large in magnitude (above {MAX_MAGNITUDE:.0e})",
                               "use values of physical size (SI units): the squares and "
                               "products of a few parameters must stay finite in double "
                               "precision")
    V.gravity(p["gravity"])
    V.restitution(p["restitution"])
    for k in (*_POSITIVE, *problem.plant.positive):
        V.positive(k, p[k])
    for k in (*_NONNEGATIVE, *problem.plant.nonnegative):
        V.nonnegative(k, p[k])
    for k in problem.target_noise.values():
        V.nonnegative(k, p[k])
    apex = p["target_apex"]
    start = problem.plant.initial[problem.plant.position_index]
    if not apex > p[start]:
        raise ProblemError("target_apex", apex,
                           f"must be above the racket ({start}={p[start]!r})",
                           "the ball must be sent up to a target above the impact")
    if p[start] > p["ball_position"] + 1e-9:
        raise ProblemError(start, p[start],
                           f"must not be above the ball (ball_position={p['ball_position']})")
    if not p["lowest_impact_height"] < apex:
        raise ProblemError("lowest_impact_height", p["lowest_impact_height"],
                           f"must be below target_apex={apex}")
    if p["ball_position"] < p["lowest_impact_height"]:
        raise ProblemError("ball_position", p["ball_position"],
                           f"is below the lowest impact height (lowest_impact_height="
                           f"{p['lowest_impact_height']} m)",
                           "the last impact cannot have happened below the ground")
    if problem.impact_time_bounds is not None:
        lo, hi = problem.impact_time_bounds
        if lo < 0:
            raise ProblemError("impact_time_bounds", problem.impact_time_bounds,
                               "must not start before the last impact (lower >= 0)")
        if not lo < hi:
            raise ProblemError("impact_time_bounds", problem.impact_time_bounds,
                               "must be an increasing pair (lower, upper)")
        if hi <= p["impact_duration"]:
            raise ProblemError(
                "impact_time_bounds", problem.impact_time_bounds,
                f"must end after the impact phase (impact_duration={p['impact_duration']} s)",
                "a cycle cannot be shorter than the impact phase",
            )


def _allowed(problem: Any, kind: str) -> list[ca.SX]:
    """The symbols an expression of ``kind`` (terminal or running) may use."""
    s = problem.symbols
    base = [s.x, s.t, s.T, s.target, s.p]
    return base if kind == "terminal" else base + [s.u]


def check_terms(problem: Any) -> None:
    """Unique, scalar cost terms in the problem's symbols, each weight a number >= 0."""
    names = [t.name for t in problem.cost_terms]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise ProblemError("cost_terms", sorted(dup), "names must be unique")
    for term in problem.cost_terms:
        if term.kind not in ("terminal", "running"):
            raise ProblemError(f"cost term {term.name!r} kind", term.kind,
                               "must be 'terminal' or 'running'")
        expr = ca.SX(term.expr)
        if expr.shape != (1, 1):
            raise ProblemError(f"cost term {term.name!r}", expr.shape, "must be scalar")
        if term.kind == "terminal" and ca.depends_on(expr, problem.symbols.u):
            raise ProblemError(f"cost term {term.name!r}", "depends on u",
                               "a terminal term is a function of the impact state only")
        if isinstance(term.weight, str) and term.weight not in problem.parameters:
            raise ProblemError(f"cost term {term.name!r} weight", term.weight,
                               "names no parameter", "add it to the parameters")
        check_free_symbols(problem, f"cost term {term.name!r}", expr, "running")
        w = problem.evaluate(term.weight_expr(problem.symbols))
        if not (np.isfinite(w) and w >= 0):
            if isinstance(term.weight, str):
                raise ProblemError(term.weight, problem.parameters[term.weight],
                                   f"must be >= 0 (weight of cost term {term.name!r})")
            used = [v.name() for v in ca.symvar(term.weight_expr(problem.symbols))]
            values = ", ".join(f"{k}={problem.parameters[k]!r}" for k in used
                               if k in problem.parameters)
            raise ProblemError(f"weight of cost term {term.name!r}", w,
                               f"must be a finite number >= 0 (from {values})")


def check_constraints(problem: Any) -> None:
    """Unique constraints in the problem's symbols, each window and bound valid."""
    names = [c.name for c in problem.constraints]
    if len(set(names)) != len(names):
        raise ProblemError("constraints", names, "names must be unique")
    for c in problem.constraints:
        check_free_symbols(problem, f"constraint {c.name!r}", ca.SX(c.expr), "running")
        if not c.lower <= c.upper:
            raise ProblemError(f"constraint {c.name!r} bounds", (c.lower, c.upper),
                               "lower must not exceed upper")
        if c.kind not in ("path", "terminal"):
            raise ProblemError(f"constraint {c.name!r} kind", c.kind,
                               "must be 'path' or 'terminal'")
        V.nonnegative(f"constraint {c.name!r} end", c.end)


def check_free_symbols(problem: Any, what: str, expr: ca.SX, kind: str) -> None:
    """``expr`` (named ``what``) uses only the problem's symbols."""
    allowed = ca.vertcat(*[ca.vec(a) for a in _allowed(problem, kind)])
    allowed_names = {allowed[i].name() for i in range(allowed.numel())}
    stray = [s.name() for s in ca.symvar(expr) if s.name() not in allowed_names]
    if stray:
        raise ProblemError(what, stray, "uses symbols that are not part of the problem",
                           "build expressions from problem.symbols")
