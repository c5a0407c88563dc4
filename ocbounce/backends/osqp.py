r"""The ``osqp`` backend: the cycle as a sparse QP in OSQP, with constraints, free time and MPC.

On the same zero-order-hold grid as ``lqg`` (:func:`ocbounce.discretize.cycle_grid`), the
racket states :math:`x_0..x_N` and inputs :math:`u_0..u_{N-1}` are the variables, the dynamics
are equality rows, and the constant part of the augmented state (the target and the constant 1)
is folded into the linear term:

.. math::
    \min_v \tfrac12 v^\top P v + q^\top v + \text{const}\quad
    \text{s.t.}\quad l \le A v \le u,

assembled directly in ``scipy.sparse`` CSC form (no modeling layer in the hot path).

**What the backend adds to lqg.** Constraints Riccati cannot handle: any constraint of the
statement that is affine in the racket state and input (bounds on the force, input or racket
position, and the hybrid no-early-contact constraint :math:`r(t) \le b(t) - margin` before the
impact, whose right-hand side moves with the ball of Eq 1).

**Free time.** A search over the grid horizons of the admissible range (the ball's descending
branch, as in ``lqg``), each QP warm-started from its nearest solved neighbour. The default,
``search="bound"``, is a branch and bound that is exact over the grid: the unconstrained optimum
of a horizon (one Riccati sweep gives it for every horizon, on a stable cost) is a lower bound
of its constrained QP, so the horizons are solved in increasing order of that bound until the
next bound is not below the best QP cost found — every horizon left out provably costs more.
Without constraints the bound is the QP's own optimum and one to three QPs are solved.
``"coarse_to_fine"`` (every ``stride``-th horizon, then around the best one) and
``"exhaustive"`` (every horizon) are kept for comparison; they are not certified.

**Settings, measured.** With costs ~1e-4 to 1e-6, OSQP's default tolerances (1e-3) stop far
from the optimum; the defaults here are ``eps_abs = eps_rel = 1e-10`` with the objective scaled
so that the largest entry of ``P`` is 1, which on the paper's cycles converges in ~50-80 ADMM
iterations to ~1e-12 relative cost of the Riccati solution. Polishing is off by default: on this
problem it was measured to *degrade* the trajectory (racket states off by ~2e-5 m after polishing
a 1e-8 solution, against ~1e-9 without). With an active no-early-contact clearance (5 cm
until 0.1 s before the impact) a QP needed ~90,000 iterations at g1 and g4 with OSQP's own rho
adaptation and 26,000-31,000 with rho re-estimated every 25 iterations (``adaptive_rho_interval
= 25``, the default here), with the same answer (states within 5e-7 of a 1e-12 solve);
unconstrained and mildly constrained QPs take the same 50-600 iterations either way. A whole
free-time search under that clearance is not faster (230 s at g4, 310 s at g1, against 224 s
and 313 s; its warm-started QPs at other horizons do not gain), but it ended ``optimal`` at g4
where OSQP's own adaptation ended ``inaccurate``.

**MPC.** :class:`ShrinkingHorizonMPC` is a closed-loop controller for the simulation: the
horizon shrinks to the planned impact and the QP is re-solved every ``resolve_every`` steps
from the measured state, by updating the constraint bounds of the *same* OSQP problem (no
rebuild) and warm-starting from the previous solution.
"""

from __future__ import annotations

import math
import time as _time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from ..discretize import (
    CycleGrid,
    DiscreteStep,
    augmented_initial_state,
    cycle_grid,
    trajectory_cost_terms,
)
from ..errors import ProblemError
from ..problem import CycleProblem
from ..riccati import RiccatiBreakdown, backward_sweep, horizon_costs
from ..solution import CheckTolerances, CycleSolution, Status
from .base import Backend, Controller, Plan, make_options, noise_refusal, register_backend
from .common import (
    check_impact_time,
    grid_horizons,
    option_bool,
    option_choice,
    option_float,
    option_int,
    option_mapping,
)

__all__ = ["OSQPOptions", "OSQPBackend", "CycleQP", "build_cycle_qp", "ShrinkingHorizonMPC",
           "osqp_status"]


