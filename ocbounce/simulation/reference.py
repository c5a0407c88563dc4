"""The trial loop in Python, for any controller (e.g. the ``osqp`` MPC), and the independent
reference of the compiled loop (:mod:`ocbounce.simulation.loop`): the same steps, with the same
random draws in the same order, each cycle's racket run by the compiled cycle of a linear plan
(:func:`ocbounce.simulation.cycle.run_cycle`), by :func:`run_cycle_policy` for a Python
policy, or with a sensory channel by :func:`ocbounce.simulation.cycle.run_cycle_on_estimates`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ocbounce.backends.base import Controller, Plan
from ocbounce.errors import OcbounceError
from ocbounce.simulation import common
from ocbounce.simulation.common import _Plant, _Pushes, _Run
from ocbounce.simulation.cycle import plant_step, run_cycle, run_cycle_on_estimates
from ocbounce.simulation.kernels import contact, locate_contact, state_at
from ocbounce.simulation.options import SimulationOptions
from ocbounce.simulation.sensory_loop import observe_update, push_partial
from ocbounce.statement import ball as ballmod
from ocbounce.statement.problem import CycleProblem

__all__ = ["run_python", "run_cycle_policy"]

def run_cycle_policy(Ai, Bi, Af, Bf, n_imp, plan: Plan, eta, eps, sqrt_kappa, x0, ip, iv,
                      b0, v0, g, dt, out_x, out_u, kp=-1, dvp=0.0):
    """The same loop for a general (Python) policy, e.g. the OSQP MPC."""
    x = np.array(x0, float)
    xn = np.empty(x.size)
    AB = np.ascontiguousarray(np.stack([Ai, Af]))
    BB = np.ascontiguousarray(np.stack([Bi, Bf]))
    out_x[0] = x
    gap_old = b0 - x0[ip]
    for k in range(plan.n_steps):
        if k == kp:
            x[iv] += dvp
            out_x[k, iv] = x[iv]
        u = plan.control(k, x, plan.target + eta[k])
        w = u * (1.0 + sqrt_kappa * eps[k])
        plant_step(AB, BB, 0 if k < n_imp else 1, x, w, xn)
        out_u[k] = u
        gap, hit = contact(b0, v0, g, (k + 1) * dt, xn, ip, iv, gap_old)
        if hit:
            return k, locate_contact(x, xn, ip, iv, b0, v0, g, k * dt, dt), w
        gap_old = gap
        x = xn.copy()
        out_x[k + 1] = x
    return -1, 0.0, 0.0


@dataclass
class _State:
    """The Python loop's state at a cycle's start (the compiled loop's ``fs``/``ist``)."""

    x: NDArray  # the plant state
    b: float  # the ball
    v: float
    t_now: float = 0.0
    last_impact: float = math.nan
    after_impact: bool = False
    replans: int = 0
    steps: int = 0


def run_python(ctrl: Controller, plant: _Plant, problem: CycleProblem,
               opts: SimulationOptions, kicks: tuple[NDArray, NDArray],
               rng: np.random.Generator, fixed_target: NDArray | None,
               on_impact: Callable[[int, float, float], tuple[float, float]] | None,
               bar: Any, estimator: tuple[Any, np.random.Generator] | None = None,
               pushes: _Pushes | None = None) -> _Run:
    """The trial loop in Python, for any controller (e.g. the ``osqp`` MPC): the same steps as
    :func:`ocbounce.simulation.loop.trial_loop`, each cycle's racket run by
    :func:`ocbounce.simulation.cycle.run_cycle` (linear plans) or :func:`run_cycle_policy`;
    with a sensory channel (``estimator``), by
    :func:`ocbounce.simulation.cycle.run_cycle_on_estimates`: the plan's gains act on the
    estimate of the racket state (certainty equivalence), and the discrete layer plans from
    the estimate."""
    pushes = _Pushes.none(opts.impacts) if pushes is None else pushes
    p = problem.parameters
    # the start: ball dropped from rest, racket at rest at r0
    st = _State(x=plant.rest_state(p["rest_position"]), b=float(opts.drop_height), v=0.0)
    rows: list[tuple[float, ...]] = []
    chunks: list[tuple[NDArray, ...]] = []
    status, message = "completed", ""
    buf = _Buffers(plant.n_x, 4096)
    if estimator is not None:  # the sample at the start of the trial
        observe_update(estimator[1], estimator[0].est, estimator[0].chan, st.x)
    while len(rows) < opts.impacts:
        # ---- discrete layer: plan the cycle (from the estimate with a sensory channel)
        seen = st.x if estimator is None else estimator[0].x_hat.copy()
        try:
            plan = common._plan(ctrl, st.b, st.v, seen, st.after_impact, st.replans, fixed_target,
                         opts.replan_window, p["gravity"])
        except OcbounceError as e:
            status, message = (common._loss_status(e), f"after {len(rows)} impacts: {e}"
                               + common._held_at_apex([r[3] for r in rows], p["target_apex"]))
            break
        plan, N = _held(plan, st, opts, p, plant.dt)
        k, s, w, n_imp = _run_plan(plan, N, st, plant, buf, rng, estimator, pushes, len(rows),
                                   p["gravity"])
        n_done = (k + 1) if k >= 0 else N
        st.steps += n_done
        if opts.record_series:
            chunks.append(buf.chunk(n_done, st, plant.dt, p["gravity"], estimator is not None))
        if k < 0:  # the plan ended before contact
            _replan(st, buf.x[N].copy(), N * plant.dt, p["gravity"])
            if st.replans > opts.max_replans:
                status, message = "ball_lost", (f"after {len(rows)} impacts: {st.replans} "
                                                "re-plans without contact"
                                                + common._held_at_apex([r[3] for r in rows],
                                                                p["target_apex"]))
                break
            continue
        rows.append(_impact(st, plan, plant, buf, k, s, w, n_imp, p, kicks, on_impact,
                            estimator, len(rows), seen))
        bar.update(1)
    table = np.array(rows, dtype=float).reshape(
        -1, len(common._impact_columns(problem, estimator is not None)))
    return _Run(rows=table, series=common._series(chunks, problem, estimator is not None),
                steps=st.steps, status=status, message=message)


class _Buffers:
    """The cycle's outputs: states and estimates at the step starts, commands."""

    def __init__(self, nx: int, cap: int) -> None:
        self.nx = nx
        self.grow(cap)

    def grow(self, cap: int) -> None:
        self.cap = cap
        self.x = np.empty((cap + 1, self.nx))
        self.u = np.empty(cap)
        self.xh = np.empty((cap + 1, self.nx))
        self.x_imp = np.empty(self.nx)

    def chunk(self, n: int, st: _State, dt: float, g: float, estimate: bool
              ) -> tuple[NDArray, ...]:
        """The series of the cycle's first ``n`` steps."""
        tau_k = dt * np.arange(n)
        return (st.t_now + tau_k, self.x[:n].copy(), self.u[:n].copy(),
                ballmod.flight(tau_k, st.b, st.v, g)[0], *([self.xh[:n].copy()] if estimate
                                                          else []))


def _held(plan: Plan, st: _State, opts: SimulationOptions, p: Any, dt: float
          ) -> tuple[Plan, int]:
    """The plan and the steps to run: with ``replan="hold"``, the plan's last gain repeated
    until the ball reaches the floor."""
    N = plan.n_steps
    if opts.replan != "hold" or plan.gains is None:
        return plan, N
    t_floor = ballmod.time_at_height(st.b, st.v, p["gravity"], p["lowest_impact_height"],
                                     "descending")
    extra = max(0, int(math.ceil(t_floor / dt)) + 2 - N) if np.isfinite(t_floor) else 0
    if not extra:
        return plan, N
    return dataclasses.replace(
        plan, gains=np.vstack([plan.gains, np.repeat(plan.gains[-1:], extra, 0)])), N + extra


def _run_plan(plan: Plan, N: int, st: _State, plant: _Plant, buf: _Buffers,
              rng: np.random.Generator, estimator: tuple[Any, np.random.Generator] | None,
              pushes: _Pushes,
              idx: int, g: float) -> tuple[int, float, float, int]:
    """Draw the noise of the cycle's ``N`` steps and run its racket: ``(k, s, w, n_imp)``
    (see :func:`ocbounce.simulation.cycle.cycle`)."""
    if N > buf.cap:
        buf.grow(2 * N)
    eps = rng.standard_normal(N)
    if plant.per_step_eta:
        eta = rng.standard_normal((N, 2)) * (plant.sd_pos, plant.sd_vel)
    else:
        eta = np.repeat(rng.standard_normal((1, 2)) * (plant.sd_pos, plant.sd_vel), N, axis=0)
    n_imp = plant.n_imp if st.after_impact else 0
    kp, dvp = -1, 0.0  # a racket push in the cycle that follows impact idx - 1
    if st.after_impact and idx and pushes.on[idx - 1]:
        kp, dvp = pushes.step, float(pushes.dv[idx - 1])
    common = (plant.Ai, plant.Bi, plant.Af, plant.Bf, n_imp)
    rest = (eta, eps, plant.sqrt_kappa, st.x, plant.ip, plant.iv, st.b, st.v,
            g, plant.dt)
    if estimator is not None:
        loop, obs_rng = estimator
        k, s, w = run_cycle_on_estimates(obs_rng, loop.est, loop.chan, *common, plan.gains,
                                         plan.target, *rest, buf.x, buf.xh, buf.u, kp, dvp)
    elif plan.gains is not None:
        k, s, w = run_cycle(*common, plan.gains, plan.target, *rest, buf.x, buf.u, kp, dvp)
    else:
        k, s, w = run_cycle_policy(*common, plan, *rest, buf.x, buf.u, kp, dvp)
    k = int(k)
    if 0 <= kp < ((k + 1) if k >= 0 else N):
        pushes.done[idx - 1] = 1
    return k, s, w, n_imp


def _replan(st: _State, x: NDArray, T: float, g: float) -> None:
    """The plan ended before contact: the next cycle starts ``T`` later, without impact."""
    st.x = x
    st.t_now += T
    b, v = ballmod.flight(T, st.b, st.v, g)
    st.b, st.v = float(b), float(v)
    st.after_impact = False
    st.replans += 1


def _impact(st: _State, plan: Plan, plant: _Plant, buf: _Buffers, k: int, s: float, w: float,
            n_imp: int, p: Any, kicks: tuple[NDArray, NDArray],
            on_impact: Callable[[int, float, float], tuple[float, float]] | None,
            estimator: tuple[Any, np.random.Generator] | None, idx: int, seen: NDArray
            ) -> tuple[float, ...]:
    """The impact inside step ``k`` at ``s`` seconds (exact ZOH state, Eq 3): its row of the
    impacts table; the state moves to the impact."""
    g, alpha, apex, dt = p["gravity"], p["restitution"], p["target_apex"], plant.dt
    M = plant.Mi if k < n_imp else plant.Mf
    x_imp = buf.x_imp
    state_at(M, buf.x[k], w, s, x_imp)
    if estimator is not None:  # the partial step into the estimator, with the command
        push_partial(estimator[0].est, estimator[0].chan, M, s, buf.u[k], plant.sqrt_kappa,
                     buf.x[k])
    t_imp = st.t_now + k * dt + s
    tau = k * dt + s
    b_imp, v_before = ballmod.flight(tau, st.b, st.v, g)
    b_imp, v_before = float(b_imp), float(v_before)
    v_after = float(ballmod.impact(v_before, x_imp[plant.iv], alpha))
    if kicks[0][idx]:
        v_after += kicks[1][idx]
    if on_impact is not None:
        b_imp, v_after = common.hook_result(on_impact, idx, b_imp, v_after)
    ap = ballmod.apex(b_imp, v_after, g) if v_after > 0 else b_imp
    row = (idx, t_imp, t_imp - st.last_impact, b_imp, v_before, v_after, *x_imp,
           st.t_now + plan.impact_time, plan.target[0], plan.target[1], ap, ap - apex,
           st.replans, *(seen if estimator is not None else ()))
    st.last_impact = st.t_now = t_imp
    st.b, st.v = b_imp, v_after
    st.x = x_imp.copy()
    st.x[plant.ip] = b_imp  # the racket is at the ball
    if estimator is not None:  # the sample at the impact
        observe_update(estimator[1], estimator[0].est, estimator[0].chan, st.x)
    st.after_impact = True
    st.replans = 0
    return row
