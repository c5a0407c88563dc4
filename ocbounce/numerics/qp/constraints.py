r"""The statement's constraints as affine rows on ``[x; u]`` at a horizon's grid nodes.

Shared by the QP backends (``osqp`` assembles the rows into its sparse matrix, ``cvxpy`` into
its model): each constraint of the statement that is affine in the racket state and input,
:math:`\text{expr} = J(t, T, \text{target}, p)\,[x; u] + e_0(t, T, \text{target}, p)`, is
compiled once per statement (:func:`affine_functions`) and evaluated at every grid node of its
window in one call (:func:`constraint_rows`); :func:`horizon_rows` gives the rows of all the
constraints of a horizon with the offsets moved to the bounds."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ocbounce.errors import ProblemError, UnsupportedProblem
from ocbounce.numerics.cache import StatementCache
from ocbounce.numerics.discretize import linear_quadratic
from ocbounce.statement.problem import CycleProblem

_AFFINE: StatementCache[list] = StatementCache()


def affine_functions(problem: CycleProblem) -> list:
    """Affine coefficients of each constraint: ``expr = a(t) . [x; u] + e0(t)``, compiled once
    per statement (the cache keeps the expressions alive, so the ids in its key stay valid)."""
    key = (id(problem.symbols), tuple(id(c) for c in problem.constraints))
    return _AFFINE.get(key, lambda: _affine(problem), (problem.symbols, problem.constraints))


def _affine(problem: CycleProblem) -> list:
    s = problem.symbols
    xu = ca.vertcat(s.x, s.u)
    out = []
    for c in problem.constraints:
        e = ca.SX(c.expr)
        J = ca.jacobian(e, xu)
        if ca.depends_on(J, xu):
            raise NotAffine(c.name)
        e0 = ca.substitute(e, xu, ca.DM.zeros(xu.shape))
        out.append((c, ca.Function(f"aff_{c.name}", [s.t, s.T, s.target, s.p], [J, e0])))
    return out


class NotAffine(Exception):
    """A constraint of the statement is not affine in the racket state and input (its name
    is the argument)."""


def qp_refusal(problem: CycleProblem, alternative: str = "") -> str | None:
    """Why a statement is not a QP on the grid (its cost not linear-quadratic, or a constraint
    not affine in the racket state and input), or None; ``alternative`` is appended to the
    advice for a non-affine constraint."""
    try:
        linear_quadratic(problem)
        affine_functions(problem)
    except UnsupportedProblem as e:
        return str(e)
    except NotAffine as e:
        return (f"constraint {e.args[0]!r} is not affine in the racket state and input; "
                f"use the collocation backend for non-linear constraints{alternative}")
    return None


def affine_rows(fn: ca.Function, t: NDArray, T: NDArray, target: NDArray, p: NDArray
                ) -> tuple[NDArray, NDArray]:
    """Coefficients ``(n, n_x + 1)`` on ``[x; u]`` and offsets ``(n,)`` of a constraint at the
    times ``t`` of horizons ending at ``T`` with targets ``target`` (``(n_target, n)``), in one
    call."""
    n = t.size
    n_xu = fn.size1_out(0) * fn.size2_out(0)
    if n == 0:
        return np.zeros((0, n_xu)), np.zeros(0)
    F = fn.map(n) if n > 1 else fn
    Jm, e0m = F(t.reshape(1, n), np.broadcast_to(T, (n,)).reshape(1, n),
                np.asarray(target, float).reshape(fn.size1_in(2), n), np.repeat(p[:, None], n, 1))
    return np.array(Jm, float).reshape(n, n_xu), np.array(e0m, float).ravel()


def path_nodes(problem: CycleProblem, con: Any, N: int, dt: float) -> NDArray:
    """Grid indices of a path constraint's window ``[start, T - end]`` in a horizon of ``N``
    steps, the impact instant ``x_N`` included when it lies in the window."""
    start = problem.constraint_start(con)
    t_all = dt * np.arange(N + 1)
    return np.flatnonzero((t_all >= start - 1e-12) & (t_all <= N * dt - con.end + 1e-12))


def constraint_rows(problem: CycleProblem, con: Any, fn: ca.Function, N: int, dt: float,
                    c: NDArray, p: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """Grid indices, coefficients ``(n, n_x + 1)`` and offsets of a constraint's rows in a
    horizon of ``N`` steps of ``dt`` with the constants ``c = [target, 1]``: a path constraint
    at every grid node of ``[start, T - end]`` (the impact instant ``x_N`` included, without an
    input there: the input at ``T`` is ``u_{N-1}``'s, already constrained at ``N - 1``), a
    terminal constraint at ``x_N``."""
    T = N * dt
    nt = c.size - 1
    nx = problem.n_x
    if con.kind == "terminal":
        J, e0 = affine_rows(fn, np.array([T]), np.array([T]), c[:nt, None], p)
        if np.any(J[:, nx:] != 0):
            raise ProblemError(f"constraint {con.name!r}", "depends on u",
                               "a terminal constraint is a function of the impact state")
        return np.array([N]), J, e0
    ks = path_nodes(problem, con, N, dt)
    Js, e0s = affine_rows(fn, dt * ks, np.full(ks.size, T),
                          np.repeat(c[:nt, None], ks.size, 1), p)
    if ks.size and ks[-1] == N and np.any(Js[-1, nx:] != 0):
        # u at the impact instant is u_{N-1}'s, already held at N-1
        ks, Js, e0s = ks[:-1], Js[:-1], e0s[:-1]
    return ks, Js, e0s


@dataclass(frozen=True)
class ConstraintRows:
    """One constraint's rows in a horizon: grid indices, coefficients on ``[x_k; u_k]`` and
    the bounds on ``J [x_k; u_k]`` (the offsets moved to the bounds).

    Attributes
    ----------
    name
        The constraint's name.
    k
        Grid indices of the rows (``(n,)``).
    J
        Coefficients ``(n, n_x + n_u)``.
    lower, upper
        Bounds ``(n,)`` (``-inf``/``inf`` where the constraint has none).
    """

    name: str
    k: NDArray
    J: NDArray
    lower: NDArray
    upper: NDArray


def horizon_rows(problem: CycleProblem, functions: list, N: int, dt: float, c: NDArray
                 ) -> list[ConstraintRows]:
    """The rows of every constraint with rows in a horizon (:func:`constraint_rows`), in the
    statement's order; ``functions`` is :func:`affine_functions` of the statement."""
    p = problem.p
    out = []
    for con, fn in functions:
        ks, J, e0 = constraint_rows(problem, con, fn, N, dt, c, p)
        if ks.size:
            out.append(ConstraintRows(con.name, ks, J, con.lower - e0, con.upper - e0))
    return out
