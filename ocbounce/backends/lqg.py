r"""The ``lqg`` backend: finite-horizon LQG with signal-dependent noise and an exact free-time scan.

The plant and the quadratic cost are derived from the symbolic statement
(:func:`ocbounce.discretize.linear_quadratic`), discretized by zero-order hold on a grid of
``dt`` (2 ms by default, as in the paper), and solved by the Riccati recursion of Todorov (2005)
for control-multiplicative noise with a fully observed racket state (Eqs 10-11):

.. math::
    z_{t+1} = A z_t + B(u_t + c\,u_t\varepsilon_t),\quad
    H_t = R + (1 + c^2) B^\top S_{t+1} B,\quad
    L_t = H_t^{-1}(B^\top S_{t+1} A + N^\top),

    S_t = Q + A^\top S_{t+1} A - (B^\top S_{t+1} A + N^\top)^\top L_t,\qquad u_t = -L_t z_t.

**Free time.** The target enters as constant states and the plant is time-invariant after the
impact phase, so the cost-to-go with *j* free steps remaining, :math:`S^{(j)}`, is the same for
every horizon. One backward sweep gives :math:`S^{(j)}` for all *j*; the cost of the horizon
:math:`T_N = N\,dt` is then :math:`Q(T_N) = z_0(T_N)^\top S_0^{(N)} z_0(T_N)`, where
:math:`S_0^{(N)}` applies the ``impact_duration/dt`` impact-phase steps to
:math:`S^{(N - n_{imp})}` and :math:`z_0(T_N)` holds the target of Eqs 1 and 6 for that
impact time. Every grid horizon of the admissible range is evaluated and the global minimum
taken (the paper's outer loop, done exactly); optional sub-grid refinement inserts one partial
step of length :math:`\delta \in (0, dt)` right after the impact phase, which makes
:math:`Q(T)` continuous in ``T``, and minimizes it with Brent's method between the grid
neighbours of the minimum.

**Expected cost.** With no additive noise, the expected cost of the optimal policy is
:math:`z_0^\top S_0 z_0`. Optimal costs are ~1e-4 to 1e-6 while the entries of
:math:`z_0 z_0^\top` are ~1e-2, so this quadratic form cancels digits; the reported
:attr:`CycleSolution.cost` is instead the sum of the expected stage costs along the trajectory
(exact policy evaluation, every term non-negative), and the quadratic form is kept in
``extras["quadratic_form_cost"]`` as a check.
"""

from __future__ import annotations

import math
import time as _time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize_scalar

from ..discretize import (
    AUGMENTED_STATE_NAMES,
    N_Z,
    CycleGrid,
    DiscreteStep,
    augmented_initial_state,
    cycle_grid,
    linear_quadratic,
    split_horizon,
)
from ..errors import ProblemError, UnsupportedProblem
from ..problem import CycleProblem, admissible_range
from ..solution import CycleSolution, Status
from .base import Backend, Controller, Plan, make_options, register_backend

__all__ = [
    "LQGOptions",
    "LQGBackend",
    "riccati_step",
    "backward_sweep",
    "PolicyEvaluation",
    "evaluate_policy",
    "monte_carlo_cost",
    "LQGController",
]


@dataclass(frozen=True)
class LQGOptions:
    """Options of the ``lqg`` backend.

    Parameters
    ----------
    dt
        Time step (s) of the zero-order-hold grid; must divide ``impact_duration``.
    cost_discretization
        ``"per_step"`` (default, the paper's method: each running term sampled at the step
        start, times dt) or ``"exact"`` (integrated exactly over each step, Van Loan).
    signal_noise
        Include the signal-dependent noise (``c`` of Eq 10) in the recursion (default True);
        False gives the deterministic finite-horizon LQR.
    refine
        Refine ``T*`` below the grid (default True).
    refine_tol
        Absolute tolerance of the refinement (s).
    impact_time
        Solve for this fixed impact time (s) instead of searching; with ``refine=False`` it is
        rounded to the grid.
    """

    dt: float = 0.002
    cost_discretization: Literal["per_step", "exact"] = "per_step"
    signal_noise: bool = True
    refine: bool = True
    refine_tol: float = 1e-7
    impact_time: float | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.dt, (int, float)) and math.isfinite(self.dt) and self.dt > 0):
            raise ProblemError("dt", self.dt, "must be a positive, finite time step (s)")
        if self.cost_discretization not in ("per_step", "exact"):
            raise ProblemError("cost_discretization", self.cost_discretization,
                               "must be 'per_step' or 'exact'")
        if not (self.refine_tol > 0):
            raise ProblemError("refine_tol", self.refine_tol, "must be > 0")
        if self.impact_time is not None and not (
                math.isfinite(self.impact_time) and self.impact_time > 0):
            raise ProblemError("impact_time", self.impact_time, "must be a positive time (s)")


