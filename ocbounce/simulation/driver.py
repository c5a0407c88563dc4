r"""Hybrid simulation of the two-layer controller over many impacts (Ronsse et al. 2010).

The loop, per cycle (METHODS, "In summary, the simulations were performed as follows"):

1. the discrete layer plans from the ball state after the last impact and the racket state:
   impact time and target (Eqs 1, 6, 7), via the controller of a backend (``lqg`` by default);
2. the continuous layer runs the racket on the control grid (Eqs 10-11) with the
   signal-dependent noise of Eq 10 and the internal target noise of Eq 12;
3. the ball flies exactly (Eq 1); an impact happens when the descending ball meets the racket,
   located inside the step (cubic Hermite interpolation of the racket position, then the exact
   ZOH state at that instant); Eq 3 with the actual racket velocity gives the new ball state;
   the damping is multiplied by ``impact_damping_factor`` for ``impact_duration`` after the
   *actual* impact (the next cycle's impact phase);
4. the next cycle starts at the impact. If a planned horizon ends before contact (the terminal
   cost trades a sub-millimetre shortfall against effort, so the contact often falls a step
   after the plan), the layer re-plans from the current state without an impact phase, the
   impact time restricted to ``replan_window`` (``replan="horizon_end"``, default; an
   unrestricted re-plan was seen to pick a far, low impact and lose the ball once in ~30
   trials), or keeps the last gain until contact (``replan="hold"``).

With the ``lqg`` controller the whole trial runs compiled (numba, cached on disk): the grid
planning of step 1, the racket steps, the contact and the impact; Python only validates the
inputs once, grows buffers and builds the tables. Other controllers (the ``osqp`` MPC) run the
same loop in Python, with the same random draws in the same order.

With a sensory channel (the statement's ``observation``, e.g. ``sensory_delay=...``,
``sensory_noise=...``) the trial runs on estimates: the discrete layer plans from the brain's
estimate of the racket state and the plan's gains act on it (certainty equivalence), the
estimator being the delay-compensated Kalman filter of :mod:`ocbounce.simulation.sensory_loop`;
with the
``lqg`` controller this loop is compiled too (:mod:`ocbounce.simulation.sensory_trial`).

A racket push (``racket_pushes``) adds a velocity step to the true racket at a set time
into the cycle that follows an impact, in every loop.
"""

from __future__ import annotations

import dataclasses
import math
import time as _time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import pandas as pd
from numba import njit
from numpy.typing import NDArray

from ocbounce.backends import get_backend
from ocbounce.backends.base import DEFAULT_BACKEND, Controller, NoiseHandling, Plan
from ocbounce.backends.lqg import LQGController
from ocbounce.errors import (
    BackendNotFound,
    OcbounceError,
    ProblemError,
    SolverFailed,
    UnsupportedProblem,
)
from ocbounce.numerics.discretize import PlantSteps, plant_steps
from ocbounce.numerics.riccati import compiled_planner
from ocbounce.progress import progress_bar, should_show
from ocbounce.results.trial import Trial
from ocbounce.statement import ball as ballmod
from ocbounce.statement.formulation import trial_problem
from ocbounce.statement.problem import CycleProblem

# the lqg controller's compiled planner, called from the compiled trial loop
_, _plan_on_grid, _descending_time = compiled_planner()

__all__ = ["Trial", "simulate", "SimulationOptions", "steady_impact_target"]


# --------------------------------------------------------------------------------------------
# The compiled inner loop
# --------------------------------------------------------------------------------------------
# The plant state ``x`` has ``n_x`` entries (the statement's); ``ip`` and ``iv`` locate the
# racket position and velocity in it. The ZOH matrices are ``(n_x, n_z)`` rows of the augmented
# step (``z = [x, target, 1]``, so the affine part is the last column) and ``B`` is ``(n_x,)``.


@njit(cache=True)
def locate_contact(x, xn, ip, iv, b0, v0, g, t0, dt):  # pragma: no cover - compiled
    """Time in the step ``[t0, t0 + dt]`` at which the ball (exact, Eq 1) meets the racket
    (cubic Hermite in position from the states at the step ends); bisection."""
    lo, hi = 0.0, dt
    for _ in range(60):
        s = 0.5 * (lo + hi)
        th = s / dt
        r = ((2 * th**3 - 3 * th**2 + 1) * x[ip] + (th**3 - 2 * th**2 + th) * dt * x[iv]
             + (-2 * th**3 + 3 * th**2) * xn[ip] + (th**3 - th**2) * dt * xn[iv])
        ts = t0 + s
        if b0 + v0 * ts - 0.5 * g * ts * ts - r > 0.0:
            lo = s
        else:
            hi = s
    return 0.5 * (lo + hi)


@njit(cache=True)
def _step(A, B, x, w, out):  # pragma: no cover - compiled
    """One ZOH step of the plant (Eq 10) with the held, noisy input ``w``."""
    nx = x.shape[0]
    one = A.shape[1] - 1
    for i in range(nx):
        acc = A[i, 0] * x[0]
        for c in range(1, nx):
            acc += A[i, c] * x[c]
        out[i] = acc + A[i, one] + B[i] * w


