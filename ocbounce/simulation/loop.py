r"""The compiled trial loop: both layers of the controller, cycle after cycle, in one compiled
kernel (:func:`trial_loop`), and its Python driver (:func:`run_compiled`), which acts only
between the kernel's calls (growing buffers and gain tables, the ``on_impact`` hook, the
progress bar, the diagnosis of a loss).

One loop serves the fully observed trial and the trial on estimates (a sensory channel): the
discrete layer plans on the grid (the compiled planner of
:func:`ocbounce.numerics.riccati.compiled_planner`) from the racket state, or from the brain's
estimate of it; the continuous layer is the cycle of :func:`ocbounce.simulation.cycle.cycle`
(the gains on the state or on the estimate, the estimator updated at every sample); at a contact
the exact ZOH state at the instant gives the impact (Eq 3), and with a channel the partial step
enters the estimator with the step's command and the impact's sample is observed at the next
cycle's start (after Python has applied an ``on_impact`` hook: the Python loop observes the
hooked state too). The random draws are those of the Python loop
(:func:`ocbounce.simulation.reference.run_python`), in the same order: the motor and target
noise of each cycle from the trial's generator, the observation and internal estimation noise
from the channel's own stream.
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
from ocbounce.simulation.cycle import cycle
from ocbounce.simulation.kernels import (
    BAD_CONTACT,
    DONE,
    PLAN_FAILED,
    SERIES_FULL,
    TABLES_SHORT,
    TOO_MANY_REPLANS,
    record_impact,
    state_at,
)
from ocbounce.simulation.options import SimulationOptions
from ocbounce.simulation.sensory_loop import observe_update, push_partial
from ocbounce.statement.problem import CycleProblem

__all__ = ["trial_loop", "run_compiled"]

# the lqg controller's compiled planner, called from the compiled trial loop
_, _plan_on_grid, _descending_time = compiled_planner()


@kernel(inline=True)
def _plan_cycle(S_imp, S_free, b, v, xs, par, after, replans, fixed, n_imp,
                zw):  # pragma: no cover - compiled
    """The discrete layer's plan of the cycle from ``xs`` (the choice of
    :func:`ocbounce.simulation.common._plan`): ``(status, N, r_des, rd_des)``."""
    g, alpha, apex, floor, t_imp, dt = par[0], par[1], par[2], par[3], par[4], par[5]
    window, r_fix, rd_fix = par[9], par[10], par[11]
    if fixed:  # the impact planned when the ball reaches the fixed height
        T_fix = _descending_time(b, v, g, r_fix)
        return _plan_on_grid(S_imp, S_free, b, v, xs, g, alpha, apex, floor, t_imp, dt,
                             n_imp, after, T_fix, True, r_fix, rd_fix, False, 0.0, 0.0, zw)
    if replans == 0 or np.isnan(window):
        return _plan_on_grid(S_imp, S_free, b, v, xs, g, alpha, apex, floor, t_imp, dt,
                             n_imp, after, np.nan, False, 0.0, 0.0, False, 0.0, 0.0, zw)
    # a re-plan during the flight: the contact is imminent
    return _plan_on_grid(S_imp, S_free, b, v, xs, g, alpha, apex, floor, t_imp, dt,
                         n_imp, False, np.nan, False, 0.0, 0.0, True, 0.0, window, zw)


@kernel(inline=True)
def _steps_to_run(N, hold, b, v, g, floor, dt):  # pragma: no cover - compiled
    """The plan's ``N`` steps, or with ``hold`` as many more as the ball needs to reach the
    floor (the last gain kept until contact)."""
    if hold:
        t_floor = _descending_time(b, v, g, floor)
        if not np.isnan(t_floor):
            return N + max(0, int(np.ceil(t_floor / dt)) + 2 - N)
    return N


@kernel(inline=True)
def _draw_noise(rng, eps, eta, n_run, per_step_eta, sd_pos, sd_vel):  # pragma: no cover
    """The motor noise (Eq 10) and the internal target noise (Eq 12) of the cycle, drawn as
    the Python loop draws them."""
    for k in range(n_run):
        eps[k] = rng.standard_normal()
    if per_step_eta:
        for k in range(n_run):
            eta[k, 0] = rng.standard_normal() * sd_pos
            eta[k, 1] = rng.standard_normal() * sd_vel
    else:
        e0 = rng.standard_normal() * sd_pos
        e1 = rng.standard_normal() * sd_vel
        for k in range(n_run):
            eta[k, 0], eta[k, 1] = e0, e1


@kernel(inline=True)
def _fill_gains(gains, L_imp, L_free, N, n0, n_run):  # pragma: no cover - compiled
    """The plan's gains step by step (the last one held beyond the horizon ``N``)."""
    j = N - n0
    for k in range(n_run):  # element by element: a slice assignment costs more than the copy
        if k < n0:
            for q in range(gains.shape[1]):
                gains[k, q] = L_imp[j, k, q]
        else:
            i = N - 1 - k if k < N else 0
            for q in range(gains.shape[1]):
                gains[k, q] = L_free[i, q]


