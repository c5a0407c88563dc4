"""The compiled trial loop: both layers of the controller, cycle after cycle, in one compiled
kernel, and its Python driver (:func:`run_compiled`), which acts only between the kernel's calls.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from ocbounce.backends.base import Controller
from ocbounce.errors import OcbounceError
from ocbounce.numerics.jit import kernel
from ocbounce.numerics.riccati import compiled_planner
from ocbounce.simulation.common import (
    _apply_hook,
    _held_at_apex,
    _impact_columns,
    _loss_status,
    _plan,
    _Plant,
    _Pushes,
    _Run,
    _series_capacity,
    _series_columns,
)
from ocbounce.simulation.kernels import (
    BAD_CONTACT,
    DONE,
    PLAN_FAILED,
    SERIES_FULL,
    TABLES_SHORT,
    TOO_MANY_REPLANS,
    locate_contact,
    record_impact,
    state_at,
)
from ocbounce.simulation.options import SimulationOptions
from ocbounce.simulation.sensory_trial import est_trial_loop
from ocbounce.statement.problem import CycleProblem

# the lqg controller's compiled planner, called from the compiled trial loop
_, _plan_on_grid, _descending_time = compiled_planner()

@kernel
def _trial_loop(rng, Ai, Bi, Af, Bf, Mi, Mf, S_imp, S_free, L_imp, L_free, par, ipar,
                pert_on, pert_dv, push_on, push_dv, push_done, fs, ist, rows,
                ser):  # pragma: no cover - compiled
    """The whole trial with the ``lqg`` controller, compiled: both layers, cycle after cycle.

    The same steps, in the same order and with the same random draws, as the Python loop of
    :func:`simulate` (``_run_python``): plan on the grid (the compiled planner of
    :func:`ocbounce.numerics.riccati.compiled_planner`), draw the noise of the cycle, run the plant
    until
    contact or the plan's end, apply the impact (Eq 3) or re-plan. It stops when ``ipar[5]``
    impacts are recorded, or returns early with a code when Python has to act (grow a buffer or
    the gain tables, or report a loss); the state in ``fs``/``ist`` is then that of a cycle's
    start, so the call can be repeated.

    Parameters: ``par = [g, alpha, apex, floor, impact_duration, dt, sqrt_kappa, sd_pos,
    sd_vel, replan_window (nan: none), r_fix, rd_fix]``; ``ipar = [n_imp, per_step_eta, fixed
    target, hold, max_replans, stop_at, record, ip, iv, push_step]`` (``ip``, ``iv``: the racket
    position and velocity in the state); state ``fs = [t_now, b, v, last_impact, x...]`` and
    ``ist = [after_impact, replans, n_rows, steps, n_series]``. The racket pushes: where
    ``push_on[i]``, ``push_dv[i]`` is added to the racket velocity at the start of step
    ``push_step`` of the cycle planned after impact ``i`` (``push_done[i]`` set to 1), unless
    that cycle ends first.

    Returns ``(code, need)``: ``need`` is the plan's status for ``PLAN_FAILED``, the series
    length needed for ``SERIES_FULL`` and the free steps needed for ``TABLES_SHORT``.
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
    xn = np.empty(nx)
    xi = np.empty(nx)
    zw = np.empty(nx + 3)  # the planner's work array
    racket = nx == 3  # the racket of Eqs 8-9: its three states on literal indices
    code, need = DONE, 0
    while n_rows < stop_at:
        # ---- discrete layer: plan the cycle
        if fixed:  # the impact planned when the ball reaches the fixed height
            T_fix = _descending_time(b, v, g, r_fix)
            status, N, r_des, rd_des = _plan_on_grid(
                S_imp, S_free, b, v, x, g, alpha, apex, floor, t_imp, dt,
                n_imp, after, T_fix, True, r_fix, rd_fix, False, 0.0, 0.0, zw)
        elif replans == 0 or np.isnan(window):
            status, N, r_des, rd_des = _plan_on_grid(
                S_imp, S_free, b, v, x, g, alpha, apex, floor, t_imp, dt,
                n_imp, after, np.nan, False, 0.0, 0.0, False, 0.0, 0.0, zw)
        else:  # a re-plan during the flight: the contact is imminent
            status, N, r_des, rd_des = _plan_on_grid(
                S_imp, S_free, b, v, x, g, alpha, apex, floor, t_imp, dt,
                n_imp, False, np.nan, False, 0.0, 0.0, True, 0.0, window, zw)
        if status == 3:
            code, need = TABLES_SHORT, N
            break
        if status != 0:
            code, need = PLAN_FAILED, status
            break
        n_run = N
        if hold:  # keep the last gain until contact
            t_floor = _descending_time(b, v, g, floor)
            if not np.isnan(t_floor):
                n_run = N + max(0, int(np.ceil(t_floor / dt)) + 2 - N)
        if record and n_ser + n_run > ser.shape[1]:
            code, need = SERIES_FULL, n_ser + n_run
            break
        # ---- the noise of the cycle (Eqs 10, 12), drawn as the Python loop draws it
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
        # ---- continuous layer: the plant on the grid (Eqs 10-11) until contact
        n0 = n_imp if after else 0
        j = N - n0
        gap_old = b - x[ip]
        hit, s, w = -1, 0.0, 0.0
        kp = -1  # the step of a racket push in this cycle
        if after and n_rows > 0 and push_on[n_rows - 1]:
            kp = push_step
        for k in range(n_run):
            if k == kp:
                x[iv] += push_dv[n_rows - 1]
                push_done[n_rows - 1] = 1
            # u = -L z with z = [x, target + eta, 1] (Eq 11), then one ZOH step (Eq 10);
            # written inline (the loop's hot path), in the order of _command and _step
            e0, e1 = r_des + eta[k, 0], rd_des + eta[k, 1]
            if k < n0:
                if racket:  # three states: the loops below on literal indices (unrolled)
                    u = -(L_imp[j, k, 0] * x[0] + L_imp[j, k, 1] * x[1] + L_imp[j, k, 2] * x[2]
                          + L_imp[j, k, 3] * e0 + L_imp[j, k, 4] * e1 + L_imp[j, k, 5])
                else:
                    acc = L_imp[j, k, 0] * x[0]
                    for c in range(1, nx):
                        acc += L_imp[j, k, c] * x[c]
                    u = -(acc + L_imp[j, k, nx] * e0 + L_imp[j, k, nx + 1] * e1
                          + L_imp[j, k, nx + 2])
            else:
                i = N - 1 - k if k < N else 0
                if racket:
                    u = -(L_free[i, 0] * x[0] + L_free[i, 1] * x[1] + L_free[i, 2] * x[2]
                          + L_free[i, 3] * e0 + L_free[i, 4] * e1 + L_free[i, 5])
                else:
                    acc = L_free[i, 0] * x[0]
                    for c in range(1, nx):
                        acc += L_free[i, c] * x[c]
                    u = -(acc + L_free[i, nx] * e0 + L_free[i, nx + 1] * e1
                          + L_free[i, nx + 2])
            w = u * (1.0 + sqrt_kappa * eps[k])
            if racket:
                if k < n0:
                    for r in range(3):
                        xn[r] = (Ai[r, 0] * x[0] + Ai[r, 1] * x[1] + Ai[r, 2] * x[2] + Ai[r, 5]
                                 + Bi[r] * w)
                else:
                    for r in range(3):
                        xn[r] = (Af[r, 0] * x[0] + Af[r, 1] * x[1] + Af[r, 2] * x[2] + Af[r, 5]
                                 + Bf[r] * w)
            elif k < n0:
                for r in range(nx):
                    acc = Ai[r, 0] * x[0]
                    for c in range(1, nx):
                        acc += Ai[r, c] * x[c]
                    xn[r] = acc + Ai[r, nx + 2] + Bi[r] * w
            else:
                for r in range(nx):
                    acc = Af[r, 0] * x[0]
                    for c in range(1, nx):
                        acc += Af[r, c] * x[c]
                    xn[r] = acc + Af[r, nx + 2] + Bf[r] * w
            if record:
                tau = dt * k
                c = n_ser + k
                ser[0, c] = t_now + tau
                for r in range(nx):
                    ser[1 + r, c] = x[r]
                ser[nx + 1, c] = u
                ser[nx + 2, c] = b + v * tau - 0.5 * g * tau * tau
            t1 = (k + 1) * dt
            gap = b + v * t1 - 0.5 * g * t1 * t1 - xn[ip]
            if gap <= 0.0 and gap_old > 0.0 and (v - g * t1) < xn[iv]:
                hit = k
                s = locate_contact(x, xn, ip, iv, b, v, g, k * dt, dt)
                break
            gap_old = gap
            for r in range(nx):
                x[r] = xn[r]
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
                code = TOO_MANY_REPLANS
                break
            continue
        # ---- the impact, inside step `hit` at s seconds (exact ZOH state, Eq 3)
        steps += hit + 1
        if record:
            n_ser += hit + 1
        state_at(Mi if hit < n0 else Mf, x, w, s, xi)
        ok, t_hit, b_imp, v_after = record_impact(
            rows[n_rows], n_rows, xi, iv, b, v, g, alpha, t_now, hit * dt, s, last_impact,
            pert_on[n_rows], pert_dv[n_rows], t_now + N * dt, r_des, rd_des, apex, replans)
        if not ok:
            code = BAD_CONTACT
            break
        n_rows += 1
        last_impact = t_hit
        t_now = t_hit
        b, v = b_imp, v_after
        x[:] = xi
        x[ip] = b_imp  # the racket is at the ball
        after = True
        replans = 0
    fs[0], fs[1], fs[2], fs[3] = t_now, b, v, last_impact
    fs[4:] = x
    ist[0], ist[1], ist[2], ist[3], ist[4] = 1 if after else 0, replans, n_rows, steps, n_ser
    return code, need