# --------------------------------------------------------------------------------------------
# Riccati recursion and policy evaluation (plain functions, reused by tests and benchmarks)
# --------------------------------------------------------------------------------------------


def riccati_step(S: NDArray, step: DiscreteStep) -> tuple[NDArray, NDArray, NDArray]:
    """One backward step of the signal-dependent-noise Riccati recursion (Eqs 10-11).

    Parameters
    ----------
    S
        Cost-to-go ``S_{t+1}``, shape ``(..., 6, 6)`` (batched over leading axes).
    step
        The discrete step ``t``.

    Returns
    -------
    (S_t, L_t, H_t)
        ``S_t`` ``(..., 6, 6)``, the gain ``L_t`` ``(..., 1, 6)`` with ``u_t = -L_t z_t``, and
        the curvature ``H_t`` ``(..., 1, 1)``.
    """
    A, B, W = step.A, step.B, step.W
    Q, N, R = W[:N_Z, :N_Z], W[:N_Z, N_Z:], W[N_Z:, N_Z:]
    SA = S @ A
    SB = S @ B
    H = R + (1.0 + step.kappa) * (B.T @ SB)
    G = B.T @ SA + N.T
    with np.errstate(divide="ignore", invalid="ignore"):  # callers check H > 0
        L = G / H if H.shape[-1] == 1 else np.linalg.solve(H, G)
    S_prev = Q + A.T @ SA - np.swapaxes(G, -1, -2) @ L
    S_prev = 0.5 * (S_prev + np.swapaxes(S_prev, -1, -2))
    return S_prev, L, H


def backward_sweep(step: DiscreteStep, S_terminal: NDArray, n: int) -> tuple[NDArray, NDArray]:
    """``n`` backward steps of a time-invariant step from ``S_terminal``.

    Returns
    -------
    (S, L)
        ``S[j]`` is the cost-to-go with ``j`` steps remaining (``S[0] = S_terminal``), shape
        ``(n+1, 6, 6)``; ``L[j]`` is the gain applied when ``j+1`` steps remain, ``(n, 1, 6)``.
    """
    S = np.empty((n + 1, N_Z, N_Z))
    L = np.empty((n, 1, N_Z))
    S[0] = S_terminal
    for j in range(n):
        S[j + 1], L[j], H = riccati_step(S[j], step)
        if not H[0, 0] > 0:
            raise _Singular(f"the Riccati curvature H={H[0, 0]:.3g} is not positive "
                            f"{j + 1} steps before the impact (is the energy weight zero?)")
    return S, L


class _Singular(ArithmeticError):
    pass


@dataclass(frozen=True)
class PolicyEvaluation:
    """Exact first and second moments of a linear policy on a cycle, and its expected cost.

    Attributes
    ----------
    mean
        Mean augmented state, ``(n+1, 6)``.
    cov
        Covariance of the augmented state, ``(n+1, 6, 6)``.
    inputs
        Mean input, ``(n,)``.
    expected_terms, nominal_terms
        Expected cost and cost of the mean (noise-free) trajectory, by term.
    """

    mean: NDArray
    cov: NDArray
    inputs: NDArray
    expected_terms: Mapping[str, float]
    nominal_terms: Mapping[str, float]

    @property
    def expected_cost(self) -> float:
        return float(sum(self.expected_terms.values()))

    @property
    def nominal_cost(self) -> float:
        return float(sum(self.nominal_terms.values()))


