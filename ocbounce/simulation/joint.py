r"""The optimal subject of a simulated trial with a sensory channel: the jointly optimal control
law and filter of Todorov's (2005) iteration in every cycle.

The certainty-equivalent subject (the default of :func:`ocbounce.simulation.driver.simulate`)
applies the fully observed gains (Eqs 10-11) to the estimate of an adaptive Kalman filter. The
optimal subject (``subject="optimal"``) runs instead, in the cycle of the grid horizon ``N``
the discrete layer chose, the pair :math:`(L_t, K_t)` that
:func:`ocbounce.numerics.estimation.solve_horizon` computes for that horizon on the
delay-augmented state :math:`X = [z; x_{t-1}; \dots; x_{t-d}]`
(:func:`ocbounce.statement.sensing.delay_augmented_system`), with either information pattern:

* ``current``: :math:`\hat X_t \leftarrow \hat X_t + K_t (y_t - H \hat X_t) + \eta_t` before
  :math:`u_t = -L_t \hat X_t`; prior :math:`\hat X_{t+1} = A_t \hat X_t + B_t u_t`;
* ``predictor``: :math:`\hat X_{t+1} = A_t \hat X_t + B_t u_t + K_t (y_t - H \hat X_t) +
  \eta_t`,

``y_t`` the delayed observation of the channel (additive and state-dependent noise),
:math:`\eta_t` the internal estimation noise on the estimate of the current plant state, and
the plant the true one of the trial (signal-dependent motor noise, Eq 10; the internal target
noise of Eq 12 on the target entries of the command).

**Tables** (:func:`joint_tables`, cached per statement in a
:class:`~ocbounce.numerics.cache.StatementCache`). The pair depends on the horizon and on the
initial error covariance :math:`\Sigma_0` (and, through the signal-dependent noise, weakly on
the initial mean). For each horizon of a band of grid horizons around the statement's fully
observed steady horizon ``N_c``, the pair is solved once, from the stationary impact-time error
covariance: :math:`\Sigma_0 \leftarrow \Sigma^e_{N_c}` (the error covariance the model's cycle
of ``N_c`` steps ends with), re-solved until its relative change (Frobenius) is below
``sigma_tol``. For each horizon the exact cost-to-go of the pair (one more backward pass with the
filter, :func:`ocbounce.numerics.estimation.backward_pass`, whose law is the one tabulated)
gives the expected cost of the cycle from any prior estimate :math:`\hat X_0`:
:math:`\hat X_0^\top P_{xx} \hat X_0 + s_0 + \mathrm{tr}(P_{ee} \Sigma_0)`.

**Discrete layer.** After an impact, the impact time minimizes that joint cost over the
band's horizons admissible for the ball (the target of each horizon from Eq 6), through the
compiled planner of the ``lqg`` backend (:func:`ocbounce.numerics.riccati.compiled_planner`)
on the joint cost folded into a quadratic form of ``z = [x_hat, target, 1]``. The drop, a
re-plan (the plan ended before contact: the impact time within ``replan_window``, as for the
other subject) and a cycle whose joint minimum falls on the band's edge or outside it are
planned by the ``lqg`` controller on the estimate, and run the nearest tabulated pair: the
law of the impact phase by time, of the free phase by steps remaining, the filter by time
after an impact (by steps remaining otherwise); the trial's message counts these cycles.

**What is approximated** (its price is measured by ``benchmarks/bench_optimal_subject.py``):
the tables are solved at the statement's nominal initial mean and the stationary
:math:`\Sigma_0`, not at each cycle's own (the adaptive filter of the other subject uses the
motor noise of the commands actually applied); the cycles outside the band (above) run a
shifted pair; the cycle ends at the contact instead of at ``N``, and the first cycle after the drop
and the re-plans have no tabulated pair of their own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from ocbounce.backends import get_backend
from ocbounce.backends.base import DEFAULT_BACKEND
from ocbounce.errors import ProblemError
from ocbounce.numerics.cache import StatementCache
from ocbounce.numerics.discretize import (
    CycleGrid,
    augmented_initial_state,
    cycle_grid,
    plant_steps,
)
from ocbounce.numerics.estimation import (
    backward_pass,
    cycle_system,
    scan_horizons,
    solve_cycle,
    solve_horizon,
)
from ocbounce.numerics.jit import kernel
from ocbounce.numerics.riccati import compiled_planner
from ocbounce.simulation import common
from ocbounce.simulation.cycle import plant_step, run_cycle_on_estimates
from ocbounce.simulation.kernels import contact, locate_contact, record_impact, state_at
from ocbounce.simulation.sensory_loop import _expm, observe_update, sensory_loop
from ocbounce.statement import ball as ballmod
from ocbounce.statement.problem import CycleProblem
from ocbounce.statement.sensing import ObservationModel

__all__ = ["JointTables", "joint_tables", "joint_cycle", "run_joint", "cycle_cost",
           "exact_channel", "SUBJECTS", "CycleMonteCarlo", "cycle_monte_carlo"]

SUBJECTS = ("certainty_equivalent", "optimal")

_TABLES: StatementCache[JointTables] = StatementCache(8)
_, _plan_on_grid, _ = compiled_planner()


@dataclass(frozen=True)
class JointTables:
    """The jointly optimal pair of every horizon of the band, and its cost-to-go.

    Attributes
    ----------
    horizons
        ``(H,)`` grid horizons (steps, after an impact), consecutive.
    L
        ``(H, N_max, n)`` laws on the augmented estimate (``u_t = -L[h, t] X_hat``).
    K
        ``(H, N_max, n, k)`` filter gains.
    P
        ``(H, n, n)``: the block of the cost-to-go on the estimate.
    c
        ``(H,)``: ``s_0 + tr(P_ee Sigma_0)``.
    cost
        ``(H,)``: the converged expected cost of each horizon from the nominal initial state.
    sigma0
        ``(n, n)`` the stationary impact-time error covariance the tables were solved from.
    sigma_change
        Relative change of ``sigma0`` at the last re-solve; ``sigma_iterations`` re-solves.
    center
        The fully observed steady horizon the band is centred on.
    d, n_z, n_x, pattern
        Delay (steps), sizes of the grid's state and of the plant state, information pattern.
    """

    horizons: NDArray
    L: NDArray
    K: NDArray
    P: NDArray
    c: NDArray
    cost: NDArray
    sigma0: NDArray
    sigma_change: float
    sigma_iterations: int
    center: int
    d: int
    n_z: int
    n_x: int
    pattern: str

    def index(self, N: int) -> int:
        """The row of horizon ``N`` (``-1`` outside the band)."""
        i = int(N) - int(self.horizons[0])
        return i if 0 <= i < self.horizons.size else -1


def _stationary_sigma(problem: CycleProblem, grid: CycleGrid, obs: ObservationModel, N: int,
                      pattern: str, tol: float, sigma_tol: float, max_sigma: int
                      ) -> tuple[NDArray, float, int]:
    """The impact-time error covariance of the cycle of ``N`` steps at its fixed point."""
    sigma: NDArray | None = None
    L = None
    change = math.inf
    it = 0
    while it < max_sigma:
        it += 1
        res = solve_horizon(problem, grid, N, obs, pattern=pattern, tol=tol, L_init=L,
                            initial_error_cov=sigma)
        new = 0.5 * (res.forward.error_cov()[N] + res.forward.error_cov()[N].T)
        change = (float(np.linalg.norm(new - sigma) / max(np.linalg.norm(new), 1e-300))
                  if sigma is not None else math.inf)
        sigma, L = new, res.L
        if change <= sigma_tol:
            break
    assert sigma is not None
    return sigma, change, it


def joint_tables(problem: CycleProblem, dt: float = 0.002, *, band: int = 15,
                 pattern: str = "current", tol: float = 1e-10, sigma_tol: float = 1e-3,
                 max_sigma: int = 12) -> JointTables:
    """The tables of the optimal subject (module notes), cached per statement, ``dt``, band and
    tolerances.

    Parameters
    ----------
    problem
        A statement with a sensory channel (``problem.observation``).
    dt
        The control grid step (s).
    band
        Half-width (steps) of the band of horizons around the fully observed steady horizon.
    pattern
        ``"current"`` or ``"predictor"``.
    tol
        Tolerance of Todorov's iteration at each horizon.
    sigma_tol, max_sigma
        Stop the fixed-point iteration of the impact-time error covariance when its relative
        change is ``<= sigma_tol`` (or after ``max_sigma`` re-solves).
    """
    if problem.observation is None:
        raise ProblemError("problem.observation", None, "the optimal subject needs a sensory "
                           "channel")
    if not (isinstance(band, int) and 0 <= band <= 1000):
        raise ProblemError("band", band, "must be a whole number of steps in [0, 1000]")
    key = (_value_key(problem), float(dt), band, pattern, tol, sigma_tol, max_sigma)
    return _TABLES.get(key, lambda: _solve_tables(problem, dt, band, pattern, tol, sigma_tol,
                                                  max_sigma), problem)


def _value_key(problem: CycleProblem) -> tuple:
    """The statement by value (the same in every build of a formulation with the same
    options): its name, symbolic cost and target law as text, parameters, formulation options,
    channel and initial state; :func:`ocbounce.statement.problem.statement_key` is by identity
    and differs between two builds."""
    terms = tuple((t.name, t.kind, str(t.expr), str(t.weight)) for t in problem.cost_terms)
    return (problem.name, terms, str(problem.target_law),
            tuple(sorted((k, float(v)) for k, v in problem.parameters.items())),
            repr(sorted(problem.options.items())), problem.observation,
            tuple(np.asarray(problem.initial_state, float).tolist()),
            tuple(problem.symbols.state_names))


def _solve_tables(problem: CycleProblem, dt: float, band: int, pattern: str, tol: float,
                  sigma_tol: float, max_sigma: int) -> JointTables:
    grid = cycle_grid(problem, dt)
    obs = problem.observation
    center = solve_cycle(problem, grid, None).n_steps
    sigma, change, its = _stationary_sigma(problem, grid, obs, center, pattern, tol, sigma_tol,
                                           max_sigma)
    lo = max(center - band, grid.n_impact + 1)
    Ns = np.arange(lo, center + band + 1)
    scan = scan_horizons(problem, grid, obs, Ns, pattern=pattern, tol=tol, keep_all=True,
                         initial_error_cov=sigma)
    n = scan.results[int(Ns[0])].L.shape[2]
    k = obs.n_outputs
    L = np.zeros((Ns.size, int(Ns[-1]), n))
    K = np.zeros((Ns.size, int(Ns[-1]), n, k))
    P = np.empty((Ns.size, n, n))
    c = np.empty(Ns.size)
    for i, N in enumerate(Ns.tolist()):
        res = scan.results[N]
        bw = backward_pass(cycle_system(grid, N, obs), res.K, pattern)
        L[i, :N], K[i, :N] = bw.L[:, 0, :], res.K
        P[i] = bw.P0[:n, :n]
        c[i] = bw.s0 + float(np.sum(bw.P0[n:, n:] * sigma))
    d = (n - grid.model.n_z) // obs.n_plant
    return JointTables(horizons=Ns, L=L, K=K, P=P, c=c, cost=scan.cost, sigma0=sigma,
                       sigma_change=change, sigma_iterations=its, center=int(center), d=d,
                       n_z=grid.model.n_z, n_x=obs.n_plant, pattern=pattern)


def exact_channel(obs: ObservationModel) -> bool:
    """A channel that gives the brain the plant state exactly: no delay, every state observed,
    no noise of any kind (the optimal subject is then the fully observed one)."""
    no_noise = not any(np.any(np.asarray(s, float)) for s in obs._sd)
    return (obs.delay == 0 and no_noise
            and np.linalg.matrix_rank(np.asarray(obs.H, float)) == obs.n_plant)


# --------------------------------------------------------------------------------------------
# Compiled: one cycle of the optimal subject
# --------------------------------------------------------------------------------------------


@kernel(inline=True)
def _k_innovation(rng, H, sd, sdep, xh, hist, x_now, y, nx, k):  # pragma: no cover
    """``y <- H x_{t-d} + noise - H X_hat_{t-d}`` (the observation of the sample, innovation)."""
    d = hist.shape[0]
    off = xh.shape[0] - nx if d > 0 else 0  # the block of x_{t-d} in the augmented estimate
    for j in range(k):
        hx = 0.0
        hxh = 0.0
        for q in range(nx):
            hx += H[j, q] * (hist[d - 1, q] if d > 0 else x_now[q])
            hxh += H[j, q] * xh[off + q]
        yj = hx
        if sd[j] != 0.0:
            yj += sd[j] * rng.standard_normal()
        if sdep[j] != 0.0:
            yj += sdep[j] * hx * rng.standard_normal()
        y[j] = yj - hxh


@kernel(inline=True)
def _k_correct(rng, Kt, esd, xh, y, nx, k):  # pragma: no cover - compiled
    """``X_hat += K_t y + eta`` (``eta`` on the current plant state)."""
    for r in range(xh.shape[0]):
        acc = 0.0
        for j in range(k):
            acc += Kt[r, j] * y[j]
        xh[r] += acc
    for r in range(nx):
        if esd[r] != 0.0:
            xh[r] += esd[r] * rng.standard_normal()


@kernel(inline=True)
def _k_predict(AB, BB, ph, u, xh, tmp, nx, nz):  # pragma: no cover - compiled
    """The prior: ``z <- A z + B u`` on the plant rows, the history shifted by one step."""
    n = xh.shape[0]
    for r in range(nx):
        acc = BB[ph, r] * u
        for q in range(nz):
            acc += AB[ph, r, q] * xh[q]
        tmp[r] = acc
    for r in range(n - 1, nz + nx - 1, -1):  # x_{t-j} <- x_{t-j+1}
        xh[r] = xh[r - nx]
    if n > nz:
        for r in range(nx):
            xh[nz + r] = xh[r]
    for r in range(nx):
        xh[r] = tmp[r]


@kernel(inline=True)
def _k_shift(hist, x):  # pragma: no cover - compiled
    """The true state's history: ``hist[0] <- x`` (the state the step started from)."""
    d = hist.shape[0]
    for j in range(d - 1, 0, -1):
        for r in range(x.shape[0]):
            hist[j, r] = hist[j - 1, r]
    if d > 0:
        for r in range(x.shape[0]):
            hist[0, r] = x[r]


