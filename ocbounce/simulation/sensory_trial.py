r"""The simulated trial on estimates, compiled: both layers with a sensory channel, cycle after
cycle.

The loop of :func:`ocbounce.simulation.driver._trial_loop` (the ``lqg`` controller's compiled trial)
with the brain's estimator of :mod:`ocbounce.simulation.sensory_loop` in it: the discrete layer
plans on
the grid from the **estimate** :math:`\hat x` of the racket state (the compiled planner of
:func:`ocbounce.numerics.riccati.compiled_planner`), the continuous layer applies the plan's gains
to the
estimate (certainty equivalence, Eq 11 on :math:`\hat x`), the true plant takes its noisy ZOH
step (Eq 10), and at every sample (each step's end, and the impact instant) the delayed noisy
observation updates the estimator (the cycle of :func:`ocbounce.simulation.sensory_loop.run_cycle`,
the
same compiled code the Python loop calls); at a contact the partial step to the impact instant
enters the estimator with the step's command (its matrix exponential in compiled code, no
BLAS: :func:`ocbounce.simulation.sensory_loop.push_partial`) and the impact follows Eq 3 with the
true
racket velocity. A racket push (``push_on``) steps the true racket's velocity at a set step of
the cycle after an impact; the estimator learns of it through the observations only.

The random draws are those of the Python loop (``ocbounce.simulation.driver._run_python``), in the
same order: the motor and target noise of each cycle from the trial's generator, the
observation and internal estimation noise from the channel's own stream. The impact sample's
observation is drawn at the start of the next call of the loop, after Python has applied an
``on_impact`` hook to the ball and racket (the Python loop observes the hooked state too).

The loop is compiled once per kind of channel when first used: for the racket (3 states) with
1 or 2 outputs on literal sizes (the cycle's small loops unroll), for any other plant or
channel on the sizes of its arrays. ``benchmarks/bench_sensory_loop.py`` prints its speed
beside the fully observed loop and the Python loop.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit

from ocbounce.numerics.riccati import compiled_planner
from ocbounce.simulation.kernels import record_impact, state_at
from ocbounce.simulation.sensory_loop import (
    cycle_3_1,
    cycle_3_2,
    cycle_any,
    observe_update,
    push_partial,
)

_, _plan_on_grid, _descending_time = compiled_planner()

# Return codes: those of ocbounce.simulation.driver._trial_loop
_DONE, _PLAN_FAILED, _SERIES_FULL, _TABLES_SHORT, _TOO_MANY_REPLANS, _BAD_CONTACT = range(6)


def est_trial_loop(chan: tuple) -> Any:
    """The compiled trial loop for the channel's sizes: the racket (3 states) with 1 or 2
    outputs on literal sizes, any other on the arrays' shapes (each compiled when first used)."""
    n, k = chan[4].shape[0], chan[0].shape[0]
    if n == 3 and k in (1, 2):
        return _est_trial_loop_3_2 if k == 2 else _est_trial_loop_3_1
    return _est_trial_loop_any


@njit(cache=True)
def _est_trial_loop_3_2(rng, obs_rng, est, chan, AB, BB, Mi, Mf, S_imp, S_free, L_imp, L_free,
                        par, ipar, pert_on, pert_dv, push_on, push_dv, push_done, fs, ist, rows,
                        ser):  # pragma: no cover - compiled
    """:func:`_est_trial_loop` with the racket's two-output cycle."""
    return _est_trial_loop(cycle_3_2, rng, obs_rng, est, chan, AB, BB, Mi, Mf, S_imp, S_free,
                           L_imp, L_free, par, ipar, pert_on, pert_dv, push_on, push_dv,
                           push_done, fs, ist, rows, ser)


@njit(cache=True)
def _est_trial_loop_3_1(rng, obs_rng, est, chan, AB, BB, Mi, Mf, S_imp, S_free, L_imp, L_free,
                        par, ipar, pert_on, pert_dv, push_on, push_dv, push_done, fs, ist, rows,
                        ser):  # pragma: no cover - compiled
    """:func:`_est_trial_loop` with the racket's one-output cycle."""
    return _est_trial_loop(cycle_3_1, rng, obs_rng, est, chan, AB, BB, Mi, Mf, S_imp, S_free,
                           L_imp, L_free, par, ipar, pert_on, pert_dv, push_on, push_dv,
                           push_done, fs, ist, rows, ser)


