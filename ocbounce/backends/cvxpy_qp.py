r"""The ``cvxpy`` backend: the cycle QP of the ``osqp`` backend, modeled in cvxpy.

The same problem as ``osqp`` (and on the same zero-order-hold grid as ``lqg``,
:func:`ocbounce.numerics.discretize.cycle_grid`): racket states :math:`x_0..x_N` and inputs
:math:`u_0..u_{N-1}` are the variables, the exactly discretized plant (Eqs 8-9) is an equality
constraint per phase, and the cost of Eq 7 on the grid is a sum of squares through a factor
:math:`F^\top F = W` of each stage and terminal weight,

.. math::
    \min_{x,u}\ \sum_{k<N} \|F_k [x_k; c; u_k]\|^2 + \|F_f [x_N; c]\|^2
    \quad\text{s.t.}\quad x_{k+1} = A_k [x_k; c] + B_k u_k,\ x_0 = \bar x_0,\
    l \le a_i^\top [x_k; u_k] \le u,

with :math:`c = [r_{des}, \dot r_{des}, 1]` (Eq 6 at :math:`T = N dt`). The model is written
independently of the osqp backend's hand-assembled matrices (its own dynamics blocks, its own
least-squares cost, its own constraint rows), so ``compare(problem, ["osqp", "cvxpy"])`` is a
real check of both.

**What cvxpy adds.** Any installed cvxpy solver (``solver="CLARABEL"`` by default, ``"OSQP"``,
``"SCS"``, ...), and convex constraints beyond the statement's affine ones:

* ``input_l1_bound``: :math:`\sum_k |u_k|\, dt \le` bound, the L1 norm of the held input
  (N s), an effort budget;
* ``input_max_bound``: :math:`\max_k |u_k| \le` bound (N);
* ``extra_constraints``: a callable ``f(x, u, info) -> list of cvxpy constraints`` on the
  state variable ``x`` (``(n_x, N + 1)``, rows ``r, r_dot, f``) and the input ``u``
  (``(n_u, N)``) of each horizon; ``info`` is a :class:`HorizonInfo` (grid times, ``dt``,
  ``N``, the impact-phase steps). The constraints must be DPP-compliant convex cvxpy
  constraints (a non-convex one is refused with cvxpy's reason). They are checked after the
  solve by cvxpy's own ``violation()`` (:data:`EXTRA_TOLERANCE`).

These extra constraints can only raise a horizon's cost, so the free-time bound below stays
valid with them.

**Parameters.** The target ``c`` and the initial state are cvxpy ``Parameter`` objects, and so
are the offsets of every constraint row (e.g. the ball's height in no early contact). A model
is compiled once per statement and horizon (cached by the statement's symbolic identity, the
horizon, the grid matrices, the constraint coefficients, the solver and the extra
constraints); a re-solve with new numbers (``problem.with_parameters(ball_position=...,
racket_position=...)``, ``impact_time=T``) only assigns the Parameters, and cvxpy reuses its
canonicalization. :func:`cycle_model` hands out that cvxpy model itself (variables,
Parameters and the solve options) for direct use; ``python benchmarks/bench_cvxpy.py`` times
both paths against the osqp backend's ``CycleQPSolver``.

**Free time.** ``search="bound"`` (default), exact over the grid: every grid horizon of the
admissible range has two kinds of lower bounds of its QP, the unconstrained optimum (one
Riccati sweep gives it for every horizon, :func:`ocbounce.numerics.riccati.horizon_costs`) and,
once a QP with active constraints is solved, the Lagrangian dual bound of its multipliers
carried to every other horizon (weak duality; computed for all horizons at once by
:class:`~ocbounce.numerics.qp.bounds.LagrangianBounds`, shared with the osqp backend, as is the
branch and bound, :func:`ocbounce.numerics.qp.search.branch_and_bound`). Horizons are solved in
increasing order of their best bound until the next bound is not below the best QP cost found
(relative slack :data:`BOUND_RTOL`): every horizon left out provably costs more, and the result is
``certified``. Without constraints one QP is solved; with the clearance "5 cm until 0.1 s
before the impact" one or two (``dual_bounds=False``: the unconstrained bounds rule out few
horizons and the search approaches a full scan). ``search="exhaustive"``: every horizon. The
status is ``OPTIMAL`` only when every horizon the bounds do not rule out was solved to
``optimal`` (or proved infeasible); otherwise it is ``INACCURATE`` (a usable answer, the grid
minimum not proven) and the message says why.

**Solver statuses** map to :class:`~ocbounce.results.solution.Status` (``optimal`` -> ``OPTIMAL``,
``optimal_inaccurate`` -> ``INACCURATE``, ``infeasible`` -> ``INFEASIBLE``, ``user_limit`` ->
``MAX_ITER``, a ``SolverError`` -> ``FAILED``), each with the solver's own words.
"""