@kernel(inline=True)
def _record(ser, n_ser, n_done, t_now, b, v, g, dt, out_x, out_xh, out_u,
            estimated):  # pragma: no cover - compiled
    """The cycle's samples into the series: time, state, input, ball (and the estimate)."""
    nx = out_x.shape[1]
    for k in range(n_done):
        tau = dt * k
        col = n_ser + k
        ser[0, col] = t_now + tau
        for r in range(nx):
            ser[1 + r, col] = out_x[k, r]
        ser[nx + 1, col] = out_u[k]
        ser[nx + 2, col] = b + v * tau - 0.5 * g * tau * tau
        if estimated:
            for r in range(nx):
                ser[nx + 3 + r, col] = out_xh[k, r]


@kernel
def _impact(est, chan, M, hit, s, w, out_x, out_xh, out_u, xi, row, n_rows, par, iv, b, v,
            t_now, N, r_des, rd_des, last_impact, kicked, kick,
            replans):  # pragma: no cover - compiled
    """The impact ``s`` seconds into step ``hit`` of the cycle (``M`` the step's generator):
    the exact ZOH state at the instant into ``xi``, with an estimator the partial step into it
    (with the step's command), and the impact's ``row`` (Eq 3; with an estimator also the
    estimate the plan was made from). Returns ``(finite, t_hit, b_imp, v_after)`` as
    :func:`ocbounce.simulation.kernels.record_impact`."""
    g, alpha, apex, dt, sqrt_kappa = par[0], par[1], par[2], par[5], par[6]
    state_at(M, out_x[hit], w, s, xi)
    if est is not None:  # the partial step into the estimator, with the command
        push_partial(est, chan, M, s, out_u[hit], sqrt_kappa, out_x[hit])
    ok, t_hit, b_imp, v_after = record_impact(
        row, n_rows, xi, iv, b, v, g, alpha, t_now, hit * dt, s, last_impact, kicked, kick,
        t_now + N * dt, r_des, rd_des, apex, replans)
    if ok and est is not None:  # the estimate the plan was made from
        nx = xi.shape[0]
        row[12 + nx:12 + 2 * nx] = out_xh[0]
    return ok, t_hit, b_imp, v_after