def evaluate_policy(
    steps: Sequence[DiscreteStep],
    gains: NDArray,
    z0: NDArray,
    terminal_terms: Mapping[str, NDArray],
    estimate_cov: NDArray | None = None,
) -> PolicyEvaluation:
    r"""Exact policy evaluation of ``u_t = -L_t (z_t + e_t)`` by moment propagation.

    .. math::
        m_{t+1} = (A - BL)m_t,\quad
        P_{t+1} = (A-BL)P_t(A-BL)^\top + BL\Sigma_eL^\top B^\top
                  + \kappa\,B B^\top\,\mathbb E[u_t^2]

    with :math:`\mathbb E[u_t^2] = L(P_t + m_tm_t^\top)L^\top + L\Sigma_eL^\top`. Each expected
    stage cost is :math:`\operatorname{tr}(K^\top W K (P_t + m_tm_t^\top)) +
    \operatorname{tr}(W_{uu} L\Sigma_e L^\top)` with :math:`K = [I; -L]`.

    Parameters
    ----------
    steps
        The cycle's discrete steps.
    gains
        ``(n, 1, 6)`` gains.
    z0
        Initial augmented state (deterministic).
    terminal_terms
        6x6 terminal weight of each terminal term.
    estimate_cov
        Optional 6x6 covariance of a state-estimate error ``e_t``, redrawn every step (the
        internal target noise of Eq 12 acts on the target entries).
    """
    n = len(steps)
    m = np.empty((n + 1, N_Z))
    P = np.zeros((n + 1, N_Z, N_Z))
    m[0] = z0
    Se = np.zeros((N_Z, N_Z)) if estimate_cov is None else np.asarray(estimate_cov, float)
    G = np.asarray(gains, float).reshape(n, 1, N_Z)
    LSeL = np.einsum("tij,jk,tlk->t", G, Se, G)  # (n,)
    for t, st in enumerate(steps):
        L = G[t]
        BL = st.B @ L
        Acl = st.A - BL
        Eu2 = (L @ (P[t] + np.outer(m[t], m[t])) @ L.T).item() + LSeL[t]
        m[t + 1] = Acl @ m[t]
        Pn = Acl @ P[t] @ Acl.T + BL @ Se @ BL.T + (st.kappa * Eu2) * (st.B @ st.B.T)
        P[t + 1] = 0.5 * (Pn + Pn.T)
    u = -np.einsum("tij,tj->t", G, m[:n])
    # stage costs, vectorized over t:  [z; u] = K z - [0; L e],  K = [I; -L]
    K = np.concatenate([np.broadcast_to(np.eye(N_Z), (n, N_Z, N_Z)), -G], axis=1)
    M2 = P[:n] + np.einsum("ti,tj->tij", m[:n], m[:n])
    zu = np.einsum("tij,tj->ti", K, m[:n])
    names = list(steps[0].W_terms) if n else []
    exp: dict[str, float] = {}
    nom: dict[str, float] = {}
    for k in names:
        W = np.stack([st.W_terms[k] for st in steps])
        KWK = np.einsum("tai,tab,tbj->tij", K, W, K)
        nom[k] = float(np.einsum("ti,tij,tj->", zu, W, zu))
        exp[k] = float(np.einsum("tij,tij->", KWK, M2) + np.dot(W[:, N_Z, N_Z], LSeL))
    for k, Wf in terminal_terms.items():
        nom[k] = float(m[n] @ Wf @ m[n])
        exp[k] = nom[k] + float(np.sum(Wf * P[n]))
    return PolicyEvaluation(mean=m, cov=P, inputs=u, expected_terms=exp, nominal_terms=nom)


def monte_carlo_cost(
    steps: Sequence[DiscreteStep],
    gains: NDArray,
    z0: NDArray,
    terminal: NDArray,
    n_samples: int,
    rng: np.random.Generator | int | None = None,
    estimate_cov: NDArray | None = None,
) -> NDArray:
    """Realized costs of ``n_samples`` noisy runs of the policy (Eq 10 noise), vectorized.

    Returns
    -------
    ndarray
        ``(n_samples,)`` costs; their mean estimates :func:`evaluate_policy`'s expected cost.
    """
    rng = np.random.default_rng(rng)
    z = np.tile(np.asarray(z0, float), (n_samples, 1))
    J = np.zeros(n_samples)
    chol = None if estimate_cov is None else np.linalg.cholesky(
        np.asarray(estimate_cov) + 1e-300 * np.eye(N_Z))
    for t, st in enumerate(steps):
        zhat = z if chol is None else z + rng.standard_normal(z.shape) @ chol.T
        u = -(zhat @ gains[t].T)  # (n, 1)
        zu = np.hstack([z, u])
        J += np.einsum("ni,ij,nj->n", zu, st.W, zu)
        eps = rng.standard_normal((n_samples, 1))
        z = z @ st.A.T + (u + math.sqrt(st.kappa) * u * eps) @ st.B.T
    J += np.einsum("ni,ij,nj->n", z, terminal, z)
    return J


# --------------------------------------------------------------------------------------------
# The cycle on the grid
# --------------------------------------------------------------------------------------------