from __future__ import annotations

import functools
import math
import threading
import time as _time
import warnings
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ocbounce._validate import option_bool, option_choice, option_float, option_int, option_mapping
from ocbounce.backends.base import (
    Backend,
    grid_qp_capabilities,
    make_options,
    register_backend,
)
from ocbounce.errors import BackendUnavailable, ProblemError, UnsupportedProblem
from ocbounce.numerics.discretize import (
    CycleGrid,
    cycle_grid,
    psd_factor,
    trajectory_cost_terms,
)
from ocbounce.numerics.grid import check_impact_time, grid_horizons
from ocbounce.numerics.qp.bounds import BOUND_RTOL, LagrangianBounds, unconstrained_costs
from ocbounce.numerics.qp.constraints import (
    ConstraintRows,
    affine_functions,
    horizon_rows,
    qp_refusal,
)
from ocbounce.numerics.qp.search import Tried, branch_and_bound
from ocbounce.numerics.riccati import RiccatiBreakdown
from ocbounce.results.solution import CheckTolerances, CycleSolution, Status, ZOHInterpolant
from ocbounce.statement.problem import CycleProblem

__all__ = ["CvxpyOptions", "CvxpyBackend", "HorizonInfo", "CycleModel", "cycle_model",
           "clear_cache", "installed_solvers", "cvxpy_status", "QP_SOLVERS", "BOUND_RTOL",
           "EXTRA_TOLERANCE"]

EXTRA_TOLERANCE = 1e-6
"""Largest violation of an extra (cvxpy) constraint accepted in a success, relative to
``max(1, bound)`` for the norm bounds and absolute for ``extra_constraints``."""

QP_SOLVERS = ("CLARABEL", "OSQP", "SCS", "ECOS", "PIQP", "PROXQP", "QOCO", "CVXOPT", "DAQP",
              "GUROBI", "MOSEK", "CPLEX", "XPRESS", "COPT", "HIGHS")
"""cvxpy solvers that accept a QP (``solver`` must name one; it must also be installed)."""

_TOL_NAMES: Mapping[str, Callable[[float, int | None], dict[str, Any]]] = {
    "CLARABEL": lambda e, it: {"tol_gap_abs": e, "tol_gap_rel": e, "tol_feas": e,
                               **({"max_iter": it} if it else {})},
    "OSQP": lambda e, it: {"eps_abs": e, "eps_rel": e, "polishing": False,
                           "max_iter": it or 200_000},
    "SCS": lambda e, it: {"eps_abs": e, "eps_rel": e, **({"max_iters": it} if it else {})},
}
"""How ``eps`` and ``max_iter`` are spelled for the solvers whose tolerances are set here;
any other solver gets only ``solver_options``."""


@dataclass(frozen=True)
class HorizonInfo:
    """What an ``extra_constraints`` callable knows of the horizon it constrains.

    Attributes
    ----------
    n_steps
        Horizon ``N`` (grid steps); the impact is at ``t[-1] = N dt``.
    dt
        Grid step (s).
    t
        Grid times ``(N + 1,)`` (s after the last impact); ``u[:, k]`` is held on
        ``[t[k], t[k+1])``.
    n_impact
        Steps of the impact phase.
    """

    n_steps: int
    dt: float
    t: NDArray
    n_impact: int