@kernel
def joint_cycle(rng, AB, BB, n_imp, N, L, K, H, sd, sdep, esd, xh, hist, eta, eps,
                sqrt_kappa, x, ip, iv, b0, v0, g, dt, out_x, out_xh, out_u, current,
                first):  # pragma: no cover - compiled
    """One cycle of the optimal subject for ``eps.shape[0]`` steps (the pair ``L[t]``,
    ``K[t]`` of the horizon ``N``, the last pair held beyond it); ``first``: observe the
    cycle's first sample (``current``). ``x``, ``xh`` (augmented estimate, its target entries
    the plan's target) and ``hist`` (the true states of the last ``d`` steps, newest first)
    advance in place. Returns ``(k, s, w)`` as :func:`ocbounce.simulation.cycle.cycle`."""
    nx = x.shape[0]
    nz = nx + 3
    k = H.shape[0]
    n_run = eps.shape[0]
    y, tmp, xn = np.empty(k), np.empty(nx), np.empty(nx)
    if current and first:
        _k_innovation(rng, H, sd, sdep, xh, hist, x, y, nx, k)
        _k_correct(rng, K[0], esd, xh, y, nx, k)
    for r in range(nx):
        out_x[0, r] = x[r]
    gap_old = b0 - x[ip]
    for t in range(n_run):
        j = t if t < N else N - 1
        out_xh[t, :] = xh
        acc = 0.0
        for q in range(xh.shape[0]):
            acc += L[j, q] * xh[q]
        u = -(acc + L[j, nx] * eta[t, 0] + L[j, nx + 1] * eta[t, 1])
        w = u * (1.0 + sqrt_kappa * eps[t])
        out_u[t] = u
        ph = 1 if t >= n_imp else 0
        plant_step(AB, BB, ph, x, w, xn)
        for r in range(nx):
            out_x[t + 1, r] = xn[r]
        gap, hit = contact(b0, v0, g, (t + 1) * dt, xn, ip, iv, gap_old)
        if hit:
            return t, locate_contact(x, xn, ip, iv, b0, v0, g, t * dt, dt), w
        gap_old = gap
        if not current:  # the predictor: y_t corrects the next estimate
            _k_innovation(rng, H, sd, sdep, xh, hist, x, y, nx, k)
        _k_predict(AB, BB, ph, u, xh, tmp, nx, nz)
        _k_shift(hist, x)
        for r in range(nx):
            x[r] = xn[r]
        if not current:
            _k_correct(rng, K[j], esd, xh, y, nx, k)
        elif t + 1 < n_run:
            jn = t + 1 if t + 1 < N else N - 1
            _k_innovation(rng, H, sd, sdep, xh, hist, x, y, nx, k)
            _k_correct(rng, K[jn], esd, xh, y, nx, k)
    out_xh[n_run, :] = xh
    return -1, 0.0, 0.0