@kernel
def trial_loop(rng, obs_rng, est, chan, AB, BB, Mi, Mf, S_imp, S_free, L_imp,
               L_free, par, ipar, pert_on, pert_dv, push_on, push_dv, push_done, fs, ist, rows,
               ser):  # pragma: no cover - compiled
    """The whole trial, compiled: both layers, cycle after cycle, until ``ipar[5]`` impacts
    are recorded, or a return with a code when Python has to act (grow a buffer or the gain
    tables, report a loss); ``fs``/``ist`` then hold a cycle's start, to call again.

    Parameters: the plant's steps stacked, ``AB = [A_imp, A_free]``, ``BB = [B_imp, B_free]``,
    ``Mi``, ``Mf`` their generators; the tables of the controller; ``par = [g, alpha, apex,
    floor, impact_duration, dt, sqrt_kappa, sd_pos, sd_vel, replan_window (nan: none), r_fix,
    rd_fix]``; ``ipar = [n_imp, per_step_eta, fixed target, hold, max_replans, stop_at, record,
    ip, iv, push_step]``; the estimator ``est``, ``chan`` and its noise ``obs_rng`` (all
    ``None`` for the fully observed trial, whose compilation then prunes the estimator's
    branches); state ``fs = [t_now, b, v, last_impact, x...]`` and ``ist = [after_impact,
    replans, n_rows, steps, n_series, pending]`` (``pending``: the sample of the trial's start
    or of the last impact is still to be observed). Where ``push_on[i]``, ``push_dv[i]`` is
    added to the racket velocity at the start of step ``push_step`` of the cycle planned after
    impact ``i`` (``push_done[i]`` set to 1), unless that cycle ends first.

    Returns ``(code, need)``: ``need`` is the plan's status for ``PLAN_FAILED``, the series
    length needed for ``SERIES_FULL`` and the free steps needed for ``TABLES_SHORT``.
    """
    g, dt, sqrt_kappa = par[0], par[5], par[6]
    n_imp, fixed, hold, record = ipar[0], ipar[2] != 0, ipar[3] != 0, ipar[6] != 0
    ip, iv = ipar[7], ipar[8]
    t_now, b, v, last_impact = fs[0], fs[1], fs[2], fs[3]
    x = fs[4:].copy()
    nx, nz = x.shape[0], L_free.shape[1]
    after, replans, n_rows, steps, n_ser = ist[0] != 0, ist[1], ist[2], ist[3], ist[4]
    estimated = est is not None
    xs = x if est is None else est[2]  # the state the plans and the gains see
    xi, zw = np.empty(nx), np.empty(nx + 3)  # the impact's state, the planner's work array
    cap = 0  # the cycle's buffers, grown to the longest cycle
    out_x, out_xh, out_u = np.empty((1, nx)), np.empty((1, nx)), np.empty(1)
    gains, eps, eta = np.empty((1, nz)), np.empty(1), np.empty((1, 2))
    target = np.empty(2)
    code, need = DONE, 0
    while n_rows < ipar[5]:
        if est is not None and ist[5] != 0:  # the sample of the trial's start or of the last impact
            observe_update(obs_rng, est, chan, x)
            ist[5] = 0
        status, N, r_des, rd_des = _plan_cycle(S_imp, S_free, b, v, xs, par, after, replans,
                                               fixed, n_imp, zw)
        if status != 0:
            code, need = (TABLES_SHORT, N) if status == 3 else (PLAN_FAILED, status)
            break
        n_run = _steps_to_run(N, hold, b, v, g, par[3], dt)
        if record and n_ser + n_run > ser.shape[1]:
            code, need = SERIES_FULL, n_ser + n_run
            break
        if n_run > cap:
            cap = max(n_run, 2 * cap)
            out_x, out_xh, out_u = np.empty((cap + 1, nx)), np.empty((cap + 1, nx)), np.empty(cap)
            gains, eps, eta = np.empty((cap, nz)), np.empty(cap), np.empty((cap, 2))
        _draw_noise(rng, eps, eta, n_run, ipar[1] != 0, par[7], par[8])
        n0 = n_imp if after else 0
        _fill_gains(gains, L_imp, L_free, N, n0, n_run)
        pushed = after and n_rows > 0 and push_on[n_rows - 1]  # a racket push in this cycle
        kp, dvp = (ipar[9], push_dv[n_rows - 1]) if pushed else (-1, 0.0)
        target[0], target[1] = r_des, rd_des
        hit, s, w = cycle(obs_rng, est, chan, AB, BB, n0, gains[:n_run], target,
                          eta, eps, sqrt_kappa, x, ip, iv, b, v, g, dt, out_x, out_xh, out_u,
                          kp, dvp)
        n_done = hit + 1 if hit >= 0 else n_run
        if 0 <= kp < n_done:
            push_done[n_rows - 1] = 1
        steps += n_done
        if record:
            _record(ser, n_ser, n_done, t_now, b, v, g, dt, out_x, out_xh, out_u, estimated)
            n_ser += n_done
        if hit < 0:  # the plan ended before contact: re-plan from here
            T = n_run * dt
            b, v, t_now = b + v * T - 0.5 * g * T * T, v - g * T, t_now + T
            after, replans = False, replans + 1
            if replans > ipar[4]:
                code = TOO_MANY_REPLANS
                break
            continue
        # ---- the impact, inside step `hit` at s seconds (exact ZOH state, Eq 3)
        ok, t_hit, b_imp, v_after = _impact(est, chan, Mi if hit < n0 else Mf, hit, s, w,
                                            out_x, out_xh, out_u, xi, rows[n_rows], n_rows, par,
                                            iv, b, v, t_now, N, r_des, rd_des, last_impact,
                                            pert_on[n_rows], pert_dv[n_rows], replans)
        if not ok:
            code = BAD_CONTACT
            break
        ist[5] = 1 if est is not None else 0  # observed at the next cycle's start (after a hook)
        n_rows += 1
        last_impact = t_now = t_hit
        b, v = b_imp, v_after
        x[:] = xi
        x[ip] = b_imp  # the racket is at the ball
        after, replans = True, 0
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
    """The trial in the compiled loop (:func:`trial_loop`, with the controller's
    ``gain_tables()``, :func:`ocbounce.simulation.common.offers_compiled_plans`); Python acts
    only between calls: growing the buffers and gain tables, the ``on_impact`` hook, the
    progress bar, losses."""
    pushes = _Pushes.none(opts.impacts) if pushes is None else pushes
    p, n, estimated = problem.parameters, opts.impacts, estimator is not None
    args = _loop_arguments(plant, problem, opts, fixed_target, pushes, estimated)
    par, ipar, fs, ist = args
    rows = np.empty((n, len(_impact_columns(problem, estimated))))
    ser = np.empty((len(_series_columns(problem, estimated)),
                    _series_capacity(problem, n, plant.dt) if opts.record_series else 0))
    if estimated:
        est_loop, obs_rng = estimator
        est, chan = est_loop.est, est_loop.chan
    else:
        est, chan, obs_rng = None, None, None
    AB = np.ascontiguousarray(np.stack([plant.Ai, plant.Af]))
    BB = np.ascontiguousarray(np.stack([plant.Bi, plant.Bf]))
    status, message = "completed", ""
    chunk = n if not show else max(1, n // 100)
    while ist[2] < n:
        done = int(ist[2])
        ipar[5] = done + 1 if on_impact is not None else min(n, done + chunk)
        code, need = trial_loop(rng, obs_rng, est, chan, AB, BB, plant.Mi, plant.Mf,
                                *ctrl.gain_tables(), par, ipar, *kicks, pushes.on, pushes.dv,
                                pushes.done, fs, ist, rows, ser)
        if ist[2] > done:
            bar.update(int(ist[2]) - done)
            if on_impact is not None:
                _apply_hook(on_impact, done, rows, fs, p["gravity"], p["target_apex"], plant.ip)
        if code == SERIES_FULL:
            grown = np.empty((ser.shape[0], max(int(need), 2 * ser.shape[1])))
            grown[:, :ist[4]] = ser[:, :ist[4]]
            ser = grown
            continue
        if code != DONE:
            seen = est[2].copy() if estimated else fs[4:].copy()
            reason, status = _stop_reason(ctrl, code, need, fs, ist, seen, fixed_target, opts,
                                          p["gravity"])
            if reason is None:
                continue
            message = (f"after {ist[2]} impacts: {reason}"
                       + _held_at_apex(rows[:ist[2], 3], p["target_apex"]))
            break
    used = int(ist[4])
    if used < 0.8 * ser.shape[1]:  # return the unused memory
        ser = ser[:, :used].copy()
    series = pd.DataFrame(ser[:, :used].T, columns=_series_columns(problem, estimated),
                          copy=False)
    return _Run(rows=rows[:ist[2]], series=series, steps=int(ist[3]), status=status,
                message=message)


def _loop_arguments(plant: _Plant, problem: CycleProblem, opts: SimulationOptions,
                    fixed_target: NDArray | None, pushes: _Pushes, estimated: bool
                    ) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """``(par, ipar, fs, ist)`` of :func:`trial_loop` at the trial's start."""
    p = problem.parameters
    window = math.nan if opts.replan_window is None else float(opts.replan_window)
    fixed = fixed_target is not None
    tgt = (float(fixed_target[0]), float(fixed_target[1])) if fixed else (0.0, 0.0)
    par = np.array([p["gravity"], p["restitution"], p["target_apex"], p["lowest_impact_height"],
                    p["impact_duration"], plant.dt, plant.sqrt_kappa, plant.sd_pos,
                    plant.sd_vel, window, *tgt])
    ipar = np.array([plant.n_imp, plant.per_step_eta, fixed, opts.replan == "hold",
                     opts.max_replans, opts.impacts, opts.record_series, plant.ip, plant.iv,
                     pushes.step], dtype=np.int64)
    fs = np.r_[0.0, float(opts.drop_height), 0.0, math.nan, plant.rest_state(p["rest_position"])]
    ist = np.zeros(6, dtype=np.int64)
    ist[5] = 1 if estimated else 0  # the sample of the trial's start
    return par, ipar, fs, ist


def _stop_reason(ctrl: Controller, code: int, need: int, fs: NDArray, ist: NDArray,
                 seen: NDArray, fixed_target: NDArray | None, opts: SimulationOptions,
                 g: float) -> tuple[str | None, str]:
    """Why the compiled loop returned: ``(None, "completed")`` when it can go on (the tables
    were extended), else the reason of the loss and the trial's status."""
    status = "ball_lost"
    if code == TABLES_SHORT:
        try:
            ctrl.extend_tables(int(need))
            return None, "completed"
        except OcbounceError as e:
            return str(e), _loss_status(e)
    if code == PLAN_FAILED:
        try:
            _plan(ctrl, fs[1], fs[2], seen, bool(ist[0]), int(ist[1]), fixed_target,
                  opts.replan_window, g)
            return "no grid horizon to plan an impact", status  # pragma: no cover - same kernel
        except OcbounceError as e:
            return str(e), _loss_status(e)
    if code == TOO_MANY_REPLANS:
        return f"{ist[1]} re-plans without contact", status
    return "the racket state at contact is not finite (the closed loop diverged)", status