@dataclass(frozen=True)
class CvxpyOptions:
    """Options of the ``cvxpy`` backend.

    Parameters
    ----------
    dt
        Time step of the ZOH grid (s), as in ``lqg`` and ``osqp``.
    cost_discretization
        ``"per_step"`` or ``"exact"``, as in ``lqg`` and ``osqp``.
    impact_time
        Solve for this fixed impact time (rounded to the grid) instead of searching.
    search
        ``"bound"`` (default, exact over the grid; see the module docstring) or
        ``"exhaustive"`` (every grid horizon).
    dual_bounds
        In ``search="bound"``, tighten the lower bounds with the Lagrangian dual bounds of
        each solved QP's multipliers (:class:`ocbounce.numerics.qp.bounds.LagrangianBounds`);
        False: the unconstrained bounds only.
    solver
        A cvxpy solver name from :data:`QP_SOLVERS` (case-insensitive) that is installed.
    eps
        Tolerance passed to Clarabel (gap and feasibility), OSQP and SCS (absolute and
        relative); other solvers use their defaults and ``solver_options``.
    max_iter
        Iteration limit for Clarabel, OSQP and SCS (default: the solver's, 200,000 for OSQP).
    objective_scale
        Factor on the objective inside the solver; default ``1 / max|W|`` over the stage and
        terminal weights (the costs are ~1e-4 to 1e-6: an unscaled gap tolerance would stop
        far from the optimum).
    input_l1_bound
        ``sum_k |u_k| dt <= input_l1_bound`` (N s), or None.
    input_max_bound
        ``max_k |u_k| <= input_max_bound`` (N), or None.
    extra_constraints
        ``f(x, u, info) -> list of cvxpy constraints`` (see the module docstring), or None.
    solver_options
        Further keyword arguments for ``cvxpy.Problem.solve`` (those set by the options above
        are refused here).
    ignore_noise
        Solve the deterministic problem although the statement has signal-dependent noise.
    max_time
        Wall-time limit of the whole solve (s); a search that reaches it ends ``TIME_LIMIT``.
    """

    dt: float = 0.002
    cost_discretization: Literal["per_step", "exact"] = "per_step"
    impact_time: float | None = None
    search: Literal["bound", "exhaustive"] = "bound"
    dual_bounds: bool = True
    solver: str = "CLARABEL"
    eps: float = 1e-10
    max_iter: int | None = None
    objective_scale: float | None = None
    input_l1_bound: float | None = None
    input_max_bound: float | None = None
    extra_constraints: Callable[..., Any] | None = None
    solver_options: Mapping[str, Any] = field(default_factory=dict)
    ignore_noise: bool = False
    max_time: float = 120.0

    def __post_init__(self) -> None:
        option_float("dt", self.dt, positive=True)
        option_choice("cost_discretization", self.cost_discretization, ("per_step", "exact"))
        option_float("impact_time", self.impact_time, positive=True, allow_none=True)
        option_choice("search", self.search, ("bound", "exhaustive"))
        option_bool("dual_bounds", self.dual_bounds)
        if not isinstance(self.solver, str):
            raise ProblemError("solver", self.solver, f"must be one of {', '.join(QP_SOLVERS)}")
        object.__setattr__(self, "solver", option_choice("solver", self.solver.upper(),
                                                         QP_SOLVERS))
        option_float("eps", self.eps, positive=True, maximum=1.0)
        option_int("max_iter", self.max_iter, minimum=1, allow_none=True)
        option_float("objective_scale", self.objective_scale, positive=True, allow_none=True)
        option_float("input_l1_bound", self.input_l1_bound, positive=True, allow_none=True)
        option_float("input_max_bound", self.input_max_bound, positive=True, allow_none=True)
        if self.extra_constraints is not None and not callable(self.extra_constraints):
            raise ProblemError("extra_constraints", self.extra_constraints,
                               "must be a callable f(x, u, info) -> list of cvxpy "
                               "constraints, or None")
        owned = ("solver", "warm_start", "verbose", "eps_abs", "eps_rel", "tol_gap_abs",
                 "tol_gap_rel", "tol_feas", "max_iter", "max_iters", "polish", "polishing")
        object.__setattr__(self, "solver_options", option_mapping(
            "solver_options", self.solver_options, forbidden=owned))
        option_bool("ignore_noise", self.ignore_noise)
        option_float("max_time", self.max_time, positive=True)


_STATUS = {
    "optimal": Status.OPTIMAL,
    "optimal_inaccurate": Status.INACCURATE,
    "infeasible": Status.INFEASIBLE,
    "infeasible_inaccurate": Status.INFEASIBLE,
    "user_limit": Status.MAX_ITER,
}


@functools.lru_cache(maxsize=1)
def installed_solvers() -> tuple[str, ...]:
    """cvxpy's installed solvers, asked once per process (cvxpy probes every solver's module
    on each call, ~5 ms)."""
    import cvxpy as cp

    return tuple(cp.installed_solvers())


