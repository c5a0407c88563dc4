"""The trial loop in Python, for any controller (e.g. the ``osqp`` MPC), and the independent
reference of the compiled loop (:mod:`ocbounce.simulation.loop`): the same steps, with the same
random draws in the same order, each cycle's racket run by the compiled cycle of a linear plan
(:func:`ocbounce.simulation.kernels.run_cycle`), by :func:`run_cycle_policy` for a Python
policy, or with a sensory channel by :func:`ocbounce.simulation.sensory_loop.run_cycle`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ocbounce.backends.base import Controller, Plan
from ocbounce.errors import OcbounceError
from ocbounce.simulation import sensory_loop as _sl
from ocbounce.simulation.common import (
    _held_at_apex,
    _impact_columns,
    _loss_status,
    _plan,
    _Plant,
    _Pushes,
    _Run,
    _series,
)
from ocbounce.simulation.kernels import contact, locate_contact, plant_step, run_cycle, state_at
from ocbounce.simulation.options import SimulationOptions
from ocbounce.statement import ball as ballmod
from ocbounce.statement.problem import CycleProblem

__all__ = ["run_python", "run_cycle_policy"]

def run_cycle_policy(Ai, Bi, Af, Bf, n_imp, plan: Plan, eta, eps, sqrt_kappa, x0, ip, iv,
                      b0, v0, g, dt, out_x, out_u, kp=-1, dvp=0.0):
    """The same loop for a general (Python) policy, e.g. the OSQP MPC."""
    x = np.array(x0, float)
    xn = np.empty(x.size)
    out_x[0] = x
    gap_old = b0 - x0[ip]
    for k in range(plan.n_steps):
        if k == kp:
            x[iv] += dvp
            out_x[k, iv] = x[iv]
        u = plan.control(k, x, plan.target + eta[k])
        w = u * (1.0 + sqrt_kappa * eps[k])
        plant_step(Ai if k < n_imp else Af, Bi if k < n_imp else Bf, x, w, xn)
        out_u[k] = u
        gap, hit = contact(b0, v0, g, (k + 1) * dt, xn, ip, iv, gap_old)
        if hit:
            return k, locate_contact(x, xn, ip, iv, b0, v0, g, k * dt, dt), w
        gap_old = gap
        x = xn.copy()
        out_x[k + 1] = x
    return -1, 0.0, 0.0


# --------------------------------------------------------------------------------------------
# Options and results
# --------------------------------------------------------------------------------------------


def run_python(ctrl: Controller, plant: _Plant, problem: CycleProblem,
                opts: SimulationOptions, kicks: tuple[NDArray, NDArray],
                rng: np.random.Generator, fixed_target: NDArray | None,
                on_impact: Callable[[int, float, float], tuple[float, float]] | None,
                bar: Any, estimator: tuple[Any, np.random.Generator] | None = None,
                pushes: _Pushes | None = None) -> _Run:
    """The trial loop in Python, for any controller (e.g. the ``osqp`` MPC): the same steps as
    :func:`_trial_loop`, each cycle's racket run by :func:`_run_cycle` (linear plans) or
    :func:`_run_cycle_policy`; with a sensory channel (``estimator``), by
    :func:`ocbounce.simulation.sensory_loop.run_cycle`: the plan's gains act on the estimate of the
    racket state (certainty equivalence), and the discrete layer plans from the estimate."""
    if estimator is not None:
        loop, obs_rng = estimator
    pushes = _Pushes.none(opts.impacts) if pushes is None else pushes
    p = problem.parameters
    g, alpha, apex = p["gravity"], p["restitution"], p["target_apex"]
    dt, n_imp_steps = plant.dt, plant.n_imp
    # the start: ball dropped from rest, racket at rest at r0
    t_now = 0.0
    b, v = float(opts.drop_height), 0.0
    x = plant.rest_state(p["rest_position"])
    nx, ip, iv = plant.n_x, plant.ip, plant.iv
    after_impact = False
    last_impact = float("nan")
    rows: list[tuple[float, ...]] = []
    series_chunks: list[tuple[NDArray, ...]] = []
    status, message = "completed", ""
    steps = 0
    replans = 0
    cap = 4096
    out_x = np.empty((cap + 1, nx))
    out_u = np.empty(cap)
    out_xh = np.empty((cap + 1, nx))
    x_imp = np.empty(nx)
    if estimator is not None:  # the sample at the start of the trial
        _sl.observe_update(obs_rng, loop.est, loop.chan, x)
    while len(rows) < opts.impacts:
        # ---- discrete layer: plan the cycle (from the estimate with a sensory channel)
        seen = x if estimator is None else loop.x_hat.copy()
        try:
            plan = _plan(ctrl, b, v, seen, after_impact, replans, fixed_target,
                         opts.replan_window, g)
        except OcbounceError as e:
            status, message = (_loss_status(e), f"after {len(rows)} impacts: {e}"
                               + _held_at_apex([r[3] for r in rows], apex))
            break
        N = plan.n_steps
        if opts.replan == "hold" and plan.gains is not None:
            t_floor = ballmod.time_at_height(b, v, g, p["lowest_impact_height"], "descending")
            extra = max(0, int(math.ceil(t_floor / dt)) + 2 - N) if np.isfinite(t_floor) else 0
            if extra:
                plan = dataclasses.replace(
                    plan, gains=np.vstack([plan.gains, np.repeat(plan.gains[-1:], extra, 0)]))
                N += extra
        if N > cap:
            cap = 2 * N
            out_x = np.empty((cap + 1, nx))
            out_u = np.empty(cap)
            out_xh = np.empty((cap + 1, nx))
        eps = rng.standard_normal(N)
        if plant.per_step_eta:
            eta = rng.standard_normal((N, 2)) * (plant.sd_pos, plant.sd_vel)
        else:
            eta = np.repeat(rng.standard_normal((1, 2)) * (plant.sd_pos, plant.sd_vel), N,
                            axis=0)
        n_imp = n_imp_steps if after_impact else 0
        kp, dvp = -1, 0.0  # a racket push in the cycle that follows impact len(rows) - 1
        if after_impact and rows and pushes.on[len(rows) - 1]:
            kp, dvp = pushes.step, float(pushes.dv[len(rows) - 1])
        if estimator is not None:
            k, s, w = _sl.run_cycle(obs_rng, loop.est, loop.chan, plant.Ai, plant.Bi,
                                    plant.Af, plant.Bf, n_imp, plan.gains, plan.target, eta,
                                    eps, plant.sqrt_kappa, x, ip, iv, b, v, g, dt, out_x,
                                    out_xh, out_u, kp, dvp)
        elif plan.gains is not None:
            k, s, w = run_cycle(plant.Ai, plant.Bi, plant.Af, plant.Bf, n_imp, plan.gains,
                                 plan.target, eta, eps, plant.sqrt_kappa, x, ip, iv, b, v, g,
                                 dt, out_x, out_u, kp, dvp)
        else:
            k, s, w = run_cycle_policy(plant.Ai, plant.Bi, plant.Af, plant.Bf, n_imp, plan,
                                        eta, eps, plant.sqrt_kappa, x, ip, iv, b, v, g, dt,
                                        out_x, out_u, kp, dvp)
        k = int(k)
        n_done = (k + 1) if k >= 0 else N
        if 0 <= kp < n_done:
            pushes.done[len(rows) - 1] = 1
        steps += n_done
        if opts.record_series:
            tau_k = dt * np.arange(n_done)
            series_chunks.append((t_now + tau_k, out_x[:n_done].copy(), out_u[:n_done].copy(),
                                  ballmod.flight(tau_k, b, v, g)[0],
                                  *([out_xh[:n_done].copy()] if estimator is not None else [])))
        if k < 0:  # the plan ended before contact
            x = out_x[N].copy()
            t_now += N * dt
            b, v = ballmod.flight(N * dt, b, v, g)
            b, v = float(b), float(v)
            after_impact = False
            replans += 1
            if replans > opts.max_replans:
                status, message = "ball_lost", (f"after {len(rows)} impacts: {replans} "
                                                "re-plans without contact"
                                                + _held_at_apex([r[3] for r in rows], apex))
                break
            continue
        # ---- the impact, inside step k at s seconds
        M = plant.Mi if k < n_imp else plant.Mf
        state_at(M, out_x[k], w, s, x_imp)
        if estimator is not None:  # the partial step into the estimator, with the command
            _sl.push_partial(loop.est, loop.chan, M, s, out_u[k], plant.sqrt_kappa, out_x[k])
        t_imp = t_now + k * dt + s
        tau = k * dt + s
        b_imp, v_before = ballmod.flight(tau, b, v, g)
        b_imp, v_before = float(b_imp), float(v_before)
        v_after = float(ballmod.impact(v_before, x_imp[iv], alpha))
        idx = len(rows)
        if kicks[0][idx]:
            v_after += kicks[1][idx]
        if on_impact is not None:
            b_imp, v_after = on_impact(idx, b_imp, v_after)
            b_imp, v_after = float(b_imp), float(v_after)
        ap = ballmod.apex(b_imp, v_after, g) if v_after > 0 else b_imp
        rows.append((idx, t_imp, t_imp - last_impact, b_imp, v_before, v_after, *x_imp,
                     t_now + plan.impact_time, plan.target[0],
                     plan.target[1], ap, ap - apex, replans,
                     *(seen if estimator is not None else ())))
        bar.update(1)
        last_impact = t_imp
        t_now = t_imp
        b, v = b_imp, v_after
        x = x_imp.copy()
        x[ip] = b_imp  # the racket is at the ball
        if estimator is not None:  # the sample at the impact
            _sl.observe_update(obs_rng, loop.est, loop.chan, x)
        after_impact = True
        replans = 0
    table = np.array(rows, dtype=float).reshape(
        -1, len(_impact_columns(problem, estimator is not None)))
    return _Run(rows=table, series=_series(series_chunks, problem, estimator is not None),
                steps=steps, status=status, message=message)

