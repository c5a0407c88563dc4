"""The paper's two-layer controller with the LQG continuous layer (Eq 11), for repeated
cycles."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ocbounce import _validate as V
from ocbounce.backends.base import (
    Controller,
    Plan,
)
from ocbounce.backends.lqg.options import LQGOptions
from ocbounce.errors import ProblemError, UnsupportedProblem
from ocbounce.numerics.discretize import (
    cycle_grid,
)
from ocbounce.numerics.grid import MAX_HORIZON_STEPS
from ocbounce.numerics.riccati import (
    compiled_planner,
)
from ocbounce.statement.problem import CycleProblem, admissible_range

MAX_PLAN_STEPS = 2 * MAX_HORIZON_STEPS
"""The longest planning horizon, in grid steps, that :class:`LQGController` builds gain tables
for: twice :data:`ocbounce.numerics.grid.MAX_HORIZON_STEPS`, the cap of one solve's horizons
(200,000 steps: 400 s of flight on the 2-ms grid, ~0.3 GB of tables). The controller's tables
serve every cycle of a trial, not one statement: they are sized 1.5 times the statement's
longest horizon and grow by at least 25 % (1.5 x 1.25 < 2), so that a trial whose plans stay
within the cap of a solve never meets this one. A horizon longer than this (e.g. a gravity of
1e-9 m/s^2 would need billions of steps) is refused with a
:class:`~ocbounce.errors.ProblemError` before any memory is taken."""


class LQGController(Controller):
    """The paper's two-layer controller with the LQG continuous layer, for repeated cycles.

    The discrete layer chooses the impact time as the global minimum of ``Q(T)`` over the grid
    horizons of the admissible range (Eqs 1, 6, 7) and the continuous layer applies the gains
    ``L_t`` of that horizon (Eq 11). The Riccati sweep (free phase) and the impact-phase steps
    of every horizon are computed once, at construction, and extended when a longer horizon is
    needed; each plan then evaluates one quadratic form per candidate horizon, in compiled code
    (the same kernel serves :meth:`plan` and the compiled loop of
    :func:`ocbounce.simulation.driver.simulate`).

    Parameters
    ----------
    problem
        The cycle statement (its ball and racket state are only a starting point; each plan
        passes the current ones).
    options
        :class:`LQGOptions` (``refine`` and ``impact_time`` are not used: plans are on the grid).

    Raises
    ------
    ProblemError
        If the problem's admissible impact times need a horizon above
        :data:`MAX_PLAN_STEPS` grid steps.
    UnsupportedProblem
        If the Riccati curvature is not positive (e.g. a zero energy weight).
    """

    def __init__(self, problem: CycleProblem, options: LQGOptions | None = None):
        o = options or LQGOptions()
        self.problem, self.options = problem, o
        if not problem.target_is_eq6:
            raise UnsupportedProblem(
                "the lqg controller plans with the impact target of Eq 6 ([r_des, r_dot_des]); "
                f"{problem.name!r} states another target")
        n_impact = problem.parameters["impact_duration"] / o.dt
        if not n_impact <= MAX_PLAN_STEPS:  # before the grid or any table is sized
            raise ProblemError(
                "dt", o.dt, f"would need {n_impact:.3g} steps for the impact phase alone "
                f"(impact_duration={problem.parameters['impact_duration']:g} s), above the cap "
                f"of {MAX_PLAN_STEPS:,} steps (MAX_PLAN_STEPS = 2 x MAX_HORIZON_STEPS)",
                "use a larger dt")
        self.grid = cycle_grid(problem, o.dt, cost=o.cost_discretization,
                               include_noise=o.signal_noise)
        self.dt = o.dt
        nz = self.grid.model.n_z
        p = problem.parameters
        self._phys = (p["gravity"], p["restitution"], p["target_apex"],
                      p["lowest_impact_height"], p["impact_duration"])
        g = self.grid
        self._steps = tuple(np.ascontiguousarray(a, dtype=float) for a in (
            g.free.A, g.free.B[:, 0], g.free.W, g.impact.A, g.impact.B[:, 0], g.impact.W,
            g.model.terminal_total))
        self._kappa = (float(g.free.kappa), float(g.impact.kappa))
        self._J = -1
        self._S_free = np.empty((0, nz, nz))
        self._L_free = np.empty((0, nz))
        self._S_imp = np.empty((0, nz, nz))
        self._L_imp = np.empty((0, g.n_impact, nz))
        lo, hi = problem.admissible_impact_times()
        need = int(math.ceil(hi / o.dt)) + 1
        self.extend_tables(min(max(need, int(math.ceil(1.5 * hi / o.dt)) + 1),
                         max(need, MAX_PLAN_STEPS)))

    # ------------------------------------------------------------------ tables
    def extend_tables(self, J: int) -> None:
        """Make the tables cover horizons of up to ``J`` free steps (grown by >= 25 %)."""
        if J <= self._J:
            return
        if J > MAX_PLAN_STEPS:
            g, _, apex, _, _ = self._phys
            raise ProblemError(
                "gravity", g, f"needs a planning horizon of {J:,} steps of dt={self.dt:g} s "
                f"({J * self.dt:.4g} s of flight below the target apex {apex:g} m), above the "
                f"cap of {MAX_PLAN_STEPS:,} steps (MAX_PLAN_STEPS = 2 x MAX_HORIZON_STEPS)",
                "use a larger gravity, a lower target_apex or a coarser dt")
        if self._J >= 0:
            J = min(max(J, int(1.25 * self._J)), MAX_PLAN_STEPS)
        J0 = self._J + 1  # rows already computed
        n = self.grid.n_impact
        nz = self.grid.model.n_z
        S_free = np.empty((J + 1, nz, nz))
        L_free = np.empty((J, nz))
        S_imp = np.empty((J + 1, nz, nz))
        L_imp = np.empty((J + 1, n, nz))
        S_free[:J0], L_free[:max(J0 - 1, 0)] = self._S_free, self._L_free
        S_imp[:J0], L_imp[:J0] = self._S_imp, self._L_imp
        bad = compiled_planner()[0](*self._steps, *self._kappa, n, J0, S_free, L_free,
                                        S_imp, L_imp)
        if bad:
            where = (f"{bad} steps before the impact" if bad > 0
                     else f"in the impact phase ({-bad - 1} free steps before the impact)")
            raise UnsupportedProblem(
                f"the Riccati curvature H is not positive {where}: the cost has no unique "
                "optimal input (is the energy weight zero?)")
        self._S_free, self._L_free, self._S_imp, self._L_imp = S_free, L_free, S_imp, L_imp
        self._J = J

    def gain_tables(self) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """``(S_imp, S_free, L_imp, L_free)`` for the compiled simulation loop.

        ``S_free[j]``: cost-to-go with ``j`` free steps remaining; ``S_imp[j]``: the same with
        the impact phase before them; ``L_free[j]``: the gain with ``j + 1`` free steps
        remaining; ``L_imp[j, i]``: the gain of impact-phase step ``i`` when ``j`` free steps
        follow it.
        """
        return self._S_imp, self._S_free, self._L_imp, self._L_free

    # ------------------------------------------------------------------ planning
    def plan(self, ball_position: float, ball_velocity: float, racket_state: NDArray, *,
             after_impact: bool = True, impact_time: float | None = None,
             target: NDArray | None = None,
             impact_time_bounds: tuple[float, float] | None = None) -> Plan:
        b, v, x, T, tgt, bnd = _plan_arguments(ball_position, ball_velocity, racket_state,
                                               after_impact, impact_time, target,
                                               impact_time_bounds, self.problem.n_x)
        g, a, apex, floor, t_imp = self._phys
        n_imp = self.grid.n_impact
        plan_on_grid = compiled_planner()[1]
        while True:
            status, N, r_des, rd_des = plan_on_grid(
                self._S_imp, self._S_free, b, v, x, g, a, apex, floor, t_imp,
                self.dt, n_imp, after_impact, T, tgt is not None,
                *(tgt if tgt is not None else (0.0, 0.0)), bnd is not None,
                *(bnd if bnd is not None else (0.0, 0.0)), np.empty(x.size + 3))
            if status != _NEEDS_TABLES:
                break
            self.extend_tables(N)
        if status != _PLANNED:
            self._refuse(status, b, v, after_impact, bnd)
        return self._grid_plan(N, after_impact, np.array([r_des, rd_des]))

    def _grid_plan(self, n_steps: int, after_impact: bool, target: NDArray) -> Plan:
        """The plan of the grid horizon ``n_steps`` towards ``target``: its gains (Eq 11)."""
        n0 = self.grid.n_impact if after_impact else 0
        j = n_steps - n0
        self.extend_tables(j)
        free = self._L_free[:j][::-1]
        gains = np.concatenate([self._L_imp[j], free]) if after_impact else free
        return Plan(n_steps=n_steps, impact_time=n_steps * self.dt, target=target, dt=self.dt,
                    gains=np.ascontiguousarray(gains))

    def _refuse(self, status: int, b: float, v: float, after_impact: bool,
                bounds: tuple[float, float] | None) -> None:
        """Raise the error a failed plan stands for (the kernel only returns a code)."""
        g, a, apex, floor, t_imp = self._phys
        if status == _EMPTY_RANGE:  # admissible_range raises the error that names the reason
            admissible_range(b, v, g, apex, floor, t_imp if after_impact else self.dt, bounds)
        if status == _TARGET_ABOVE_APEX:
            raise ProblemError("T", "a planned impact", "gives an impact above the target apex",
                               "use the admissible impact times (descending branch)")
        raise ProblemError("ball state", (b, v), "leaves no grid horizon to plan an impact")


# Status codes of the compiled planner (``plan_on_grid``)
_PLANNED, _EMPTY_RANGE, _NO_GRID_HORIZON, _NEEDS_TABLES, _TARGET_ABOVE_APEX = range(5)


def _plan_arguments(ball_position: Any, ball_velocity: Any, racket_state: Any,
                    after_impact: Any, impact_time: Any, target: Any, bounds: Any,
                    n_x: int = 3):
    """The arguments of :meth:`LQGController.plan`, checked once (the kernel checks nothing)."""

    b = V.as_float("ball_position", ball_position)
    v = V.as_float("ball_velocity", ball_velocity)
    if not isinstance(after_impact, (bool, np.bool_)):
        raise ProblemError("after_impact", after_impact, "must be True or False")
    x = np.asarray(racket_state, dtype=float)
    if x.shape != (n_x,) or not np.all(np.isfinite(x)):
        raise ProblemError("racket_state", racket_state,
                           f"must be {n_x} finite numbers (the plant's state)")
    T = math.nan
    if impact_time is not None:
        T = V.as_float("impact_time", impact_time)
        if not T >= 0:
            raise ProblemError("impact_time", impact_time, "must be a time >= 0 (s)")
    tgt = None
    if target is not None:
        tgt = tuple(float(t) for t in np.asarray(target, dtype=float).ravel())
        if len(tgt) != 2 or not all(math.isfinite(t) for t in tgt):
            raise ProblemError("target", target, "must be [r_des, r_dot_des], finite")
    bnd = None
    if bounds is not None:
        lo_hi = np.asarray(bounds, dtype=float).ravel()
        if lo_hi.shape != (2,) or np.isnan(lo_hi).any():
            raise ProblemError("impact_time_bounds", bounds, "must be (lower, upper) in s")
        bnd = (float(lo_hi[0]), float(lo_hi[1]))
    return b, v, x, T, tgt, bnd