def cvxpy_status(status: str | None) -> Status:
    """cvxpy's status string in the package's vocabulary; unbounded (impossible for this cost,
    which is bounded below) or anything unknown is ``FAILED``."""
    return _STATUS.get(str(status), Status.FAILED)


# --------------------------------------------------------------------------------------------
# One horizon's model
# --------------------------------------------------------------------------------------------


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


_MODELS: OrderedDict[tuple, _Model] = OrderedDict()
_MODELS_MAX = 32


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
    m = _MODELS.get(key)
    if m is not None:
        _MODELS.move_to_end(key)
        return m, True
    m = _Model(grid, N, problem.symbols.x.numel(), rows, o, scale)
    m.key_alive = (problem.symbols, problem.constraints, o.extra_constraints)
    _MODELS[key] = m
    while len(_MODELS) > _MODELS_MAX:
        _MODELS.popitem(last=False)
    return m, False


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


def cycle_model(problem: CycleProblem, impact_time: float, options: Any = None,
                **kwargs: Any) -> CycleModel:
    """The cvxpy model the backend solves for a fixed impact time, with its Parameters set.

    For users who want the cvxpy objects themselves: assign ``model.initial_state.value`` or
    ``model.target.value`` and call ``model.problem.solve(**model.solve_options)`` for a warm
    Parameter re-solve without the backend's bookkeeping (no grid rebuilt, no self-check);
    :meth:`CvxpyBackend.solve` with ``impact_time`` gives the checked
    :class:`~ocbounce.results.solution.CycleSolution` of the same model.

    Parameters
    ----------
    problem
        The statement (deterministic, or ``ignore_noise=True``).
    impact_time
        Impact time (s), rounded to the grid as the backend's ``impact_time`` option.
    options, kwargs
        :class:`CvxpyOptions` (``impact_time`` and ``search`` do not apply).

    Raises
    ------
    BackendUnavailable, UnsupportedProblem, ProblemError
        As :meth:`CvxpyBackend.solve`.
    """
    be = CvxpyBackend()
    if not be.is_available():
        raise BackendUnavailable("cycle_model needs cvxpy; install it with pip install "
                                 "ocbounce[cvxpy]")
    o = make_options(CvxpyOptions, options, kwargs)
    reason = be.unsupported_reason(problem, o)
    if reason:
        raise UnsupportedProblem(f"backend 'cvxpy' cannot solve {problem.name!r}: {reason}")
    grid = cycle_grid(problem, o.dt, cost=o.cost_discretization, include_noise=False)
    n_x = problem.symbols.x.numel()
    _check_constant_rows(grid, n_x)
    T = check_impact_time(problem, impact_time)
    N = max(int(round(T / grid.dt)), grid.n_impact + 1)
    check_impact_time(problem, N * grid.dt, "impact_time (on the grid)")
    tg = np.asarray(problem.target_at(N * grid.dt), float).ravel()
    rows = horizon_rows(problem, affine_functions(problem), N, grid.dt, np.r_[tg, 1.0])
    scale = CvxpyBackend._scale(grid, o)
    m, _ = _get_model(problem, grid, N, rows, o, scale)
    m.assign(np.r_[tg, 1.0], problem.initial_state, rows)
    return CycleModel(problem=m.problem, x=m.X, u=m.U, target=m.c, initial_state=m.x0,
                      n_steps=N, dt=grid.dt, scale=scale,
                      solve_options=_solve_options(o, None))


def _solve_options(o: CvxpyOptions, time_left: float | None) -> dict[str, Any]:
    """The keyword arguments of ``cvxpy.Problem.solve`` for the options."""
    kw: dict[str, Any] = {"solver": o.solver, "warm_start": True, "verbose": False}
    if o.solver in _TOL_NAMES:
        kw.update(_TOL_NAMES[o.solver](o.eps, o.max_iter))
    if time_left is not None:
        if o.solver == "CLARABEL":
            kw["time_limit"] = max(time_left, 1e-3)
        elif o.solver == "OSQP":
            kw["time_limit"] = max(time_left, 1e-3)
        elif o.solver == "SCS":
            kw["time_limit_secs"] = max(time_left, 1e-3)
    kw.update(o.solver_options)
    return kw


# --------------------------------------------------------------------------------------------
# The backend
# --------------------------------------------------------------------------------------------