@dataclass(frozen=True)
class OSQPOptions:
    """Options of the ``osqp`` backend.

    Parameters
    ----------
    dt
        Time step of the ZOH grid (s), as in ``lqg``.
    cost_discretization
        ``"per_step"`` or ``"exact"``, as in ``lqg``.
    impact_time
        Solve for this fixed impact time (rounded to the grid) instead of searching.
    search
        ``"bound"`` (default): branch and bound over the grid horizons with the unconstrained
        Riccati optimum as the bound (exact over the grid, see the module docstring);
        ``"coarse_to_fine"``: every ``max(stride, n/20)``-th of the ``n`` grid horizons, then
        around the best one with strides shrinking fivefold (~40-60 QPs, not certified);
        ``"exhaustive"``: every horizon.
    stride
        Smallest coarse stride (grid steps).
    eps_abs, eps_rel, max_iter, polishing
        OSQP settings (see the module docstring for why these defaults).
    objective_scale
        Factor on ``P`` and ``q`` inside OSQP; default: ``1 / max|P|``.
    ignore_noise
        Solve the deterministic problem although the statement has signal-dependent noise.
    mpc_resolve_every
        For the closed-loop controller: re-solve the MPC every this many steps.
    max_time
        Wall-time limit of the whole solve (s); a search that reaches it ends ``TIME_LIMIT``.
    settings
        Further OSQP settings, passed through (known OSQP setting names only; those set by
        the options above are refused here).
    """

    dt: float = 0.002
    cost_discretization: Literal["per_step", "exact"] = "per_step"
    impact_time: float | None = None
    search: Literal["bound", "coarse_to_fine", "exhaustive"] = "bound"
    stride: int = 10
    eps_abs: float = 1e-10
    eps_rel: float = 1e-10
    max_iter: int = 100000
    polishing: bool = False
    objective_scale: float | None = None
    ignore_noise: bool = False
    mpc_resolve_every: int = 10
    max_time: float = 60.0
    settings: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        option_float("dt", self.dt, positive=True)
        option_choice("cost_discretization", self.cost_discretization, ("per_step", "exact"))
        option_float("impact_time", self.impact_time, positive=True, allow_none=True)
        option_choice("search", self.search, ("bound", "coarse_to_fine", "exhaustive"))
        option_int("stride", self.stride, minimum=1)
        option_float("eps_abs", self.eps_abs, positive=True, maximum=1.0)
        option_float("eps_rel", self.eps_rel, positive=True, maximum=1.0)
        option_int("max_iter", self.max_iter, minimum=1)
        option_bool("polishing", self.polishing)
        option_float("objective_scale", self.objective_scale, positive=True, allow_none=True)
        option_bool("ignore_noise", self.ignore_noise)
        option_int("mpc_resolve_every", self.mpc_resolve_every, minimum=1)
        option_float("max_time", self.max_time, positive=True)
        owned = ("eps_abs", "eps_rel", "max_iter", "polishing", "time_limit", "verbose")
        object.__setattr__(self, "settings", option_mapping(
            "settings", self.settings, known=OSQP_SETTINGS, forbidden=owned))
        for k, v in self.settings.items():
            if isinstance(v, str) and k not in ("linsys_solver", "device"):
                raise ProblemError(f"settings[{k!r}]", v, "must be a number or a flag")


OSQP_SETTINGS = frozenset({
    "adaptive_rho", "adaptive_rho_fraction", "adaptive_rho_interval", "adaptive_rho_tolerance",
    "alpha", "cg_max_iter", "cg_precond", "cg_tol_fraction", "cg_tol_reduction",
    "check_dualgap", "check_termination", "delta", "eps_dual_inf", "eps_prim_inf",
    "linsys_solver", "polish_refine_iter", "rho", "scaled_termination", "scaling", "sigma",
    "warm_starting", "eps_abs", "eps_rel", "max_iter", "polishing", "time_limit", "verbose"})
"""The OSQP 1.x settings ``settings`` may name."""


def osqp_status(status_val: int, status: str) -> Status:
    """OSQP's status mapped to the package's vocabulary."""
    import osqp

    S = osqp.SolverStatus
    table = {
        S.OSQP_SOLVED: Status.OPTIMAL,
        S.OSQP_SOLVED_INACCURATE: Status.INACCURATE,
        S.OSQP_PRIMAL_INFEASIBLE: Status.INFEASIBLE,
        S.OSQP_PRIMAL_INFEASIBLE_INACCURATE: Status.INFEASIBLE,
        S.OSQP_MAX_ITER_REACHED: Status.MAX_ITER,
        S.OSQP_TIME_LIMIT_REACHED: Status.TIME_LIMIT,
    }
    try:
        return table.get(S(status_val), Status.FAILED)
    except ValueError:
        return Status.FAILED


# --------------------------------------------------------------------------------------------
# The QP of one horizon
# --------------------------------------------------------------------------------------------