@kernel
def _impact_row(row, n_rows, xi, iv, b, v, g, alpha, t_now, t_step, s, last_impact, kicked,
                kick, t_plan, r_des, rd_des, apex, replans):  # pragma: no cover - compiled
    return record_impact(row, n_rows, xi, iv, b, v, g, alpha, t_now, t_step, s, last_impact,
                         kicked, kick, t_plan, r_des, rd_des, apex, replans)


def cycle_cost(grid: CycleGrid, N: int, X: NDArray, U: NDArray, target: NDArray) -> float:
    """The realized cost of one cycle on the grid (the discretized Eq 7): ``sum_t [z_t; u_t]'
    W_t [z_t; u_t] + z_N' W_f z_N``, ``z = [x, target, 1]``, from the states ``X`` ``(N + 1,
    n_x)`` and commands ``U`` ``(N,)``."""
    steps = grid.steps(int(N))
    nx = X.shape[1]
    Z = np.empty((N + 1, nx + 4))
    Z[:, :nx] = X[:N + 1]
    Z[:, nx:nx + 2] = target
    Z[:, nx + 2] = 1.0
    Z[:N, nx + 3] = U[:N]
    W = np.stack([s.W for s in steps])
    cost = float(np.einsum("ti,tij,tj->", Z[:N], W, Z[:N]))
    z = Z[N, :nx + 3]
    return cost + float(z @ grid.model.terminal_total @ z)


