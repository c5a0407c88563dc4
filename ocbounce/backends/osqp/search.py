"""The free-time search over the grid horizons: branch and bound, coarse to fine, exhaustive."""

from __future__ import annotations

import math
import time as _time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ocbounce.backends.base import on_bound_note
from ocbounce.backends.osqp.options import OSQPOptions
from ocbounce.backends.osqp.qp import (
    EXACT_START_ITER,
    CycleQP,
    build_cycle_qp,
    riccati_start,
)
from ocbounce.backends.osqp.solvers import (
    SolvedQP,
    clarabel_available,
    solve_clarabel,
    solve_osqp,
)
from ocbounce.numerics.discretize import (
    CycleGrid,
)
from ocbounce.numerics.qp.bounds import BOUND_RTOL, LagrangianBounds, Sweep, unconstrained_costs
from ocbounce.numerics.qp.constraints import (
    affine_functions,
)
from ocbounce.numerics.qp.search import Tried, branch_and_bound
from ocbounce.numerics.riccati import RiccatiBreakdown, backward_sweep
from ocbounce.results.solution import CycleSolution, Status
from ocbounce.statement.problem import CycleProblem


def _pad(v: NDArray, N_old: int, N_new: int, nx: int) -> NDArray:
    """A warm start for a horizon of ``N_new`` steps from a solution of ``N_old`` steps
    (``nx`` states per step)."""
    X = v[: nx * (N_old + 1)].reshape(N_old + 1, nx)
    U = v[nx * (N_old + 1):]
    if N_new >= N_old:
        X = np.vstack([X, np.repeat(X[-1:], N_new - N_old, axis=0)])
        U = np.r_[U, np.repeat(U[-1:], N_new - N_old)]
    else:
        X, U = X[: N_new + 1], U[:N_new]
    return np.r_[X.ravel(), U]