@dataclass
class _Result:
    N: int
    status: Status
    message: str
    X: NDArray | None
    U: NDArray | None
    c: NDArray
    cost: float
    iterations: int
    time: float
    cached: bool
    duals: dict[str, NDArray] = field(default_factory=dict)
    extra_violation: dict[str, float] = field(default_factory=dict)
    nodes: dict[str, NDArray] = field(default_factory=dict)


@register_backend
class CvxpyBackend(Backend):
    """The cycle QP of ``osqp`` modeled in cvxpy: any installed QP solver, Parameters for
    re-solves, convex constraints beyond bounds."""

    name = "cvxpy"
    requires = ("cvxpy",)
    Options = CvxpyOptions
    description = ("the osqp cycle QP in cvxpy (Clarabel, OSQP, SCS, ...): norm bounds and "
                   "user cvxpy constraints, Parameters for re-solves")
    capabilities = grid_qp_capabilities(controller=False)

    def unsupported_reason(self, problem: CycleProblem, options: Any = None) -> str | None:
        o = options if isinstance(options, CvxpyOptions) else CvxpyOptions()
        reason = qp_refusal(problem, ", or state a convex one through extra_constraints")
        if reason is not None:
            return reason
        installed = installed_solvers()
        if o.solver not in installed:
            qp = [s for s in QP_SOLVERS if s in installed]
            return (f"solver={o.solver!r} is not installed; installed QP solvers: "
                    f"{', '.join(qp) or 'none'}")
        return None

    def check_tolerances(self, options: Any) -> CheckTolerances:
        """As ``osqp``: dynamics to 1e-6 relative, constraints to 1e-6 relative."""
        return CheckTolerances(dynamics=1e-6, constraints=1e-6, target=1e-9)

    # ---------------------------------------------------------------- one horizon
    def _solve_horizon(self, problem: CycleProblem, grid: CycleGrid, N: int, o: CvxpyOptions,
                       fns: list, scale: float, time_left: float) -> _Result:
        t0 = _time.perf_counter()
        dt = grid.dt
        tg = np.asarray(problem.target_at(N * dt), float).ravel()
        c = np.r_[tg, 1.0]
        rows = horizon_rows(problem, fns, N, dt, c)
        for r in rows:  # a row without a state or input term holds or not by its data alone
            if not np.any(r.J != 0):
                tol = 1e-9 * np.maximum(1.0, np.abs(np.where(np.isfinite(r.lower), r.lower, 0)))
                if np.any(r.lower > tol) or np.any(r.upper < -tol):
                    return _Result(N, Status.INFEASIBLE, f"constraint {r.name!r} does not "
                                   "involve the racket state or input and is violated at "
                                   f"T = {N * dt:.6g} s (infeasible)", None, None, c,
                                   math.nan, 0, _time.perf_counter() - t0, False)
        model, cached = _get_model(problem, grid, N, rows, o, scale)
        with model.lock:
            return self._solve_model(model, cached, grid, N, o, rows, c, problem.initial_state,
                                     scale, time_left, t0)

    def _solve_model(self, model: _Model, cached: bool, grid: CycleGrid, N: int,
                     o: CvxpyOptions, rows: list[ConstraintRows], c: NDArray, x0: NDArray,
                     scale: float, time_left: float, t0: float) -> _Result:
        """Assign the data, solve and read the answer (under the model's lock)."""
        import cvxpy as cp

        model.assign(c, x0, rows)
        kw = _solve_options(o, time_left)
        name = f"cvxpy/{o.solver}"
        try:
            with warnings.catch_warnings():  # the status says it, in the package's words
                warnings.filterwarnings("ignore", "Solution may be inaccurate", UserWarning)
                model.problem.solve(**kw)
        except cp.error.SolverError as e:
            if "nrecognized setting" in str(e):
                raise ProblemError("solver_options", dict(o.solver_options),
                                   f"were refused by {o.solver}: {e}") from None
            return _Result(N, Status.FAILED, f"{name}: {e}", None, None, c, math.nan, 0,
                           _time.perf_counter() - t0, cached)
        except (TypeError, ValueError) as e:  # an option the solver does not know
            raise ProblemError("solver_options", dict(o.solver_options),
                               f"were refused by {o.solver}: {e}") from None
        status = cvxpy_status(model.problem.status)
        stats = model.problem.solver_stats
        iters = int(stats.num_iters) if stats is not None and stats.num_iters else 0
        msg = f"{name}: {model.problem.status} after {iters} iterations"
        if status is Status.MAX_ITER and time_left < 1.0:
            status = Status.TIME_LIMIT
        elapsed = _time.perf_counter() - t0
        if not status.success or model.X.value is None:
            st = status if not status.success else Status.FAILED
            return _Result(N, st, msg, None, None, c, math.nan, iters, elapsed, cached)
        X = np.array(model.X.value, float)
        U = np.array(model.U.value, float)
        z = np.hstack([X.T, np.repeat(c[None, :], N + 1, axis=0)])
        cost = float(sum(trajectory_cost_terms(grid.steps(N), z, U[0], grid.model.terminal)
                         .values()))
        duals = {}  # the osqp backend's convention: > 0 on an upper bound, < 0 on a lower one
        for nm, (k_lo, k_hi) in model.row_cons.items():
            y = np.zeros(model.J[nm].shape[0])
            if k_hi is not None and k_hi.dual_value is not None:
                y = y + np.asarray(k_hi.dual_value, float) / scale
            if k_lo is not None and k_lo.dual_value is not None:
                y = y - np.asarray(k_lo.dual_value, float) / scale
            duals[nm] = y
        viol = model.extra_violation()
        bad = {k: v for k, v in viol.items() if not v <= EXTRA_TOLERANCE}
        if bad:
            status = Status.CHECK_FAILED
            msg += "; extra constraints violated: " + ", ".join(
                f"{k} by {v:.3g}" for k, v in bad.items())
        nodes = {r_.name: r_.k for r_ in rows if r_.name in duals}
        return _Result(N, status, msg, X, U, c, cost, iters, elapsed, cached, duals, viol, nodes)

    @staticmethod
    def _scale(grid: CycleGrid, o: CvxpyOptions) -> float:
        if o.objective_scale is not None:
            return float(o.objective_scale)
        m = max(float(np.abs(W).max()) for W in (grid.impact.W, grid.free.W,
                                                 grid.model.terminal_total))
        return 1.0 / m if m > 0 else 1.0

    # ---------------------------------------------------------------- the search
    def _solve(self, problem: CycleProblem, o: CvxpyOptions, warm_start: Any) -> CycleSolution:
        t0 = _time.perf_counter()
        deadline = t0 + o.max_time
        grid = cycle_grid(problem, o.dt, cost=o.cost_discretization, include_noise=False)
        _check_constant_rows(grid, problem.symbols.x.numel())
        lo, hi = problem.admissible_impact_times()
        Ns = self._horizons(problem, o, grid, lo, hi)
        fns = affine_functions(problem)
        scale = self._scale(grid, o)
        lb, duals, kind = self._lower_bounds(problem, grid, Ns, o, fns)
        setup = _time.perf_counter() - t0
        t1 = _time.perf_counter()
        search = _CvxpySearch(self, problem, grid, o, fns, scale, Ns, deadline)
        out = search.run(lb, duals)
        results = search.results
        solve = _time.perf_counter() - t1
        evaluated = np.array(sorted(results), dtype=int)
        curve = np.array([results[N].cost for N in evaluated], float)
        base = {"impact_times": evaluated * grid.dt, "cost_curve": curve,
                "n_qp": len(results), "admissible_impact_times": (lo, hi),
                "solver": o.solver}
        feasible = [N for N in evaluated.tolist() if results[N].status.success]
        if not feasible:
            return self._no_feasible_horizon(problem, o, results, evaluated, out.timed_out,
                                             base, setup, solve)
        N_best = min(feasible, key=lambda N: results[N].cost)
        r = results[N_best]
        fixed = o.impact_time is not None
        on_bound = not fixed and N_best in (int(Ns[0]), int(Ns[-1]))
        status, msg, certified = self._verdict(o, Ns, results, r, lb, kind, out.timed_out,
                                               grid.dt, lo, hi, on_bound)
        extras = {
            **base,
            "certified": certified,
            "search": kind,
            "bound_updates": out.bound_updates,
            "lower_bound_curve": (Ns * grid.dt, lb) if lb is not None else None,
            "n_steps": N_best,
            "iterations": r.iterations,
            "target": r.c[:-1].copy(),
            "constraint_duals": r.duals,
            "constraint_nodes": r.nodes,
            "extra_constraint_violation": r.extra_violation,
            "compiled_cached": r.cached,
            "qp_solver": o.solver,
            "on_bound": on_bound,
        }
        T = N_best * grid.dt
        return self._solution(problem, grid, r, status, msg, extras, setup, solve,
                              on_bound, (T, T) if fixed else (lo, hi))

    @staticmethod
    def _horizons(problem: CycleProblem, o: CvxpyOptions, grid: CycleGrid, lo: float,
                  hi: float) -> NDArray:
        """The grid horizons to search: the fixed impact time's, or the admissible range's."""
        dt, n_imp = grid.dt, grid.n_impact
        if o.impact_time is None:
            return grid_horizons(problem, dt, n_imp, lo, hi)
        T_fix = check_impact_time(problem, o.impact_time)
        N = max(int(round(T_fix / dt)), n_imp + 1)
        check_impact_time(problem, N * dt, "impact_time (on the grid)")
        return np.array([N])

    @staticmethod
    def _lower_bounds(problem: CycleProblem, grid: CycleGrid, Ns: NDArray, o: CvxpyOptions,
                      fns: list) -> tuple[NDArray | None, LagrangianBounds | None, str]:
        """The unconstrained lower bound of every horizon and the dual bounds of the search
        (None when not searched by bound), and the search's kind: ``"exhaustive"`` when the
        Riccati recursion breaks down."""
        if len(Ns) == 1 or o.search != "bound":
            return None, None, o.search
        try:
            lb, sweep = unconstrained_costs(problem, grid, Ns)
        except RiccatiBreakdown:
            return None, None, "exhaustive"
        duals = LagrangianBounds(problem, grid, sweep, fns) if o.dual_bounds and fns else None
        return lb, duals, o.search

    def _no_feasible_horizon(self, problem: CycleProblem, o: CvxpyOptions,
                             results: dict[int, _Result], evaluated: NDArray, timed_out: bool,
                             extras: dict[str, Any], setup: float,
                             solve: float) -> CycleSolution:
        """The failure when no horizon was solved: timed out, infeasible, or the first QP's
        status."""
        if not results:
            return CycleSolution.failure(self.name, problem, Status.TIME_LIMIT,
                                         f"no horizon was solved within max_time="
                                         f"{o.max_time:g} s", setup, solve, extras)
        r0 = results[int(evaluated[0])]
        status = Status.TIME_LIMIT if timed_out else r0.status
        if status.success:
            status = Status.FAILED
        if all(results[N].status is Status.INFEASIBLE for N in evaluated.tolist()):
            status = Status.INFEASIBLE
        return CycleSolution.failure(self.name, problem, status,
                                     f"no horizon was solved; {r0.message}", setup, solve,
                                     extras)

    @staticmethod
    def _verdict(o: CvxpyOptions, Ns: NDArray, results: dict[int, _Result], r: _Result,
                 lb: NDArray | None, kind: str, timed_out: bool, dt: float, lo: float,
                 hi: float, on_bound: bool) -> tuple[Status, str, bool]:
        """The status, message and certificate of the best horizon: proven when every horizon
        not ruled out by its bound was solved to optimality (or proved infeasible)."""
        lb_of = dict(zip(Ns.tolist(), lb.tolist(), strict=True)) if lb is not None else {}
        unresolved = [N for N in Ns.tolist()
                      if not (N in results and results[N].status in (Status.OPTIMAL,
                                                                     Status.INFEASIBLE))
                      and not (lb is not None and lb_of[N] >= r.cost * (1 - BOUND_RTOL))]
        certified = not timed_out and not unresolved and r.status is Status.OPTIMAL
        status, msg = r.status, r.message
        if on_bound:
            msg += (f"; T* lies on the bound of the admissible impact times "
                    f"[{lo:.6g}, {hi:.6g}] s")
        if timed_out:
            status = Status.TIME_LIMIT
            msg += (f"; the search stopped at max_time={o.max_time:g} s after {len(results)} "
                    f"QPs (best so far T = {r.N * dt:.6g} s)")
        elif len(Ns) > 1 and certified:
            msg += (f"; T* global over the {len(Ns)} grid horizons"
                    + (" (every other horizon's lower bound is higher)" if kind == "bound"
                       else " (every horizon solved)"))
        elif len(Ns) > 1:
            status = Status.INACCURATE if status is Status.OPTIMAL else status
            msg += (f"; T* not proven global over the grid: {len(unresolved)} horizon(s) "
                    "neither solved to optimality nor ruled out by their bound")
        return status, msg, certified

    def _solution(self, problem: CycleProblem, grid: CycleGrid, r: _Result, status: Status,
                  msg: str, extras: dict[str, Any], setup: float, solve: float,
                  on_bound: bool, rng: tuple[float, float]) -> CycleSolution:
        """The :class:`CycleSolution` of the best horizon (cost by term on the stable form)."""
        dt, N = grid.dt, r.N
        z = np.hstack([r.X.T, np.repeat(r.c[None, :], N + 1, axis=0)])
        terms = trajectory_cost_terms(grid.steps(N), z, r.U[0], grid.model.terminal)
        terms = {t.name: terms[t.name] for t in problem.cost_terms}
        T = N * dt
        return CycleSolution(
            backend=self.name, status=status, message=msg, impact_time=T,
            cost=float(sum(terms.values())), cost_terms=terms, time=dt * np.arange(N + 1),
            states=r.X, inputs=r.U, setup_time=setup, solve_time=solve, extras=extras,
            problem_name=problem.name, dt=dt, grid_only=True, grid_impact_time=T,
            target=r.c[:-1].copy(), landscape=(extras["impact_times"], extras["cost_curve"]),
            on_bound=on_bound, impact_time_range=rng, iterations=r.iterations,
            interpolant=ZOHInterpolant.on_grid(grid.model.A, grid.model.B, grid.n_impact,
                                               N, r.c),
            problem=problem)


