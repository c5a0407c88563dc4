"""Optional constraints of a cycle (:class:`Constraint`): bounds on a state or input
(:func:`bound`), no early contact with the ball (:func:`no_early_contact`), and the admissible
impact times of a ball flight (:func:`admissible_range`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import casadi as ca

from ocbounce import _validate as V
from ocbounce.errors import ProblemError
from ocbounce.statement import ball as ballmod
from ocbounce.statement.symbols import Symbols, check_symbols, checked_name, scalar_expr

__all__ = ["Constraint", "no_early_contact", "bound", "admissible_range"]

@dataclass(frozen=True)
class Constraint:
    """An optional constraint on the cycle (honoured by the backends that support constraints).

    Parameters
    ----------
    name
        Unique name.
    expr
        Scalar CasADi expression in ``x``, ``u``, ``t``, ``T``, ``target`` and parameters.
    lower, upper
        Bounds, ``lower <= expr <= upper`` (use ``-inf``/``inf`` for one-sided constraints).
    kind
        ``"path"``: enforced at every time of the cycle with ``t >= start``;
        ``"terminal"``: at the impact.
    start
        For path constraints, the time after the last impact from which the constraint holds
        (s), or ``"impact_phase"`` for the end of the impact phase (no early contact starts
        there, when ball and racket have separated).
    end
        For path constraints, the constraint holds until ``T - end`` (s before the impact).
    description
        One line for reports.
    """

    name: str
    expr: ca.SX
    lower: float = -math.inf
    upper: float = math.inf
    kind: Literal["path", "terminal"] = "path"
    start: float | Literal["impact_phase"] = 0.0
    end: float = 0.0
    description: str = ""

    def __post_init__(self) -> None:
        checked_name("constraint name", self.name)
        where = f"constraint {self.name!r}"
        object.__setattr__(self, "expr", scalar_expr(f"{where} expr", self.expr))
        lo = V.real(f"{where} lower", self.lower, allow_inf=True)
        hi = V.real(f"{where} upper", self.upper, allow_inf=True)
        if not lo <= hi:
            raise ProblemError(f"{where} bounds", (lo, hi), "lower must not exceed upper")
        if lo == math.inf or hi == -math.inf:
            raise ProblemError(f"{where} bounds", (lo, hi), "can never hold")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)
        if self.kind not in ("path", "terminal"):
            raise ProblemError(f"{where} kind", self.kind, "must be 'path' or 'terminal'")
        if not (isinstance(self.start, str) and self.start == "impact_phase"):
            start = V.real(f"{where} start", self.start)
            if start < 0:
                raise ProblemError(f"{where} start", start,
                                   "must be >= 0 (s after the last impact) or 'impact_phase'")
            object.__setattr__(self, "start", start)
        end = V.real(f"{where} end", self.end)
        if end < 0:
            raise ProblemError(f"{where} end", end, "must be >= 0 (s before the impact)")
        object.__setattr__(self, "end", end)
        if not isinstance(self.description, str):
            raise ProblemError(f"{where} description", self.description, "must be a string")


def no_early_contact(sym: Symbols, margin: float = 0.0, start: str | float = "impact_phase",
                     end: float | None = None, name: str = "no_early_contact") -> Constraint:
    """The hybrid constraint ``r(t) <= b(t) - margin`` before the impact.

    Parameters
    ----------
    sym
        The problem's symbols.
    margin
        Clearance between racket and ball (m, >= 0).
    start
        Time after the last impact from which it holds; ``"impact_phase"`` (default) means the
        end of the impact phase, when ball and racket have separated.
    end
        It holds until ``T - end``. Required (> 0) with a clearance: a margin > 0 up to the
        impact contradicts the contact at ``T`` (the racket would have to jump the margin in
        an instant), so the answer would depend on where a backend samples the constraint.
        Default 0 for ``margin = 0``.
    """
    check_symbols(sym)
    margin = V.real("margin", margin)
    V.nonnegative("margin", margin)
    if end is None:
        if margin > 0:
            raise ProblemError("end", end, "must be given (> 0) with a clearance margin > 0",
                               "e.g. end=0.03: the clearance holds until 30 ms before impact")
        end = 0.0
    end = V.real("end", end)
    V.nonnegative("end", end)
    if isinstance(start, str) and start == "impact_phase":
        start_val: float | str = start
    else:
        start_val = V.real("start", start)
        V.nonnegative("start", start_val)
    checked_name("name", name)
    b, _ = sym.ball()
    return Constraint(name, sym.r - b, upper=-margin, kind="path", start=start_val,
                      end=end,
                      description=f"racket stays {margin:g} m below the ball until "
                                  f"{end:g} s before impact")


def bound(sym: Symbols, variable: str, lower: float = -math.inf, upper: float = math.inf,
          name: str | None = None) -> Constraint:
    """A bound on a state or input along the cycle, e.g. ``bound(sym, "f", -5, 5)``.

    Parameters
    ----------
    sym
        The problem's symbols.
    variable
        A state or input name, e.g. ``"r"``, ``"r_dot"``, ``"f"`` (the state of Eqs 8-9) or
        ``"u"`` (the input).
    lower, upper
        The bounds (``-inf``/``inf`` for one side); ``lower <= upper``.
    name
        Default ``"<variable>_bounds"``.
    """
    check_symbols(sym)
    names = (*sym.state_names, *sym.input_names)
    if not isinstance(variable, str) or variable not in names:
        raise ProblemError("variable", variable, f"must be one of {names}")
    lower = V.real("lower", lower, allow_inf=True)
    upper = V.real("upper", upper, allow_inf=True)
    if not lower <= upper:
        raise ProblemError("lower", lower, f"must not exceed upper={upper!r}")
    if lower == -math.inf and upper == math.inf:
        raise ProblemError("lower", lower, "and upper=inf constrain nothing",
                           "give a finite lower or upper bound, or leave the bound out")
    if lower == math.inf or upper == -math.inf:
        raise ProblemError("lower" if lower == math.inf else "upper",
                           lower if lower == math.inf else upper, "leaves no admissible value")
    if name is not None:
        checked_name("name", name)
    return Constraint(name or f"{variable}_bounds", sym[variable], lower=lower, upper=upper,
                      kind="path", description=f"{lower:g} <= {variable} <= {upper:g}")


def admissible_range(ball_position: float, ball_velocity: float, gravity: float,
                     target_apex: float, lowest_impact_height: float, min_time: float = 0.0,
                     bounds: tuple[float, float] | None = None) -> tuple[float, float]:
    """Admissible impact times of a ball flight (Eq 1): the descending branch, below the target
    apex, above ``lowest_impact_height``, not before ``min_time``, within ``bounds``.

    Raises
    ------
    ProblemError
        If the range is empty.
    """
    inputs = dict(ball_position=ball_position, ball_velocity=ball_velocity,
                  target_apex=target_apex, lowest_impact_height=lowest_impact_height,
                  min_time=min_time)
    x = {k: V.real(k, v) for k, v in inputs.items()}
    g = V.real("gravity", gravity)
    V.gravity(g)
    x["gravity"] = g
    if bounds is not None:
        bounds = V.pair("impact_time_bounds", bounds, allow_inf=True)
    b0, v0 = x["ball_position"], x["ball_velocity"]
    try:
        lo = max(v0 / g, 0.0, x["min_time"])
        t_apex_target = ballmod.time_at_height(b0, v0, g, x["target_apex"], "descending")
        hi = ballmod.time_at_height(b0, v0, g, x["lowest_impact_height"], "descending")
    except ProblemError:  # an overflow, reported under this function's names
        V.finite_result(math.inf, x)
    V.finite_result(lo, x)
    if not math.isnan(t_apex_target):
        lo = max(lo, t_apex_target)
    if math.isnan(hi):
        hi = 0.0
    by_bounds = bounds is not None and hi > lo  # else the ball state alone leaves no time
    if by_bounds:
        lo = max(lo, bounds[0])
        hi = min(hi, bounds[1])
    if not hi > lo:
        given = ", ".join(f"{k}={v:g}" for k, v in x.items())
        raise ProblemError(
            "impact_time_bounds" if by_bounds else "ball state", bounds if by_bounds
            else (b0, v0),
            f"leave no admissible impact time (descending branch gives [{lo:.4g}, "
            f"{hi:.4g}] s with {given})",
            "check the ball state, lowest_impact_height and impact_time_bounds",
        )
    return float(lo), float(hi)
