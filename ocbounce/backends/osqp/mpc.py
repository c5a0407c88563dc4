"""Closed-loop shrinking-horizon MPC of one cycle."""

from __future__ import annotations

import time as _time

import numpy as np
from numpy.typing import NDArray

from ocbounce.backends.osqp.options import OSQPOptions
from ocbounce.backends.osqp.qp import (
    build_cycle_qp,
)
from ocbounce.backends.osqp.solvers import (
    new_osqp,
    osqp_status,
    qp_settings,
)
from ocbounce.errors import ProblemError
from ocbounce.numerics.discretize import (
    cycle_grid,
)
from ocbounce.numerics.qp.constraints import affine_functions, horizon_rows
from ocbounce.results.solution import Status
from ocbounce.statement.problem import CycleProblem


class ShrinkingHorizonMPC:
    """Closed-loop MPC of one cycle with a horizon that shrinks to the planned impact.

    The QP of the whole planned horizon is set up once (with identity rows on the states). At a
    re-solve at step ``k`` the dynamics row into ``x_k`` is freed and ``x_k`` is fixed to the
    measured state — both by updating the bound vectors of the same OSQP problem — so the past
    decouples from the future and the factorization structure is reused (OSQP refactors the
    KKT matrix numerically when the equality pattern of the rows changes); the solve is
    warm-started from the previous primal and dual solution.

    The target the QP steers to is the controller's estimate of it: :meth:`control` takes the
    perceived target ``[r_des, r_dot_des]`` (the planned target plus the internal target noise
    of Eq 12, as the simulation hands it to every policy) and, at the start and at every
    re-solve, writes it into the same OSQP problem (``q = q_map c``, the constant, the
    dynamics' right-hand side and the offsets of the constraint rows, all linear in ``c``)
    before solving: the plan is then the optimum for the perceived target, as the LQG
    controller's ``u_k = -L_k [x_k; target; 1]`` is (Eq 11).

    Parameters
    ----------
    problem
        The cycle.
    impact_time
        Planned impact time (s), rounded to the grid.
    options
        :class:`OSQPOptions` (``impact_time`` and ``search`` are ignored).
    resolve_every
        Re-solve every this many steps (``k``); in between the plan's inputs are applied.

    Examples
    --------
    >>> mpc = ShrinkingHorizonMPC(problem, sol.impact_time)          # doctest: +SKIP
    >>> u0 = mpc.control(0, x0)                                        # doctest: +SKIP
    """

    def __init__(self, problem: CycleProblem, impact_time: float,
                 options: OSQPOptions | None = None, resolve_every: int = 10,
                 warm: bool = True):

        o = options or OSQPOptions(ignore_noise=True)
        if resolve_every < 1:
            raise ProblemError("resolve_every", resolve_every, "must be >= 1")
        self.options, self.every, self.warm = o, int(resolve_every), warm
        self.grid = cycle_grid(problem, o.dt, cost=o.cost_discretization, include_noise=False)
        N = int(round(impact_time / o.dt))
        if N <= self.grid.n_impact:
            raise ProblemError("impact_time", impact_time, "must be longer than the impact phase")
        self.problem = problem
        self._cfuns = affine_functions(problem)
        self.qp = build_cycle_qp(problem, self.grid, N, mpc_rows=True,
                                 constraint_functions=self._cfuns)
        self.n_steps = N
        self.scale, st = qp_settings(o, self.qp)
        st["warm_starting"] = warm
        self._m = new_osqp()
        t0 = _time.perf_counter()
        self._m.setup(self.qp.P * self.scale, self.qp.q * self.scale, self.qp.A,
                      self.qp.l.copy(), self.qp.u.copy(), **st)
        self.setup_time = _time.perf_counter() - t0
        self._l, self._u = self.qp.l.copy(), self.qp.u.copy()
        self._q_moved = False  # set_target moved q: every later update sends it
        self.iterations: list[int] = []
        self.solve_times: list[float] = []
        self.statuses: list[Status] = []
        self._solve()

    def _solve(self) -> None:
        t0 = _time.perf_counter()
        res = self._m.solve(raise_error=False)
        self.solve_times.append(_time.perf_counter() - t0)
        self.iterations.append(int(res.info.iter))
        status = osqp_status(res.info.status_val, res.info.status)
        self.statuses.append(status)
        if not status.success:
            raise ProblemError("MPC re-solve", res.info.status,
                               "OSQP did not solve the shrinking-horizon QP")
        self.x = np.array(res.x, float)
        self.y = np.array(res.y, float)
        self.states, self.inputs = self.qp.split(self.x)

    def control(self, k: int, x: NDArray, target: NDArray | None = None) -> float:
        """The input to apply at step ``k`` given the measured racket state ``x`` at step ``k``.

        Re-solves from ``x`` when ``k`` is a positive multiple of ``resolve_every``; with a
        ``target`` (the perceived ``[r_des, r_dot_des]``) that differs from the QP's, at
        ``k = 0`` and at every re-solve, for that target.
        """
        if not 0 <= k < self.n_steps:
            raise ProblemError("k", k, f"must lie in [0, {self.n_steps})")
        resolve = k > 0 and k % self.every == 0
        moved = target is not None and (k == 0 or resolve) and self.set_target(target)
        if resolve:
            self.update_state(k, x)
        elif moved:
            self._m.update(q=self.qp.q * self.scale, l=self._l, u=self._u)
            if self.warm:
                self._m.warm_start(x=self.x, y=self.y)
            self._solve()
        return float(self.inputs[k])

    def set_target(self, target: NDArray) -> bool:
        """Write the target ``[r_des, r_dot_des]`` into the QP data (``q``, the constant, the
        dynamics rows still in force and the constraint rows' bounds) without solving;
        whether it changed. The next solve sends them to OSQP."""
        qp = self.qp
        c = np.r_[np.asarray(target, float).ravel(), 1.0]
        if c.shape != qp.c.shape or not np.all(np.isfinite(c)):
            raise ProblemError("target", target, f"must be {qp.c.size - 1} finite numbers")
        if np.array_equal(c, qp.c):
            return False
        qp.q = qp.q_map @ c
        qp.const = float(c @ qp.const_map @ c)
        a, b = qp.rows["dynamics"]
        live = np.isfinite(self._l[a:b])  # the rows update_state freed stay free
        rhs = qp.dyn_map @ c
        self._l[a:b][live] = rhs[live]
        self._u[a:b][live] = rhs[live]
        for r in horizon_rows(self.problem, self._cfuns, self.n_steps, self.grid.dt, c):
            r0, r1 = qp.rows[r.name]
            self._l[r0:r1], self._u[r0:r1] = r.lower, r.upper
        qp.c = c
        self._q_moved = True
        return True

    def update_state(self, k: int, x: NDArray) -> None:
        """Fix ``x_k`` to the measured state and re-solve (bounds update, warm start)."""
        a, _ = self.qp.rows["dynamics"]
        m0, _ = self.qp.rows["mpc"]
        nx = self.qp.n_state
        dyn = slice(a + nx * (k - 1), a + nx * k)  # x_k = A x_{k-1} + B u_{k-1}
        self._l[dyn], self._u[dyn] = -np.inf, np.inf
        y = self.y.copy()
        y[dyn] = 0.0  # a freed row carries no multiplier
        # earlier fixing rows stay: each past segment stays anchored at its measured state
        # (unfixing them leaves a nearly flat past segment that slows ADMM and triggers a
        # false dual-infeasibility certificate)
        row = slice(m0 + nx * (k - 1), m0 + nx * k)
        self._l[row] = self._u[row] = np.asarray(x, float)
        # the multiplier of the new fixing row is the one the freed dynamics row had
        y[row] = self.y[dyn]
        if self._q_moved:
            self._m.update(q=self.qp.q * self.scale, l=self._l, u=self._u)
        else:
            self._m.update(l=self._l, u=self._u)
        if self.warm:
            xw = self.x.copy()
            xw[nx * k: nx * k + nx] = x
            self._m.warm_start(x=xw, y=y)
        self._solve()