@njit(cache=True)
def _command(L, x, t0, t1):  # pragma: no cover - compiled
    """``u = -L z`` with ``z = [x, t0, t1, 1]`` (Eq 11)."""
    nx = x.shape[0]
    acc = L[0] * x[0]
    for c in range(1, nx):
        acc += L[c] * x[c]
    return -(acc + L[nx] * t0 + L[nx + 1] * t1 + L[nx + 2])


@njit(cache=True)
def _contact(b0, v0, g, t1, xn, ip, iv, gap_old):  # pragma: no cover - compiled
    """Gap ball - racket at ``t1`` and whether the descending ball has met the racket."""
    gap = b0 + v0 * t1 - 0.5 * g * t1 * t1 - xn[ip]
    return gap, gap <= 0.0 and gap_old > 0.0 and (v0 - g * t1) < xn[iv]


@njit(cache=True)
def _run_cycle(Ai, Bi, Af, Bf, n_imp, gains, target, eta, eps, sqrt_kappa, x0, ip, iv, b0,
               v0, g, dt, out_x, out_u, kp=-1, dvp=0.0):  # pragma: no cover - compiled
    """Run one planned cycle with a linear policy (Eq 11) until contact or the plan's end.

    Returns ``(k, s, w)``: the impact lies in step ``k`` at ``s`` seconds after its start,
    with the held input ``w``; ``k = -1`` if the plan ended first. ``out_x[: k + 1]`` holds the
    plant states at the step starts, ``out_u`` the commands. ``dvp`` is added to the racket
    velocity at the start of step ``kp`` (a racket push, before the step's command).
    """
    n = gains.shape[0]
    x = x0.copy()
    xn = np.empty(x0.shape[0])
    out_x[0, :] = x
    gap_old = b0 - x0[ip]  # 0 right after an impact; > 0 for a re-plan during the flight
    for k in range(n):
        if k == kp:
            x[iv] += dvp
            out_x[k, iv] = x[iv]
        u = _command(gains[k], x, target[0] + eta[k, 0], target[1] + eta[k, 1])
        w = u * (1.0 + sqrt_kappa * eps[k])
        if k < n_imp:
            _step(Ai, Bi, x, w, xn)
        else:
            _step(Af, Bf, x, w, xn)
        out_u[k] = u
        gap, hit = _contact(b0, v0, g, (k + 1) * dt, xn, ip, iv, gap_old)
        if hit:
            return k, locate_contact(x, xn, ip, iv, b0, v0, g, k * dt, dt), w
        gap_old = gap
        x[:] = xn
        out_x[k + 1, :] = x
    return -1, 0.0, 0.0


@njit(cache=True)
def state_at(M, x, w, s, out):  # pragma: no cover - compiled
    """The plant state ``s`` seconds into a ZOH step from ``x`` with the held input ``w``.

    The first ``n_x`` entries of :math:`e^{Ms}[x; w; 1]` with the ``(n_x + 2)``-square
    generator ``M = [[A, B, a], [0, 0, 0]]`` of the phase (the exact ZOH state, as
    :func:`ocbounce.numerics.discretize.zoh` gives it), by its Taylor series on the vector: ``s``
    is split
    into ``m`` pieces with :math:`\\|M\\|_1 s/m \\le 1/2` and the series of each piece is summed
    until a term falls below 1e-20 of the sum (no BLAS, no matrix exponential).
    """
    n = M.shape[0]
    nx = n - 2
    norm = 0.0
    for c in range(n):
        col = 0.0
        for r in range(n):
            col += abs(M[r, c])
        norm = max(norm, col)
    m = max(1, int(np.ceil(norm * s / 0.5)))
    h = s / m
    y = np.empty(n)
    for r in range(nx):
        y[r] = x[r]
    y[nx], y[nx + 1] = w, 1.0
    term = np.empty(n)
    nxt = np.empty(n)
    for _ in range(m):
        term[:] = y
        for k in range(1, 60):
            big = 0.0
            small = 0.0
            for r in range(n):
                acc = 0.0
                for c in range(n):
                    acc += M[r, c] * term[c]
                nxt[r] = acc * h / k
            for r in range(n):
                term[r] = nxt[r]
                y[r] += nxt[r]
                big = max(big, abs(y[r]))
                small = max(small, abs(nxt[r]))
            if not small > 1e-20 * big:
                break
    for r in range(nx):
        out[r] = y[r]


# Return codes of the compiled trial loop
_DONE, _PLAN_FAILED, _SERIES_FULL, _TABLES_SHORT, _TOO_MANY_REPLANS, _BAD_CONTACT = range(6)
# Columns of the impact table, in the order of the compiled loop's rows: these, the plant
# state at impact (:func:`_state_columns`), then _AFTER_STATE_COLUMNS
_BEFORE_STATE_COLUMNS = ["impact", "time", "period", "ball_position", "ball_velocity_before",
                         "ball_velocity_after"]
_AFTER_STATE_COLUMNS = ["planned_time", "target_position", "target_velocity", "apex",
                        "height_error", "replans"]
_RACKET_COLUMNS = {"r": "racket_position", "r_dot": "racket_velocity", "f": "racket_force"}