@register_backend
class LQGBackend(Backend):
    """Finite-horizon LQG with signal-dependent noise (Todorov 2005) and an exact scan of T."""

    name = "lqg"
    requires = ("numpy", "scipy", "casadi")
    Options = LQGOptions
    description = ("finite-horizon LQG, signal-dependent noise, one Riccati sweep for every "
                   "impact time on the grid")

    def unsupported_reason(self, problem: CycleProblem, options: Any = None) -> str | None:
        if problem.constraints:
            names = ", ".join(c.name for c in problem.constraints)
            return (f"it cannot honour constraints ({names}); use the 'osqp' or 'collocation' "
                    "backend, or drop the constraints")
        try:
            linear_quadratic(problem)
        except UnsupportedProblem as e:
            return str(e)
        return None

    def controller(self, problem: CycleProblem, options: Any = None,
                   **kwargs: Any) -> LQGController:
        """The closed-loop LQG controller of repeated cycles (the paper's two-layer model).

        The Riccati sweep does not depend on the ball or racket state, so it is computed once
        here and every :meth:`LQGController.plan` only evaluates ``Q(T)`` for the new initial
        state (a quadratic form per candidate horizon) and slices the gains.
        """
        o = make_options(LQGOptions, options, kwargs)
        reason = self.unsupported_reason(problem, o)
        if reason:
            raise UnsupportedProblem(f"backend {self.name!r} cannot control {problem.name!r}: "
                                     f"{reason}")
        return LQGController(problem, o)

    # ------------------------------------------------------------------ building blocks
    def grid(self, problem: CycleProblem, options: LQGOptions | None = None) -> CycleGrid:
        """Derive and discretize the problem on the backend's grid."""
        o = options or LQGOptions()
        return cycle_grid(problem, o.dt, cost=o.cost_discretization,
                          include_noise=o.signal_noise)

    @staticmethod
    def initial_state(problem: CycleProblem, T: Any) -> NDArray:
        """Augmented initial states ``[x0, target(T), 1]`` for impact times ``T``."""
        return augmented_initial_state(problem, T)

    # ------------------------------------------------------------------ solve
    def _solve(self, problem: CycleProblem, o: LQGOptions, warm_start: Any) -> CycleSolution:
        t0 = _time.perf_counter()
        grid = self.grid(problem, o)
        setup = _time.perf_counter() - t0
        t1 = _time.perf_counter()
        try:
            sol = self._scan_and_evaluate(problem, o, grid)
        except _Singular as e:
            return self._failed(problem, str(e), setup, _time.perf_counter() - t1)
        solve = _time.perf_counter() - t1
        return _replace_times(sol, setup, solve)

    def _failed(self, problem: CycleProblem, msg: str, setup: float,
                solve: float) -> CycleSolution:
        return CycleSolution.failure(self.name, problem, Status.FAILED, msg, setup, solve)

    def _scan_and_evaluate(self, problem: CycleProblem, o: LQGOptions,
                           grid: CycleGrid) -> CycleSolution:
        dt, n_imp = grid.dt, grid.n_impact
        Wf = grid.model.terminal_total
        lo, hi = problem.admissible_impact_times()
        if o.impact_time is not None:
            if o.impact_time <= problem.impact_duration:
                raise ProblemError("impact_time", o.impact_time,
                                   f"must be longer than the impact phase "
                                   f"({problem.impact_duration} s)")
            lo = hi = float(o.impact_time)
            if not o.refine:
                lo = hi = round(o.impact_time / dt) * dt
        N_lo = max(int(math.ceil(lo / dt - 1e-9)), n_imp)
        N_hi = int(math.floor(hi / dt + 1e-9))
        fixed = o.impact_time is not None
        if N_hi < N_lo and not (fixed and o.refine):
            raise ProblemError("dt", dt, f"leaves no grid horizon in the admissible impact "
                               f"times [{lo:.6g}, {hi:.6g}] s", "use a smaller dt")
        # one sweep of the free phase serves every horizon
        J = max(N_hi, N_lo) - n_imp + 1
        S_free, L_free = backward_sweep(grid.free, Wf, J)
        # the impact phase, batched over every horizon
        S0 = S_free.copy()
        for _ in range(n_imp):
            S0, _, H = riccati_step(S0, grid.impact)
            if not np.all(H > 0):
                raise _Singular("the Riccati curvature is not positive in the impact phase")
        Ns = np.arange(N_lo, N_hi + 1)
        Ts = Ns * dt
        if fixed:
            q_grid = np.zeros(0)
        else:
            Z = self.initial_state(problem, Ts)
            q_grid = np.einsum("ni,nij,nj->n", Z, S0[Ns - n_imp], Z)
            if not np.all(np.isfinite(q_grid)):
                raise _Singular("the cost-to-go is not finite on the grid")

        def q_of(T: float) -> float:
            N, delta = split_horizon(T, dt, n_imp)
            S = S_free[N - n_imp]
            if delta > 0:
                S, _, _ = riccati_step(S, grid.partial(delta))
            for _ in range(n_imp):
                S, _, _ = riccati_step(S, grid.impact)
            z = self.initial_state(problem, T)[0]
            return float(z @ S @ z)

        on_bound = False
        if fixed:
            T_star = lo
            k = None
        else:
            k = int(np.argmin(q_grid))
            T_star = float(Ts[k])
            on_bound = k in (0, len(Ts) - 1)
            if o.refine:
                a = max(Ts[k] - dt if k > 0 else lo, lo)
                b = min(Ts[k] + dt if k < len(Ts) - 1 else hi, hi)
                if b > a:
                    res = minimize_scalar(q_of, bounds=(a, b), method="bounded",
                                          options={"xatol": o.refine_tol})
                    if res.success and res.fun <= q_grid[k]:
                        T_star = float(res.x)
                        on_bound = on_bound and (abs(T_star - a) < 2 * o.refine_tol
                                                 or abs(T_star - b) < 2 * o.refine_tol)
        # the optimal horizon: its steps and gains
        N, delta = split_horizon(T_star, dt, n_imp) if o.refine or fixed else (int(Ns[k]), 0.0)
        n_free = N - n_imp
        steps = grid.steps(N, delta)
        gains = np.empty((len(steps), 1, N_Z))
        # free steps use the sweep's gains: the free step at position i (of n_free) has
        # n_free - i steps remaining
        if n_free:
            gains[len(steps) - n_free:] = L_free[:n_free][::-1]
        S = S_free[n_free]
        head = steps[: len(steps) - n_free]
        for i in range(len(head) - 1, -1, -1):
            S, gains[i], _ = riccati_step(S, head[i])
        z0 = self.initial_state(problem, T_star)[0]
        q_form = float(z0 @ S @ z0)
        ev = evaluate_policy(steps, gains, z0, grid.model.terminal)
        h = np.array([s.h for s in steps])
        time = np.concatenate([[0.0], np.cumsum(h)])
        cost = ev.expected_cost
        ok = np.isfinite(cost) and np.all(np.isfinite(ev.mean))
        status = Status.OPTIMAL if ok else Status.FAILED
        msg = status.value
        if on_bound:
            msg += ("; the minimum lies on the bound of the admissible impact times "
                    f"[{lo:.6g}, {hi:.6g}] s")
        order = [t.name for t in problem.cost_terms]
        extras: dict[str, Any] = {
            "gains": gains[:, 0, :],
            "gain_labels": AUGMENTED_STATE_NAMES,
            "target": z0[3:5].copy(),
            "impact_times": Ts if not fixed else np.array([T_star]),
            "cost_curve": q_grid if not fixed else np.array([q_form]),
            "grid_impact_time": float(Ts[k]) if k is not None else float("nan"),
            "admissible_impact_times": (lo, hi),
            "on_bound": on_bound,
            "quadratic_form_cost": q_form,
            "nominal_cost": ev.nominal_cost,
            "nominal_cost_terms": {k: ev.nominal_terms[k] for k in order},
            "state_covariance": ev.cov[:, :3, :3],
            "step_durations": h,
            "dt": dt,
            "n_impact_steps": n_imp,
            "cost_discretization": o.cost_discretization,
            "signal_noise_gain": grid.model.signal_noise_gain if o.signal_noise else 0.0,
        }
        return CycleSolution(
            backend=self.name, status=status, message=msg, impact_time=T_star, cost=cost,
            cost_terms={k: ev.expected_terms[k] for k in order}, time=time,
            states=ev.mean[:, :3].T.copy(),
            inputs=ev.inputs[None, :], extras=extras, problem_name=problem.name)


