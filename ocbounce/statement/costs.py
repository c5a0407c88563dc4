"""The cost of a cycle as named terms (:class:`CostTerm`): the four of Eq 7
(:func:`paper_cost_terms`) and any a user adds."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import casadi as ca

from ocbounce import _validate as V
from ocbounce.errors import ProblemError
from ocbounce.statement.symbols import Symbols, checked_name, scalar_expr

__all__ = ["CostTerm", "paper_cost_terms"]

@dataclass(frozen=True)
class CostTerm:
    r"""One named term of the cycle cost (Eq 7 and its extensions).

    Parameters
    ----------
    name
        Unique name, e.g. ``"terminal_position"`` or ``"energy"``.
    kind
        ``"terminal"`` (evaluated at the impact, in ``x``, ``target``, parameters) or
        ``"running"`` (integrated over the cycle, :math:`\int_0^T \ell\,dt`, in ``x``, ``u``,
        ``t``, ``target``, parameters).
    expr
        The scalar CasADi expression, *without* the weight.
    weight
        A parameter name, a number, or a CasADi expression in the parameters.
    description
        One line for reports.
    """

    name: str
    kind: Literal["terminal", "running"]
    expr: ca.SX
    weight: str | float | ca.SX = 1.0
    description: str = ""

    def __post_init__(self) -> None:
        checked_name("cost term name", self.name)
        where = f"cost term {self.name!r}"
        if self.kind not in ("terminal", "running"):
            raise ProblemError(f"{where} kind", self.kind, "must be 'terminal' or 'running'")
        object.__setattr__(self, "expr", scalar_expr(f"{where} expr", self.expr))
        w = self.weight
        if isinstance(w, str):
            checked_name(f"{where} weight", w)
        elif isinstance(w, (ca.SX, ca.MX)):
            scalar_expr(f"{where} weight", w)
        else:
            w = V.real(f"{where} weight", w)
            if w < 0:
                raise ProblemError(f"{where} weight", w, "must be >= 0")
            object.__setattr__(self, "weight", w)
        if not isinstance(self.description, str):
            raise ProblemError(f"{where} description", self.description, "must be a string")

    def weight_expr(self, sym: Symbols) -> ca.SX:
        """The weight as a CasADi expression in the parameters."""
        if isinstance(self.weight, str):
            return sym[self.weight]
        return ca.SX(self.weight) if not isinstance(self.weight, ca.SX) else self.weight

    def weighted(self, sym: Symbols) -> ca.SX:
        """``weight * expr``."""
        return self.weight_expr(sym) * self.expr


def paper_cost_terms(sym: Symbols, energy_weight: str | ca.SX = "w_energy",
                     rest_weight: str | ca.SX = "w_rest") -> tuple[CostTerm, ...]:
    r"""The four terms of Eq 7.

    .. math::
        Q = \|r(T) - r_{des}\|^2 + \|\dot r(T) - \dot r_{des}\|^2
            + w_{rest}\int_0^T \|r - r_0\|^2 dt + w_{energy}\int_0^T \|u\|^2 dt

    The weights are continuous-time weights; how the paper's per-step values map onto them is
    the formulation's choice (see :mod:`formulations.ronsse2010`).
    """
    return (
        CostTerm("terminal_position", "terminal", (sym.r - sym.r_des) ** 2, "w_position",
                 "squared racket position error at impact (Eq 7, term 1)"),
        CostTerm("terminal_velocity", "terminal", (sym.r_dot - sym.r_dot_des) ** 2,
                 "w_velocity", "squared racket velocity error at impact (Eq 7, term 2)"),
        CostTerm("rest", "running", (sym.r - sym["rest_position"]) ** 2, rest_weight,
                 "excursion from the rest position r0 (Eq 7, term 3)"),
        CostTerm("energy", "running", sym.u[0] ** 2, energy_weight,
                 "control effort (Eq 7, term 4)"),
    )