class _CvxpySearch:
    """The horizons of one solve, in the order of the branch and bound
    (:func:`ocbounce.numerics.qp.search.branch_and_bound`; without bounds: every horizon in
    turn)."""

    def __init__(self, backend: CvxpyBackend, problem: CycleProblem, grid: CycleGrid,
                 o: CvxpyOptions, fns: list, scale: float, Ns: NDArray, deadline: float):
        self.backend, self.problem, self.grid, self.o = backend, problem, grid, o
        self.fns, self.scale, self.Ns, self.deadline = fns, scale, Ns, deadline
        self.results: dict[int, _Result] = {}

    def left(self) -> float:
        return self.deadline - _time.perf_counter()

    def solve(self, i: int) -> Tried | None:
        left = self.left()
        if left <= 0:
            return None
        N = int(self.Ns[i])
        r = self.backend._solve_horizon(self.problem, self.grid, N, self.o, self.fns,
                                        self.scale, left)
        self.results[N] = r
        return Tried(r.status.success, r.cost, r.status is Status.INFEASIBLE,
                     r.status is Status.TIME_LIMIT)

    def run(self, lb: NDArray | None, duals: LagrangianBounds | None) -> Any:
        def tighten(i: int, cand: NDArray) -> NDArray | None:
            r = self.results[int(self.Ns[i])]
            if not r.duals:
                return None
            return duals.bounds(_DualShim(r), _DualShim.multipliers(r), self.Ns[cand])

        bounds = lb if lb is not None else np.full(self.Ns.size, -np.inf)
        return branch_and_bound(bounds, self.solve, tighten if duals is not None else None,
                                self.left)


