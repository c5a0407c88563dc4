"""The ``osqp`` backend class."""

from __future__ import annotations

import time as _time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ocbounce.backends.base import (
    Backend,
    grid_qp_capabilities,
    make_options,
    register_backend,
)
from ocbounce.backends.osqp.controller import OSQPController
from ocbounce.backends.osqp.options import OSQPOptions
from ocbounce.backends.osqp.qp import (
    CycleQP,
)
from ocbounce.backends.osqp.search import FreeTimeSearch
from ocbounce.backends.osqp.solvers import (
    SolvedQP,
    clarabel_available,
    grid_solution,
    qp_settings,
    solve_clarabel,
    solve_osqp,
)
from ocbounce.errors import UnsupportedProblem
from ocbounce.numerics.discretize import (
    CycleGrid,
    cycle_grid,
)
from ocbounce.numerics.grid import fixed_grid_horizon, grid_horizons
from ocbounce.numerics.qp.constraints import (
    qp_refusal,
)
from ocbounce.results.solution import CheckTolerances, CycleSolution, Status
from ocbounce.statement.problem import CycleProblem


@register_backend
class OSQPBackend(Backend):
    """The cycle as a sparse QP (OSQP 1.x, Clarabel for the hard ones): constraints, free-time
    search, MPC."""

    name = "osqp"
    requires = ("osqp", "scipy")
    Options = OSQPOptions
    description = "sparse QP on the lqg grid (OSQP): bounds, no early contact, MPC"
    capabilities = grid_qp_capabilities(controller=True)

    def unsupported_reason(self, problem: CycleProblem, options: Any = None) -> str | None:
        o = options if isinstance(options, OSQPOptions) else OSQPOptions()
        reason = qp_refusal(problem)
        if reason is not None:
            return reason
        if o.qp_solver == "clarabel" and not clarabel_available():
            return "qp_solver='clarabel' needs the clarabel package (pip install clarabel)"
        return None

    def controller(self, problem: CycleProblem, options: Any = None,
                   **kwargs: Any) -> OSQPController:
        """A closed-loop controller: free-time QP plan, then shrinking-horizon MPC."""
        o = make_options(OSQPOptions, options, kwargs)
        reason = self.refusal(problem, o)
        if reason:
            raise UnsupportedProblem(f"backend {self.name!r} cannot control {problem.name!r}: "
                                     f"{reason}")
        return OSQPController(problem, o, self)

    @staticmethod
    def settings(o: OSQPOptions, qp: CycleQP) -> tuple[float, dict[str, Any]]:
        """Objective scale and OSQP settings for a QP (:func:`qp_settings`)."""
        return qp_settings(o, qp)

    def _solve_qp(self, qp: CycleQP, o: OSQPOptions, warm: NDArray | None = None,
                  time_limit: float | None = None, max_iter: int | None = None,
                  warm_y: NDArray | None = None, exact_start: bool = False) -> SolvedQP:
        """One QP with OSQP (:func:`solve_osqp`)."""
        return solve_osqp(qp, o, warm, time_limit, max_iter, warm_y, exact_start)

    def _solve_qp_clarabel(self, qp: CycleQP, o: OSQPOptions,
                           time_limit: float | None = None) -> SolvedQP:
        """One QP with Clarabel (:func:`solve_clarabel`)."""
        return solve_clarabel(qp, o, time_limit)


    def _solve(self, problem: CycleProblem, o: OSQPOptions, warm_start: Any) -> CycleSolution:
        t0 = _time.perf_counter()
        deadline = t0 + o.max_time
        grid = cycle_grid(problem, o.dt, cost=o.cost_discretization, include_noise=False)
        lo, hi = problem.admissible_impact_times()
        fixed = o.impact_time is not None
        Ns = self._horizons(problem, o, grid, lo, hi)
        setup = _time.perf_counter() - t0
        t1 = _time.perf_counter()
        search = FreeTimeSearch(self.name, problem, grid, o, Ns, deadline, warm_start)
        search.run_search()
        results = search.results
        evaluated = np.array(sorted(results), dtype=int)
        curve = np.array([results[N].objective if results[N].status.success else np.nan
                          for N in evaluated])
        feasible = [N for N in evaluated if results[N].status.success]
        solve = _time.perf_counter() - t1
        if not feasible:
            return self._no_feasible_horizon(problem, o, search, evaluated, grid.dt, curve,
                                             setup, solve)
        N_best = int(min(feasible, key=lambda N: results[N].objective))
        r = results[N_best]
        on_bound = not fixed and N_best in (int(Ns[0]), int(Ns[-1]))
        status, msg = search.verdict(r, N_best * grid.dt, lo, hi, on_bound)
        extras = {
            "impact_times": evaluated * grid.dt,
            "cost_curve": curve,
            "n_qp": len(results),
            "total_iterations": int(sum(x.iterations for x in results.values())),
            "qp_solvers": {s: sum(1 for x in results.values() if x.solver == s)
                           for s in ("osqp", "clarabel")},
            "bound_updates": search.bound_updates,
            "bound_time": search.bound_time,
            "admissible_impact_times": (lo, hi),
            "certified": search.certified,
            "lower_bound_curve": (Ns * grid.dt, search.lb) if search.lb is not None else None,
        }
        T_best = N_best * grid.dt
        return grid_solution(self.name, problem, grid, r, status, msg, setup, solve, extras,
                              on_bound=on_bound, impact_time_range=None if not fixed else
                              (T_best, T_best), search_range=(lo, hi))

    @staticmethod
    def _horizons(problem: CycleProblem, o: OSQPOptions, grid: CycleGrid, lo: float,
                  hi: float) -> NDArray:
        """The grid horizons to search: the fixed impact time's, or the admissible range's."""
        dt, n_imp = grid.dt, grid.n_impact
        if o.impact_time is not None:
            N = fixed_grid_horizon(problem, o.impact_time, dt, n_imp)
            return grid_horizons(problem, dt, n_imp, N * dt, N * dt)
        return grid_horizons(problem, dt, n_imp, lo, hi)

    def _no_feasible_horizon(self, problem: CycleProblem, o: OSQPOptions, search: FreeTimeSearch,
                             evaluated: NDArray, dt: float, curve: NDArray, setup: float,
                             solve: float) -> CycleSolution:
        """The failure when no horizon was solved: timed out, or the first QP's status."""
        impact_times = evaluated * dt
        if not evaluated.size:
            return self._no_solution(problem, Status.TIME_LIMIT, "no horizon was solved "
                                     f"within max_time={o.max_time:g} s", setup, solve,
                                     impact_times, curve)
        r0 = search.results[int(evaluated[0])]
        status = r0.status if r0.status is not Status.OPTIMAL else Status.FAILED
        if search.timed_out:
            status = Status.TIME_LIMIT
        return self._no_solution(problem, status, f"no horizon was solved; {r0.message}",
                                 setup, solve, impact_times, curve)

    def check_tolerances(self, options: Any) -> CheckTolerances:
        """OSQP's residuals: the states satisfy the ZOH dynamics rows to ``eps_abs``-level
        accuracy (relative 1e-7 allowed), constraints to 1e-6 relative."""
        return CheckTolerances(dynamics=1e-6, constraints=1e-6, target=1e-9)

    def _no_solution(self, problem, status, msg, setup, solve, impact_times, curve):
        return self.failure(problem, status, msg, setup, solve,
                            landscape=(impact_times, curve))