@njit(cache=True)
def _est_trial_loop_any(rng, obs_rng, est, chan, AB, BB, Mi, Mf, S_imp, S_free, L_imp, L_free,
                        par, ipar, pert_on, pert_dv, push_on, push_dv, push_done, fs, ist, rows,
                        ser):  # pragma: no cover - compiled
    """:func:`_est_trial_loop` with the cycle on the arrays' sizes."""
    return _est_trial_loop(cycle_any, rng, obs_rng, est, chan, AB, BB, Mi, Mf, S_imp, S_free,
                           L_imp, L_free, par, ipar, pert_on, pert_dv, push_on, push_dv,
                           push_done, fs, ist, rows, ser)


@njit(cache=True, inline="always")
def _est_trial_loop(cycle, rng, obs_rng, est, chan, AB, BB, Mi, Mf, S_imp, S_free, L_imp,
                    L_free, par, ipar, pert_on, pert_dv, push_on, push_dv, push_done, fs, ist,
                    rows, ser):  # pragma: no cover - compiled
    """The whole trial on estimates with the ``lqg`` controller, compiled (``cycle``: the
    estimator's cycle for the channel's sizes, :func:`ocbounce.simulation.sensory_loop.cycle`).

    The arguments and the state are those of :func:`ocbounce.simulation.driver._trial_loop`, with
    the
    estimator's arrays ``est`` and the channel's ``chan``
    (:mod:`ocbounce.simulation.sensory_loop`), the
    observation noise's generator ``obs_rng``, ``ist[5] = 1`` while the sample of the trial's
    start or of the last impact is still to be observed, and the series' rows ``n_x + 3 ..``
    holding the estimate; the plant's steps are stacked, ``AB = [A_imp, A_free]``, ``BB =
    [B_imp, B_free]``. Returns ``(code, need)`` as ``_trial_loop``.
    """
    g, alpha, apex, floor, t_imp, dt = par[0], par[1], par[2], par[3], par[4], par[5]
    sqrt_kappa, sd_pos, sd_vel, window, r_fix, rd_fix = (par[6], par[7], par[8], par[9],
                                                        par[10], par[11])
    n_imp, per_step_eta, fixed, hold = ipar[0], ipar[1] != 0, ipar[2] != 0, ipar[3] != 0
    max_replans, stop_at, record = ipar[4], ipar[5], ipar[6] != 0
    ip, iv, push_step = ipar[7], ipar[8], ipar[9]
    t_now, b, v, last_impact = fs[0], fs[1], fs[2], fs[3]
    x = fs[4:].copy()
    nx = x.shape[0]
    after, replans, n_rows, steps, n_ser = ist[0] != 0, ist[1], ist[2], ist[3], ist[4]
    pending = ist[5] != 0
    xh = est[2]
    nz = L_free.shape[1]
    xi = np.empty(nx)
    zw = np.empty(nx + 3)  # the planner's work array
    cap = 0  # the cycle's buffers, grown to the longest cycle
    out_x = np.empty((1, nx))
    out_xh = np.empty((1, nx))
    out_u = np.empty(1)
    gains = np.empty((1, nz))
    target = np.empty(2)
    x_plan = np.empty(nx)  # the estimate the cycle's plan was made from
    code, need = _DONE, 0
    while n_rows < stop_at:
        if pending:  # the sample of the trial's start or of the last impact
            observe_update(obs_rng, est, chan, x)
            pending = False
        # ---- discrete layer: plan the cycle from the estimate
        if fixed:
            T_fix = _descending_time(b, v, g, r_fix)
            status, N, r_des, rd_des = _plan_on_grid(
                S_imp, S_free, b, v, xh, g, alpha, apex, floor, t_imp, dt,
                n_imp, after, T_fix, True, r_fix, rd_fix, False, 0.0, 0.0, zw)
        elif replans == 0 or np.isnan(window):
            status, N, r_des, rd_des = _plan_on_grid(
                S_imp, S_free, b, v, xh, g, alpha, apex, floor, t_imp, dt,
                n_imp, after, np.nan, False, 0.0, 0.0, False, 0.0, 0.0, zw)
        else:
            status, N, r_des, rd_des = _plan_on_grid(
                S_imp, S_free, b, v, xh, g, alpha, apex, floor, t_imp, dt,
                n_imp, False, np.nan, False, 0.0, 0.0, True, 0.0, window, zw)
        if status == 3:
            code, need = _TABLES_SHORT, N
            break
        if status != 0:
            code, need = _PLAN_FAILED, status
            break
        for r in range(nx):
            x_plan[r] = xh[r]
        n_run = N
        if hold:
            t_floor = _descending_time(b, v, g, floor)
            if not np.isnan(t_floor):
                n_run = N + max(0, int(np.ceil(t_floor / dt)) + 2 - N)
        if record and n_ser + n_run > ser.shape[1]:
            code, need = _SERIES_FULL, n_ser + n_run
            break
        eps = np.empty(n_run)
        for k in range(n_run):
            eps[k] = rng.standard_normal()
        eta = np.empty((n_run, 2))
        if per_step_eta:
            for k in range(n_run):
                eta[k, 0] = rng.standard_normal() * sd_pos
                eta[k, 1] = rng.standard_normal() * sd_vel
        else:
            e0 = rng.standard_normal() * sd_pos
            e1 = rng.standard_normal() * sd_vel
            for k in range(n_run):
                eta[k, 0], eta[k, 1] = e0, e1
        n0 = n_imp if after else 0
        j = N - n0
        kp, dvp = -1, 0.0
        if after and n_rows > 0 and push_on[n_rows - 1]:
            kp, dvp = push_step, push_dv[n_rows - 1]
        if n_run > cap:
            cap = max(n_run, 2 * cap)
            out_x = np.empty((cap + 1, nx))
            out_xh = np.empty((cap + 1, nx))
            out_u = np.empty(cap)
            gains = np.empty((cap, nz))
        for k in range(n_run):  # the plan's gains (the last one held beyond N)
            for q in range(nz):
                gains[k, q] = L_imp[j, k, q] if k < n0 else L_free[N - 1 - k if k < N else 0, q]
        target[0], target[1] = r_des, rd_des
        # ---- continuous layer on the estimate
        hit, s, w = cycle(obs_rng, est, chan, AB, BB, n0, gains[:n_run], target, eta, eps,
                          sqrt_kappa, x, ip, iv, b, v, g, dt, out_x, out_xh, out_u, kp, dvp)
        n_done = hit + 1 if hit >= 0 else n_run
        if 0 <= kp < n_done:
            push_done[n_rows - 1] = 1
        if record:
            for k in range(n_done):
                tau = dt * k
                col = n_ser + k
                ser[0, col] = t_now + tau
                for r in range(nx):
                    ser[1 + r, col] = out_x[k, r]
                    ser[nx + 3 + r, col] = out_xh[k, r]
                ser[nx + 1, col] = out_u[k]
                ser[nx + 2, col] = b + v * tau - 0.5 * g * tau * tau
        if hit < 0:  # the plan ended before contact: re-plan from here
            steps += n_run
            if record:
                n_ser += n_run
            T = n_run * dt
            b, v = b + v * T - 0.5 * g * T * T, v - g * T
            t_now += T
            after = False
            replans += 1
            if replans > max_replans:
                code = _TOO_MANY_REPLANS
                break
            continue
        # ---- the impact, inside step `hit` at s seconds (exact ZOH state, Eq 3)
        steps += hit + 1
        if record:
            n_ser += hit + 1
        M = Mi if hit < n0 else Mf
        state_at(M, out_x[hit], w, s, xi)
        # the partial step into the estimator, with the command
        push_partial(est, chan, M, s, out_u[hit], sqrt_kappa, out_x[hit])
        row = rows[n_rows]
        ok, t_hit, b_imp, v_after = record_impact(
            row, n_rows, xi, iv, b, v, g, alpha, t_now, hit * dt, s, last_impact,
            pert_on[n_rows], pert_dv[n_rows], t_now + N * dt, r_des, rd_des, apex, replans)
        if not ok:
            code = _BAD_CONTACT
            break
        a = 6 + nx
        for r in range(nx):
            row[a + 6 + r] = x_plan[r]
        n_rows += 1
        last_impact = t_hit
        t_now = t_hit
        b, v = b_imp, v_after
        x[:] = xi
        x[ip] = b_imp  # the racket is at the ball
        pending = True  # observed at the next cycle's start (after an on_impact hook)
        after = True
        replans = 0
    fs[0], fs[1], fs[2], fs[3] = t_now, b, v, last_impact
    fs[4:] = x
    ist[0], ist[1], ist[2], ist[3], ist[4] = 1 if after else 0, replans, n_rows, steps, n_ser
    ist[5] = 1 if pending else 0
    return code, need