def _check_constant_rows(grid: CycleGrid, n_x: int) -> None:
    """The augmented state's constant part (target, 1) must stay constant over a step."""
    for st in (grid.impact, grid.free):
        n_z = st.A.shape[0]
        if not (np.allclose(st.A[n_x:, :n_x], 0.0) and np.allclose(st.B[n_x:], 0.0)
                and np.allclose(st.A[n_x:, n_x:], np.eye(n_z - n_x))):
            raise UnsupportedProblem("the discretized plant changes the constant part of the "
                                     "augmented state; the cvxpy model needs it constant")


class _DualShim:
    """What :meth:`LagrangianBounds.bounds` reads of a solved horizon: its length, and the
    row range and grid nodes of each constraint in the multiplier vector."""

    def __init__(self, r: _Result):
        self.n_steps = r.N
        self.rows: dict[str, tuple[int, int]] = {}
        self.nodes: dict[str, NDArray] = {}
        a = 0
        for name, y in r.duals.items():
            self.rows[name] = (a, a + y.size)
            self.nodes[name] = r.nodes[name]
            a += y.size

    @staticmethod
    def multipliers(r: _Result) -> NDArray:
        """The multipliers in the osqp backend's convention (> 0 on an upper bound)."""
        return np.concatenate(list(r.duals.values())) if r.duals else np.zeros(0)