@njit(cache=True, inline="always")
def record_impact(row, n_rows, xi, iv, b, v, g, alpha, t_now, t_step, s, last_impact, kicked,
                  kick, t_plan, r_des, rd_des, apex, replans):  # pragma: no cover - compiled
    """The impact ``s`` seconds into the step starting ``t_step`` seconds into the cycle that
    started at ``t_now`` with the ball at
    ``(b, v)`` (Eq 1) and the racket state ``xi`` at the contact: the ball's velocity after it
    (Eq 3, plus the ``kick`` when ``kicked``), its apex and height error (Eq 2), written into
    the impacts-table ``row`` (its first ``12 + n_x`` columns). Returns ``(finite, t_hit,
    b_imp, v_after)``; with a non-finite racket state nothing is written."""
    t_hit = t_now + t_step + s
    tau = t_step + s
    b_imp = b + v * tau - 0.5 * g * tau * tau
    v_before = v - g * tau
    nx = xi.shape[0]
    finite = True
    for r in range(nx):
        finite = finite and np.isfinite(xi[r])
    if not finite:
        return False, t_hit, b_imp, v_before
    v_after = -alpha * v_before + (1.0 + alpha) * xi[iv]
    if kicked:
        v_after += kick
    ap = b_imp + v_after * v_after / (2.0 * g) if v_after > 0 else b_imp
    row[0], row[1], row[2], row[3] = n_rows, t_hit, t_hit - last_impact, b_imp
    row[4], row[5] = v_before, v_after
    for r in range(nx):
        row[6 + r] = xi[r]
    a = 6 + nx
    row[a], row[a + 1], row[a + 2] = t_plan, r_des, rd_des
    row[a + 3], row[a + 4], row[a + 5] = ap, ap - apex, replans
    return True, t_hit, b_imp, v_after


def _state_columns(problem: CycleProblem) -> list[str]:
    """Impact-table columns of the plant state: ``racket_position``, ``racket_velocity`` for
    the racket outputs, ``racket_force`` for the racket's ``f``, ``racket_<name>`` otherwise."""
    plant = problem.plant
    out = []
    for name in problem.symbols.state_names:
        if name == plant.position:
            out.append("racket_position")
        elif name == plant.velocity:
            out.append("racket_velocity")
        else:
            out.append(_RACKET_COLUMNS.get(name, f"racket_{name}"))
    return out


def _impact_columns(problem: CycleProblem, estimate: bool = False) -> list[str]:
    """The impact table's columns; with a sensory channel (``estimate``) also the estimate of
    the plant state the impact's plan was made from (``plan_racket_position``, ...)."""
    plan = [f"plan_{c}" for c in _state_columns(problem)] if estimate else []
    return [*_BEFORE_STATE_COLUMNS, *_state_columns(problem), *_AFTER_STATE_COLUMNS, *plan]


def _series_columns(problem: CycleProblem, estimate: bool = False) -> list[str]:
    """The series' columns: time, the plant state, the input, the ball (and with a sensory
    channel the estimate of each state, ``<name>_hat``)."""
    names = problem.symbols.state_names
    return ["time", *names, "u", "ball", *([f"{n}_hat" for n in names] if estimate else [])]


@njit(cache=True)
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

    Returns ``(code, need)``: ``need`` is the plan's status for ``_PLAN_FAILED``, the series
    length needed for ``_SERIES_FULL`` and the free steps needed for ``_TABLES_SHORT``.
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
    code, need = _DONE, 0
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
            code, need = _TABLES_SHORT, N
            break
        if status != 0:
            code, need = _PLAN_FAILED, status
            break
        n_run = N
        if hold:  # keep the last gain until contact
            t_floor = _descending_time(b, v, g, floor)
            if not np.isnan(t_floor):
                n_run = N + max(0, int(np.ceil(t_floor / dt)) + 2 - N)
        if record and n_ser + n_run > ser.shape[1]:
            code, need = _SERIES_FULL, n_ser + n_run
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
                code = _TOO_MANY_REPLANS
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
            code = _BAD_CONTACT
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


def steady_impact_target(problem: CycleProblem, controller: str = DEFAULT_BACKEND,
                         controller_options: Mapping[str, Any] | None = None,
                         impacts: int = 25) -> NDArray:
    """The impact state of the noiseless full model's period-1 pattern: ``[b*, r_dot*]``.

    ``b*`` is the impact height the deterministic closed loop settles at; ``r_dot*`` is Eq 6 at
    steady state for that height (the open-loop ablation's constant desired impact state).
    """
    quiet = problem.with_parameters(signal_noise=0.0, n_pos=0.0, n_vel=0.0)
    tr = simulate(quiet, impacts=impacts, seed=0, controller=controller, record_series=False,
                  controller_options=controller_options)
    if tr.status != "completed":
        raise ProblemError("steady state", tr.message, "the noiseless model did not settle")
    p = problem.parameters
    b_star = float(tr.impacts["ball_position"].iloc[-5:].mean())
    drop = p["target_apex"] - b_star
    rd = ballmod.desired_racket_velocity(b_star, -math.sqrt(2 * p["gravity"] * drop),
                                         p["gravity"], p["restitution"], p["target_apex"])
    return np.array([b_star, float(rd)])