@dataclass
class CycleQP:
    """The QP of one cycle horizon, in OSQP's form.

    Attributes
    ----------
    P, q, A, l, u
        ``min 1/2 v'Pv + q'v  s.t.  l <= Av <= u`` (``P`` upper triangular CSC).
    const
        Constant of the objective (the target's own cost).
    n_steps
        Horizon ``N`` (grid steps).
    c
        The constant part of the augmented state, ``[r_des, r_dot_des, 1]``.
    rows
        Row ranges by block name (``"initial"``, ``"dynamics"``, each constraint's name, and
        ``"mpc"`` for the state-fixing rows of the MPC mode).
    steps
        The horizon's discrete steps.
    """

    P: sp.csc_matrix
    q: NDArray
    A: sp.csc_matrix
    l: NDArray
    u: NDArray
    const: float
    n_steps: int
    c: NDArray
    rows: dict[str, tuple[int, int]]
    steps: list[DiscreteStep]
    terminal: Mapping[str, NDArray] = field(default_factory=dict)

    @property
    def n_x(self) -> int:
        return 3 * (self.n_steps + 1)

    def split(self, v: NDArray) -> tuple[NDArray, NDArray]:
        """Variables -> states ``(3, N+1)`` and inputs ``(N,)``."""
        return v[: self.n_x].reshape(self.n_steps + 1, 3).T, v[self.n_x:]

    def objective(self, v: NDArray) -> float:
        """``1/2 v'Pv + q'v + const`` (with ``P`` stored upper triangular)."""
        Pv = self.P @ v + self.P.T @ v - self.P.diagonal() * v
        return float(0.5 * v @ Pv + self.q @ v + self.const)


_XU = [0, 1, 2, 6]
_C = [3, 4, 5]


def _constraint_functions(problem: CycleProblem):
    """Affine coefficients of each constraint: ``expr = a(t) . [x; u] + e0(t)``."""
    s = problem.symbols
    xu = ca.vertcat(s.x, s.u)
    out = []
    for c in problem.constraints:
        e = ca.SX(c.expr)
        J = ca.jacobian(e, xu)
        if ca.depends_on(J, xu):
            raise _NotAffine(c.name)
        e0 = ca.substitute(e, xu, ca.DM.zeros(4))
        out.append((c, ca.Function(f"aff_{c.name}", [s.t, s.T, s.target, s.p], [J, e0])))
    return out


class _NotAffine(Exception):
    pass


