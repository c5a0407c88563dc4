"""The options of the ``cvxpy`` backend, its solvers and their statuses."""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from numpy.typing import NDArray

from ocbounce._validate import option_bool, option_choice, option_float, option_int, option_mapping
from ocbounce.errors import ProblemError
from ocbounce.results.solution import Status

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
        object.__setattr__(self, "solver_options", option_mapping(
            "solver_options", self.solver_options, forbidden=_OWNED_SETTINGS))
        option_bool("ignore_noise", self.ignore_noise)
        option_float("max_time", self.max_time, positive=True)


_OWNED_SETTINGS: Mapping[str, str | None] = {
    "solver": "solver", "eps_abs": "eps", "eps_rel": "eps", "tol_gap_abs": "eps",
    "tol_gap_rel": "eps", "tol_feas": "eps", "max_iter": "max_iter", "max_iters": "max_iter",
    "warm_start": None, "verbose": None, "polish": None, "polishing": None}
"""The settings of ``cvxpy.Problem.solve`` the backend sets, each to the option that sets it
(``None``: fixed by the backend); refused in ``solver_options``."""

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