def _replace_times(sol: CycleSolution, setup: float, solve: float) -> CycleSolution:
    import dataclasses

    return dataclasses.replace(sol, setup_time=setup, solve_time=solve)


#: The longest planning horizon, in grid steps, that :class:`LQGController` builds gain tables
#: for (200,000 steps: 400 s of flight on the 2-ms grid, ~0.3 GB of tables). A horizon longer
#: than this (e.g. a gravity of 1e-9 m/s^2 would need billions of steps) is refused with a
#: :class:`~ocbounce.errors.ProblemError` before any memory is taken.
MAX_HORIZON_STEPS = 200_000


class LQGController(Controller):
    """The paper's two-layer controller with the LQG continuous layer, for repeated cycles.

    The discrete layer chooses the impact time as the global minimum of ``Q(T)`` over the grid
    horizons of the admissible range (Eqs 1, 6, 7) and the continuous layer applies the gains
    ``L_t`` of that horizon (Eq 11). The Riccati sweep (free phase) and the impact-phase steps
    of every horizon are computed once, at construction, and extended when a longer horizon is
    needed; each plan then evaluates one quadratic form per candidate horizon, in compiled code
    (the same kernel serves :meth:`plan` and the compiled loop of
    :func:`ocbounce.simulation.simulate`).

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
        :data:`MAX_HORIZON_STEPS` grid steps.
    UnsupportedProblem
        If the Riccati curvature is not positive (e.g. a zero energy weight).
    """

    def __init__(self, problem: CycleProblem, options: LQGOptions | None = None):
        o = options or LQGOptions()
        self.problem, self.options = problem, o
        self.grid = cycle_grid(problem, o.dt, cost=o.cost_discretization,
                               include_noise=o.signal_noise)
        self.dt = o.dt
        p = problem.parameters
        self._phys = (p["gravity"], p["restitution"], p["target_apex"],
                      p["lowest_impact_height"], p["impact_duration"])
        g = self.grid
        self._steps = tuple(np.ascontiguousarray(a, dtype=float) for a in (
            g.free.A, g.free.B[:, 0], g.free.W, g.impact.A, g.impact.B[:, 0], g.impact.W,
            g.model.terminal_total))
        self._kappa = (float(g.free.kappa), float(g.impact.kappa))
        self._J = -1
        self._S_free = np.empty((0, N_Z, N_Z))
        self._L_free = np.empty((0, N_Z))
        self._S_imp = np.empty((0, N_Z, N_Z))
        self._L_imp = np.empty((0, g.n_impact, N_Z))
        lo, hi = problem.admissible_impact_times()
        need = int(math.ceil(hi / o.dt)) + 1
        self._extend(min(max(need, int(math.ceil(1.5 * hi / o.dt)) + 1),
                         max(need, MAX_HORIZON_STEPS)))

    # ------------------------------------------------------------------ tables
    def _extend(self, J: int) -> None:
        """Make the tables cover horizons of up to ``J`` free steps (grown by >= 25 %)."""
        if J <= self._J:
            return
        if J > MAX_HORIZON_STEPS:
            g, _, apex, _, _ = self._phys
            raise ProblemError(
                "gravity", g, f"needs a planning horizon of {J:,} steps of dt={self.dt:g} s "
                f"({J * self.dt:.4g} s of flight below the target apex {apex:g} m), above the "
                f"cap of {MAX_HORIZON_STEPS:,} steps (MAX_HORIZON_STEPS)",
                "use a larger gravity, a lower target_apex or a coarser dt")
        if self._J >= 0:
            J = min(max(J, int(1.25 * self._J)), MAX_HORIZON_STEPS)
        J0 = self._J + 1  # rows already computed
        n = self.grid.n_impact
        S_free = np.empty((J + 1, N_Z, N_Z))
        L_free = np.empty((J, N_Z))
        S_imp = np.empty((J + 1, N_Z, N_Z))
        L_imp = np.empty((J + 1, n, N_Z))
        S_free[:J0], L_free[:max(J0 - 1, 0)] = self._S_free, self._L_free
        S_imp[:J0], L_imp[:J0] = self._S_imp, self._L_imp
        bad = _kernels().riccati_tables(*self._steps, *self._kappa, n, J0, S_free, L_free,
                                        S_imp, L_imp)
        if bad:
            where = (f"{bad} steps before the impact" if bad > 0
                     else f"in the impact phase ({-bad - 1} free steps before the impact)")
            raise UnsupportedProblem(
                f"the Riccati curvature H is not positive {where}: the cost has no unique "
                "optimal input (is the energy weight zero?)")
        self._S_free, self._L_free, self._S_imp, self._L_imp = S_free, L_free, S_imp, L_imp
        self._J = J

    def _kernel_data(self) -> tuple[NDArray, NDArray, NDArray, NDArray]:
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
                                               impact_time_bounds)
        g, a, apex, floor, t_imp = self._phys
        n_imp = self.grid.n_impact
        plan_on_grid = _kernels().plan_on_grid
        while True:
            status, N, r_des, rd_des = plan_on_grid(
                self._S_imp, self._S_free, b, v, x[0], x[1], x[2], g, a, apex, floor, t_imp,
                self.dt, n_imp, after_impact, T, tgt is not None,
                *(tgt if tgt is not None else (0.0, 0.0)), bnd is not None,
                *(bnd if bnd is not None else (0.0, 0.0)))
            if status != _NEEDS_TABLES:
                break
            self._extend(N)
        if status != _PLANNED:
            self._refuse(status, b, v, after_impact, bnd)
        return self._grid_plan(N, after_impact, np.array([r_des, rd_des]))

    def _grid_plan(self, n_steps: int, after_impact: bool, target: NDArray) -> Plan:
        """The plan of the grid horizon ``n_steps`` towards ``target``: its gains (Eq 11)."""
        n0 = self.grid.n_impact if after_impact else 0
        j = n_steps - n0
        self._extend(j)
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
                    after_impact: Any, impact_time: Any, target: Any, bounds: Any):
    """The arguments of :meth:`LQGController.plan`, checked once (the kernel checks nothing)."""
    from .. import _validate as V

    b = V.as_float("ball_position", ball_position)
    v = V.as_float("ball_velocity", ball_velocity)
    if not isinstance(after_impact, (bool, np.bool_)):
        raise ProblemError("after_impact", after_impact, "must be True or False")
    x = np.asarray(racket_state, dtype=float)
    if x.shape != (3,) or not np.all(np.isfinite(x)):
        raise ProblemError("racket_state", racket_state, "must be 3 finite numbers "
                           "(position, velocity, force)")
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