class FreeTimeSearch:
    """The free-time search of one solve: the QPs solved so far, their warm starts, the QP
    solver in use, the lower bounds and whether the result is certified."""

    def __init__(self, backend: str, problem: CycleProblem, grid: CycleGrid,
                 o: OSQPOptions, Ns: NDArray, deadline: float, warm_start: Any):
        self.problem, self.grid, self.o = problem, grid, o
        self.Ns, self.deadline = Ns, deadline
        self.results: dict[int, SolvedQP] = {}
        self.cfuns = affine_functions(problem)  # compiled once for every horizon
        self.warm_pool: dict[int, NDArray] = {}
        if isinstance(warm_start, CycleSolution) and warm_start.backend == backend and \
                "qp_x" in warm_start.extras:
            self.warm_pool[int(warm_start.extras["n_steps"])] = warm_start.extras["qp_x"]
        self.timed_out = False
        self.certified = False
        self.why_not = ""
        self.kind = o.search
        self.lb: NDArray | None = None
        self.bound_updates = 0
        self.bound_time = 0.0
        self.solver = "clarabel" if o.qp_solver == "clarabel" else "osqp"
        self.sweep: Sweep | None = None  # the free-phase Riccati sweep, when computed
        self._no_sweep = False  # the sweep broke down: no Riccati starts

    # ---------------------------------------------------------------- one horizon
    def left(self) -> float:
        return self.deadline - _time.perf_counter()

    def run(self, N: int) -> SolvedQP | None:
        """The QP of horizon ``N`` (solved once); ``None`` when the time is up."""
        N = int(N)
        if N in self.results:
            return self.results[N]
        left = self.left()
        if left <= 0:
            self.timed_out = True
            return None
        qp = build_cycle_qp(self.problem, self.grid, N, constraint_functions=self.cfuns)
        r = self.solve_qp(qp)
        self.results[N] = r
        if r.status is Status.TIME_LIMIT:
            self.timed_out = True
        if r.status.success and r.solver == "osqp":
            self.warm_pool[N] = r.x
        return r

    def riccati_start(self, qp: CycleQP) -> tuple[NDArray, NDArray] | None:
        """:func:`riccati_start` of ``qp`` with the search's sweep (computed here when the
        search has none or a shorter one); None when the recursion breaks down."""
        need = qp.n_steps - self.grid.n_impact
        if self._no_sweep or need < 1:
            return None
        try:
            if self.sweep is None or self.sweep.L_free.shape[0] < need:
                self.sweep = Sweep(*backward_sweep(self.grid.free,
                                                    self.grid.model.terminal_total, need + 1))
            v, y = riccati_start(self.grid, self.sweep, qp)
        except RiccatiBreakdown:
            self._no_sweep = True
            return None
        if not (np.all(np.isfinite(v)) and np.all(np.isfinite(y))):
            return None
        return v, y

    def solve_qp(self, qp: CycleQP) -> SolvedQP:
        """OSQP or Clarabel as ``qp_solver`` says (see :class:`OSQPOptions`).

        A QP without constraint rows starts from its exact optimum (:meth:`riccati_start`,
        primal and dual), which OSQP confirms in one iteration; one with constraint rows from
        the nearest horizon OSQP solved (cold for the first). The unconstrained optimum is not
        used as a start there: with a clearance (5 cm until 0.01 s before the impact, g7, T =
        0.71 s) OSQP needed 10,140 iterations from it against 2,570 cold, with a force bound
        8,345 against 13,710. With ``settings={"warm_starting": False}`` OSQP starts cold.
        """
        o, N = self.o, qp.n_steps
        has_ineq = bool(np.any(qp.l != qp.u))
        if self.solver == "clarabel" or (o.qp_solver == "auto" and has_ineq
                                         and clarabel_available()):
            return solve_clarabel(qp, o, time_limit=self.left())
        pool = self.warm_pool
        # only the initial-state and dynamics rows: the Riccati start is the QP's optimum
        plain = qp.l.size == qp.rows["dynamics"][1]
        cold = o.settings.get("warm_starting", True) is False  # OSQP ignores any start
        start = self.riccati_start(qp) if plain and not cold else None
        spent: SolvedQP | None = None
        if start is not None:
            r = solve_osqp(qp, o, start[0], time_limit=self.left(),
                                       max_iter=min(o.max_iter, EXACT_START_ITER),
                                       warm_y=start[1], exact_start=True)
            if r.status.success or r.status is Status.TIME_LIMIT:
                return r
            spent = r  # not confirmed (e.g. a user's objective_scale): the usual start
        near = min(pool, key=lambda M: abs(M - N)) if pool else None
        w = _pad(pool[near], near, N, qp.n_state) if near is not None else None
        switch = (o.qp_solver == "auto" and o.switch_iter < o.max_iter
                  and clarabel_available())
        r = solve_osqp(qp, o, w, time_limit=self.left(),
                                   max_iter=o.switch_iter if switch else None)
        if spent is not None:
            r.message += (f" (the start from the Riccati optimum was not confirmed after "
                          f"{spent.iterations} iterations)")
            r.iterations += spent.iterations
            r.time += spent.time
        if switch and r.status is Status.MAX_ITER:
            self.solver = "clarabel"  # and for every later QP of this search
            c = solve_clarabel(qp, o, time_limit=self.left())
            c.message += f" (OSQP had not converged after {r.iterations} iterations)"
            c.iterations += r.iterations
            c.time += r.time
            return c
        return r

    # ---------------------------------------------------------------- the searches
    def run_search(self) -> None:
        Ns, o = self.Ns, self.o
        if len(Ns) == 1 or o.search == "exhaustive":
            for N in Ns:
                if self.run(N) is None:
                    break
            self.certified = not self.timed_out and not self._unresolved(np.inf)
            return
        if o.search == "bound":
            try:
                self.lb, sweep = unconstrained_costs(self.problem, self.grid, Ns)
            except RiccatiBreakdown:
                self.kind = "coarse_to_fine"  # no bound: the heuristic search, not certified
                self._no_sweep = True
            else:
                self.sweep = sweep
                self.branch_and_bound(sweep)
                return
        self.coarse_to_fine()

    def _unresolved(self, best: float) -> list[int]:
        """Solved horizons whose QP neither succeeded nor proved infeasible, and whose lower
        bound does not rule them out: nothing is known of their cost."""
        out = []
        for N in sorted(self.results):
            r = self.results[N]
            if r.status.success or r.status is Status.INFEASIBLE:
                continue
            i = int(np.searchsorted(self.Ns, N))
            if self.lb is None or not self.lb[i] >= best * (1 - BOUND_RTOL):
                out.append(int(N))
        return out

    def branch_and_bound(self, sweep: Sweep) -> None:
        """Solve horizons in increasing order of their lower bound until the next bound is
        not below the best cost; tighten the bounds with each QP's multipliers
        (:func:`ocbounce.numerics.qp.search.branch_and_bound`)."""
        Ns, o = self.Ns, self.o
        assert self.lb is not None
        duals = LagrangianBounds(self.problem, self.grid, sweep, self.cfuns) \
            if o.dual_bounds and self.cfuns else None

        def solve(i: int) -> Tried | None:
            r = self.run(Ns[i])
            if r is None:
                return None
            return Tried(r.status.success, r.objective, r.status is Status.INFEASIBLE,
                         r.status is Status.TIME_LIMIT)

        def tighten(i: int, cand: NDArray) -> NDArray | None:
            r = self.results[int(Ns[i])]
            return None if r.y is None else duals.bounds(r.qp, r.y, Ns[cand])

        out = branch_and_bound(self.lb, solve, tighten if duals is not None else None,
                               self.left)
        self.timed_out |= out.timed_out
        self.bound_updates += out.bound_updates
        self.bound_time += out.bound_time
        best = out.best
        unresolved = self._unresolved(best)
        self.certified = not self.timed_out and not unresolved
        if unresolved:
            self.why_not = (f"the QPs of {len(unresolved)} horizon(s) failed without proving "
                            f"infeasibility, e.g. N = {unresolved[0]}: "
                            f"{self.results[unresolved[0]].message}")

    def coarse_to_fine(self) -> None:
        """See :class:`OSQPOptions` ``search``."""
        lo_N, hi_N = int(self.Ns[0]), int(self.Ns[-1])
        step = max(self.o.stride, int(math.ceil((hi_N - lo_N) / 20)))
        for N in list(range(lo_N, hi_N + 1, step)) + [hi_N]:
            self.run(N)
        while not self.timed_out:
            best_N = min((r.objective if r.status.success else np.inf, N)
                         for N, r in self.results.items())[1]
            if step == 1:
                break
            window, step = step, max(1, step // 5)
            for N in range(max(lo_N, best_N - window + 1),
                           min(hi_N, best_N + window - 1) + 1, step):
                self.run(N)

    def verdict(self, r: SolvedQP, T_best: float, lo: float, hi: float, on_bound: bool
                ) -> tuple[Status, str]:
        """The status and message of the best horizon: on a bound, timed out, certified
        global or not."""
        search, o, Ns = self, self.o, self.Ns
        msg = r.message + (on_bound_note(lo, hi) if on_bound else "")
        status = r.status
        if search.timed_out:
            status = Status.TIME_LIMIT
            msg += (f"; the search stopped at max_time={o.max_time:g} s after "
                    f"{len(search.results)} QPs (best so far T = {T_best:.6g} s)")
        elif len(Ns) > 1 and search.certified:
            msg += (f"; T* global over the {len(Ns)} grid horizons"
                    + (" (every other horizon's lower bound is higher)"
                       if search.kind == "bound" else ""))
        elif len(Ns) > 1:  # an uncertified T* is not the optimum (cvxpy's rule too)
            status = Status.INACCURATE if status is Status.OPTIMAL else status
            msg += "; T* not certified global" + (
                f" ({search.why_not})" if search.why_not else " (coarse-to-fine search)")
        return status, msg