def build_cycle_qp(problem: CycleProblem, grid: CycleGrid, n_steps: int,
                   mpc_rows: bool = False, constraint_functions: list | None = None) -> CycleQP:
    """Assemble the QP of a horizon of ``n_steps`` grid steps in CSC form.

    Parameters
    ----------
    problem, grid
        The statement and its discretization (:func:`ocbounce.discretize.cycle_grid`).
    n_steps
        Horizon ``N``; the impact time is ``N * dt``.
    mpc_rows
        Add identity rows on ``x_1 .. x_{N-1}`` (free by default) so that the MPC mode can fix
        a measured state by updating bounds.
    constraint_functions
        The compiled affine coefficients of the constraints (``_constraint_functions``), to
        build them once for a search over many horizons.
    """
    N, dt = n_steps, grid.dt
    steps = grid.steps(N)
    T = N * dt
    c = np.r_[problem.target_at(T), 1.0]
    nX = 3 * (N + 1)
    nV = nX + N
    W = np.stack([st.W for st in steps])  # (N, 7, 7)
    # objective: per step, the (x_t, u_t) block and its coupling to the constants
    idx = np.empty((N, 4), dtype=int)
    idx[:, :3] = 3 * np.arange(N)[:, None] + np.arange(3)
    idx[:, 3] = nX + np.arange(N)
    Wxu = W[:, _XU][:, :, _XU]
    rows = np.repeat(idx, 4, axis=1).ravel()
    cols = np.tile(idx, (1, 4)).ravel()
    vals = 2.0 * Wxu.reshape(N, 16).ravel()
    Wf = grid.model.terminal_total
    ti = 3 * N + np.arange(3)
    rows = np.r_[rows, np.repeat(ti, 3)]
    cols = np.r_[cols, np.tile(ti, 3)]
    vals = np.r_[vals, 2.0 * Wf[:3, :3].ravel()]
    P = sp.coo_matrix((vals, (rows, cols)), shape=(nV, nV)).tocsc()
    P = sp.triu(P, format="csc")
    q = np.zeros(nV)
    np.add.at(q, idx.ravel(), 2.0 * (W[:, _XU][:, :, _C] @ c).ravel())
    q[ti] += 2.0 * Wf[:3, 3:] @ c
    const = float(np.einsum("i,tij,j->", c, W[:, _C][:, :, _C], c) + c @ Wf[3:, 3:] @ c)
    # constraints: initial state, dynamics, then the statement's constraints
    Ar, Ac, Av = [np.arange(3)], [np.arange(3)], [np.ones(3)]
    lo = [problem.initial_state]
    hi = [problem.initial_state]
    blocks = {"initial": (0, 3)}
    A_t = np.stack([st.A[:3, :3] for st in steps])
    B_t = np.stack([st.B[:3, 0] for st in steps])
    b_t = np.stack([st.A[:3, 3:] @ c for st in steps])
    r0 = 3 + 3 * np.arange(N)  # first row of each step's block
    # x_{t+1}
    Ar.append((r0[:, None] + np.arange(3)).ravel())
    Ac.append((3 * (np.arange(N) + 1)[:, None] + np.arange(3)).ravel())
    Av.append(np.ones(3 * N))
    # -A_t x_t
    rr = (r0[:, None, None] + np.arange(3)[None, :, None]).repeat(3, axis=2)
    cc = (3 * np.arange(N)[:, None, None] + np.arange(3)[None, None, :]).repeat(3, axis=1)
    Ar.append(rr.ravel())
    Ac.append(cc.ravel())
    Av.append(-A_t.ravel())
    # -B_t u_t
    Ar.append((r0[:, None] + np.arange(3)).ravel())
    Ac.append(np.repeat(nX + np.arange(N), 3))
    Av.append(-B_t.ravel())
    lo.append(b_t.ravel())
    hi.append(b_t.ravel())
    blocks["dynamics"] = (3, 3 + 3 * N)
    nrow = 3 + 3 * N
    if constraint_functions is None:
        constraint_functions = _constraint_functions(problem)
    for con, fn in constraint_functions:
        if con.kind == "terminal":
            J, e0 = (np.array(v, float) for v in fn(T, T, c[:2], problem.p))
            if abs(J[0, 3]) > 0:
                raise ProblemError(f"constraint {con.name!r}", "depends on u",
                                   "a terminal constraint is a function of the impact state")
            ks = np.array([N])
            Js, e0s = J.reshape(1, 4), e0.reshape(1)
        else:
            start = problem.constraint_start(con)
            # every grid time of the window [start, T - end], the impact instant x_N included
            # (the input has no value there: an input term is held at u_{N-1})
            t_all = dt * np.arange(N + 1)
            ks = np.flatnonzero((t_all >= start - 1e-12) & (t_all <= T - con.end + 1e-12))
            if ks.size == 0:
                continue
            F = fn.map(ks.size)
            Jm, e0m = F(t_all[ks], T, np.repeat(c[:2, None], ks.size, 1),
                        np.repeat(problem.p[:, None], ks.size, 1))
            Js = np.array(Jm, float).reshape(ks.size, 4)  # map concatenates horizontally
            e0s = np.array(e0m, float).ravel()
            if ks[-1] == N:
                if Js[-1, 3] != 0:  # u at the impact instant is u_{N-1}'s, already held
                    ks, Js, e0s = ks[:-1], Js[:-1], e0s[:-1]
                if ks.size == 0:
                    continue
        n = ks.size
        rws = nrow + np.arange(n)
        for j in range(4):
            nz = Js[:, j] != 0
            if not np.any(nz):
                continue
            Ar.append(rws[nz])
            Ac.append(3 * ks[nz] + j if j < 3 else nX + ks[nz])
            Av.append(Js[nz, j])
        lo.append(con.lower - e0s)
        hi.append(con.upper - e0s)
        blocks[con.name] = (nrow, nrow + n)
        nrow += n
    if mpc_rows and N > 1:
        k = np.arange(1, N)
        Ar.append((nrow + 3 * (k - 1)[:, None] + np.arange(3)).ravel())
        Ac.append((3 * k[:, None] + np.arange(3)).ravel())
        Av.append(np.ones(3 * (N - 1)))
        lo.append(np.full(3 * (N - 1), -np.inf))
        hi.append(np.full(3 * (N - 1), np.inf))
        blocks["mpc"] = (nrow, nrow + 3 * (N - 1))
        nrow += 3 * (N - 1)
    A = sp.coo_matrix((np.concatenate(Av), (np.concatenate(Ar), np.concatenate(Ac))),
                      shape=(nrow, nV)).tocsc()
    return CycleQP(P=P, q=q, A=A, l=np.concatenate(lo), u=np.concatenate(hi), const=const,
                   n_steps=N, c=c, rows=blocks, steps=steps, terminal=grid.model.terminal)


def _qp_cost(qp: CycleQP, v: NDArray) -> float:
    """The cost of a QP solution on the stable, factored form (see
    :func:`ocbounce.discretize.trajectory_cost_terms`), which the free-time search compares."""
    X, U = qp.split(v)
    z = np.hstack([X.T, np.repeat(qp.c[None, :], X.shape[1], axis=0)])
    return float(sum(trajectory_cost_terms(qp.steps, z, U, qp.terminal).values()))