# --------------------------------------------------------------------------------------------
# The trial of the optimal subject
# --------------------------------------------------------------------------------------------


@dataclass
class _Subject:
    """The optimal subject's estimate and channel in a trial."""

    tables: JointTables
    xh: NDArray  # the augmented estimate [x_hat, target, 1, x_hat_{t-1}, ..., x_hat_{t-d}]
    hist: NDArray  # the true plant states of the last d steps, newest first
    H: NDArray
    sd: NDArray
    sdep: NDArray
    esd: NDArray
    rng: np.random.Generator
    S_tab: NDArray  # the joint cost as a form of z = [x_hat, target, 1], per free steps
    pending: bool = True  # the sample of the cycle's start is still to be observed
    shifted: int = 0  # cycles planned outside the band (pair matched by steps remaining)

    @classmethod
    def of(cls, tables: JointTables, obs: ObservationModel, x0: NDArray, n_imp: int,
           rng: np.random.Generator) -> _Subject:
        n, nz, d = tables.P.shape[1], tables.n_z, tables.d
        xh = np.zeros(n)
        xh[:tables.n_x] = x0
        xh[nz - 1] = 1.0
        xh[nz:] = np.tile(x0, d)
        S_tab = np.zeros((int(tables.horizons[-1]) - n_imp + 3, nz, nz))
        S_tab[:, nz - 1, nz - 1] = 1e300  # no tabulated pair: never the minimum in the band
        sd, sdep, esd = (np.ascontiguousarray(np.asarray(a, float)) for a in obs._sd)
        return cls(tables=tables, xh=xh, hist=np.tile(x0, (d, 1)).reshape(d, tables.n_x),
                   H=np.ascontiguousarray(np.asarray(obs.H, float)), sd=sd, sdep=sdep, esd=esd,
                   rng=rng, S_tab=S_tab)

    def forms(self, n_imp: int) -> NDArray:
        """The joint cost of every band horizon from the current (prior) estimate, folded into
        ``z' S z`` (the history and the constant into the entries of ``z``'s last one)."""
        tb, nz = self.tables, self.tables.n_z
        h = self.xh[nz:]
        P = tb.P
        a = P[:, :nz, nz:] @ h
        S = P[:, :nz, :nz].copy()
        S[:, :, nz - 1] += a
        S[:, nz - 1, :] += a
        S[:, nz - 1, nz - 1] += np.einsum("i,hij,j->h", h, P[:, nz:, nz:], h) + tb.c
        self.S_tab[tb.horizons - n_imp] = S
        return self.S_tab


