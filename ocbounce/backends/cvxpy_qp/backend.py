"""The ``cvxpy`` backend class and :func:`cycle_model`."""

from __future__ import annotations

import math
import time as _time
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ocbounce.backends.base import (
    Backend,
    grid_qp_capabilities,
    make_options,
    register_backend,
)
from ocbounce.backends.cvxpy_qp.model import (
    CycleModel,
    _check_constant_rows,
    _get_model,
    _Model,
)
from ocbounce.backends.cvxpy_qp.options import (
    EXTRA_TOLERANCE,
    QP_SOLVERS,
    CvxpyOptions,
    _solve_options,
    cvxpy_status,
    installed_solvers,
)
from ocbounce.errors import BackendUnavailable, ProblemError, UnsupportedProblem
from ocbounce.numerics.discretize import (
    CycleGrid,
    cycle_grid,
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