def _unconstrained_costs(problem: CycleProblem, grid: CycleGrid, Ns: NDArray) -> NDArray:
    """The optimal cost of every horizon without the constraints (one Riccati sweep, on the
    stable cost of :func:`ocbounce.riccati.horizon_costs`): a lower bound of each QP."""
    S_free, L_free = backward_sweep(grid.free, grid.model.terminal_total,
                                    int(Ns[-1]) - grid.n_impact + 1)
    hc = horizon_costs(grid.impact, grid.free, grid.n_impact, S_free, L_free, Ns,
                       augmented_initial_state(problem, Ns * grid.dt),
                       grid.model.terminal_total, evaluate_all=False)
    # where the forms were not trusted, only candidates were evaluated; the others' forms are
    # upper-bounded by their own error, so use form - error as a safe lower bound there
    return np.where(hc.evaluated, hc.cost, hc.form - hc.form_error)


def _pad(v: NDArray, N_old: int, N_new: int) -> NDArray:
    """A warm start for a horizon of ``N_new`` steps from a solution of ``N_old`` steps."""
    X = v[: 3 * (N_old + 1)].reshape(N_old + 1, 3)
    U = v[3 * (N_old + 1):]
    if N_new >= N_old:
        X = np.vstack([X, np.repeat(X[-1:], N_new - N_old, axis=0)])
        U = np.r_[U, np.repeat(U[-1:], N_new - N_old)]
    else:
        X, U = X[: N_new + 1], U[:N_new]
    return np.r_[X.ravel(), U]


class _Solved:
    __slots__ = ("qp", "x", "y", "status", "message", "iterations", "objective", "time")

    def __init__(self, qp, x, y, status, message, iterations, objective, time):
        self.qp, self.x, self.y, self.status = qp, x, y, status
        self.message, self.iterations, self.objective, self.time = message, iterations, \
            objective, time