def _pair(sub: _Subject, N: int, after: bool, n_imp: int) -> tuple[NDArray, NDArray]:
    """The pair ``(L, K)`` of the horizon ``N``: the tabulated one, or (outside the band, or a
    cycle without impact phase) the nearest tabulated pair: the law of the impact phase by time
    and of the free phase by steps remaining, the filter by time after an impact (its error
    covariance starts at the impact's) and by steps remaining otherwise (a re-plan near the
    contact)."""
    tb = sub.tables
    i = tb.index(N)
    if after and i >= 0:
        return tb.L[i, :N], tb.K[i, :N]
    sub.shifted += 1
    i = 0 if N < tb.horizons[0] else (tb.horizons.size - 1 if i < 0 else i)
    Nb, n0 = int(tb.horizons[i]), (n_imp if after else 0)
    t = np.arange(N)
    law = np.clip(t + Nb - N, n0, Nb - 1)  # the free phase by steps remaining
    law[:n0] = t[:n0]  # the impact phase by time
    filt = np.minimum(t, Nb - 1) if after else law
    return np.ascontiguousarray(tb.L[i, law]), np.ascontiguousarray(tb.K[i, filt])


def run_joint(ctrl: Any, plant: Any, problem: CycleProblem, opts: Any,
              kicks: tuple[NDArray, NDArray], rng: np.random.Generator,
              sub: _Subject, on_impact: Any, bar: Any) -> Any:
    """The trial of the optimal subject (module notes): Python between cycles, each cycle in
    the compiled :func:`joint_cycle`; the draws of the motor and target noise as the other
    loops draw them, the channel's from its own stream. Returns the loop's ``_Run``."""
    from_common = common
    p = problem.parameters
    g, alpha, apex = p["gravity"], p["restitution"], p["target_apex"]
    dt, nx, nz = plant.dt, plant.n_x, sub.tables.n_z
    AB = np.ascontiguousarray(np.stack([plant.Ai, plant.Af]))
    BB = np.ascontiguousarray(np.stack([plant.Bi, plant.Bf]))
    x = plant.rest_state(p["rest_position"])
    b, v, t_now, last_impact = float(opts.drop_height), 0.0, 0.0, math.nan
    after, replans, steps = False, 0, 0
    rows: list[NDArray] = []
    chunks: list[tuple[NDArray, ...]] = []
    n_cols = len(from_common._impact_columns(problem, True))
    status, message = "completed", ""
    zw = np.empty(nx + 3)
    current = sub.tables.pattern == "current"
    while len(rows) < opts.impacts:
        N, target = _choose(ctrl, sub, b, v, after, replans, opts, p, plant, zw, from_common)
        if N < 0:
            status, message = "ball_lost", f"after {len(rows)} impacts: {target}"
            break
        L, K = _pair(sub, N, after, plant.n_imp)
        n_run, n0 = N, plant.n_imp if after else 0
        eps = rng.standard_normal(n_run)
        eta = (rng.standard_normal((n_run, 2)) * (plant.sd_pos, plant.sd_vel)
               if plant.per_step_eta else
               np.repeat(rng.standard_normal((1, 2)) * (plant.sd_pos, plant.sd_vel), n_run, 0))
        sub.xh[nx:nx + 2] = target
        out_x, out_xh, out_u = np.empty((n_run + 1, nx)), np.empty((n_run + 1, sub.xh.size)), \
            np.empty(n_run)
        hit, s, w = joint_cycle(sub.rng, AB, BB, n0, N, L, K, sub.H, sub.sd, sub.sdep, sub.esd,
                                sub.xh, sub.hist, eta, eps, plant.sqrt_kappa, x, plant.ip,
                                plant.iv, b, v, g, dt, out_x, out_xh, out_u, current,
                                sub.pending)
        n_done = hit + 1 if hit >= 0 else n_run
        steps += n_done
        if opts.record_series:
            tau = dt * np.arange(n_done)
            chunks.append((t_now + tau, out_x[:n_done].copy(), out_u[:n_done].copy(),
                           ballmod.flight(tau, b, v, g)[0], out_xh[:n_done, :nx].copy()))
        if hit < 0:
            T = n_run * dt
            b, v, t_now = b + v * T - 0.5 * g * T * T, v - g * T, t_now + T
            after, replans, sub.pending = False, replans + 1, True
            if replans > opts.max_replans:
                status, message = "ball_lost", f"after {len(rows)} impacts: {replans} re-plans"
                break
            continue
        row = np.full(n_cols, np.nan)
        xi = np.empty(nx)
        M = plant.Mi if hit < n0 else plant.Mf
        state_at(M, out_x[hit], w, s, xi)
        _partial(sub, M, s, float(out_u[hit]), out_x[hit], nx, nz)
        idx = len(rows)
        ok, t_hit, b_imp, v_after = _impact_row(
            row, idx, xi, plant.iv, b, v, g, alpha, t_now, hit * dt, s, last_impact,
            bool(kicks[0][idx]), float(kicks[1][idx]), t_now + N * dt, float(target[0]),
            float(target[1]), apex, replans)
        if not ok:
            status, message = "ball_lost", f"after {idx} impacts: the racket state diverged"
            break
        row[12 + nx:12 + 2 * nx] = out_xh[0, :nx]
        rows.append(row)
        bar.update(1)
        if on_impact is not None:
            arr = np.array(rows)
            fs = np.r_[t_hit, b_imp, v_after, t_hit, xi]
            from_common._apply_hook(on_impact, idx, arr, fs, g, apex, plant.ip)
            rows[idx] = arr[idx]
            b_imp, v_after = fs[1], fs[2]
        last_impact = t_now = t_hit
        b, v = b_imp, v_after
        x = xi.copy()
        x[plant.ip] = b_imp
        after, replans, sub.pending = True, 0, True
    table = np.array(rows, dtype=float).reshape(-1, n_cols)
    series = from_common._series(chunks, problem, True) if opts.record_series else \
        pd.DataFrame()
    if sub.shifted:
        note = (f"{sub.shifted} cycles planned outside the band of tabulated horizons "
                f"{int(sub.tables.horizons[0])}..{int(sub.tables.horizons[-1])} steps (or "
                "without impact phase): their pair matched by steps remaining")
        message = f"{message}; {note}" if message else note
    return from_common._Run(rows=table, series=series, steps=steps, status=status,
                            message=message)