def _run_cycle_policy(Ai, Bi, Af, Bf, n_imp, plan: Plan, eta, eps, sqrt_kappa, x0, ip, iv,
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
        _step(Ai if k < n_imp else Af, Bi if k < n_imp else Bf, x, w, xn)
        out_u[k] = u
        gap, hit = _contact(b0, v0, g, (k + 1) * dt, xn, ip, iv, gap_old)
        if hit:
            return k, locate_contact(x, xn, ip, iv, b0, v0, g, k * dt, dt), w
        gap_old = gap
        x = xn.copy()
        out_x[k + 1] = x
    return -1, 0.0, 0.0


# --------------------------------------------------------------------------------------------
# Options and results
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SimulationOptions:
    """Options of :func:`simulate` (see there)."""

    impacts: int = 846
    controller: str = DEFAULT_BACKEND
    feedback: Literal["full", "open_loop"] = "full"
    replan: Literal["horizon_end", "hold"] = "horizon_end"
    replan_window: float | None = 0.05
    drop_height: float = 0.8
    open_loop_target: tuple[float, float] | None = None
    perturbations: Mapping[int, float] = field(default_factory=dict)
    record_series: bool = True
    controller_options: Mapping[str, Any] = field(default_factory=dict)
    max_replans: int = 20

    def __post_init__(self) -> None:
        if not (_is_int(self.impacts) and self.impacts >= 1):
            raise ProblemError("impacts", self.impacts, "must be a positive integer")
        if self.feedback not in ("full", "open_loop"):
            raise ProblemError("feedback", self.feedback, "must be 'full' or 'open_loop'")
        if self.replan not in ("horizon_end", "hold"):
            raise ProblemError("replan", self.replan, "must be 'horizon_end' or 'hold'")
        if not (_is_real(self.drop_height) and math.isfinite(self.drop_height)):
            raise ProblemError("drop_height", self.drop_height, "must be a finite height (m)")
        if self.replan_window is not None and not (
                _is_real(self.replan_window) and math.isfinite(self.replan_window)
                and self.replan_window > 0):
            raise ProblemError("replan_window", self.replan_window,
                               "must be a positive time (s) or None")
        if not isinstance(self.record_series, (bool, np.bool_)):
            raise ProblemError("record_series", self.record_series, "must be True or False")
        if not (_is_int(self.max_replans) and self.max_replans >= 0):
            raise ProblemError("max_replans", self.max_replans, "must be a whole number >= 0")


def _is_int(x: Any) -> bool:
    """A whole number, not a bool."""
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def _is_real(x: Any) -> bool:
    """A real number, not a bool."""
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(
        x, (bool, np.bool_))


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------


def _problem_from(problem_or_formulation: Any, gravity: Any, build: Mapping[str, Any]
                  ) -> CycleProblem:
    if isinstance(problem_or_formulation, CycleProblem):
        if gravity is not None or build:
            raise TypeError("pass gravity and formulation options to the formulation's build(),"
                            " not with a CycleProblem")
        return problem_or_formulation
    kw = dict(build)
    if gravity is not None:
        kw["gravity"] = gravity
    return trial_problem(problem_or_formulation, kw)


def simulate(
    problem_or_formulation: Any = "ronsse2010",
    *,
    gravity: float | str | None = None,
    impacts: int = 846,
    seed: int | np.random.Generator | np.random.SeedSequence | None = None,
    controller: str = DEFAULT_BACKEND,
    feedback: Literal["full", "open_loop"] = "full",
    replan: Literal["horizon_end", "hold"] = "horizon_end",
    replan_window: float | None = 0.05,
    drop_height: float = 0.8,
    open_loop_target: tuple[float, float] | None = None,
    perturbations: Mapping[int, float] | None = None,
    racket_pushes: Mapping[int, float] | None = None,
    push_delay: float = 0.1,
    on_impact: Callable[[int, float, float], tuple[float, float]] | None = None,
    record_series: bool = True,
    progress: bool | None = None,
    controller_options: Mapping[str, Any] | None = None,
    **build_options: Any,
) -> Trial:
    """Simulate the two-layer controller bouncing the ball for ``impacts`` impacts.

    Parameters
    ----------
    problem_or_formulation
        A :class:`CycleProblem` (its parameters are used; its ball and racket state are not), or
        a formulation name / module with ``build()`` (default ``"ronsse2010"``).
    gravity
        Passed to the formulation's ``build`` (m/s^2 or ``"g1"``..``"g7"``).
    impacts
        Number of impacts to simulate (the paper: 846, of which the first 6 are discarded).
    seed
        Seed, :class:`numpy.random.SeedSequence` or :class:`numpy.random.Generator`; the same
        seed gives the same trial.
    controller
        Backend whose controller plans the cycles: any backend whose capabilities declare a
        controller (``ocbounce backends`` lists them); default
        :data:`~ocbounce.backends.base.DEFAULT_BACKEND` (compiled loop). A controller that does
        not model the signal-dependent noise plans the deterministic cycle (its
        ``ignore_noise_option`` is set, or it is given the statement with ``signal_noise=0``);
        the simulated plant keeps the noise.
    feedback
        ``"full"``: the target follows the ball (Eq 6); ``"open_loop"``: the ablation of RESULTS
        — a constant desired impact position and velocity (``open_loop_target``, default
        :func:`steady_impact_target`: the noiseless full model's steady impact height and the
        steady-state velocity of Eq 6 there), the impact planned when the ball reaches that
        position, so the V/HE gain is forced to zero.
    replan
        What to do when a planned horizon ends before contact: ``"horizon_end"`` (default)
        re-plan from the current state, without an impact phase, with the impact time chosen
        within ``replan_window``; ``"hold"`` keep applying the last gain until contact
        (linear-policy plans; other policies re-plan).
    replan_window
        Upper bound (s) on the impact time of a re-plan during the flight (default 50 ms: the
        contact is imminent); ``None`` lets it range over the whole descending branch.
    drop_height
        The trial starts with the ball dropped from rest at this height (m; the paper: 0.8) and
        the racket at rest at its rest position.
    perturbations
        ``{impact index: velocity step (m/s)}`` added to the ball just after those impacts (the
        perturbation experiment the paper leaves for future work).
    racket_pushes
        ``{impact index k: velocity step (m/s)}``: a push of the racket, the step added to the
        racket velocity state of the true plant at the start of grid step
        ``round(push_delay / dt)`` of the cycle planned after impact ``k`` (before that step's
        command). If that cycle ends first (contact or re-plan), the push is not applied; the
        trial lists such pushes in ``options["racket_pushes_dropped"]`` and its message. The
        keys are whole numbers ``0 <= k < impacts - 1`` (a cycle follows the impact).
    push_delay
        Time (s, >= 0) from the impact to the racket push (default 0.1).
    on_impact
        ``on_impact(k, ball_position, ball_velocity) -> (ball_position, ball_velocity)``, called
        after each impact (after ``perturbations``) to modify the ball state.
    record_series
        Keep the sampled time series (racket, input, ball; with a sensory channel also the
        estimate of each state, ``<name>_hat``, at the step starts).
    progress
        Show a progress bar (default: when the run is long and stderr is a terminal).
    controller_options
        Options of the controller's backend (e.g. ``{"dt": 0.001}``).
    **build_options
        Further options of the formulation's ``build`` (parameters, ambiguous readings).

    Returns
    -------
    Trial
    """
    for name, value in (("perturbations", perturbations), ("racket_pushes", racket_pushes),
                        ("controller_options", controller_options)):
        if value is not None and not isinstance(value, Mapping):
            raise ProblemError(name, value, "must be a mapping (or None)")
    from ocbounce.backends.base import Backend

    if not (isinstance(controller, (str, Backend))
            or (isinstance(controller, type) and issubclass(controller, Backend))):
        raise ProblemError("controller", controller,
                           "must be a backend name (see `ocbounce backends`), a Backend or a "
                           "Backend class")
    opts = SimulationOptions(impacts=impacts, controller=controller, feedback=feedback,
                             replan=replan, replan_window=replan_window,
                             drop_height=drop_height,
                             open_loop_target=open_loop_target,
                             perturbations=dict(perturbations or {}),
                             record_series=record_series,
                             controller_options=dict(controller_options or {}))
    problem = _problem_from(problem_or_formulation, gravity, build_options)
    try:
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    except (TypeError, ValueError):
        raise ProblemError("seed", seed, "must be None, a non-negative int, a "
                           "numpy.random.SeedSequence or a numpy.random.Generator") from None
    p = problem.parameters
    g = p["gravity"]
    if not opts.drop_height > p["rest_position"]:
        raise ProblemError("drop_height", opts.drop_height,
                           f"must be above the racket at rest (rest_position="
                           f"{p['rest_position']} m)", "the ball is dropped onto the racket")
    kicks = _perturbation_steps(opts.perturbations, opts.impacts)
    if on_impact is not None and not callable(on_impact):
        raise ProblemError("on_impact", on_impact, "must be a function (k, b, v) -> (b, v)")
    if progress is not None and not isinstance(progress, (bool, np.bool_)):
        raise ProblemError("progress", progress, "must be True, False or None")
    try:
        backend = get_backend(controller)
    except BackendNotFound as e:  # the error names the argument it came through
        raise BackendNotFound(f"invalid controller={controller!r}: {e}") from None
    c_opts = dict(opts.controller_options)
    planned = problem  # the statement the controller plans on (the plant keeps the noise)
    caps = backend.capabilities
    if caps.noise is not NoiseHandling.MODELLED:
        if caps.ignore_noise_option is not None:
            c_opts.setdefault(caps.ignore_noise_option, True)
        else:
            planned = problem.with_parameters(signal_noise=0.0)
    with one_blas_thread():  # the set-up's few LAPACK calls (expm, eigvalsh)
        ctrl: Controller = backend.controller(planned, **c_opts)
        plant = _Plant.of(problem, plant_steps(problem, ctrl.dt))  # the true plant
    pushes = _Pushes.of(racket_pushes or {}, push_delay, opts.impacts, plant.dt)
    # open-loop ablation: a constant desired impact state
    fixed_target = None
    if opts.feedback == "open_loop":
        if opts.open_loop_target is not None:
            fixed_target = np.asarray(opts.open_loop_target, float)
            if fixed_target.shape != (2,) or not np.all(np.isfinite(fixed_target)):
                raise ProblemError("open_loop_target", opts.open_loop_target,
                                   "must be (position, velocity), finite")
        else:
            fixed_target = steady_impact_target(problem, controller, c_opts)
    show = should_show(progress, long_enough=opts.impacts >= 200)
    bar = progress_bar(opts.impacts, show, f"g={g:g}", "impact", leave=False)
    t_wall = _time.perf_counter()
    estimator = _estimator(problem, plant, ctrl, rng)
    try:
        if isinstance(ctrl, LQGController) and (estimator is None
                                                or _ESTIMATED_LOOP == "compiled"):
            extra = {} if estimator is None and not pushes.requested else dict(
                pushes=pushes, estimator=estimator)
            run = _run_compiled(ctrl, plant, problem, opts, kicks, rng, fixed_target,
                                on_impact, bar, show, **extra)
        else:
            run = _run_python(ctrl, plant, problem, opts, kicks, rng, fixed_target, on_impact,
                              bar, estimator, pushes=pushes)
    finally:
        bar.close()
    wall = _time.perf_counter() - t_wall
    impacts_df = pd.DataFrame(run.rows, columns=_impact_columns(problem, estimator is not None))
    impacts_df["impact"] = impacts_df["impact"].astype(np.int64)
    impacts_df["replans"] = impacts_df["replans"].astype(np.int64)
    series = run.series if opts.record_series else pd.DataFrame()
    dropped = pushes.dropped()
    message = run.message
    if dropped:
        note = (f"racket pushes after impacts {dropped} not applied: the cycle ended before "
                f"step {pushes.step} (push_delay={pushes.delay:g} s)")
        message = f"{message}; {note}" if message else note
    return Trial(impacts=impacts_df, series=series, gravity=g, seed=_seed_repr(seed),
                 options={**{k: getattr(opts, k) for k in (
                     "impacts", "controller", "feedback", "replan", "replan_window",
                     "drop_height")},
                          "perturbations": dict(opts.perturbations),
                          "racket_pushes": pushes.as_dict(), "push_delay": pushes.delay,
                          "racket_pushes_dropped": dropped,
                          "controller_options": dict(opts.controller_options),
                          "formulation_options": dict(problem.options),
                          "dt": plant.dt},
                 parameters=dict(p), status=run.status, message=message, steps=run.steps,
                 wall_time=wall)


_ESTIMATED_LOOP: Literal["compiled", "python"] = "compiled"
"""The loop of a trial with a sensory channel and the ``lqg`` controller: the compiled
:func:`ocbounce.simulation.sensory_trial._est_trial_loop`, or ``"python"`` (:func:`_run_python`,
the loop
of the other controllers; the tests compare the two)."""


@dataclass(frozen=True)
class _Pushes:
    """The racket pushes of a trial, per impact index, checked once (see :func:`simulate`)."""

    on: NDArray  # (impacts,) bool: a push in the cycle after impact i
    dv: NDArray  # (impacts,) velocity step (m/s)
    done: NDArray  # (impacts,) int8, set to 1 by the loops when the push was applied
    step: int  # the grid step of the cycle at whose start it is applied
    delay: float

    @property
    def requested(self) -> bool:
        return bool(self.on.any())

    @classmethod
    def none(cls, impacts: int) -> _Pushes:
        return cls(np.zeros(impacts, dtype=bool), np.zeros(impacts),
                   np.zeros(impacts, dtype=np.int8), -1, 0.0)

    @classmethod
    def of(cls, pushes: Mapping[Any, Any], delay: Any, impacts: int, dt: float) -> _Pushes:
        """Checked: whole-number keys ``0 <= k < impacts - 1``, finite steps (m/s), a finite
        ``delay >= 0`` (s) of at most 1000 s."""
        if not (_is_real(delay) and math.isfinite(delay) and 0.0 <= delay <= 1000.0):
            raise ProblemError("push_delay", delay,
                               "must be a finite time (s) between 0 and 1000")
        out = cls.none(impacts)
        for k, dv in pushes.items():
            if not _is_int(k):
                raise ProblemError("racket_pushes", {k: dv},
                                   f"keys must be whole impact indices, not {k!r}")
            if not 0 <= k < impacts - 1:
                raise ProblemError("racket_pushes", {k: dv},
                                   f"the key {k!r} must be an impact index in [0, "
                                   f"{impacts - 1}) (the push acts in the cycle that follows "
                                   "the impact)")
            if not (_is_real(dv) and math.isfinite(dv)):
                raise ProblemError(f"racket_pushes[{k!r}]", dv,
                                   "must be a finite velocity step (m/s)")
            out.on[int(k)], out.dv[int(k)] = True, float(dv)
        return dataclasses.replace(out, step=int(round(float(delay) / dt)), delay=float(delay))

    def as_dict(self) -> dict[int, float]:
        return {int(i): float(self.dv[i]) for i in np.flatnonzero(self.on)}

    def dropped(self) -> list[int]:
        """The impacts whose push was requested and not applied."""
        return [int(i) for i in np.flatnonzero(self.on & (self.done == 0))]


def one_blas_thread() -> Any:
    """A context in which BLAS and LAPACK run on one thread (``threadpoolctl``).

    The simulation's set-up makes a few small LAPACK calls (matrix exponentials, eigenvalues);
    on a loaded machine a multi-threaded BLAS can take milliseconds each for them (threads
    waiting on each other), so they run on one thread, as do the reproduction's workers. The
    previous limits are restored on exit.
    """
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")


def _perturbation_steps(perturbations: Mapping[Any, Any], impacts: int
                        ) -> tuple[NDArray, NDArray]:
    """``(on, dv)`` per impact index from ``{impact index: velocity step}`` (checked once)."""
    on = np.zeros(impacts, dtype=bool)
    dv = np.zeros(impacts)
    for k, step in perturbations.items():
        if not (_is_real(step) and math.isfinite(step)):
            raise ProblemError(f"perturbations[{k!r}]", step,
                               "must be a finite velocity step (m/s)")
    for idx in range(impacts):
        if idx in perturbations:  # the keys as a dict lookup sees them (6, 6.0, np.int64(6))
            on[idx], dv[idx] = True, float(perturbations[idx])
    return on, dv


@dataclass(frozen=True)
class _Plant:
    """The true plant on the control grid and its noise (Eqs 10, 12), from the dynamics alone
    (:func:`ocbounce.numerics.discretize.plant_steps`): whatever the controller and its cost."""

    Ai: NDArray  # (n_x, n_z) impact-phase ZOH step on [x, target, 1] (target columns unused)
    Bi: NDArray  # (n_x,)
    Af: NDArray
    Bf: NDArray
    Mi: NDArray  # (n_x + 2, n_x + 2) continuous generator [[A, B, a], 0] of the impact phase
    Mf: NDArray
    sqrt_kappa: float
    n_imp: int
    dt: float
    sd_pos: float
    sd_vel: float
    per_step_eta: bool
    ip: int  # the racket position in the state
    iv: int  # the racket velocity in the state

    @property
    def n_x(self) -> int:
        return int(self.Ai.shape[0])

    @classmethod
    def of(cls, problem: CycleProblem, steps: PlantSteps) -> _Plant:
        """The plant of ``steps`` with the noise of ``problem``."""
        lay = steps.plant.layout
        nx = lay.n_x

        def generator(phase: str) -> NDArray:
            A, B = steps.plant.A[phase], steps.plant.B[phase]
            M = np.zeros((nx + 2, nx + 2))
            M[:nx, :nx], M[:nx, nx], M[:nx, nx + 1] = A[:nx, :nx], B[:nx, 0], A[:nx, lay.one]
            return M

        if problem.n_target != 2:
            raise UnsupportedProblem(
                f"the simulation plans impacts on a target of the racket position and velocity "
                f"(2 entries, Eq 6); {problem.name!r} has the target "
                f"{problem.symbols.target_names}")
        sd_pos, sd_vel = problem.target_noise_std()
        return cls(Ai=np.ascontiguousarray(steps.A["impact"][:nx]),
                   Bi=np.ascontiguousarray(steps.B["impact"][:nx, 0]),
                   Af=np.ascontiguousarray(steps.A["free"][:nx]),
                   Bf=np.ascontiguousarray(steps.B["free"][:nx, 0]),
                   Mi=generator("impact"), Mf=generator("free"),
                   sqrt_kappa=math.sqrt(steps.kappa), n_imp=steps.n_impact, dt=steps.dt,
                   sd_pos=float(sd_pos), sd_vel=float(sd_vel),
                   per_step_eta=problem.noise.internal_noise_redraw == "step",
                   ip=problem.plant.position_index, iv=problem.plant.velocity_index)

    def rest_state(self, rest_position: float) -> NDArray:
        """The plant at rest at the rest position (zero velocity, force, input)."""
        x = np.zeros(self.n_x)
        x[self.ip] = rest_position
        return x


@dataclass
class _Run:
    """What a trial loop produced."""

    rows: NDArray  # (n_impacts, 12 + n_x), columns _impact_columns(problem)
    series: pd.DataFrame
    steps: int
    status: str = "completed"
    message: str = ""


def _plan(ctrl: Controller, b: float, v: float, x: NDArray, after_impact: bool, replans: int,
          fixed_target: NDArray | None, window: float | None, g: float) -> Plan:
    """The discrete layer's call for this cycle (the compiled loop makes the same choice)."""
    if fixed_target is not None:
        # the impact planned when the ball reaches the fixed height; if it is already below
        # it, the impact time is free
        T_arr = ballmod.time_at_height(b, v, g, fixed_target[0], "descending")
        return ctrl.plan(b, v, x, after_impact=after_impact,
                         impact_time=T_arr if np.isfinite(T_arr) else None, target=fixed_target)
    if replans == 0 or window is None:
        return ctrl.plan(b, v, x, after_impact=after_impact)
    # a re-plan during the flight: the contact is imminent
    return ctrl.plan(b, v, x, after_impact=False, impact_time_bounds=(0.0, window))


def _loss_status(e: BaseException) -> str:
    """``"solver_failed"`` when the planner's solver failed or refused (a numerical breakdown,
    an unsupported statement), ``"ball_lost"`` when no impact can be planned for the ball."""
    return "solver_failed" if isinstance(e, (SolverFailed, UnsupportedProblem)) else "ball_lost"


def _series_capacity(problem: CycleProblem, impacts: int, dt: float) -> int:
    """A first guess of the trial's grid steps: the admissible flight of the cycle, + 20 %."""
    try:
        hi = problem.admissible_impact_times()[1]
    except OcbounceError:
        hi = 512 * dt
    return int(1.2 * impacts * math.ceil(hi / dt)) + 4096


def _run_compiled(ctrl: LQGController, plant: _Plant, problem: CycleProblem,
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
        from ocbounce.simulation.sensory_trial import est_trial_loop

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
        if code == _DONE:
            continue
        if code == _SERIES_FULL:
            grown = np.empty((ser.shape[0], max(int(need), 2 * ser.shape[1])))
            grown[:, :ist[4]] = ser[:, :ist[4]]
            ser = grown
            continue
        if code == _TABLES_SHORT:
            try:
                ctrl.extend_tables(int(need))
                continue
            except OcbounceError as e:
                reason, status = str(e), _loss_status(e)
        elif code == _PLAN_FAILED:
            try:
                _plan(ctrl, fs[1], fs[2], seen(), bool(ist[0]), int(ist[1]),
                      fixed_target, opts.replan_window, g)
                reason = "no grid horizon to plan an impact"  # pragma: no cover - same kernel
            except OcbounceError as e:
                reason, status = str(e), _loss_status(e)
        elif code == _TOO_MANY_REPLANS:
            reason = f"{ist[1]} re-plans without contact"
        else:  # _BAD_CONTACT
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


def _apply_hook(on_impact: Callable[[int, float, float], tuple[float, float]], idx: int,
                rows: NDArray, fs: NDArray, g: float, apex: float, ip: int) -> None:
    """``on_impact`` on the impact just recorded: its row and the loop's ball state
    (``fs = [t, b, v, last_impact, x...]``, ``ip`` the racket position in ``x``)."""
    row = rows[idx]
    b_imp, v_after = on_impact(idx, float(row[3]), float(row[5]))
    b_imp, v_after = float(b_imp), float(v_after)
    ap = ballmod.apex(b_imp, v_after, g) if v_after > 0 else b_imp
    a = len(_BEFORE_STATE_COLUMNS) + fs.size - 4  # the apex's column
    row[3], row[5], row[a + 3], row[a + 4] = b_imp, v_after, ap, ap - apex
    fs[1], fs[2], fs[4 + ip] = b_imp, v_after, b_imp  # the racket is at the ball


def _estimator(problem: CycleProblem, plant: _Plant, ctrl: Controller,
               rng: np.random.Generator) -> tuple[Any, np.random.Generator] | None:
    """The delay-compensated estimator of the statement's sensory channel and the generator of
    its observation noise (``None`` without a channel).

    The observation noise has its own stream, spawned from the trial's seed without drawing
    from it, so the motor and target noise of a trial are the same with and without a channel.
    """
    if problem.observation is None:
        return None
    from ocbounce.simulation.sensory_loop import sensory_loop

    if not isinstance(ctrl, LQGController):  # the compiled planner's linear plans
        raise UnsupportedProblem(
            f"simulate cannot run {problem.name!r} with this controller: the statement has a "
            "sensory channel (observation), and the estimator acts on linear plans (gains) "
            "only; use the default controller")
    spawn = getattr(rng, "spawn", None)
    obs_rng = spawn(1)[0] if spawn is not None else np.random.default_rng(
        rng.bit_generator._seed_seq.spawn(1)[0])
    loop = sensory_loop(problem.observation, plant.Af, plant.dt,
                        x0=plant.rest_state(problem.parameters["rest_position"]))
    return loop, obs_rng


def _run_python(ctrl: Controller, plant: _Plant, problem: CycleProblem,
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
        from ocbounce.simulation import sensory_loop as _sl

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
            k, s, w = _run_cycle(plant.Ai, plant.Bi, plant.Af, plant.Bf, n_imp, plan.gains,
                                 plan.target, eta, eps, plant.sqrt_kappa, x, ip, iv, b, v, g,
                                 dt, out_x, out_u, kp, dvp)
        else:
            k, s, w = _run_cycle_policy(plant.Ai, plant.Bi, plant.Af, plant.Bf, n_imp, plan,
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


def _held_at_apex(heights: Any, apex: float, last: int = 2) -> str:
    """A diagnosis to append to a loss message when the impacts crept up to the target apex.

    The collapse METHODS warns of: with too little rest cost the racket rises to meet the ball
    ever higher until it holds it at the apex (the impacts come faster and faster, the ball
    barely leaves the racket): the last impacts all happen near the apex.
    """
    if len(heights) < last:
        return ""
    if min(heights[-last:]) > 0.95 * apex:
        return ("; the impacts rose to the target apex and the racket ended up holding the "
                "ball there (the trivial solution of METHODS): these parameters have no "
                "bouncing pattern below the apex (e.g. the rest weight is too small for the "
                "energy weight, or the gravity is far above the range w_rest = 0.012 sqrt(g) "
                "was tuned for)")
    return ""


def _series(chunks, problem: CycleProblem, estimate: bool = False) -> pd.DataFrame:
    if not chunks:
        return pd.DataFrame(columns=_series_columns(problem, estimate))
    t, X, U, B = (np.concatenate([c[i] for c in chunks]) for i in range(4))
    names = problem.symbols.state_names
    out = {"time": t, **{n: X[:, i] for i, n in enumerate(names)}, "u": U, "ball": B}
    if estimate:
        Xh = np.concatenate([c[4] for c in chunks])
        out.update({f"{n}_hat": Xh[:, i] for i, n in enumerate(names)})
    return pd.DataFrame(out)


def _seed_repr(seed: Any) -> Any:
    if isinstance(seed, (int, np.integer)) or seed is None:
        return None if seed is None else int(seed)
    if isinstance(seed, np.random.SeedSequence):
        return {"entropy": seed.entropy, "spawn_key": list(seed.spawn_key)}
    return repr(seed)