@register_backend
class OSQPBackend(Backend):
    """The cycle as a sparse QP (OSQP 1.x): constraints, free-time search, MPC."""

    name = "osqp"
    requires = ("osqp", "scipy")
    Options = OSQPOptions
    description = "sparse QP on the lqg grid (OSQP): bounds, no early contact, MPC"

    def unsupported_reason(self, problem: CycleProblem, options: Any = None) -> str | None:
        from ..discretize import linear_quadratic
        from ..errors import UnsupportedProblem

        o = options if isinstance(options, OSQPOptions) else OSQPOptions()
        reason = noise_refusal(problem, o.ignore_noise, "the QP is deterministic")
        if reason:
            return reason
        try:
            linear_quadratic(problem)
            _constraint_functions(problem)
        except UnsupportedProblem as e:
            return str(e)
        except _NotAffine as e:
            return (f"constraint {e.args[0]!r} is not affine in the racket state and input; "
                    "use the collocation backend for non-linear constraints")
        return None

    def controller(self, problem: CycleProblem, options: Any = None,
                   **kwargs: Any) -> OSQPController:
        """A closed-loop controller: free-time QP plan, then shrinking-horizon MPC."""
        from ..errors import UnsupportedProblem

        o = make_options(OSQPOptions, options, kwargs)
        reason = self.unsupported_reason(problem, o)
        if reason:
            raise UnsupportedProblem(f"backend {self.name!r} cannot control {problem.name!r}: "
                                     f"{reason}")
        return OSQPController(problem, o, self)

    @staticmethod
    def settings(o: OSQPOptions, qp: CycleQP) -> tuple[float, dict[str, Any]]:
        """Objective scale and OSQP settings for a QP."""
        scale = o.objective_scale
        if scale is None:
            m = float(np.abs(qp.P.data).max()) if qp.P.nnz else 1.0
            scale = 1.0 / m if m > 0 else 1.0
        # The cycle cost is a sum of PSD terms, bounded below, so the QP is never dual
        # infeasible; with the tiny curvature of the energy term, OSQP's default certificate
        # tolerance (1e-4) was seen to report a false dual infeasibility: it is disabled.
        # rho is re-estimated every 25 iterations (OSQP's automatic interval came out at 50
        # here): 2.9-3.4x fewer iterations on a QP with an active clearance constraint, the
        # same count on the others (see the module docstring).
        st = dict(eps_abs=o.eps_abs, eps_rel=o.eps_rel, max_iter=o.max_iter,
                  polishing=o.polishing, verbose=False, check_termination=5,
                  eps_dual_inf=1e-15, adaptive_rho_interval=25)
        st.update(dict(o.settings))
        return scale, st

    def _solve_qp(self, qp: CycleQP, o: OSQPOptions, warm: NDArray | None = None,
                  time_limit: float | None = None) -> _Solved:
        import osqp

        scale, st = self.settings(o, qp)
        if time_limit is not None:
            st["time_limit"] = max(float(time_limit), 1e-3)
        t0 = _time.perf_counter()
        m = osqp.OSQP()
        m.setup(qp.P * scale, qp.q * scale, qp.A, qp.l, qp.u, **st)
        if warm is not None:
            m.warm_start(x=warm)
        res = m.solve(raise_error=False)
        elapsed = _time.perf_counter() - t0
        status = osqp_status(res.info.status_val, res.info.status)
        x = np.array(res.x, float) if status.success else np.full(qp.q.size, np.nan)
        y = np.array(res.y, float) / scale if status.success else None
        obj = _qp_cost(qp, x) if status.success else float("nan")
        return _Solved(qp, x, y, status, f"OSQP: {res.info.status} after {res.info.iter} "
                       "iterations", int(res.info.iter), obj, elapsed)

    def _solve(self, problem: CycleProblem, o: OSQPOptions, warm_start: Any) -> CycleSolution:
        t0 = _time.perf_counter()
        deadline = t0 + o.max_time
        grid = cycle_grid(problem, o.dt, cost=o.cost_discretization, include_noise=False)
        lo, hi = problem.admissible_impact_times()
        dt, n_imp = grid.dt, grid.n_impact
        fixed = o.impact_time is not None
        if fixed:
            T_fix = check_impact_time(problem, o.impact_time)
            N = max(int(round(T_fix / dt)), n_imp + 1)
            check_impact_time(problem, N * dt, "impact_time (on the grid)")
            Ns = grid_horizons(problem, dt, n_imp, N * dt, N * dt)
        else:
            Ns = grid_horizons(problem, dt, n_imp, lo, hi)
        setup = _time.perf_counter() - t0
        t1 = _time.perf_counter()
        results: dict[int, _Solved] = {}
        cfuns = _constraint_functions(problem)  # compiled once for every horizon
        warm_pool: dict[int, NDArray] = {}
        if isinstance(warm_start, CycleSolution) and warm_start.backend == self.name and \
                "qp_x" in warm_start.extras:
            warm_pool[int(warm_start.extras["n_steps"])] = warm_start.extras["qp_x"]
        timed_out = False

        def run(N: int) -> _Solved | None:
            nonlocal timed_out
            N = int(N)
            if N not in results:
                left = deadline - _time.perf_counter()
                if left <= 0:
                    timed_out = True
                    return None
                qp = build_cycle_qp(problem, grid, N, constraint_functions=cfuns)
                near = min(warm_pool, key=lambda M: abs(M - N)) if warm_pool else None
                w = _pad(warm_pool[near], near, N) if near is not None else None
                r = self._solve_qp(qp, o, w, time_limit=left)
                results[N] = r
                if r.status is Status.TIME_LIMIT:
                    timed_out = True
                if r.status.success:
                    warm_pool[N] = r.x
            return results[N]

        search, certified, bound_curve = o.search, False, None
        if search == "bound" and len(Ns) > 1:
            try:
                bound_curve = _unconstrained_costs(problem, grid, Ns)
            except RiccatiBreakdown:
                search = "coarse_to_fine"  # no bound: the heuristic search, not certified
        if len(Ns) == 1 or search == "exhaustive":
            for N in Ns:
                if run(N) is None:
                    break
            certified = not timed_out
        elif search == "bound":
            # branch and bound: QP(N) >= LB(N); solve in increasing LB until LB >= best
            order = np.argsort(bound_curve, kind="stable")
            best = np.inf
            for i in order:
                if bound_curve[i] >= best * (1 - 1e-9) - 1e-300:
                    certified = True
                    break
                r = run(Ns[i])
                if r is None:
                    break
                if r.status.success:
                    best = min(best, r.objective)
            else:
                certified = not timed_out
        else:
            # coarse to fine, see OSQPOptions.search
            lo_N, hi_N = int(Ns[0]), int(Ns[-1])
            step = max(o.stride, int(math.ceil((hi_N - lo_N) / 20)))
            for N in list(range(lo_N, hi_N + 1, step)) + [hi_N]:
                run(N)
            while not timed_out:
                best_N = min((r.objective if r.status.success else np.inf, N)
                             for N, r in results.items())[1]
                if step == 1:
                    break
                window, step = step, max(1, step // 5)
                for N in range(max(lo_N, best_N - window + 1),
                               min(hi_N, best_N + window - 1) + 1, step):
                    run(N)
        evaluated = np.array(sorted(results), dtype=int)
        curve = np.array([results[N].objective if results[N].status.success else np.nan
                          for N in evaluated])
        feasible = [N for N in evaluated if results[N].status.success]
        solve = _time.perf_counter() - t1
        if not feasible:
            if not len(evaluated):
                return self._no_solution(problem, Status.TIME_LIMIT, "no horizon was solved "
                                         f"within max_time={o.max_time:g} s", setup, solve,
                                         evaluated * dt, curve)
            r0 = results[int(evaluated[0])]
            status = r0.status if r0.status is not Status.OPTIMAL else Status.FAILED
            return self._no_solution(problem, status, f"no horizon was solved; {r0.message}",
                                     setup, solve, evaluated * dt, curve)
        N_best = int(min(feasible, key=lambda N: results[N].objective))
        r = results[N_best]
        X, U = r.qp.split(r.x)
        z = np.hstack([X.T, np.repeat(r.qp.c[None, :], X.shape[1], axis=0)])
        terms = trajectory_cost_terms(r.qp.steps, z, U, grid.model.terminal)
        order = [t.name for t in problem.cost_terms]
        terms = {k: terms[k] for k in order}
        cost = float(sum(terms.values()))
        T = N_best * dt
        on_bound = not fixed and N_best in (int(Ns[0]), int(Ns[-1]))
        msg = r.message + (f"; T* lies on the bound of the admissible impact times "
                           f"[{lo:.6g}, {hi:.6g}] s" if on_bound else "")
        status = r.status
        if timed_out:
            status = Status.TIME_LIMIT
            msg += (f"; the search stopped at max_time={o.max_time:g} s after {len(results)} "
                    f"QPs (best so far T = {T:.6g} s)")
        elif len(Ns) > 1 and certified:
            msg += (f"; T* global over the {len(Ns)} grid horizons"
                    + (" (every other horizon's unconstrained optimum is higher)"
                       if search == "bound" else ""))
        elif len(Ns) > 1:
            msg += "; T* not certified global (coarse-to-fine search)"
        duals = {name: r.y[a:b] for name, (a, b) in r.qp.rows.items()
                 if name not in ("initial", "dynamics")}
        extras = {
            "impact_times": evaluated * dt,
            "cost_curve": curve,
            "grid_impact_time": T,
            "n_steps": N_best,
            "iterations": r.iterations,
            "total_iterations": int(sum(x.iterations for x in results.values())),
            "n_qp": len(results),
            "objective": r.objective,
            "target": r.qp.c[:2].copy(),
            "constraint_duals": duals,
            "qp_x": r.x,
            "on_bound": on_bound,
            "admissible_impact_times": (lo, hi),
            "dt": dt,
            "grid_only": True,
            "certified": certified,
            "lower_bound_curve": (Ns * dt, bound_curve) if bound_curve is not None else None,
        }
        return CycleSolution(
            backend=self.name, status=status, message=msg, impact_time=T, cost=cost,
            cost_terms=terms, time=dt * np.arange(N_best + 1), states=X, inputs=U[None, :],
            setup_time=setup, solve_time=solve, extras=extras, problem_name=problem.name,
            dt=dt, grid_only=True, grid_impact_time=T, target=r.qp.c[:2].copy(),
            landscape=(evaluated * dt, curve), on_bound=on_bound,
            impact_time_range=(lo, hi) if not fixed else (T, T), iterations=r.iterations,
            problem=problem)

    def check_tolerances(self, options: Any) -> CheckTolerances:
        """OSQP's residuals: the states satisfy the ZOH dynamics rows to ``eps_abs``-level
        accuracy (relative 1e-7 allowed), constraints to 1e-6 relative."""
        return CheckTolerances(dynamics=1e-6, constraints=1e-6, target=1e-9)

    def _no_solution(self, problem, status, msg, setup, solve, impact_times, curve):
        return CycleSolution.failure(self.name, problem, status, msg, setup, solve,
                                     {"impact_times": impact_times, "cost_curve": curve})


# --------------------------------------------------------------------------------------------
# Closed-loop MPC
# --------------------------------------------------------------------------------------------


class ShrinkingHorizonMPC:
    """Closed-loop MPC of one cycle with a horizon that shrinks to the planned impact.

    The QP of the whole planned horizon is set up once (with identity rows on the states). At a
    re-solve at step ``k`` the dynamics row into ``x_k`` is freed and ``x_k`` is fixed to the
    measured state — both by updating the bound vectors of the same OSQP problem — so the past
    decouples from the future and the factorization structure is reused (OSQP refactors the
    KKT matrix numerically when the equality pattern of the rows changes); the solve is
    warm-started from the previous primal and dual solution.

    Parameters
    ----------
    problem
        The cycle.
    impact_time
        Planned impact time (s), rounded to the grid.
    options
        :class:`OSQPOptions` (``impact_time`` and ``search`` are ignored).
    resolve_every
        Re-solve every this many steps (``k``); in between the plan's inputs are applied.

    Examples
    --------
    >>> mpc = ShrinkingHorizonMPC(problem, sol.impact_time)          # doctest: +SKIP
    >>> u0 = mpc.control(0, x0)                                        # doctest: +SKIP
    """

    def __init__(self, problem: CycleProblem, impact_time: float,
                 options: OSQPOptions | None = None, resolve_every: int = 10,
                 warm: bool = True):
        import osqp

        o = options or OSQPOptions(ignore_noise=True)
        if resolve_every < 1:
            raise ProblemError("resolve_every", resolve_every, "must be >= 1")
        self.options, self.every, self.warm = o, int(resolve_every), warm
        self.grid = cycle_grid(problem, o.dt, cost=o.cost_discretization, include_noise=False)
        N = int(round(impact_time / o.dt))
        if N <= self.grid.n_impact:
            raise ProblemError("impact_time", impact_time, "must be longer than the impact phase")
        self.qp = build_cycle_qp(problem, self.grid, N, mpc_rows=True)
        self.n_steps = N
        self.scale, st = OSQPBackend.settings(o, self.qp)
        st["warm_starting"] = warm
        self._m = osqp.OSQP()
        t0 = _time.perf_counter()
        self._m.setup(self.qp.P * self.scale, self.qp.q * self.scale, self.qp.A,
                      self.qp.l.copy(), self.qp.u.copy(), **st)
        self.setup_time = _time.perf_counter() - t0
        self._l, self._u = self.qp.l.copy(), self.qp.u.copy()
        self.iterations: list[int] = []
        self.solve_times: list[float] = []
        self.statuses: list[Status] = []
        self._solve()

    def _solve(self) -> None:
        t0 = _time.perf_counter()
        res = self._m.solve(raise_error=False)
        self.solve_times.append(_time.perf_counter() - t0)
        self.iterations.append(int(res.info.iter))
        status = osqp_status(res.info.status_val, res.info.status)
        self.statuses.append(status)
        if not status.success:
            raise ProblemError("MPC re-solve", res.info.status,
                               "OSQP did not solve the shrinking-horizon QP")
        self.x = np.array(res.x, float)
        self.y = np.array(res.y, float)
        self.states, self.inputs = self.qp.split(self.x)

    def control(self, k: int, x: NDArray) -> float:
        """The input to apply at step ``k`` given the measured racket state ``x`` at step ``k``.

        Re-solves from ``x`` when ``k`` is a positive multiple of ``resolve_every``.
        """
        if not 0 <= k < self.n_steps:
            raise ProblemError("k", k, f"must lie in [0, {self.n_steps})")
        if k > 0 and k % self.every == 0:
            self.update_state(k, x)
        return float(self.inputs[k])

    def update_state(self, k: int, x: NDArray) -> None:
        """Fix ``x_k`` to the measured state and re-solve (bounds update, warm start)."""
        a, _ = self.qp.rows["dynamics"]
        m0, _ = self.qp.rows["mpc"]
        dyn = slice(a + 3 * (k - 1), a + 3 * k)  # x_k = A x_{k-1} + B u_{k-1}
        self._l[dyn], self._u[dyn] = -np.inf, np.inf
        y = self.y.copy()
        y[dyn] = 0.0  # a freed row carries no multiplier
        # earlier fixing rows stay: each past segment stays anchored at its measured state
        # (unfixing them leaves a nearly flat past segment that slows ADMM and triggers a
        # false dual-infeasibility certificate)
        row = slice(m0 + 3 * (k - 1), m0 + 3 * k)
        self._l[row] = self._u[row] = np.asarray(x, float)
        # the multiplier of the new fixing row is the one the freed dynamics row had
        y[row] = self.y[dyn]
        self._m.update(l=self._l, u=self._u)
        if self.warm:
            xw = self.x.copy()
            xw[3 * k: 3 * k + 3] = x
            self._m.warm_start(x=xw, y=y)
        self._solve()


class OSQPController(Controller):
    """Closed-loop control of repeated cycles with OSQP: the discrete layer plans the impact
    time by the backend's free-time QP search from the current ball and racket state, and the
    continuous layer is a :class:`ShrinkingHorizonMPC` to that impact, re-solved every
    ``mpc_resolve_every`` steps from the measured racket state. The MPC uses the planned
    target (the internal target noise of Eq 12 does not enter it)."""

    def __init__(self, problem: CycleProblem, options: OSQPOptions, backend: OSQPBackend):
        self.problem, self.options, self.backend = problem, options, backend
        self.dt = options.dt

    def plan(self, ball_position: float, ball_velocity: float, racket_state: NDArray, *,
             after_impact: bool = True, impact_time: float | None = None,
             target: NDArray | None = None,
             impact_time_bounds: tuple[float, float] | None = None) -> Plan:
        from ..errors import UnsupportedProblem

        if target is not None:
            raise UnsupportedProblem("the osqp controller plans with the target of Eq 6; an "
                                     "imposed target (open-loop ablation) needs 'lqg'")
        x = np.asarray(racket_state, float)
        prob = self.problem.with_parameters(
            ball_position=ball_position, ball_velocity=ball_velocity,
            racket_position=min(x[0], ball_position), racket_velocity=x[1], racket_force=x[2],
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
                    target=mpc.qp.c[:2].copy(), dt=o.dt,
                    policy=lambda k, x, tgt: mpc.control(k, x))