def _choose(ctrl: Any, sub: _Subject, b: float, v: float, after: bool, replans: int,
            opts: Any, p: Any, plant: Any, zw: NDArray, cm: Any) -> tuple[int, Any]:
    """The cycle's horizon and target: the minimum of the joint cost over the band's
    admissible horizons after an impact, if it lies inside the band (not at an edge, where the
    minimum may lie beyond it); otherwise (the drop, a re-plan, a minimum at the band's edge)
    the ``lqg`` controller's choice on the estimate. ``(-1, reason)`` if none."""
    nx = plant.n_x
    xs = np.ascontiguousarray(sub.xh[:nx])
    if after:
        S = sub.forms(plant.n_imp)
        status, N, r, rd = _plan_on_grid(
            S, S, b, v, xs, p["gravity"], p["restitution"], p["target_apex"],
            p["lowest_impact_height"], p["impact_duration"], plant.dt, plant.n_imp, True,
            math.nan, False, 0.0, 0.0, False, 0.0, 0.0, zw)
        i = sub.tables.index(N) if status == 0 else -1
        if 0 < i < sub.tables.horizons.size - 1:  # inside the band, not at an edge
            return int(N), np.array([r, rd])
    try:
        plan = cm._plan(ctrl, b, v, xs, after, replans, None, opts.replan_window,
                            p["gravity"])
    except Exception as e:  # noqa: BLE001 - the planner's refusal is the loss's reason
        return -1, str(e)
    return int(plan.n_steps), np.asarray(plan.target, float)