_KERNELS: Any = None


def _kernels() -> Any:
    """The controller's compiled kernels (numba, imported on first use, cached on disk)."""
    global _KERNELS
    if _KERNELS is None:
        _KERNELS = _compile_kernels()
    return _KERNELS


def _compile_kernels() -> Any:  # pragma: no cover - the bodies run compiled
    """Define the compiled Riccati tables and grid planner.

    ``ocbounce.simulation``'s compiled loop calls ``plan_on_grid``; numba's disk cache tracks
    only the source file of the function it caches, so after editing ``plan_on_grid`` here,
    touch ``ocbounce/simulation.py`` (or clear its ``__pycache__``) too.
    """
    from types import SimpleNamespace

    from numba import njit

    # The kernels call no other kernel: a closure over another compiled function would change
    # numba's cache key in every process (the cache would never be hit).
    @njit(cache=True)
    def riccati_tables(Af, Bf, Wf, Ai, Bi, Wi, S_terminal, kf, ki, n_imp, J0, S_free, L_free,
                       S_imp, L_imp):
        """Fill rows ``J0..J`` of the tables (rows below ``J0`` are kept) with the recursion of
        :func:`riccati_step`; 0 on success, else the first step whose curvature ``H`` is not
        positive (``j`` free steps before the impact, or ``-(j + 1)`` in the impact phase)."""
        J = S_free.shape[0] - 1
        S = np.empty((6, 6))
        SA = np.empty((6, 6))
        SB = np.empty(6)
        G = np.empty(6)
        P = np.empty((6, 6))
        for j in range(J0, J + 1):
            if j == 0:
                S[:, :] = S_terminal
                S_free[0] = S
            else:
                S[:, :] = S_free[j - 1]
            # stage 0: the free step that makes S_free[j]; stages 1..n_imp: the impact phase
            for stage in range(0 if j > 0 else 1, n_imp + 1):
                if stage == 0:
                    A, B, W, kappa, L = Af, Bf, Wf, kf, L_free[j - 1]
                else:
                    A, B, W, kappa, L = Ai, Bi, Wi, ki, L_imp[j, n_imp - stage]
                for r in range(6):
                    sb = 0.0
                    for c in range(6):
                        acc = 0.0
                        for k in range(6):
                            acc += S[r, k] * A[k, c]
                        SA[r, c] = acc
                        sb += S[r, c] * B[c]
                    SB[r] = sb
                bsb = 0.0
                for r in range(6):
                    bsb += B[r] * SB[r]
                H = W[6, 6] + (1.0 + kappa) * bsb
                if not H > 0:
                    return j if stage == 0 else -(j + 1)
                for c in range(6):
                    acc = 0.0
                    for r in range(6):
                        acc += B[r] * SA[r, c]
                    G[c] = acc + W[c, 6]
                for c in range(6):
                    L[c] = G[c] / H
                for r in range(6):
                    for c in range(6):
                        acc = 0.0
                        for k in range(6):
                            acc += A[k, r] * SA[k, c]
                        P[r, c] = W[r, c] + acc - G[r] * L[c]
                for r in range(6):
                    for c in range(6):
                        S[r, c] = 0.5 * (P[r, c] + P[c, r])
                if stage == 0:
                    S_free[j] = S
            S_imp[j] = S
        return 0

    @njit(cache=True)
    def descending_time(b, v, g, height):
        """:func:`ocbounce.ball.time_at_height` on the descending branch (nan if never)."""
        disc = v * v + 2.0 * g * (b - height)
        if disc < 0:
            return np.nan
        t = (v + np.sqrt(disc)) / g
        return t if t >= 0 else np.nan

    @njit(cache=True)
    def plan_on_grid(S_imp, S_free, b, v, x0, x1, x2, g, alpha, apex, floor, t_imp, dt, n_imp,
                     after_impact, impact_time, fixed, r_fix, rd_fix, bounded, lo_b, hi_b):
        """The discrete layer on the grid: the horizon minimizing ``z0' S0 z0`` (Eqs 1, 6, 7).

        Returns ``(status, N, r_des, r_dot_des)``; with ``status == _NEEDS_TABLES``, ``N`` is
        the number of free steps the tables must cover.
        """
        n0 = n_imp if after_impact else 0
        if not np.isnan(impact_time):
            N_lo = max(int(np.rint(impact_time / dt)), n0 + 1)
            N_hi = N_lo
        else:
            # ocbounce.problem.admissible_range, with the same operations
            lo = v / g
            if 0.0 > lo:
                lo = 0.0
            min_time = t_imp if after_impact else dt
            if min_time > lo:
                lo = min_time
            # ocbounce.ball.time_at_height (descending) of the target apex and of the floor
            disc = v * v + 2.0 * g * (b - apex)
            if disc >= 0:
                t_apex = (v + np.sqrt(disc)) / g
                if t_apex >= 0 and t_apex > lo:
                    lo = t_apex
            hi = 0.0
            disc = v * v + 2.0 * g * (b - floor)
            if disc >= 0:
                t_floor = (v + np.sqrt(disc)) / g
                if t_floor >= 0:
                    hi = t_floor
            if bounded:
                if lo_b > lo:
                    lo = lo_b
                if hi_b < hi:
                    hi = hi_b
            if not hi > lo:
                return 1, 0, 0.0, 0.0
            N_lo = max(int(np.ceil(lo / dt - 1e-9)), n0 + 1)
            N_hi = int(np.floor(hi / dt + 1e-9))
            if N_hi < N_lo:
                return 2, 0, 0.0, 0.0
        if N_hi + 1 > S_free.shape[0] - 1:
            return 3, N_hi + 1, 0.0, 0.0
        tol = apex + 1e-9 * (1.0 + abs(apex))
        tab = S_imp if after_impact else S_free
        best, q_best, r_best, rd_best = -1, np.inf, 0.0, 0.0
        z0, z1, z2 = x0, x1, x2
        z3, z4 = r_fix, rd_fix
        for N in range(N_lo, N_hi + 1):
            if not fixed:  # Eqs 1 and 6 (ocbounce.ball.impact_target)
                T = N * dt
                bT = b + v * T - 0.5 * g * T * T
                if bT > tol:
                    return 4, 0, 0.0, 0.0
                b6 = bT if bT < apex else apex
                z3 = bT
                z4 = (alpha * (v - g * T) + np.sqrt(2.0 * g * (apex - b6))) / (1.0 + alpha)
            i = N - n0
            # z' S z, S symmetric, z = [x, r_des, r_dot_des, 1]
            q = (tab[i, 0, 0] * z0 * z0 + tab[i, 1, 1] * z1 * z1 + tab[i, 2, 2] * z2 * z2
                 + tab[i, 3, 3] * z3 * z3 + tab[i, 4, 4] * z4 * z4 + tab[i, 5, 5]
                 + 2.0 * (z0 * (tab[i, 0, 1] * z1 + tab[i, 0, 2] * z2 + tab[i, 0, 3] * z3
                                + tab[i, 0, 4] * z4 + tab[i, 0, 5])
                          + z1 * (tab[i, 1, 2] * z2 + tab[i, 1, 3] * z3 + tab[i, 1, 4] * z4
                                  + tab[i, 1, 5])
                          + z2 * (tab[i, 2, 3] * z3 + tab[i, 2, 4] * z4 + tab[i, 2, 5])
                          + z3 * (tab[i, 3, 4] * z4 + tab[i, 3, 5]) + z4 * tab[i, 4, 5]))
            if best < 0 or q < q_best or np.isnan(q):  # numpy's argmin: first minimum or nan
                best, q_best, r_best, rd_best = N, q, z3, z4
                if np.isnan(q):
                    break
        return 0, best, r_best, rd_best

    return SimpleNamespace(riccati_tables=riccati_tables, plan_on_grid=plan_on_grid,
                           descending_time=descending_time)
