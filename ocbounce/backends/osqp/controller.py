"""The closed-loop controller of repeated cycles with OSQP."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ocbounce.backends.base import (
    Backend,
    Controller,
    Plan,
)
from ocbounce.backends.osqp.mpc import ShrinkingHorizonMPC
from ocbounce.backends.osqp.options import OSQPOptions
from ocbounce.errors import ProblemError, UnsupportedProblem
from ocbounce.statement.problem import CycleProblem


class OSQPController(Controller):
    """Closed-loop control of repeated cycles with OSQP: the discrete layer plans the impact
    time by the backend's free-time QP search from the current ball and racket state, and the
    continuous layer is a :class:`ShrinkingHorizonMPC` to that impact, re-solved every
    ``mpc_resolve_every`` steps from the measured racket state. The MPC steers to the
    perceived target the policy receives (the planned target plus the internal target noise of
    Eq 12, drawn by the simulation in the same order for every controller), as the LQG
    controller does."""

    def __init__(self, problem: CycleProblem, options: OSQPOptions, backend: Backend):
        self.problem, self.options, self.backend = problem, options, backend
        self.dt = options.dt

    def plan(self, ball_position: float, ball_velocity: float, racket_state: NDArray, *,
             after_impact: bool = True, impact_time: float | None = None,
             target: NDArray | None = None,
             impact_time_bounds: tuple[float, float] | None = None) -> Plan:
        if target is not None:
            raise UnsupportedProblem("the osqp controller plans with the target of Eq 6; an "
                                     "imposed target (open-loop ablation) needs 'lqg'")
        x = np.asarray(racket_state, float)
        plant = self.problem.plant
        start = dict(zip(plant.initial, x.tolist(), strict=True))
        pos = plant.initial[plant.position_index]
        start[pos] = min(start[pos], ball_position)
        prob = self.problem.with_parameters(
            ball_position=ball_position, ball_velocity=ball_velocity, **start,
            impact_duration=self.problem.impact_duration if after_impact else 0.0)
        if impact_time_bounds is not None:
            prob = prob.with_impact_time_bounds(*impact_time_bounds)
        o = self.options
        if impact_time is None:
            sol = self.backend.solve(prob, o)
            if not sol.success:
                raise ProblemError("plan", sol.status.name, sol.message)
            impact_time = sol.impact_time
        mpc = ShrinkingHorizonMPC(prob, impact_time, o, resolve_every=o.mpc_resolve_every)
        return Plan(n_steps=mpc.n_steps, impact_time=mpc.n_steps * o.dt,
                    target=mpc.qp.c[:-1].copy(), dt=o.dt,
                    policy=lambda k, x, tgt: mpc.control(k, x, tgt))
