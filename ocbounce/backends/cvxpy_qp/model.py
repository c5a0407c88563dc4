"""The cvxpy model of one horizon, compiled once and cached, with Parameters for re-solves."""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ocbounce.backends.cvxpy_qp.options import (
    CvxpyOptions,
    HorizonInfo,
)
from ocbounce.errors import ProblemError, UnsupportedProblem
from ocbounce.numerics.cache import StatementCache
from ocbounce.numerics.discretize import (
    CycleGrid,
    psd_factor,
)
from ocbounce.numerics.qp.constraints import (
    ConstraintRows,
)
from ocbounce.statement.problem import CycleProblem


class _Model:
    """The cvxpy problem of one horizon with the target, the initial state and the
    constraint offsets as Parameters (compiled by cvxpy on its first solve, reused after)."""

    def __init__(self, grid: CycleGrid, N: int, n_x: int, rows: list[ConstraintRows],
                 o: CvxpyOptions, scale: float):
        import cvxpy as cp

        self.N, self.n_x = N, n_x
        n_z = grid.free.A.shape[0]
        n_u = grid.free.B.shape[1]
        self.X = cp.Variable((n_x, N + 1), name="x")
        self.U = cp.Variable((n_u, N), name="u")
        self.c = cp.Parameter(n_z - n_x, name="c")
        self.x0 = cp.Parameter(n_x, name="x0")
        cons, obj = self._dynamics_and_cost(cp, grid)
        cons += self._row_constraints(cp, rows)
        self.extra = self._extra_constraints(cp, grid, o)
        cons += [c for _, c, _ in self.extra]
        self.problem = cp.Problem(cp.Minimize(scale * obj), cons)
        self.lock = threading.Lock()  # one solve at a time of this shared, cached object
        if not self.problem.is_dcp(dpp=True):
            raise UnsupportedProblem(
                "the cvxpy model is not DPP-compliant convex (an extra constraint is not "
                "convex, or multiplies Parameters); see cvxpy's DCP and DPP rules")
        self.J = {r.name: r.J for r in rows}

    def _dynamics_and_cost(self, cp: Any, grid: CycleGrid) -> tuple[list, Any]:
        """The initial state and the dynamics of each phase (Eqs 8-9), and the cost of Eq 7
        as sums of squares through the factors of the weights."""
        N, n_x, X, U = self.N, self.n_x, self.X, self.U
        n_z = grid.free.A.shape[0]
        cons = [X[:, 0] == self.x0]
        obj = 0
        n_imp = min(grid.n_impact, N)
        for st, k0, k1 in ((grid.impact, 0, n_imp), (grid.free, n_imp, N)):
            m = k1 - k0
            if m <= 0:
                continue
            ones = np.ones((1, m))
            Axx, Axc, Bx = st.A[:n_x, :n_x], st.A[:n_x, n_x:], st.B[:n_x]
            drift = cp.reshape(Axc @ self.c, (n_x, 1), order="F") @ ones
            cons.append(X[:, k0 + 1:k1 + 1] == Axx @ X[:, k0:k1] + Bx @ U[:, k0:k1] + drift)
            F = psd_factor(st.W)
            if F.shape[0]:
                off = cp.reshape(F[:, n_x:n_z] @ self.c, (F.shape[0], 1), order="F") @ ones
                obj = obj + cp.sum_squares(F[:, :n_x] @ X[:, k0:k1] + F[:, n_z:] @ U[:, k0:k1]
                                           + off)
        Ff = psd_factor(grid.model.terminal_total)
        if Ff.shape[0]:
            obj = obj + cp.sum_squares(Ff[:, :n_x] @ X[:, N] + Ff[:, n_x:] @ self.c)
        return cons, obj

    def _row_constraints(self, cp: Any, rows: list[ConstraintRows]) -> list:
        """The statement's constraint rows, their bounds as Parameters."""
        N, n_x, X, U = self.N, self.n_x, self.X, self.U
        n_u = U.shape[0]
        self.bounds: list[tuple[str, Any, Any]] = []
        self.row_cons: dict[str, tuple] = {}
        cons = []
        for r in rows:
            ku = np.minimum(r.k, N - 1)
            expr = 0
            for j in range(n_x):
                if np.any(r.J[:, j] != 0):
                    expr = expr + cp.multiply(r.J[:, j], X[j, r.k])
            for j in range(n_u):
                if np.any(r.J[:, n_x + j] != 0):
                    expr = expr + cp.multiply(r.J[:, n_x + j], U[j, ku])
            lo = cp.Parameter(r.k.size, name=f"{r.name}_lower") if np.all(
                np.isfinite(r.lower)) else None
            hi = cp.Parameter(r.k.size, name=f"{r.name}_upper") if np.all(
                np.isfinite(r.upper)) else None
            if isinstance(expr, int):  # no coefficient: the rows are constants
                continue
            made = (expr >= lo if lo is not None else None, expr <= hi if hi is not None
                    else None)
            self.bounds.append((r.name, lo, hi))
            self.row_cons[r.name] = made
            cons += [k for k in made if k is not None]
        return cons

    def _extra_constraints(self, cp: Any, grid: CycleGrid, o: CvxpyOptions) -> list:
        """The norm bounds of the options and the user's ``extra_constraints``, each as
        ``(name, constraint, bound)``."""
        X, U, N = self.X, self.U, self.N
        extra: list = []
        if o.input_l1_bound is not None:
            extra.append(("input_l1_bound", grid.dt * cp.sum(cp.abs(U))
                          <= o.input_l1_bound, o.input_l1_bound))
        if o.input_max_bound is not None:
            extra.append(("input_max_bound", cp.max(cp.abs(U)) <= o.input_max_bound,
                          o.input_max_bound))
        if o.extra_constraints is None:
            return extra
        info = HorizonInfo(n_steps=N, dt=grid.dt, t=grid.dt * np.arange(N + 1),
                           n_impact=grid.n_impact)
        try:
            user = o.extra_constraints(X, U, info)
        except Exception as e:  # the user's code: reported under the option's name
            raise ProblemError("extra_constraints", o.extra_constraints,
                               f"raised {type(e).__name__}: {e}",
                               "it receives x (n_x, N + 1), u (n_u, N) and a "
                               "HorizonInfo") from None
        if isinstance(user, cp.constraints.constraint.Constraint):
            user = [user]
        try:
            user = list(user)
        except TypeError:
            raise ProblemError("extra_constraints", o.extra_constraints,
                               "must return a list of cvxpy constraints") from None
        for i, con in enumerate(user):
            if not isinstance(con, cp.constraints.constraint.Constraint):
                raise ProblemError("extra_constraints", type(con).__name__,
                                   "must return cvxpy constraints (e.g. x[0] <= 0.1)")
            extra.append((f"extra_constraints[{i}]", con, None))
        return extra

    def assign(self, c: NDArray, x0: NDArray, rows: list[ConstraintRows]) -> None:
        """Write the data of one solve into the Parameters."""
        self.c.value = c
        self.x0.value = x0
        by = {r.name: r for r in rows}
        for name, lo, hi in self.bounds:
            r = by[name]
            if lo is not None:
                lo.value = r.lower
            if hi is not None:
                hi.value = r.upper

    def extra_violation(self) -> dict[str, float]:
        """cvxpy's own violation of each extra constraint, relative to ``max(1, bound)`` for
        the norm bounds."""
        out = {}
        for name, con, bnd in self.extra:
            v = con.violation()
            v = float(np.max(v)) if np.size(v) else 0.0
            out[name] = v / max(1.0, bnd) if bnd is not None else v
        return out