def run_compiled(ctrl: Controller, plant: _Plant, problem: CycleProblem,
                  opts: SimulationOptions, kicks: tuple[NDArray, NDArray],
                  rng: np.random.Generator, fixed_target: NDArray | None,
                  on_impact: Callable[[int, float, float], tuple[float, float]] | None,
                  bar: Any, show: bool, pushes: _Pushes | None = None,
                  estimator: tuple[Any, np.random.Generator] | None = None) -> _Run:
    """The trial in the compiled loop (:func:`_trial_loop`, or with a sensory channel
    :func:`ocbounce.simulation.sensory_trial._est_trial_loop`); Python acts only between calls:
    growing
    the buffers and gain tables, the ``on_impact`` hook, the progress bar, losses."""
    pushes = _Pushes.none(opts.impacts) if pushes is None else pushes
    p = problem.parameters
    g, apex, n = p["gravity"], p["target_apex"], opts.impacts
    window = math.nan if opts.replan_window is None else float(opts.replan_window)
    fixed = fixed_target is not None
    tgt = (float(fixed_target[0]), float(fixed_target[1])) if fixed else (0.0, 0.0)
    par = np.array([g, p["restitution"], apex, p["lowest_impact_height"],
                    p["impact_duration"], plant.dt, plant.sqrt_kappa, plant.sd_pos,
                    plant.sd_vel, window, *tgt])
    ipar = np.array([plant.n_imp, plant.per_step_eta, fixed, opts.replan == "hold",
                     opts.max_replans, n, opts.record_series, plant.ip, plant.iv, pushes.step],
                    dtype=np.int64)
    fs = np.r_[0.0, float(opts.drop_height), 0.0, math.nan, plant.rest_state(p["rest_position"])]
    ist = np.zeros(6, dtype=np.int64)
    rows = np.empty((n, len(_impact_columns(problem, estimator is not None))))
    ser = np.empty((len(_series_columns(problem, estimator is not None)),
                    _series_capacity(problem, n, plant.dt) if opts.record_series else 0))
    if estimator is None:
        def loop(*a: Any) -> tuple[int, int]:
            return _trial_loop(rng, *a)

        def seen() -> NDArray:  # the state the discrete layer plans from
            return fs[4:].copy()
    else:
        est_loop, obs_rng = estimator
        _est_trial_loop = est_trial_loop(est_loop.chan)
        ist[5] = 1  # the sample of the trial's start
        AB = np.ascontiguousarray(np.stack([plant.Ai, plant.Af]))
        BB = np.ascontiguousarray(np.stack([plant.Bi, plant.Bf]))

        def loop(Ai: NDArray, Bi: NDArray, Af: NDArray, Bf: NDArray,
                 *a: Any) -> tuple[int, int]:
            return _est_trial_loop(rng, obs_rng, est_loop.est, est_loop.chan, AB, BB, *a)

        def seen() -> NDArray:
            return est_loop.x_hat.copy()
    status, message = "completed", ""
    chunk = n if not show else max(1, n // 100)
    while ist[2] < n:
        done = int(ist[2])
        ipar[5] = done + 1 if on_impact is not None else min(n, done + chunk)
        code, need = loop(plant.Ai, plant.Bi, plant.Af, plant.Bf, plant.Mi, plant.Mf,
                          *ctrl.gain_tables(), par, ipar, *kicks, pushes.on, pushes.dv,
                          pushes.done, fs, ist, rows, ser)
        if ist[2] > done:
            bar.update(int(ist[2]) - done)
            if on_impact is not None:
                _apply_hook(on_impact, done, rows, fs, g, apex, plant.ip)
        if code == DONE:
            continue
        if code == SERIES_FULL:
            grown = np.empty((ser.shape[0], max(int(need), 2 * ser.shape[1])))
            grown[:, :ist[4]] = ser[:, :ist[4]]
            ser = grown
            continue
        if code == TABLES_SHORT:
            try:
                ctrl.extend_tables(int(need))
                continue
            except OcbounceError as e:
                reason, status = str(e), _loss_status(e)
        elif code == PLAN_FAILED:
            try:
                _plan(ctrl, fs[1], fs[2], seen(), bool(ist[0]), int(ist[1]),
                      fixed_target, opts.replan_window, g)
                reason = "no grid horizon to plan an impact"  # pragma: no cover - same kernel
            except OcbounceError as e:
                reason, status = str(e), _loss_status(e)
        elif code == TOO_MANY_REPLANS:
            reason = f"{ist[1]} re-plans without contact"
        else:  # BAD_CONTACT
            reason = ("the racket state at contact is not finite (the closed loop diverged)")
        if status == "completed":
            status = "ball_lost"
        message = (f"after {ist[2]} impacts: {reason}"
                   + _held_at_apex(rows[:ist[2], 3], apex))
        break
    used = int(ist[4])
    if used < 0.8 * ser.shape[1]:  # return the unused memory
        ser = ser[:, :used].copy()
    series = pd.DataFrame(ser[:, :used].T, columns=_series_columns(problem, estimator is not None),
                          copy=False)
    return _Run(rows=rows[:ist[2]], series=series, steps=int(ist[3]), status=status,
                message=message)