def _partial(sub: _Subject, M: NDArray, s: float, u: float, x_start: NDArray, nx: int,
             nz: int) -> None:
    """The partial step of ``s`` seconds to the contact into the estimate (the prior) and the
    true history."""
    E = _expm(np.ascontiguousarray(M), float(s))
    A, Bv, a = E[:nx, :nx], E[:nx, nx], E[:nx, nx + 1]
    xh = sub.xh
    new = A @ xh[:nx] + Bv * u + a
    if xh.size > nz:
        xh[nz + nx:] = xh[nz:-nx].copy()
        xh[nz:nz + nx] = xh[:nx]
    xh[:nx] = new
    if sub.hist.shape[0]:
        sub.hist[1:] = sub.hist[:-1].copy()
        sub.hist[0] = x_start


# --------------------------------------------------------------------------------------------
# Monte Carlo of one simulated cycle (the check of the tables against their predicted cost)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CycleMonteCarlo:
    """Realized costs of one simulated cycle of ``N`` steps (the ball out of reach), from the
    nominal initial state known exactly, for both subjects on the same motor noise.

    Attributes
    ----------
    predicted
        The joint optimum's expected cost of the horizon
        (:func:`ocbounce.numerics.estimation.solve_horizon`, no initial error).
    optimal, certainty_equivalent
        ``(trials,)`` realized costs (the discretized Eq 7) of the optimal subject's cycle
        (:func:`joint_cycle`) and of the certainty-equivalent one
        (:func:`ocbounce.simulation.cycle.run_cycle_on_estimates`, the fully observed gains on
        the adaptive Kalman estimate).
    """

    N: int
    predicted: float
    optimal: NDArray
    certainty_equivalent: NDArray

    @staticmethod
    def summary(costs: NDArray) -> tuple[float, float]:
        """Mean and two standard errors."""
        return float(costs.mean()), float(2 * costs.std(ddof=1) / math.sqrt(costs.size))