_MODELS: StatementCache[_Model] = StatementCache(32)


def _model_key(problem: CycleProblem, grid: CycleGrid, N: int, rows: list[ConstraintRows],
               o: CvxpyOptions, scale: float) -> tuple:
    mats = np.concatenate([np.ravel(a) for a in (
        grid.impact.A, grid.impact.B, grid.impact.W, grid.free.A, grid.free.B, grid.free.W,
        grid.model.terminal_total)])
    fin = tuple((r.name, r.k.tobytes(), r.J.tobytes(), bool(np.all(np.isfinite(r.lower))),
                 bool(np.all(np.isfinite(r.upper)))) for r in rows)
    return (id(problem.symbols), tuple(id(c) for c in problem.constraints), int(N),
            grid.dt, grid.n_impact, mats.tobytes(), fin, o.input_l1_bound, o.input_max_bound,
            id(o.extra_constraints) if o.extra_constraints is not None else None, scale)


def _get_model(problem: CycleProblem, grid: CycleGrid, N: int, rows: list[ConstraintRows],
               o: CvxpyOptions, scale: float) -> tuple[_Model, bool]:
    """The cached model of a horizon, or a new one; and whether it was cached."""
    key = _model_key(problem, grid, N, rows, o, scale)
    cached = key in _MODELS
    m = _MODELS.get(key, lambda: _Model(grid, N, problem.symbols.x.numel(), rows, o, scale),
                    (problem.symbols, problem.constraints, o.extra_constraints))
    return m, cached


def clear_cache() -> None:
    """Forget the compiled models (e.g. to time a cold solve)."""
    _MODELS.clear()


@dataclass(frozen=True)
class CycleModel:
    """The backend's cvxpy model of one horizon, its Parameters set to a statement's data.

    Attributes
    ----------
    problem
        The ``cvxpy.Problem`` (objective scaled by ``scale``); the backend's cached object,
        so a solve re-uses its compilation.
    x, u
        Variables: states ``(n_x, N + 1)`` (rows ``r, r_dot, f``) and inputs ``(n_u, N)``.
    target, initial_state
        Parameters: ``[r_des, r_dot_des, 1]`` (Eq 6 at ``T``) and ``x_0``.
    n_steps, dt, scale
        Horizon (steps), grid step (s) and the objective's scale factor (the cost of Eq 7 on
        the grid is ``problem.value / scale``).
    solve_options
        The keyword arguments the backend passes to ``problem.solve`` (solver, tolerances).
    """

    problem: Any
    x: Any
    u: Any
    target: Any
    initial_state: Any
    n_steps: int
    dt: float
    scale: float
    solve_options: Mapping[str, Any]


def _check_constant_rows(grid: CycleGrid, n_x: int) -> None:
    """The augmented state's constant part (target, 1) must stay constant over a step."""
    for st in (grid.impact, grid.free):
        n_z = st.A.shape[0]
        if not (np.allclose(st.A[n_x:, :n_x], 0.0) and np.allclose(st.B[n_x:], 0.0)
                and np.allclose(st.A[n_x:, n_x:], np.eye(n_z - n_x))):
            raise UnsupportedProblem("the discretized plant changes the constant part of the "
                                     "augmented state; the cvxpy model needs it constant")