def cycle_monte_carlo(problem: CycleProblem, N: int, trials: int, *, dt: float = 0.002,
                      seed: int = 0, pattern: str = "current",
                      certainty_equivalent: bool = True) -> CycleMonteCarlo:
    """:class:`CycleMonteCarlo` of the statement's nominal cycle of ``N`` steps after an
    impact: the same initial state (exact estimate, the plant at rest before), the same
    horizon and cost for the prediction and both subjects; no internal target noise (Eq 12 is
    not in the prediction)."""
    grid = cycle_grid(problem, dt)
    obs = problem.observation
    res = solve_horizon(problem, grid, N, obs, pattern=pattern)
    sysN = cycle_system(grid, N, obs)
    z0 = augmented_initial_state(problem, N * dt)[0]
    X0 = sysN.initial_state(z0)
    plant = common._Plant.of(problem, plant_steps(problem, dt))
    AB = np.ascontiguousarray(np.stack([plant.Ai, plant.Af]))
    BB = np.ascontiguousarray(np.stack([plant.Bi, plant.Bf]))
    sd, sdep, esd = (np.ascontiguousarray(np.asarray(a, float)) for a in obs._sd)
    H = np.ascontiguousarray(np.asarray(obs.H, float))
    L, K = np.ascontiguousarray(res.L[:, 0, :]), np.ascontiguousarray(res.K)
    nx, d, g = plant.n_x, sysN.d, float(problem.parameters["gravity"])
    rng = np.random.default_rng(seed)
    o1, o2 = rng.spawn(2)
    eta = np.zeros((N, 2))
    out_x, out_u = np.empty((N + 1, nx)), np.empty(N)
    out_xh = np.empty((N + 1, X0.size))
    ce_gains = ce_loop = None
    if certainty_equivalent:
        ctrl = get_backend(DEFAULT_BACKEND).controller(problem, dt=dt)  # simulate's default
        ce_gains = ctrl._grid_plan(N, True, z0[nx:nx + 2]).gains
        ce_loop = sensory_loop(obs, plant.Af, dt, x0=z0[:nx])
    opt, ce = np.empty(trials), np.full(trials, np.nan)
    for i in range(trials):
        eps = rng.standard_normal(N)
        x, xh = z0[:nx].copy(), X0.copy()
        hist = np.tile(z0[:nx], (d, 1)).reshape(d, nx)
        joint_cycle(o1, AB, BB, plant.n_imp, N, L, K, H, sd, sdep, esd, xh, hist, eta, eps,
                    plant.sqrt_kappa, x, plant.ip, plant.iv, 1e9, 0.0, g, dt, out_x, out_xh,
                    out_u, pattern == "current", True)
        opt[i] = cycle_cost(grid, N, out_x, out_u, z0[nx:nx + 2])
        if ce_loop is not None:
            ce_loop.reset(z0[:nx])
            observe_update(o2, ce_loop.est, ce_loop.chan, z0[:nx])
            xo = np.empty((N + 1, nx))
            run_cycle_on_estimates(o2, ce_loop.est, ce_loop.chan, plant.Ai, plant.Bi, plant.Af,
                                   plant.Bf, plant.n_imp, ce_gains, z0[nx:nx + 2], eta, eps,
                                   plant.sqrt_kappa, z0[:nx], plant.ip, plant.iv, 1e9, 0.0,
                                   g, dt, xo, np.empty((N + 1, nx)), out_u)
            ce[i] = cycle_cost(grid, N, xo, out_u, z0[nx:nx + 2])
    return CycleMonteCarlo(N=N, predicted=res.cost, optimal=opt, certainty_equivalent=ce)
