r"""The ``osqp`` backend: the cycle as a sparse QP in OSQP, with constraints, free time and MPC.

On the same zero-order-hold grid as ``lqg`` (:func:`ocbounce.numerics.discretize.cycle_grid`), the
racket states :math:`x_0..x_N` and inputs :math:`u_0..u_{N-1}` are the variables, the dynamics
are equality rows, and the constant part of the augmented state (the target and the constant 1)
is folded into the linear term:

.. math::
    \min_v \tfrac12 v^\top P v + q^\top v + \text{const}\quad
    \text{s.t.}\quad l \le A v \le u,

assembled directly in ``scipy.sparse`` CSC form (no modeling layer in the hot path). ``q``, the
constant and the right-hand side of the dynamics rows are linear in ``c = [r_des, r_dot_des,
1]`` (:attr:`CycleQP.q_map`, :attr:`CycleQP.dyn_map`), so a new target or initial state is a new
``q``/``l``/``u`` of the same matrices: :class:`CycleQPSolver` re-solves the same OSQP problem.

**What the backend adds to lqg.** Constraints Riccati cannot handle: any constraint of the
statement that is affine in the racket state and input (bounds on the force, input or racket
position, and the hybrid no-early-contact constraint :math:`r(t) \le b(t) - margin` before the
impact, whose right-hand side moves with the ball of Eq 1).

**Free time.** A search over the grid horizons of the admissible range (the ball's descending
branch, as in ``lqg``). The default, ``search="bound"``, is a branch and bound that is exact
over the grid. Every horizon has two kinds of lower bounds of its constrained QP:

* the unconstrained optimum (one Riccati sweep gives it for every horizon, on a stable cost);
* the Lagrangian dual bound :math:`g_N(y) = \min_{v:\,\text{dynamics}} f_N(v) +
  y^+{}^\top(Cv - u) + y^-{}^\top(l - Cv) \le QP(N)` for *any* multipliers ``y`` (weak
  duality). Once a QP is solved, its constraint multipliers are carried to every other horizon
  (at the same grid times, and at the same times before the impact) and :math:`g_N` is
  computed for all of them at once by an affine Riccati recursion (the quadratic part is the
  unconstrained sweep's) and a forward pass that sums the non-negative stage costs, so nothing
  cancels (:class:`LagrangianBounds`). At the QP's own horizon the bound is its optimum
  (strong duality), and nearby it stays tight.

The horizons are solved in increasing order of their best bound until the next bound is not
below the best QP cost found: every horizon left out provably costs more. Without constraints
the first bound is the QP's own optimum and one to three QPs are solved. With the clearance "5
cm until 0.1 s before the impact" (``no_early_contact(sym, margin=0.05, end=0.1)``) the
unconstrained bounds rule out no horizon at g1 and g4 (the clearance multiplies the cost 150-
to 860-fold), while the dual bounds of the first QP rule out all but at most one other.
``"coarse_to_fine"`` (every ``stride``-th horizon, then around the best one) and
``"exhaustive"`` (every horizon) are kept for comparison; they are not certified.

**QP solvers.** ``qp_solver="auto"`` (default) solves a QP with inequality rows with the
interior-point solver Clarabel and one without with OSQP (ADMM), and hands a QP on which
OSQP has not converged after ``switch_iter`` iterations to Clarabel; ``"osqp"`` and
``"clarabel"`` force one. An active clearance is hard for ADMM and easy for an
interior-point method: ``python benchmarks/bench_osqp.py`` prints the iterations and seconds
per QP of both on the search above, and that they reach the same
T* and cost (to 3e-9): 31,000-54,000 OSQP iterations (5-13 s) per QP at g1 and g4 against
12-13 Clarabel iterations (0.13-0.14 s), on a loaded 2-core machine.

**Warm starts.** A QP with no constraint rows (the initial state and the dynamics only)
starts from its exact optimum, primal and dual (:func:`riccati_start`: the closed loop of the
search's Riccati gains, and the costates from the stationarity of the Lagrangian), and OSQP
accepts it after its first iteration: its termination test checks the primal and dual
residuals on the QP's own matrices (to ``eps_abs``, ``eps_rel``), so the sparse QP, built
independently of the sweep, still verifies the Riccati optimum (a wrong start would cost
iterations, not the answer). A QP with constraint rows starts from the nearest horizon OSQP
solved (cold for the first); the unconstrained optimum was not a reliably better start there
(see :meth:`_Search.solve_qp`).
``settings={"warm_starting": False}`` gives OSQP's cold start (~55 iterations on the paper's
cycles).

**Settings, measured.** With costs ~1e-4 to 1e-6, OSQP's default tolerances (1e-3) stop far
from the optimum; the defaults here are ``eps_abs = eps_rel = 1e-10`` (Clarabel: the same gap
and feasibility tolerances) with the objective scaled so that the largest entry of ``P`` is 1,
which on the paper's cycles converges in ~50-80 ADMM iterations to ~1e-12 relative cost of the
Riccati solution. Polishing is off by default: on this problem it was measured to *degrade*
the trajectory (racket states off by ~2e-5 m after polishing a 1e-8 solution, against ~1e-9
without). rho is re-estimated every 25 iterations (``adaptive_rho_interval = 25``): with an
active clearance the QP at T* needed 45,000-68,000 iterations at g1 and g4 with OSQP's own rho
interval and 31,000-49,000 with this one, with the same answer (``bench_osqp.py --slow``).

**Parametric re-solve.** :class:`CycleQPSolver` sets up the QP of one horizon once and
re-solves it for new targets, initial states or ball states by updating ``q``, ``l`` and
``u`` of the same OSQP object, warm-started from an active-set prediction (see the class).

**MPC.** :class:`ShrinkingHorizonMPC` is a closed-loop controller for the simulation: the
horizon shrinks to the planned impact and the QP is re-solved every ``resolve_every`` steps
from the measured state, by updating the constraint bounds of the *same* OSQP problem (no
rebuild) and warm-starting from the previous solution.
"""

from __future__ import annotations

import math
import re
import time as _time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from ocbounce import _validate as V
from ocbounce._validate import option_bool, option_choice, option_float, option_int, option_mapping
from ocbounce.backends.base import (
    Backend,
    Capabilities,
    Controller,
    NoiseHandling,
    Plan,
    make_options,
    on_bound_note,
    register_backend,
)
from ocbounce.errors import BackendUnavailable, ProblemError, UnsupportedProblem
from ocbounce.numerics.discretize import (
    AugmentedLayout,
    CycleGrid,
    DiscreteStep,
    augmented_initial_state,
    augmented_layout,
    cycle_grid,
    psd_factor,
    trajectory_cost_terms,
)
from ocbounce.numerics.grid import fixed_grid_horizon, grid_horizons
from ocbounce.numerics.riccati import RiccatiBreakdown, backward_sweep, horizon_costs, impact_phase
from ocbounce.results.solution import CheckTolerances, CycleSolution, Status, ZOHInterpolant
from ocbounce.statement.problem import CycleProblem

__all__ = ["OSQPOptions", "OSQPBackend", "CycleQP", "build_cycle_qp", "CycleQPSolver",
           "CycleQPResult", "LagrangianBounds", "ShrinkingHorizonMPC", "osqp_status",
           "clarabel_status"]

BOUND_RTOL = 1e-9
"""A horizon is ruled out when its lower bound is at least ``best * (1 - BOUND_RTOL)``: the
slack covers the rounding of the bounds (relative ~1e-15) and of the QP costs compared."""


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
        Riccati optimum and the Lagrangian dual bounds as lower bounds (exact over the grid,
        see the module docstring); ``"coarse_to_fine"``: every ``max(stride, n/20)``-th of the
        ``n`` grid horizons, then around the best one with strides shrinking fivefold (~40-60
        QPs, not certified); ``"exhaustive"``: every horizon.
    stride
        Smallest coarse stride (grid steps).
    eps_abs, eps_rel, max_iter, polishing
        OSQP settings (see the module docstring for why these defaults). ``eps_abs`` and
        ``eps_rel`` are also Clarabel's absolute and relative gap tolerances (``eps_abs`` its
        feasibility tolerance); Clarabel's iteration limit is ``min(max_iter, 500)``.
    qp_solver
        ``"auto"`` (default): Clarabel (interior point) for a QP with inequality rows, OSQP
        (ADMM, see the module docstring for its starts) for one without, and Clarabel for
        a QP on which OSQP has not converged after ``switch_iter`` iterations and for every
        later QP of the search; ``"osqp"`` or ``"clarabel"`` for every QP.
    switch_iter
        See ``qp_solver``. With ``max_iter <= switch_iter`` OSQP's own limit applies and a QP
        that reaches it ends ``MAX_ITER``.
    dual_bounds
        Use the Lagrangian dual bounds in ``search="bound"`` (False: the unconstrained bounds
        only, as a comparison).
    objective_scale
        Factor on ``P`` and ``q`` inside the QP solver; default: ``1 / max|P|``.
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
    qp_solver: Literal["auto", "osqp", "clarabel"] = "auto"
    switch_iter: int = 2000
    dual_bounds: bool = True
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
        option_choice("qp_solver", self.qp_solver, ("auto", "osqp", "clarabel"))
        option_int("switch_iter", self.switch_iter, minimum=1)
        option_bool("dual_bounds", self.dual_bounds)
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

CLARABEL_MAX_ITER = 500
"""Clarabel's iteration limit is ``min(max_iter, CLARABEL_MAX_ITER)`` (it needs 10-30)."""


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


_CLARABEL_STATUS = {
    "Solved": Status.OPTIMAL,
    "AlmostSolved": Status.INACCURATE,
    "PrimalInfeasible": Status.INFEASIBLE,
    "AlmostPrimalInfeasible": Status.INFEASIBLE,
    "MaxIterations": Status.MAX_ITER,
    "MaxTime": Status.TIME_LIMIT,
}


def clarabel_status(status: Any) -> Status:
    """Clarabel's status (its name, e.g. ``"Solved"``) in the package's vocabulary; a dual
    infeasibility (impossible for this bounded-below cost), a numerical error or a lack of
    progress is ``FAILED``."""
    return _CLARABEL_STATUS.get(str(status).split(".")[-1], Status.FAILED)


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
        The constant part of the augmented state, ``[target, 1]`` (``[r_des, r_dot_des, 1]``).
    rows
        Row ranges by block name (``"initial"``, ``"dynamics"``, each constraint's name, and
        ``"mpc"`` for the state-fixing rows of the MPC mode).
    steps
        The horizon's discrete steps.
    terminal
        ``n_z x n_z`` weight of each terminal cost term.
    q_map, const_map, dyn_map
        The data that depend on ``c``: ``q = q_map @ c`` (``(n_v, n_c)``), ``const = c'
        const_map c`` and the right-hand side of the dynamics rows ``dyn_map @ c``
        (``(n_x N, n_c)``), ``n_c = n_target + 1``.
    nodes
        For each path or terminal constraint with rows, the grid indices ``k`` of its rows
        (the row constrains ``x_k``, and ``u_k`` for ``k < N``).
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
    q_map: sp.csc_matrix | None = None
    const_map: NDArray | None = None
    dyn_map: NDArray | None = None
    nodes: dict[str, NDArray] = field(default_factory=dict)
    n_state: int = 3

    @property
    def n_x(self) -> int:
        """Number of state variables, ``n_state * (N + 1)``."""
        return self.n_state * (self.n_steps + 1)

    @property
    def n_target(self) -> int:
        """Entries of the impact target in :attr:`c`."""
        return self.c.size - 1

    def split(self, v: NDArray) -> tuple[NDArray, NDArray]:
        """Variables -> states ``(n_state, N+1)`` and inputs ``(N,)``."""
        return v[: self.n_x].reshape(self.n_steps + 1, self.n_state).T, v[self.n_x:]

    def objective(self, v: NDArray) -> float:
        """``1/2 v'Pv + q'v + const`` (with ``P`` stored upper triangular)."""
        Pv = self.P @ v + self.P.T @ v - self.P.diagonal() * v
        return float(0.5 * v @ Pv + self.q @ v + self.const)


_CFUN_CACHE: dict[tuple, tuple[list, object]] = {}


def _constraint_functions(problem: CycleProblem) -> list:
    """Affine coefficients of each constraint: ``expr = a(t) . [x; u] + e0(t)``, compiled once
    per statement (the cache keeps the expressions alive, so the ids in its key stay valid)."""
    key = (id(problem.symbols), tuple(id(c) for c in problem.constraints))
    hit = _CFUN_CACHE.get(key)
    if hit is not None:
        return hit[0]
    s = problem.symbols
    xu = ca.vertcat(s.x, s.u)
    out = []
    for c in problem.constraints:
        e = ca.SX(c.expr)
        J = ca.jacobian(e, xu)
        if ca.depends_on(J, xu):
            raise _NotAffine(c.name)
        e0 = ca.substitute(e, xu, ca.DM.zeros(xu.shape))
        out.append((c, ca.Function(f"aff_{c.name}", [s.t, s.T, s.target, s.p], [J, e0])))
    if len(_CFUN_CACHE) > 64:
        _CFUN_CACHE.clear()
    _CFUN_CACHE[key] = (out, (problem.symbols, problem.constraints))
    return out


class _NotAffine(Exception):
    pass


def _affine_rows(fn: ca.Function, t: NDArray, T: NDArray, target: NDArray, p: NDArray
                 ) -> tuple[NDArray, NDArray]:
    """Coefficients ``(n, n_x + 1)`` on ``[x; u]`` and offsets ``(n,)`` of a constraint at the
    times ``t`` of horizons ending at ``T`` with targets ``target`` (``(n_target, n)``), in one
    call."""
    n = t.size
    n_xu = fn.size1_out(0) * fn.size2_out(0)
    if n == 0:
        return np.zeros((0, n_xu)), np.zeros(0)
    F = fn.map(n) if n > 1 else fn
    Jm, e0m = F(t.reshape(1, n), np.broadcast_to(T, (n,)).reshape(1, n),
                np.asarray(target, float).reshape(fn.size1_in(2), n), np.repeat(p[:, None], n, 1))
    return np.array(Jm, float).reshape(n, n_xu), np.array(e0m, float).ravel()


def _path_nodes(problem: CycleProblem, con: Any, N: int, dt: float) -> NDArray:
    """Grid indices of a path constraint's window ``[start, T - end]`` in a horizon of ``N``
    steps, the impact instant ``x_N`` included when it lies in the window."""
    start = problem.constraint_start(con)
    t_all = dt * np.arange(N + 1)
    return np.flatnonzero((t_all >= start - 1e-12) & (t_all <= N * dt - con.end + 1e-12))


def _constraint_rows(problem: CycleProblem, con: Any, fn: ca.Function, N: int, dt: float,
                     c: NDArray, p: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """Grid indices, coefficients ``(n, n_x + 1)`` and offsets of a constraint's rows in a
    horizon."""
    T = N * dt
    nt = c.size - 1
    nx = problem.n_x
    if con.kind == "terminal":
        J, e0 = _affine_rows(fn, np.array([T]), np.array([T]), c[:nt, None], p)
        if abs(J[0, nx]) > 0:
            raise ProblemError(f"constraint {con.name!r}", "depends on u",
                               "a terminal constraint is a function of the impact state")
        return np.array([N]), J, e0
    ks = _path_nodes(problem, con, N, dt)
    Js, e0s = _affine_rows(fn, dt * ks, np.full(ks.size, T),
                           np.repeat(c[:nt, None], ks.size, 1), p)
    if ks.size and ks[-1] == N and Js[-1, nx] != 0:
        # u at the impact instant is u_{N-1}'s, already held at N-1
        ks, Js, e0s = ks[:-1], Js[:-1], e0s[:-1]
    return ks, Js, e0s


def _phases(grid: CycleGrid, N: int) -> NDArray:
    """The kind of each step of a horizon: 0 in the impact phase, then 1 (free)."""
    ph = np.ones(N, dtype=np.intp)
    ph[: min(grid.n_impact, N)] = 0
    return ph


def _step_arrays(grid: CycleGrid, N: int) -> tuple[NDArray, NDArray]:
    """Per-step ``A`` ``(N, n_z, n_z)`` and ``B`` ``(N, n_z)`` of a horizon (the impact phase,
    then free steps), by indexing the two discrete steps."""
    ph = _phases(grid, N)
    A = np.stack([grid.impact.A, grid.free.A])[ph]
    B = np.stack([grid.impact.B[:, 0], grid.free.B[:, 0]])[ph]
    return A, B


def build_cycle_qp(problem: CycleProblem, grid: CycleGrid, n_steps: int,
                   mpc_rows: bool = False, constraint_functions: list | None = None) -> CycleQP:
    """Assemble the QP of a horizon of ``n_steps`` grid steps in CSC form.

    The variables are ``v = [x_0 .. x_N, u_0 .. u_{N-1}]``; the rows are the initial state, the
    dynamics, the statement's constraints and (with ``mpc_rows``) the MPC's state rows.

    Parameters
    ----------
    problem, grid
        The statement and its discretization (:func:`ocbounce.numerics.discretize.cycle_grid`).
    n_steps
        Horizon ``N``; the impact time is ``N * dt``.
    mpc_rows
        Add identity rows on ``x_1 .. x_{N-1}`` (free by default) so that the MPC mode can fix
        a measured state by updating bounds.
    constraint_functions
        The compiled affine coefficients of the constraints (``_constraint_functions``), to
        build them once for a search over many horizons.
    """
    N = n_steps
    lay = augmented_layout(problem)
    c = np.r_[problem.target_at(N * grid.dt), 1.0]
    A_all, B_all = _step_arrays(grid, N)
    P, q_map, const_map = _qp_objective(grid, lay, N)
    rows = _QPRows(lay.n_x, N)
    rows.add_initial(problem.initial_state)
    dyn_map = rows.add_dynamics(A_all, B_all, lay, c)
    nodes = rows.add_constraints(problem, constraint_functions, grid.dt, c)
    if mpc_rows and N > 1:
        rows.add_mpc()
    A = sp.csc_matrix((np.concatenate(rows.Av), (np.concatenate(rows.Ar),
                                                 np.concatenate(rows.Ac))),
                      shape=(rows.n, rows.nV))
    return CycleQP(P=P, q=q_map @ c, A=A, l=np.concatenate(rows.lo), u=np.concatenate(rows.hi),
                   const=float(c @ const_map @ c), n_steps=N, c=c, rows=rows.blocks,
                   steps=grid.steps(N), terminal=grid.model.terminal, q_map=q_map,
                   const_map=const_map, dyn_map=dyn_map, nodes=nodes, n_state=lay.n_x)


def _qp_objective(grid: CycleGrid, lay: AugmentedLayout, N: int
                  ) -> tuple[sp.csc_matrix, sp.csc_matrix, NDArray]:
    """``P`` (upper triangular), ``q_map`` and ``const_map`` of a horizon: per step, the
    ``(x_t, u_t)`` block of the stage weight and its coupling to the constants ``c``.

    ``P`` is block diagonal (each step's ``(x_t, u_t)`` and the terminal ``x_N``; the inputs
    are the last ``N`` variables), so its CSC arrays are written directly: column by column,
    the upper triangle of each block in row order, zeros of the weights included (the same
    pattern for every statement of a plant)."""
    nx, nz = lay.n_x, lay.n_z
    nxu, nc = nx + 1, nz - nx
    XU = [*range(nx), nz]  # (x, u) in [z; u]
    C = list(range(nx, nz))  # (target, 1) in z
    nX = nx * (N + 1)
    nV = nX + N
    ph = _phases(grid, N)
    Wk = np.stack([grid.impact.W, grid.free.W])  # the two kinds of step
    Wf = grid.model.terminal_total
    tc, tr = np.triu_indices(nx)[::-1]  # upper triangle, by column then row
    order = np.lexsort((tr, tc))
    tr, tc = tr[order], tc[order]
    kx = nx * np.arange(N + 1)
    # x columns (steps 0..N-1, then the terminal x_N), then the u columns
    x_rows = (kx[:, None] + tr[None, :]).ravel()
    x_vals = np.r_[(2.0 * Wk[:, tr, tc])[ph].ravel(), 2.0 * Wf[tr, tc]]
    u_rows = np.empty((N, nxu), dtype=np.int64)
    u_rows[:, :nx] = kx[:N, None] + np.arange(nx)
    u_rows[:, nx] = nX + np.arange(N)
    u_vals = (2.0 * Wk[:, XU, nz])[ph]
    counts = np.r_[np.tile(np.arange(1, nx + 1), N + 1), np.full(N, nxu)]
    P = sp.csc_matrix((np.r_[x_vals, u_vals.ravel()], np.r_[x_rows, u_rows.ravel()],
                       np.r_[0, np.cumsum(counts)]), shape=(nV, nV))
    P.has_sorted_indices = True
    # q_map: every column holds the x rows (steps, then x_N) and the u rows, in row order
    Wxc = (2.0 * Wk[:, XU][:, :, C])[ph]  # (N, n_x + 1, n_c)
    q_cols = np.concatenate([Wxc[:, :nx].reshape(nx * N, nc), 2.0 * Wf[:nx, nx:],
                             Wxc[:, nx]])  # (n_v, n_c), rows in variable order
    q_map = sp.csc_matrix((q_cols.T.ravel(), np.tile(np.arange(nV), nc),
                           nV * np.arange(nc + 1)), shape=(nV, nc))
    q_map.has_sorted_indices = True
    n_imp = min(grid.n_impact, N)
    const_map = (n_imp * grid.impact.W[np.ix_(C, C)] + (N - n_imp) * grid.free.W[np.ix_(C, C)]
                 + Wf[nx:, nx:])
    return P, q_map, const_map


class _QPRows:
    """The constraint rows of a horizon's QP, block by block (triplets and bounds)."""

    def __init__(self, nx: int, N: int):
        self.nx, self.N = nx, N
        self.nX = nx * (N + 1)
        self.nV = self.nX + N
        self.Ar: list[NDArray] = []
        self.Ac: list[NDArray] = []
        self.Av: list[NDArray] = []
        self.lo: list[NDArray] = []
        self.hi: list[NDArray] = []
        self.blocks: dict[str, tuple[int, int]] = {}
        self.n = 0

    def add_initial(self, x0: NDArray) -> None:
        """``x_0 = x0``."""
        nx = self.nx
        self.Ar.append(np.arange(nx))
        self.Ac.append(np.arange(nx))
        self.Av.append(np.ones(nx))
        self.lo.append(x0)
        self.hi.append(x0)
        self.blocks["initial"] = (0, nx)
        self.n = nx

    def add_dynamics(self, A_all: NDArray, B_all: NDArray, lay: AugmentedLayout,
                     c: NDArray) -> NDArray:
        """``x_{t+1} - A_t x_t - B_t u_t = A_t[:, c] c`` for every step; returns ``dyn_map``."""
        nx, N, nX = self.nx, self.N, self.nX
        dyn_map = A_all[:, :nx, nx:].reshape(nx * N, lay.n_z - nx)
        b_t = dyn_map @ c
        r0 = self.n + nx * np.arange(N)  # first row of each step's block
        # x_{t+1}
        self.Ar.append((r0[:, None] + np.arange(nx)).ravel())
        self.Ac.append((nx * (np.arange(N) + 1)[:, None] + np.arange(nx)).ravel())
        self.Av.append(np.ones(nx * N))
        # -A_t x_t
        rr = (r0[:, None, None] + np.arange(nx)[None, :, None]).repeat(nx, axis=2)
        cc = (nx * np.arange(N)[:, None, None] + np.arange(nx)[None, None, :]).repeat(nx, axis=1)
        self.Ar.append(rr.ravel())
        self.Ac.append(cc.ravel())
        self.Av.append(-A_all[:, :nx, :nx].ravel())
        # -B_t u_t
        self.Ar.append((r0[:, None] + np.arange(nx)).ravel())
        self.Ac.append(np.repeat(nX + np.arange(N), nx))
        self.Av.append(-B_all[:, :nx].ravel())
        self.lo.append(b_t)
        self.hi.append(b_t)
        self.blocks["dynamics"] = (self.n, self.n + nx * N)
        self.n += nx * N
        return dyn_map

    def add_constraints(self, problem: CycleProblem, constraint_functions: list | None,
                        dt: float, c: NDArray) -> dict[str, NDArray]:
        """The statement's constraints, each a block; returns the grid nodes of each."""
        nx, N, nX = self.nx, self.N, self.nX
        nodes: dict[str, NDArray] = {}
        if constraint_functions is None:
            constraint_functions = _constraint_functions(problem)
        p = problem.p
        for con, fn in constraint_functions:
            ks, Js, e0s = _constraint_rows(problem, con, fn, N, dt, c, p)
            if ks.size == 0:
                continue
            n = ks.size
            rws = self.n + np.arange(n)
            for j in range(nx + 1):
                nz = Js[:, j] != 0
                if not np.any(nz):
                    continue
                self.Ar.append(rws[nz])
                self.Ac.append(nx * ks[nz] + j if j < nx else nX + ks[nz])
                self.Av.append(Js[nz, j])
            self.lo.append(con.lower - e0s)
            self.hi.append(con.upper - e0s)
            self.blocks[con.name] = (self.n, self.n + n)
            nodes[con.name] = ks
            self.n += n
        return nodes

    def add_mpc(self) -> None:
        """Identity rows on ``x_1 .. x_{N-1}``, free until the MPC fixes a measured state."""
        nx, N = self.nx, self.N
        k = np.arange(1, N)
        self.Ar.append((self.n + nx * (k - 1)[:, None] + np.arange(nx)).ravel())
        self.Ac.append((nx * k[:, None] + np.arange(nx)).ravel())
        self.Av.append(np.ones(nx * (N - 1)))
        self.lo.append(np.full(nx * (N - 1), -np.inf))
        self.hi.append(np.full(nx * (N - 1), np.inf))
        self.blocks["mpc"] = (self.n, self.n + nx * (N - 1))
        self.n += nx * (N - 1)


def _qp_terms(qp: CycleQP, v: NDArray) -> dict[str, float]:
    """The cost terms of a QP solution on the stable, factored form (see
    :func:`ocbounce.numerics.discretize.trajectory_cost_terms`); their sum is what the free-time
    search
    compares, and the solution reports them."""
    X, U = qp.split(v)
    z = np.hstack([X.T, np.repeat(qp.c[None, :], X.shape[1], axis=0)])
    return trajectory_cost_terms(qp.steps, z, U, qp.terminal)


@dataclass(frozen=True)
class _Sweep:
    """The unconstrained free-phase Riccati sweep shared by every horizon of a search."""

    S_free: NDArray
    L_free: NDArray


def _unconstrained_costs(problem: CycleProblem, grid: CycleGrid, Ns: NDArray
                         ) -> tuple[NDArray, _Sweep]:
    """The optimal cost of every horizon without the constraints (one Riccati sweep, on the
    stable cost of :func:`ocbounce.numerics.riccati.horizon_costs`): a lower bound of each QP."""
    S_free, L_free = backward_sweep(grid.free, grid.model.terminal_total,
                                    int(Ns[-1]) - grid.n_impact + 1)
    hc = horizon_costs(grid.impact, grid.free, grid.n_impact, S_free, L_free, Ns,
                       augmented_initial_state(problem, Ns * grid.dt),
                       grid.model.terminal_total, evaluate_all=False)
    # where the forms were not trusted, only candidates were evaluated; the others' forms are
    # upper-bounded by their own error, so use form - error as a safe lower bound there
    return np.where(hc.evaluated, hc.cost, hc.form - hc.form_error), _Sweep(S_free, L_free)


def _unit_lower_band(blocks: NDArray, nx: int) -> NDArray:
    """LAPACK lower band storage (``2 nx`` rows) of the unit lower block-bidiagonal matrix with
    identity diagonal blocks and ``-blocks[k]`` below the diagonal block ``k + 1`` (order
    ``nx (N + 1)`` for ``N`` blocks): entry ``(r, c)`` at ``[r - c, c]``."""
    N = blocks.shape[0]
    ab = np.zeros((2 * nx, nx * (N + 1)))
    ab[0] = 1.0
    for i in range(nx):  # row nx (k + 1) + i, column nx k + j: offset nx + i - j
        for j in range(nx):
            ab[nx + i - j, j: nx * N: nx] = -blocks[:, i, j]
    return ab


def _unit_lower_solve(ab: NDArray, b: NDArray, transpose: bool = False) -> NDArray:
    """``L x = b`` (or ``L' x = b``) for the unit lower band matrix ``ab`` of
    :func:`_unit_lower_band` (LAPACK ``dtbtrs``)."""
    from scipy.linalg.lapack import dtbtrs

    x, info = dtbtrs(ab, b[:, None], uplo="L", trans="T" if transpose else "N", diag="U")
    if info != 0:  # pragma: no cover - a unit diagonal is never singular
        raise RiccatiBreakdown(f"the triangular solve failed (LAPACK info {info})")
    return x[:, 0]


EXACT_START_ITER = 25
"""ADMM iterations in which OSQP must confirm the Riccati start of a QP without constraint rows
(it takes 1 on the paper's cycles); past them the QP is solved from the usual start."""


def riccati_start(grid: CycleGrid, sweep: _Sweep, qp: CycleQP) -> tuple[NDArray, NDArray]:
    r"""The exact optimum of a horizon's QP without the statement's constraints, primal and
    dual, from the Riccati gains: a start from which OSQP confirms the unconstrained optimum
    in one iteration.

    The primal is the optimal closed loop :math:`u_k = -L_k z_k`, :math:`z = [x; c]`, of the
    sweep (impact-phase gains of this horizon, then the free-phase gains by steps remaining):
    :math:`x_{k+1} - (A_k - B_k L_k)_{xx} x_k = (A_k - B_k L_k)_{xc}\,c`, a unit lower
    block-bidiagonal system solved by one banded triangular solve. The dual is the one that
    makes the Lagrangian stationary in the states (OSQP's convention,
    :math:`P v + q + A^\top y = 0`): on the state columns the initial-state and dynamics rows
    form the same kind of unit triangular matrix :math:`A_X`, so
    :math:`A_X^\top y = -(P v + q)_X` is one banded triangular solve
    (the costates, :math:`y_k = -\partial V_{k+1} / \partial x_{k+1}`); the inputs'
    stationarity then holds by the optimality of the gains. The constraint rows get zero
    multipliers.

    Parameters
    ----------
    grid
        The deterministic grid of the search.
    sweep
        A free-phase sweep with at least ``N - n_impact`` steps.
    qp
        The horizon's QP (:func:`build_cycle_qp`).

    Returns
    -------
    (v, y)
        Variables and multipliers of the *unscaled* QP (multiply ``y`` by the objective scale
        for OSQP's scaled problem).

    Raises
    ------
    RiccatiBreakdown
        If a curvature of the impact phase is not positive.
    """
    N, nx, c = qp.n_steps, qp.n_state, qp.c
    n_imp = min(grid.n_impact, N)
    nz = nx + c.size
    G = np.empty((N, nz))
    if n_imp:
        _, L_imp = impact_phase(sweep.S_free[[N - n_imp]], grid.impact, n_imp)
        G[:n_imp] = L_imp[:, 0]
    # free step k has N - k steps remaining: gain L_free[N - k - 1]
    G[n_imp:] = sweep.L_free[N - n_imp - 1::-1, 0] if N > n_imp else G[n_imp:]
    A_all, B_all = _step_arrays(grid, N)
    Bx = B_all[:, :nx]
    Acl = A_all[:, :nx, :] - Bx[:, :, None] * G[:, None, :]  # (N, nx, nz): rows of x_{k+1}
    rhs = np.r_[qp.l[:nx], np.einsum("kij,j->ki", Acl[:, :, nx:], c).ravel()]
    X = _unit_lower_solve(_unit_lower_band(Acl[:, :, :nx], nx), rhs).reshape(N + 1, nx)
    U = -(np.einsum("ki,ki->k", G[:, :nx], X[:N]) + G[:, nx:] @ c)
    v = np.r_[X.ravel(), U]
    g = qp.P @ v + qp.P.T @ v - qp.P.diagonal() * v + qp.q
    nX = nx * (N + 1)
    y = np.zeros(qp.l.size)
    y[:nX] = _unit_lower_solve(_unit_lower_band(A_all[:, :nx, :nx], nx), -g[:nX],
                               transpose=True)
    return v, y


# --------------------------------------------------------------------------------------------
# Lagrangian dual bounds of many horizons at once
# --------------------------------------------------------------------------------------------


class LagrangianBounds:
    r"""Lower bounds of the constrained QPs of many horizons from one set of multipliers.

    For multipliers ``y`` of a horizon's constraint rows (OSQP's sign convention: ``y > 0`` on
    an upper bound, ``y < 0`` on a lower bound), the Lagrangian dual function

    .. math::
        g_N(y) = \min_{v:\ \text{dynamics, } x_0} f_N(v) + \sum_i y_i^+ (a_i^\top v - u_i)
                 + y_i^- (l_i - a_i^\top v) \;\le\; QP(N)

    is a lower bound of the constrained optimum of horizon ``N`` (weak duality), with equality
    at the multipliers of ``N``'s own solution (strong duality). The minimization is an LQ
    problem whose stage costs gain linear terms: in the augmented state (the constant 1 carries
    them) only the column of the 1 changes, so the quadratic part of the cost-to-go is the
    unconstrained sweep's and its affine part obeys a linear backward recursion, batched over
    the horizons. :math:`g_N` is then the Lagrangian of the minimizing trajectory, summed
    forward (non-negative stage costs through their factors, plus the linear terms), so it is
    not a difference of large quadratic forms.

    Parameters
    ----------
    problem, grid
        The statement and its (deterministic) grid.
    sweep
        The free-phase sweep of :func:`_unconstrained_costs`.
    constraint_functions
        The statement's compiled constraint coefficients.
    """

    def __init__(self, problem: CycleProblem, grid: CycleGrid, sweep: _Sweep,
                 constraint_functions: list):
        self.problem, self.grid, self.cfuns = problem, grid, constraint_functions
        self.n_imp = grid.n_impact
        lay = self.layout = augmented_layout(problem)
        one, nz = lay.one, lay.n_z  # the constant 1 in z; u in [z; u]
        fr = grid.free
        self.S_free = sweep.S_free
        # (J, n_z - 1): gain on (x, target) with j + 1 steps remaining
        self.L1 = sweep.L_free[:, 0, :one]
        self.A11, self.a, self.B5 = fr.A[:one, :one], fr.A[:one, one], fr.B[:one, 0]
        S11 = sweep.S_free[:-1, :one, :one]  # S_{t+1} with j steps remaining after step t
        self.Sa = S11 @ self.a  # (J, n_z - 1)
        self.aSa = self.Sa @ self.a  # (J,)
        self.H = fr.W[nz, nz] + np.einsum("i,jik,k->j", self.B5, S11, self.B5)
        self.M = self.A11[None] - self.B5[None, :, None] * self.L1[:, None, :]
        self.F_imp = psd_factor(grid.impact.W)
        self.F_free = psd_factor(fr.W)
        self.F_term = psd_factor(grid.model.terminal_total)

    def map_multipliers(self, qp: CycleQP, y: NDArray, Ns: NDArray
                        ) -> list[tuple[NDArray, NDArray, NDArray, NDArray, NDArray]]:
        """The events ``(batch, k, y, coefficients, constants)`` of the multipliers of ``qp``
        carried to the horizons ``Ns``, one list per alignment of a path constraint's rows:
        at the same grid times; at the same times before the impact; and each row by the
        nearer end of its window (rows nearer the start at the same time, the others at the
        same time before the impact). Any alignment gives a valid bound; when no multiplier
        lies in the middle half of its window, the last one alone is used."""
        dt, p = self.grid.dt, self.problem.p
        M = qp.n_steps
        nN = Ns.size
        out = []
        seen: set[bytes] = set()
        middle = False
        for con, _ in self.cfuns:
            if con.kind == "terminal" or con.name not in qp.rows:
                continue
            a, b = qp.rows[con.name]
            yc = np.abs(y[a:b])
            nodes = qp.nodes[con.name]
            if yc.size and yc.max() > 0:
                k_act = nodes[yc > 1e-9 * yc.max()]
                w0, w1 = nodes[0], nodes[-1]
                middle |= bool(np.any((k_act > w0 + (w1 - w0) / 4)
                                      & (k_act < w1 - (w1 - w0) / 4)))
        for align in ("time", "end", "nearer") if middle else ("nearer",):
            bs, ks, ys, Js, cst = [], [], [], [], []
            for con, fn in self.cfuns:
                if con.name not in qp.rows:
                    continue
                a, b = qp.rows[con.name]
                yc = np.asarray(y[a:b], float)
                if not math.isfinite(con.upper):
                    yc = np.minimum(yc, 0.0)
                if not math.isfinite(con.lower):
                    yc = np.maximum(yc, 0.0)
                big = np.abs(yc).max() if yc.size else 0.0
                sel = np.flatnonzero(np.abs(yc) > 1e-9 * big) if big > 0 else np.zeros(0, int)
                if sel.size == 0:
                    continue
                kM = qp.nodes[con.name][sel]
                if con.kind == "terminal":
                    kk = np.repeat(Ns[:, None], sel.size, 1)
                else:
                    nodes = qp.nodes[con.name]
                    if align == "time":
                        late = np.zeros(sel.size, dtype=bool)
                    elif align == "end":
                        late = np.ones(sel.size, dtype=bool)
                    else:
                        late = kM - nodes[0] > nodes[-1] - kM
                    kk = kM[None, :] + np.where(late[None, :], (Ns - M)[:, None], 0)
                bb = np.repeat(np.arange(nN)[:, None], sel.size, 1)
                yy = np.broadcast_to(yc[sel][None, :], (nN, sel.size))
                if con.kind != "terminal":
                    start = self.problem.constraint_start(con)
                    t = dt * kk
                    inside = ((t >= start - 1e-12) & (t <= (Ns * dt)[:, None] - con.end + 1e-12)
                              & (kk >= 0) & (kk <= Ns[:, None]))
                else:
                    inside = np.ones_like(kk, dtype=bool)
                bb, kk, yy = bb[inside], kk[inside], yy[inside]
                if bb.size == 0:
                    continue
                T = Ns[bb] * dt
                J, e0 = _affine_rows(fn, dt * kk, T, self.problem.target_at(T).reshape(
                    self.layout.n_target, -1), p)
                # no row at N with an input term
                ok = ~((kk == Ns[bb]) & (J[:, self.layout.n_x] != 0))
                bb, kk, yy, J, e0 = bb[ok], kk[ok], yy[ok], J[ok], e0[ok]
                yp, ym = np.maximum(yy, 0.0), np.maximum(-yy, 0.0)
                up = np.where(yp > 0, con.upper - e0, 0.0)
                lw = np.where(ym > 0, con.lower - e0, 0.0)
                bs.append(bb)
                ks.append(kk)
                ys.append(yy)
                Js.append(J)
                cst.append(-(yp * up) + ym * lw)
            if bs:
                ev = (np.concatenate(bs), np.concatenate(ks), np.concatenate(ys),
                      np.concatenate(Js), np.concatenate(cst))
                key = ev[0].tobytes() + ev[1].tobytes()
                if key not in seen:  # an alignment that coincides with an earlier one
                    seen.add(key)
                    out.append(ev)
        return out

    def bounds(self, qp: CycleQP, y: NDArray, Ns: NDArray) -> NDArray:
        """``max`` over the alignments of :math:`g_N(y)` for each horizon of ``Ns`` (sorted);
        ``-inf`` where no multiplier reaches a horizon (no information)."""
        Ns = np.asarray(Ns, dtype=int)
        if y is None or not np.all(np.isfinite(y)):
            return np.full(Ns.size, -np.inf)
        maps = self.map_multipliers(qp, y, Ns)
        if not maps:
            return np.full(Ns.size, -np.inf)
        m = len(maps)
        # one batch: entry m * b + j is horizon b under alignment j (still sorted by N)
        ev = [np.concatenate(x) for x in zip(*[(m * bb + j, kk, yy[:, None] * J, cst)
                                               for j, (bb, kk, yy, J, cst) in enumerate(maps)],
                                             strict=True)]
        g = self.dual_values(np.repeat(Ns, m), *ev)
        reached = np.zeros(m * Ns.size, dtype=bool)
        reached[ev[0]] = True
        return np.where(reached, g, -np.inf).reshape(Ns.size, m).max(axis=1)

    def dual_values(self, Ns: NDArray, ev_b: NDArray, ev_k: NDArray, ev_h: NDArray,
                    ev_c: NDArray) -> NDArray:
        r"""The dual function of each horizon ``Ns[b]`` (sorted ascending) with the linear
        terms ``ev_h[e] . [x_k; u_k]`` at ``k = ev_k[e]`` of horizon ``ev_b[e]`` and the
        constants ``ev_c``.

        Both passes run over the free steps by steps remaining ``r`` (``k = N - r - 1``), so
        that every horizon still in its free phase uses the same gains and matrices at the
        same iteration; the impact phase (the first ``n_impact`` steps) is batched with per-
        horizon matrices.
        """
        n_imp, dt = self.n_imp, self.grid.dt
        nx, one, nz = self.layout.n_x, self.layout.one, self.layout.n_z
        nb = Ns.size
        R_max = int(Ns.max()) - n_imp
        Wf = self.grid.model.terminal_total
        fr, im = self.grid.free, self.grid.impact
        r_ev = Ns[ev_b] - ev_k - 1  # steps remaining after the event's step, -1 at k = N
        fin = np.flatnonzero(r_ev < 0)  # rows on the impact state x_N
        free_ev = np.flatnonzero((r_ev >= 0) & (ev_k >= n_imp))
        order = free_ev[np.argsort(r_ev[free_ev], kind="stable")]
        r_sorted = r_ev[order]
        starts = np.searchsorted(Ns, np.arange(R_max) + n_imp, side="right")  # active suffix

        def events(r: int) -> NDArray:
            e0, e1 = np.searchsorted(r_sorted, [r, r + 1])
            return order[e0:e1]

        # ---- backward: affine part s = S[:one, one], sigma = S[one, one] of the cost-to-go,
        # (n_z - 1, nb)
        s = np.repeat(Wf[:one, one][:, None], nb, axis=1)
        sig = np.full(nb, Wf[one, one])
        np.add.at(s[:nx].T, ev_b[fin], 0.5 * ev_h[fin, :nx])
        l5 = np.zeros((R_max, nb))  # affine gain on the 1 at steps remaining r, horizon b
        q_base, q55, n5_base = fr.W[:one, one], fr.W[one, one], fr.W[one, nz]
        a = self.a
        for r in range(R_max):
            i0 = int(starts[r])
            if i0 >= nb:
                break
            ss = s[:, i0:]
            n5 = np.full(nb - i0, n5_base)
            ev = events(r)
            s_add = None
            if ev.size:
                np.add.at(n5, ev_b[ev] - i0, 0.5 * ev_h[ev, nx])
                s_add = np.zeros((nb - i0, nx))
                np.add.at(s_add, ev_b[ev] - i0, 0.5 * ev_h[ev, :nx])
            w = ss + self.Sa[r][:, None]
            lr = (self.B5 @ w + n5) / self.H[r]
            l5[r, i0:] = lr
            sig[i0:] += q55 + self.aSa[r] + 2.0 * (a @ ss) - self.H[r] * lr ** 2
            s_new = self.M[r].T @ w - self.L1[r][:, None] * n5 + q_base[:, None]
            if s_add is not None:
                s_new[:nx] += s_add.T
            s[:, i0:] = s_new
        # ---- impact phase: full steps per horizon (their quadratic part depends on N)
        L_imp = np.zeros((max(n_imp, 1), nb, nz))
        imp_ev = np.flatnonzero((ev_k < n_imp) & (r_ev >= 0))
        if n_imp:
            S = self.S_free[Ns - n_imp].copy()
            S[:, :one, one] = s.T
            S[:, one, :one] = s.T
            S[:, one, one] = sig
            A, B = im.A, im.B
            for k in range(n_imp - 1, -1, -1):
                W = np.broadcast_to(im.W, (nb, nz + 1, nz + 1)).copy()
                ev = imp_ev[ev_k[imp_ev] == k]
                for j, col in (*((i, i) for i in range(nx)), (nx, nz)):
                    np.add.at(W[:, col, one], ev_b[ev], 0.5 * ev_h[ev, j])
                    np.add.at(W[:, one, col], ev_b[ev], 0.5 * ev_h[ev, j])
                SA = S @ A
                SB = (S @ B)[:, :, 0]
                H = W[:, nz, nz] + SB @ B[:, 0]
                G = B[:, 0] @ SA + W[:, :nz, nz]
                L = G / H[:, None]
                S = W[:, :nz, :nz] + np.swapaxes(SA, 1, 2) @ A - G[:, :, None] * L[:, None, :]
                S = 0.5 * (S + np.swapaxes(S, 1, 2))
                L_imp[k] = L
        # ---- forward: the minimizing trajectory, its cost and the linear terms, (n_z, nb)
        z = augmented_initial_state(self.problem, Ns * dt).T.copy()
        cost = np.zeros(nb)
        lag = np.zeros(nb)
        Fi, Ff = self.F_imp, self.F_free
        for k in range(n_imp):
            u = -np.einsum("bi,ib->b", L_imp[k], z)
            cost += np.sum((Fi[:, :nz] @ z + Fi[:, nz:] * u) ** 2, axis=0)
            ev = imp_ev[ev_k[imp_ev] == k]
            if ev.size:
                xu = np.vstack([z[:nx], u])[:, ev_b[ev]]
                np.add.at(lag, ev_b[ev], np.einsum("ei,ie->e", ev_h[ev], xu))
            z = im.A @ z + im.B * u
        A6, B6 = fr.A, fr.B
        for r in range(R_max - 1, -1, -1):
            i0 = int(starts[r])
            if i0 >= nb:
                continue
            zz = z[:, i0:]
            u = -(self.L1[r] @ zz[:one] + l5[r, i0:])
            cost[i0:] += np.sum((Ff[:, :nz] @ zz + Ff[:, nz:] * u) ** 2, axis=0)
            ev = events(r)
            if ev.size:
                pos = ev_b[ev] - i0
                xu = np.vstack([zz[:nx, pos], u[pos]])
                np.add.at(lag, ev_b[ev], np.einsum("ei,ie->e", ev_h[ev], xu))
            z[:, i0:] = A6 @ zz + B6 * u
        cost += np.sum((self.F_term @ z) ** 2, axis=0)
        # impact-instant rows (k = N): linear terms on the final state
        if fin.size:
            np.add.at(lag, ev_b[fin], np.einsum("ei,ie->e", ev_h[fin, :nx],
                                                z[:nx, ev_b[fin]]))
        out = cost + lag + np.bincount(ev_b, weights=ev_c, minlength=nb)
        return np.where(np.isfinite(out), out, -np.inf)


def _pad(v: NDArray, N_old: int, N_new: int, nx: int) -> NDArray:
    """A warm start for a horizon of ``N_new`` steps from a solution of ``N_old`` steps
    (``nx`` states per step)."""
    X = v[: nx * (N_old + 1)].reshape(N_old + 1, nx)
    U = v[nx * (N_old + 1):]
    if N_new >= N_old:
        X = np.vstack([X, np.repeat(X[-1:], N_new - N_old, axis=0)])
        U = np.r_[U, np.repeat(U[-1:], N_new - N_old)]
    else:
        X, U = X[: N_new + 1], U[:N_new]
    return np.r_[X.ravel(), U]


@dataclass
class _Solved:
    qp: CycleQP
    x: NDArray
    y: NDArray | None
    status: Status
    message: str
    iterations: int
    objective: float
    time: float
    solver: str = "osqp"
    terms: dict[str, float] | None = None  # the cost terms of x (_qp_terms), when computed


_FOUND: dict[str, str] = {}
"""What :func:`_clarabel_available` and :func:`_new_osqp` found once (a failed look-up is
repeated: a package may be installed later)."""


def _clarabel_available() -> bool:
    if "clarabel" in _FOUND:
        return True
    import importlib.util

    if importlib.util.find_spec("clarabel") is None:
        return False
    _FOUND["clarabel"] = "clarabel"
    return True


def _new_osqp() -> Any:
    """An ``osqp.OSQP`` object with OSQP's default linear-algebra backend, looked up once per
    process (OSQP's own look-up tries to import its GPU and MKL backends on every call)."""
    import osqp

    if "osqp_algebra" not in _FOUND:
        _FOUND["osqp_algebra"] = osqp.default_algebra()
    return osqp.OSQP(algebra=_FOUND["osqp_algebra"])


@register_backend
class OSQPBackend(Backend):
    """The cycle as a sparse QP (OSQP 1.x, Clarabel for the hard ones): constraints, free-time
    search, MPC."""

    name = "osqp"
    requires = ("osqp", "scipy")
    Options = OSQPOptions
    description = "sparse QP on the lqg grid (OSQP): bounds, no early contact, MPC"
    capabilities = Capabilities(
        noise=NoiseHandling.IGNORABLE, ignore_noise_option="ignore_noise",
        constraints=frozenset({"path", "terminal"}), fixed_impact_time="impact_time",
        controller=True, grid_exact=True, grid_step_option="dt", interpolant="zoh",
        compare_options={"cost_discretization": "exact"})

    def unsupported_reason(self, problem: CycleProblem, options: Any = None) -> str | None:
        from ocbounce.numerics.discretize import linear_quadratic

        o = options if isinstance(options, OSQPOptions) else OSQPOptions()
        try:
            linear_quadratic(problem)
            _constraint_functions(problem)
        except UnsupportedProblem as e:
            return str(e)
        except _NotAffine as e:
            return (f"constraint {e.args[0]!r} is not affine in the racket state and input; "
                    "use the collocation backend for non-linear constraints")
        if o.qp_solver == "clarabel" and not _clarabel_available():
            return "qp_solver='clarabel' needs the clarabel package (pip install clarabel)"
        return None

    def controller(self, problem: CycleProblem, options: Any = None,
                   **kwargs: Any) -> OSQPController:
        """A closed-loop controller: free-time QP plan, then shrinking-horizon MPC."""
        o = make_options(OSQPOptions, options, kwargs)
        reason = self.refusal(problem, o)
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
        # here): 1.4x fewer iterations on the QP at T* with an active clearance constraint at
        # g1 and g4 (see the module docstring).
        st = dict(eps_abs=o.eps_abs, eps_rel=o.eps_rel, max_iter=o.max_iter,
                  polishing=o.polishing, verbose=False, check_termination=5,
                  eps_dual_inf=1e-15, adaptive_rho_interval=25)
        st.update(dict(o.settings))
        return scale, st

    def _solve_qp(self, qp: CycleQP, o: OSQPOptions, warm: NDArray | None = None,
                  time_limit: float | None = None, max_iter: int | None = None,
                  warm_y: NDArray | None = None, exact_start: bool = False) -> _Solved:
        """One QP with OSQP (``max_iter`` overrides the option's limit).

        ``warm`` and ``warm_y`` are a primal and dual start (``warm_y`` for the unscaled QP,
        OSQP's sign convention). With ``exact_start`` (the start is the QP's optimum:
        :func:`riccati_start` of a QP without constraint rows) termination is checked every
        iteration and the problem is not equilibrated, unless ``settings`` says otherwise, so
        that OSQP checks the start's residuals after its first iteration and stops.
        """

        scale, st = self.settings(o, qp)
        if time_limit is not None:
            st["time_limit"] = max(float(time_limit), 1e-3)
        if max_iter is not None:
            st["max_iter"] = int(max_iter)
        if exact_start:
            # confirm the start at once; OSQP's equilibration (scaling) only speeds up
            # iterations, which a confirmed start does not need (setup 2 ms faster at g1)
            for k, val in (("check_termination", 1), ("scaling", 0)):
                if k not in o.settings:
                    st[k] = val
        t0 = _time.perf_counter()
        m = _new_osqp()
        m.setup(qp.P * scale, qp.q * scale, qp.A, qp.l, qp.u, **st)
        if warm is not None:
            m.warm_start(x=warm, y=None if warm_y is None else warm_y * scale)
        res = m.solve(raise_error=False)
        elapsed = _time.perf_counter() - t0
        status = osqp_status(res.info.status_val, res.info.status)
        x = np.array(res.x, float) if status.success else np.full(qp.q.size, np.nan)
        y = np.array(res.y, float) / scale if status.success else None
        terms = _qp_terms(qp, x) if status.success else None
        obj = float(sum(terms.values())) if terms is not None else float("nan")
        return _Solved(qp, x, y, status, f"OSQP: {res.info.status} after {res.info.iter} "
                       "iterations", int(res.info.iter), obj, elapsed, "osqp", terms)

    def _solve_qp_clarabel(self, qp: CycleQP, o: OSQPOptions,
                           time_limit: float | None = None) -> _Solved:
        """One QP with Clarabel: ``l = u`` rows as a zero cone, finite one-sided bounds as a
        non-negative cone; its multipliers returned in OSQP's convention."""
        import clarabel

        scale = self.settings(o, qp)[0]
        t0 = _time.perf_counter()
        eq = qp.l == qp.u
        iu = np.flatnonzero(~eq & np.isfinite(qp.u))
        il = np.flatnonzero(~eq & np.isfinite(qp.l))
        ie = np.flatnonzero(eq)
        Ar = qp.A.tocsr()
        A = sp.vstack([Ar[ie], Ar[iu], -Ar[il]], format="csc")
        b = np.r_[qp.l[ie], qp.u[iu], -qp.l[il]]
        cones = [clarabel.ZeroConeT(ie.size)]
        if iu.size + il.size:
            cones.append(clarabel.NonnegativeConeT(iu.size + il.size))
        st = clarabel.DefaultSettings()
        st.verbose = False
        st.tol_gap_abs, st.tol_gap_rel, st.tol_feas = o.eps_abs, o.eps_rel, o.eps_abs
        st.max_iter = min(o.max_iter, CLARABEL_MAX_ITER)
        if time_limit is not None:
            st.time_limit = max(float(time_limit), 1e-3)
        res = clarabel.DefaultSolver((qp.P * scale).tocsc(), qp.q * scale, A, b, cones,
                                     st).solve()
        elapsed = _time.perf_counter() - t0
        status = clarabel_status(res.status)
        if status.success:
            x = np.array(res.x, float)
            z = np.array(res.z, float) / scale
            y = np.zeros(qp.l.size)
            y[ie] = z[: ie.size]
            np.add.at(y, iu, z[ie.size: ie.size + iu.size])
            np.add.at(y, il, -z[ie.size + iu.size:])
            terms = _qp_terms(qp, x)
            obj = float(sum(terms.values()))
        else:
            x, y, obj, terms = np.full(qp.q.size, np.nan), None, float("nan"), None
        words = re.sub(r"(?<!^)([A-Z])", r" \1", str(res.status).split(".")[-1]).lower()
        return _Solved(qp, x, y, status, f"Clarabel: {words} after {res.iterations} "
                       "iterations", int(res.iterations), obj, elapsed, "clarabel", terms)

    def _solve(self, problem: CycleProblem, o: OSQPOptions, warm_start: Any) -> CycleSolution:
        t0 = _time.perf_counter()
        deadline = t0 + o.max_time
        grid = cycle_grid(problem, o.dt, cost=o.cost_discretization, include_noise=False)
        lo, hi = problem.admissible_impact_times()
        fixed = o.impact_time is not None
        Ns = self._horizons(problem, o, grid, lo, hi)
        setup = _time.perf_counter() - t0
        t1 = _time.perf_counter()
        search = _Search(self, problem, grid, o, Ns, deadline, warm_start)
        search.run_search()
        results = search.results
        evaluated = np.array(sorted(results), dtype=int)
        curve = np.array([results[N].objective if results[N].status.success else np.nan
                          for N in evaluated])
        feasible = [N for N in evaluated if results[N].status.success]
        solve = _time.perf_counter() - t1
        if not feasible:
            return self._no_feasible_horizon(problem, o, search, evaluated, grid.dt, curve,
                                             setup, solve)
        N_best = int(min(feasible, key=lambda N: results[N].objective))
        r = results[N_best]
        on_bound = not fixed and N_best in (int(Ns[0]), int(Ns[-1]))
        status, msg = self._verdict(o, search, r, Ns, N_best * grid.dt, lo, hi, on_bound)
        extras = {
            "impact_times": evaluated * grid.dt,
            "cost_curve": curve,
            "n_qp": len(results),
            "total_iterations": int(sum(x.iterations for x in results.values())),
            "qp_solvers": {s: sum(1 for x in results.values() if x.solver == s)
                           for s in ("osqp", "clarabel")},
            "bound_updates": search.bound_updates,
            "bound_time": search.bound_time,
            "admissible_impact_times": (lo, hi),
            "certified": search.certified,
            "lower_bound_curve": (Ns * grid.dt, search.lb) if search.lb is not None else None,
        }
        T_best = N_best * grid.dt
        return _grid_solution(self.name, problem, grid, r, status, msg, setup, solve, extras,
                              on_bound=on_bound, impact_time_range=None if not fixed else
                              (T_best, T_best), search_range=(lo, hi))

    @staticmethod
    def _horizons(problem: CycleProblem, o: OSQPOptions, grid: CycleGrid, lo: float,
                  hi: float) -> NDArray:
        """The grid horizons to search: the fixed impact time's, or the admissible range's."""
        dt, n_imp = grid.dt, grid.n_impact
        if o.impact_time is not None:
            N = fixed_grid_horizon(problem, o.impact_time, dt, n_imp)
            return grid_horizons(problem, dt, n_imp, N * dt, N * dt)
        return grid_horizons(problem, dt, n_imp, lo, hi)

    def _no_feasible_horizon(self, problem: CycleProblem, o: OSQPOptions, search: _Search,
                             evaluated: NDArray, dt: float, curve: NDArray, setup: float,
                             solve: float) -> CycleSolution:
        """The failure when no horizon was solved: timed out, or the first QP's status."""
        impact_times = evaluated * dt
        if not evaluated.size:
            return self._no_solution(problem, Status.TIME_LIMIT, "no horizon was solved "
                                     f"within max_time={o.max_time:g} s", setup, solve,
                                     impact_times, curve)
        r0 = search.results[int(evaluated[0])]
        status = r0.status if r0.status is not Status.OPTIMAL else Status.FAILED
        if search.timed_out:
            status = Status.TIME_LIMIT
        return self._no_solution(problem, status, f"no horizon was solved; {r0.message}",
                                 setup, solve, impact_times, curve)

    @staticmethod
    def _verdict(o: OSQPOptions, search: _Search, r: _Solved, Ns: NDArray, T_best: float,
                 lo: float, hi: float, on_bound: bool) -> tuple[Status, str]:
        """The status and message of the best horizon: on a bound, timed out, certified
        global or not."""
        msg = r.message + (on_bound_note(lo, hi) if on_bound else "")
        status = r.status
        if search.timed_out:
            status = Status.TIME_LIMIT
            msg += (f"; the search stopped at max_time={o.max_time:g} s after "
                    f"{len(search.results)} QPs (best so far T = {T_best:.6g} s)")
        elif len(Ns) > 1 and search.certified:
            msg += (f"; T* global over the {len(Ns)} grid horizons"
                    + (" (every other horizon's lower bound is higher)"
                       if search.kind == "bound" else ""))
        elif len(Ns) > 1:
            msg += "; T* not certified global" + (
                f" ({search.why_not})" if search.why_not else " (coarse-to-fine search)")
        return status, msg

    def check_tolerances(self, options: Any) -> CheckTolerances:
        """OSQP's residuals: the states satisfy the ZOH dynamics rows to ``eps_abs``-level
        accuracy (relative 1e-7 allowed), constraints to 1e-6 relative."""
        return CheckTolerances(dynamics=1e-6, constraints=1e-6, target=1e-9)

    def _no_solution(self, problem, status, msg, setup, solve, impact_times, curve):
        return self.failure(problem, status, msg, setup, solve,
                            landscape=(impact_times, curve))


def _grid_solution(backend: str, problem: CycleProblem, grid: CycleGrid, r: _Solved,
                   status: Status, msg: str, setup: float, solve: float,
                   extras: Mapping[str, Any], *, on_bound: bool = False,
                   impact_time_range: tuple[float, float] | None = None,
                   search_range: tuple[float, float] | None = None,
                   report_target: bool = True) -> CycleSolution:
    """The :class:`CycleSolution` of a solved horizon (cost by term on the stable form)."""
    dt = grid.dt
    N = r.qp.n_steps
    X, U = r.qp.split(r.x)
    # the QP's terminal weights are the grid's (build_cycle_qp): the terms of the search hold
    terms = r.terms if r.terms is not None else _qp_terms(r.qp, r.x)
    terms = {t.name: terms[t.name] for t in problem.cost_terms}
    cost = float(sum(terms.values()))
    T = N * dt
    duals = ({name: r.y[a:b] for name, (a, b) in r.qp.rows.items()
              if name not in ("initial", "dynamics", "mpc")} if r.y is not None else {})
    ex = {
        **extras,
        "n_steps": N,
        "iterations": r.iterations,
        "objective": r.objective,
        "target": r.qp.c[:-1].copy(),
        "constraint_duals": duals,
        "qp_x": r.x,
        "qp_solver": r.solver,
        "on_bound": on_bound,
    }
    if search_range is not None:
        ex.setdefault("admissible_impact_times", search_range)
    rng = impact_time_range if impact_time_range is not None else search_range
    return CycleSolution(
        backend=backend, status=status, message=msg, impact_time=T, cost=cost,
        cost_terms=terms, time=dt * np.arange(N + 1), states=X, inputs=U[None, :],
        setup_time=setup, solve_time=solve, extras=ex, problem_name=problem.name,
        dt=dt, grid_only=True, grid_impact_time=T,
        target=r.qp.c[:-1].copy() if report_target else None,
        landscape=(ex.get("impact_times", np.array([T])),
                   ex.get("cost_curve", np.array([r.objective]))),
        on_bound=on_bound, impact_time_range=rng, iterations=r.iterations,
        interpolant=ZOHInterpolant.on_grid(grid.model.A, grid.model.B, grid.n_impact, N,
                                           r.qp.c), problem=problem)


class _Search:
    """The free-time search of one solve: the QPs solved so far, their warm starts, the QP
    solver in use, the lower bounds and whether the result is certified."""

    def __init__(self, backend: OSQPBackend, problem: CycleProblem, grid: CycleGrid,
                 o: OSQPOptions, Ns: NDArray, deadline: float, warm_start: Any):
        self.backend, self.problem, self.grid, self.o = backend, problem, grid, o
        self.Ns, self.deadline = Ns, deadline
        self.results: dict[int, _Solved] = {}
        self.cfuns = _constraint_functions(problem)  # compiled once for every horizon
        self.warm_pool: dict[int, NDArray] = {}
        if isinstance(warm_start, CycleSolution) and warm_start.backend == backend.name and \
                "qp_x" in warm_start.extras:
            self.warm_pool[int(warm_start.extras["n_steps"])] = warm_start.extras["qp_x"]
        self.timed_out = False
        self.certified = False
        self.why_not = ""
        self.kind = o.search
        self.lb: NDArray | None = None
        self.bound_updates = 0
        self.bound_time = 0.0
        self.solver = "clarabel" if o.qp_solver == "clarabel" else "osqp"
        self.sweep: _Sweep | None = None  # the free-phase Riccati sweep, when computed
        self._no_sweep = False  # the sweep broke down: no Riccati starts

    # ---------------------------------------------------------------- one horizon
    def left(self) -> float:
        return self.deadline - _time.perf_counter()

    def run(self, N: int) -> _Solved | None:
        """The QP of horizon ``N`` (solved once); ``None`` when the time is up."""
        N = int(N)
        if N in self.results:
            return self.results[N]
        left = self.left()
        if left <= 0:
            self.timed_out = True
            return None
        qp = build_cycle_qp(self.problem, self.grid, N, constraint_functions=self.cfuns)
        r = self.solve_qp(qp)
        self.results[N] = r
        if r.status is Status.TIME_LIMIT:
            self.timed_out = True
        if r.status.success and r.solver == "osqp":
            self.warm_pool[N] = r.x
        return r

    def riccati_start(self, qp: CycleQP) -> tuple[NDArray, NDArray] | None:
        """:func:`riccati_start` of ``qp`` with the search's sweep (computed here when the
        search has none or a shorter one); None when the recursion breaks down."""
        need = qp.n_steps - self.grid.n_impact
        if self._no_sweep or need < 1:
            return None
        try:
            if self.sweep is None or self.sweep.L_free.shape[0] < need:
                self.sweep = _Sweep(*backward_sweep(self.grid.free,
                                                    self.grid.model.terminal_total, need + 1))
            v, y = riccati_start(self.grid, self.sweep, qp)
        except RiccatiBreakdown:
            self._no_sweep = True
            return None
        if not (np.all(np.isfinite(v)) and np.all(np.isfinite(y))):
            return None
        return v, y

    def solve_qp(self, qp: CycleQP) -> _Solved:
        """OSQP or Clarabel as ``qp_solver`` says (see :class:`OSQPOptions`).

        A QP without constraint rows starts from its exact optimum (:meth:`riccati_start`,
        primal and dual), which OSQP confirms in one iteration; one with constraint rows from
        the nearest horizon OSQP solved (cold for the first). The unconstrained optimum is not
        used as a start there: with a clearance (5 cm until 0.01 s before the impact, g7, T =
        0.71 s) OSQP needed 10,140 iterations from it against 2,570 cold, with a force bound
        8,345 against 13,710. With ``settings={"warm_starting": False}`` OSQP starts cold.
        """
        o, N = self.o, qp.n_steps
        has_ineq = bool(np.any(qp.l != qp.u))
        if self.solver == "clarabel" or (o.qp_solver == "auto" and has_ineq
                                         and _clarabel_available()):
            return self.backend._solve_qp_clarabel(qp, o, time_limit=self.left())
        pool = self.warm_pool
        # only the initial-state and dynamics rows: the Riccati start is the QP's optimum
        plain = qp.l.size == qp.rows["dynamics"][1]
        cold = o.settings.get("warm_starting", True) is False  # OSQP ignores any start
        start = self.riccati_start(qp) if plain and not cold else None
        spent: _Solved | None = None
        if start is not None:
            r = self.backend._solve_qp(qp, o, start[0], time_limit=self.left(),
                                       max_iter=min(o.max_iter, EXACT_START_ITER),
                                       warm_y=start[1], exact_start=True)
            if r.status.success or r.status is Status.TIME_LIMIT:
                return r
            spent = r  # not confirmed (e.g. a user's objective_scale): the usual start
        near = min(pool, key=lambda M: abs(M - N)) if pool else None
        w = _pad(pool[near], near, N, qp.n_state) if near is not None else None
        switch = (o.qp_solver == "auto" and o.switch_iter < o.max_iter
                  and _clarabel_available())
        r = self.backend._solve_qp(qp, o, w, time_limit=self.left(),
                                   max_iter=o.switch_iter if switch else None)
        if spent is not None:
            r.message += (f" (the start from the Riccati optimum was not confirmed after "
                          f"{spent.iterations} iterations)")
            r.iterations += spent.iterations
            r.time += spent.time
        if switch and r.status is Status.MAX_ITER:
            self.solver = "clarabel"  # and for every later QP of this search
            c = self.backend._solve_qp_clarabel(qp, o, time_limit=self.left())
            c.message += f" (OSQP had not converged after {r.iterations} iterations)"
            c.iterations += r.iterations
            c.time += r.time
            return c
        return r

    # ---------------------------------------------------------------- the searches
    def run_search(self) -> None:
        Ns, o = self.Ns, self.o
        if len(Ns) == 1 or o.search == "exhaustive":
            for N in Ns:
                if self.run(N) is None:
                    break
            self.certified = not self.timed_out and not self._unresolved(np.inf)
            return
        if o.search == "bound":
            try:
                self.lb, sweep = _unconstrained_costs(self.problem, self.grid, Ns)
            except RiccatiBreakdown:
                self.kind = "coarse_to_fine"  # no bound: the heuristic search, not certified
                self._no_sweep = True
            else:
                self.sweep = sweep
                self.branch_and_bound(sweep)
                return
        self.coarse_to_fine()

    def _unresolved(self, best: float) -> list[int]:
        """Solved horizons whose QP neither succeeded nor proved infeasible, and whose lower
        bound does not rule them out: nothing is known of their cost."""
        out = []
        for N in sorted(self.results):
            r = self.results[N]
            if r.status.success or r.status is Status.INFEASIBLE:
                continue
            i = int(np.searchsorted(self.Ns, N))
            if self.lb is None or not self.lb[i] >= best * (1 - BOUND_RTOL):
                out.append(int(N))
        return out

    def branch_and_bound(self, sweep: _Sweep) -> None:
        """Solve horizons in increasing order of their lower bound until the next bound is
        not below the best cost; tighten the bounds with each QP's multipliers."""
        Ns, o = self.Ns, self.o
        lb = self.lb
        assert lb is not None
        done = np.zeros(Ns.size, dtype=bool)
        duals = LagrangianBounds(self.problem, self.grid, sweep, self.cfuns) \
            if o.dual_bounds and self.cfuns else None
        best = np.inf
        while True:
            open_ = ~done & ~(lb >= best * (1 - BOUND_RTOL) - 1e-300)
            if not open_.any():
                break
            i = int(np.flatnonzero(open_)[np.argmin(lb[open_])])
            r = self.run(Ns[i])
            if r is None:
                break
            done[i] = True
            if r.status.success:
                best = min(best, r.objective)
                lb[i] = max(lb[i], r.objective)
            elif r.status is Status.INFEASIBLE:
                lb[i] = np.inf
            if self.timed_out:
                break
            cand = np.flatnonzero(~done & ~(lb >= best * (1 - BOUND_RTOL)))
            if duals is not None and r.status.success and cand.size >= 2 and r.y is not None:
                if self.left() <= 0:
                    self.timed_out = True
                    break
                tb = _time.perf_counter()
                g = duals.bounds(r.qp, r.y, Ns[cand])
                lb[cand] = np.maximum(lb[cand], g)
                self.bound_updates += 1
                self.bound_time += _time.perf_counter() - tb
        unresolved = self._unresolved(best)
        self.certified = not self.timed_out and not unresolved
        if unresolved:
            self.why_not = (f"the QPs of {len(unresolved)} horizon(s) failed without proving "
                            f"infeasibility, e.g. N = {unresolved[0]}: "
                            f"{self.results[unresolved[0]].message}")

    def coarse_to_fine(self) -> None:
        """See :class:`OSQPOptions` ``search``."""
        lo_N, hi_N = int(self.Ns[0]), int(self.Ns[-1])
        step = max(self.o.stride, int(math.ceil((hi_N - lo_N) / 20)))
        for N in list(range(lo_N, hi_N + 1, step)) + [hi_N]:
            self.run(N)
        while not self.timed_out:
            best_N = min((r.objective if r.status.success else np.inf, N)
                         for N, r in self.results.items())[1]
            if step == 1:
                break
            window, step = step, max(1, step // 5)
            for N in range(max(lo_N, best_N - window + 1),
                           min(hi_N, best_N + window - 1) + 1, step):
                self.run(N)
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
        self._m = _new_osqp()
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
        nx = self.qp.n_state
        dyn = slice(a + nx * (k - 1), a + nx * k)  # x_k = A x_{k-1} + B u_{k-1}
        self._l[dyn], self._u[dyn] = -np.inf, np.inf
        y = self.y.copy()
        y[dyn] = 0.0  # a freed row carries no multiplier
        # earlier fixing rows stay: each past segment stays anchored at its measured state
        # (unfixing them leaves a nearly flat past segment that slows ADMM and triggers a
        # false dual-infeasibility certificate)
        row = slice(m0 + nx * (k - 1), m0 + nx * k)
        self._l[row] = self._u[row] = np.asarray(x, float)
        # the multiplier of the new fixing row is the one the freed dynamics row had
        y[row] = self.y[dyn]
        self._m.update(l=self._l, u=self._u)
        if self.warm:
            xw = self.x.copy()
            xw[nx * k: nx * k + nx] = x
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
        from ocbounce.errors import UnsupportedProblem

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
                    policy=lambda k, x, tgt: mpc.control(k, x))


# --------------------------------------------------------------------------------------------
# Parametric re-solve of one horizon
# --------------------------------------------------------------------------------------------


def _updatable(problem: CycleProblem) -> tuple[str, ...]:
    """The parameters :meth:`CycleQPSolver.update` changes: the ball state and the plant's
    initial state (``racket_position``, ``racket_velocity``, ``racket_force`` for the racket)."""
    return ("ball_position", "ball_velocity", *problem.plant.initial)


@dataclass(frozen=True)
class CycleQPResult:
    """One solve of a :class:`CycleQPSolver`.

    Attributes
    ----------
    status, message
        OSQP's outcome in the package's vocabulary, and its own words.
    impact_time
        ``N * dt`` (s).
    target
        The ``[r_des, r_dot_des]`` solved for.
    states, inputs
        ``(n_x, N + 1)`` plant states and ``(N,)`` inputs (NaN when not a success).
    cost
        The cost (Eq 7 on the grid) on the stable, factored form, as the backend reports it.
    iterations
        OSQP iterations of this solve.
    solve_time
        Wall time of :meth:`CycleQPSolver.solve` (s): prediction, update and OSQP.
    primal_residual
        ``max(l - Av, Av - u, 0)`` of the unscaled QP at the solution.
    predicted
        The solve started from the active-set prediction (see :class:`CycleQPSolver`).
    x, y
        OSQP's primal variables and the multipliers of the unscaled QP (OSQP's convention).
    """

    status: Status
    message: str
    impact_time: float
    target: NDArray
    states: NDArray
    inputs: NDArray
    cost: float
    iterations: int
    solve_time: float
    primal_residual: float
    predicted: bool
    x: NDArray = field(repr=False)
    y: NDArray = field(repr=False)

    @property
    def success(self) -> bool:
        """True when :attr:`status` is ``OPTIMAL`` or ``INACCURATE``."""
        return self.status.success


class CycleQPSolver:
    r"""The QP of one horizon, set up once in OSQP and re-solved for new targets, initial
    states or ball states (parametric re-solve).

    The matrices ``P`` and ``A`` of a horizon depend only on the plant, the cost weights and
    ``dt``; a new impact target ``c`` (Eq 6, or imposed), initial racket state ``x_0`` or ball
    state (which moves the target and the right-hand side of a no-early-contact constraint)
    changes only ``q = q_map c``, the constant and the bounds ``l, u``. :meth:`update` writes
    those into the *same* OSQP object (no new factorization) and :meth:`solve` re-solves it,
    warm-started from a prediction: the equality-constrained QP of the last solution's active
    set (the dynamics, the initial state and the constraint rows with a non-zero multiplier)
    solved directly with a sparse LU factorization of its KKT matrix, cached per active set.
    When the active set does not change, the prediction is the new optimum and OSQP confirms
    it in one iteration (termination is checked every iteration); otherwise OSQP iterates from
    there. The answer is OSQP's, at the backend's tolerances: it equals
    ``OSQPBackend().solve(problem, impact_time=T)`` of the updated statement to solver
    precision.

    Parameters
    ----------
    problem
        The statement (deterministic, or with ``ignore_noise=True`` in the options).
    impact_time
        The impact time (s), rounded to the grid as the backend's ``impact_time`` option.
    options
        :class:`OSQPOptions` (or a mapping); ``kwargs`` are merged in. ``search``,
        ``qp_solver`` and ``impact_time`` do not apply.
    predict
        Start each solve from the active-set prediction (default); False: from OSQP's own
        previous iterate (its warm start), for comparison.

    Raises
    ------
    UnsupportedProblem
        If the backend cannot solve the statement.
    ProblemError
        For an impact time the flight does not allow.

    Examples
    --------
    >>> qps = CycleQPSolver(problem, 0.7)                              # doctest: +SKIP
    >>> first = qps.solve()                                            # doctest: +SKIP
    >>> qps.update(ball_position=0.01, ball_velocity=3.3)              # doctest: +SKIP
    >>> again = qps.solve()           # same OSQP object, warm          # doctest: +SKIP
    """

    def __init__(self, problem: CycleProblem, impact_time: float, options: Any = None, *,
                 predict: bool = True, **kwargs: Any):

        backend = OSQPBackend()
        if not backend.is_available():
            raise BackendUnavailable("CycleQPSolver needs osqp and scipy (pip install osqp)")
        o = make_options(OSQPOptions, options, kwargs)
        reason = backend.refusal(problem, o)
        if reason:
            raise UnsupportedProblem(f"backend 'osqp' cannot solve {problem.name!r}: {reason}")
        self.predict = option_bool("predict", predict)
        t0 = _time.perf_counter()
        self.options, self._backend = o, backend
        self._base, self._problem = problem, problem
        self._params = dict(problem.parameters)
        self._changed: dict[str, float] = {}
        self._p = problem.p
        self._pidx = {n: i for i, n in enumerate(problem.symbols.names)}
        self.grid = cycle_grid(problem, o.dt, cost=o.cost_discretization, include_noise=False)
        dt = self.grid.dt
        N = fixed_grid_horizon(problem, impact_time, dt, self.grid.n_impact)
        self.impact_time = N * dt
        self.n_steps = N
        self._cfuns = _constraint_functions(problem)
        self.qp = build_cycle_qp(problem, self.grid, N, constraint_functions=self._cfuns)
        qp = self.qp
        self.scale, st = OSQPBackend.settings(o, qp)
        st["check_termination"] = 1
        st["warm_starting"] = True
        self._m = _new_osqp()
        self._m.setup(qp.P * self.scale, qp.q * self.scale, qp.A, qp.l.copy(), qp.u.copy(),
                      **st)
        self._Pfull = (qp.P + sp.triu(qp.P, 1, format="csc").T).tocsc() * self.scale
        self._Arows = qp.A.tocsr()
        self._eq = qp.l == qp.u
        self._imposed = False
        # constraint rows whose offsets follow the target or the parameters update() sets
        s = problem.symbols
        changeable = ca.vertcat(*(s[k] for k in _updatable(problem) if k in s))
        self._rows = []
        for con, fn in self._cfuns:
            if con.name not in qp.rows:
                continue
            e = ca.SX(con.expr)
            self._rows.append((con, fn, qp.nodes[con.name], qp.rows[con.name],
                               bool(ca.depends_on(e, s.target)),
                               bool(ca.depends_on(e, changeable))))
        self._coef = {con.name: self._row_data(con, fn, ks, qp.c, problem.p)[0]
                      for con, fn, ks, _, _, _ in self._rows}
        F = [psd_factor(self.grid.impact.W), psd_factor(self.grid.free.W)]
        self._F = F
        self._F_term = psd_factor(self.grid.model.terminal_total)
        self._x: NDArray | None = None
        self._y: NDArray | None = None  # OSQP's (scaled) multipliers of the last success
        self._eq_rows = np.flatnonzero(self._eq)
        self._n_eq = self._eq_rows.size
        self._K0: Any = None
        self._Z0: NDArray | None = None
        self._n_ineq = int(qp.l.size - self._n_eq)
        self._resp: dict[int, NDArray] = {}
        self.last: CycleQPResult | None = None
        self.setup_time = _time.perf_counter() - t0

    # ---------------------------------------------------------------- data
    def _row_data(self, con: Any, fn: ca.Function, ks: NDArray, c: NDArray, p: NDArray
                  ) -> tuple[NDArray, NDArray]:
        dt, T = self.grid.dt, self.impact_time
        nt = c.size - 1
        if con.kind == "terminal":
            return _affine_rows(fn, np.array([T]), np.array([T]), c[:nt, None], p)
        return _affine_rows(fn, dt * ks, np.full(ks.size, T), np.repeat(c[:nt, None], ks.size, 1),
                            p)

    @property
    def target(self) -> NDArray:
        """The impact target (``[r_des, r_dot_des]``) the next solve uses."""
        return self.qp.c[:-1].copy()

    @property
    def problem(self) -> CycleProblem:
        """The statement with the current data (built and validated on first access after an
        :meth:`update`, which itself checks only the values it changes)."""
        if self._problem is None:
            self._problem = self._base.with_parameters(**self._changed)
        return self._problem

    def update(self, *, initial_state: Any = None, target: Any = None,
               ball_position: Any = None, ball_velocity: Any = None) -> None:
        """New data for the next :meth:`solve`, written into the same OSQP problem.

        Parameters
        ----------
        initial_state
            The plant's state at the cycle start (``[r, r_dot, f]`` for the racket).
        target
            Impose the impact target (``[r_des, r_dot_des]``) instead of Eq 6.
        ball_position, ball_velocity
            A new ball state after the last impact (either or both): the target becomes Eq 6
            at the same impact time for this ball (unless a target is imposed), and the
            offsets of the constraints that depend on the ball (e.g. no early contact) move.

        Raises
        ------
        ProblemError
            For a value that is not a finite number (or pair/triple of them), a racket above
            the ball, or a ball state whose flight does not allow this solver's impact time
            (Eqs 1 and 6).
        UnsupportedProblem
            If a constraint's coefficients on the state and input change with the ball state
            (only its offsets may; build a new solver instead).
        """
        par = dict(self._params)
        changes: dict[str, float] = {}
        plant = self._base.plant
        nx = len(plant.initial)
        if initial_state is not None:
            x0 = V.pair("initial_state", initial_state, nx)
            changes.update(zip(plant.initial, x0, strict=True))
        moved = ball_position is not None or ball_velocity is not None
        if ball_position is not None:
            changes["ball_position"] = V.real("ball_position", ball_position)
        if ball_velocity is not None:
            changes["ball_velocity"] = V.real("ball_velocity", ball_velocity)
        tg = (V.pair("target", target, self._base.n_target) if target is not None else None)
        par.update(changes)
        pos = plant.initial[plant.position_index]
        if par[pos] > par["ball_position"] + 1e-9:
            raise ProblemError(pos, par[pos],
                               f"must not be above the ball (ball_position="
                               f"{par['ball_position']})")
        if not par["target_apex"] > par[pos]:
            raise ProblemError(pos, par[pos],
                               f"must be below target_apex={par['target_apex']}")
        if par["ball_position"] < par["lowest_impact_height"]:
            raise ProblemError("ball_position", par["ball_position"],
                               f"is below the lowest impact height (lowest_impact_height="
                               f"{par['lowest_impact_height']} m)")
        T = self.impact_time
        qp = self.qp
        c_old = qp.c.copy()
        if tg is not None:
            c = np.r_[tg, 1.0]
            self._imposed = True
        elif moved and not self._imposed:
            c = np.r_[self._target(par, T), 1.0]
        else:
            c = c_old
        if moved and self._imposed:
            self._target(par, T)  # the flight must still allow T
        c_changed = not np.array_equal(c, c_old)
        l, u = qp.l, qp.u
        pv = self._p.copy()
        for k, v in changes.items():
            if k in self._pidx:
                pv[self._pidx[k]] = v
        if c_changed:
            qp.q = qp.q_map @ c
            qp.const = float(c @ qp.const_map @ c)
            a, b = qp.rows["dynamics"]
            l[a:b] = u[a:b] = qp.dyn_map @ c
        rows = []
        for con, fn, ks, (a, b), on_target, on_par in self._rows:
            if not ((on_target and c_changed) or (on_par and changes)):
                continue
            J, e0 = self._row_data(con, fn, ks, c, pv)
            if not np.array_equal(J, self._coef[con.name]):
                raise UnsupportedProblem(
                    f"the coefficients of constraint {con.name!r} on the racket state and "
                    "input change with this update; build a new CycleQPSolver")
            rows.append((a, b, con.lower - e0, con.upper - e0))
        # every check passed: commit
        qp.c = c
        if initial_state is not None:
            l[0:nx] = u[0:nx] = np.array(x0)
        for a, b, lo_, hi_ in rows:
            l[a:b], u[a:b] = lo_, hi_
        self._params, self._p = par, pv
        if changes:
            self._changed.update(changes)
            self._problem = None
        self._m.update(q=qp.q * self.scale, l=l, u=u)

    def _target(self, par: Mapping[str, float], T: float) -> NDArray:
        """The statement's target at ``T`` with the parameters ``par``."""
        if self._base.target_is_eq6:
            return self._eq6_target(par, T)
        return self._base.replace(parameters=dict(par)).target_at(T)

    @staticmethod
    def _eq6_target(par: Mapping[str, float], T: float) -> NDArray:
        """Eq 6 at ``T`` for the flight of ``par``, refusing a ``T`` the flight does not allow
        (after the ball falls below ``lowest_impact_height``, or with the ball above the
        target apex)."""
        from ocbounce.statement import ball as ballmod

        bp, bv, g = par["ball_position"], par["ball_velocity"], par["gravity"]
        t_low = ballmod.time_at_height(bp, bv, g, par["lowest_impact_height"], "descending")
        state = (bp, bv)
        if not (np.isfinite(t_low) and T <= t_low + 1e-9 * max(1.0, t_low)):
            raise ProblemError("ball state", state, f"does not allow this solver's impact time "
                               f"{T:.6g} s: the ball is below lowest_impact_height then")
        try:
            tg = np.array(ballmod.impact_target(T, bp, bv, g, par["restitution"],
                                                par["target_apex"]), float)
        except ProblemError as e:
            raise ProblemError("ball state", state, f"does not allow this solver's impact "
                               f"time {T:.6g} s: {e.requirement}") from None
        if not np.all(np.isfinite(tg)):
            raise ProblemError("ball state", state, f"gives no finite target at {T:.6g} s")
        return tg

    # ---------------------------------------------------------------- solve
    def _side(self) -> NDArray:
        """The active set of the last solution: ``+1`` on an upper bound, ``-1`` on a lower
        bound (rows with a non-zero multiplier), ``2`` on the equality rows, 0 elsewhere."""
        side = np.where(self._eq, 2, 0).astype(np.int8)
        if self._y is not None:
            y = self._y
            ineq = ~self._eq
            big = float(np.abs(y[ineq]).max()) if ineq.any() else 0.0
            if big > 0:
                on = ineq & (np.abs(y) > 1e-9 * max(big, float(np.abs(y).max())))
                side[on & (y > 0)] = 1
                side[on & (y < 0)] = -1
        return side

    def _responses(self, rows: NDArray) -> NDArray:
        """Columns ``K0^{-1} [a_i; 0]`` of the equality-constrained KKT matrix ``K0`` for the
        inequality rows ``rows``, computed once per row."""
        new = [int(i) for i in rows if int(i) not in self._resp]
        if new:
            n = self.qp.q.size
            rhs = np.zeros((n + self._n_eq, len(new)))
            rhs[:n] = self._Arows[new].toarray().T
            cols = self._K0.solve(rhs)
            for k, i in enumerate(new):
                self._resp[i] = cols[:, k]
        return np.column_stack([self._resp[int(i)] for i in rows])

    def _predict(self, rounds: int = 50) -> tuple[NDArray, NDArray] | None:
        """The prediction of the optimum: the KKT solution of the QP with the last solution's
        active rows held at their bounds, corrected by primal-dual active-set steps (rows it
        violates are added at the violated bound, rows whose multiplier changed sign are freed)
        until it is consistent. The equality rows' KKT matrix ``K0`` is factorized once (sparse
        LU); active rows enter through their Schur complement, so a step that changes a few
        rows costs a few solves. None when a matrix is singular."""
        from scipy.sparse.linalg import splu

        qp = self.qp
        n, eq = qp.q.size, self._eq_rows
        if self._K0 is None:
            E = self._Arows[eq]
            K = sp.bmat([[self._Pfull, E.T], [E, None]], format="csc")
            try:
                self._K0 = splu(K, permc_spec="COLAMD")
            except RuntimeError:  # exactly singular: dependent equality rows
                self._K0 = False
            else:
                # the equality-constrained optimum is linear in (c, x0) when the only
                # equality rows are the initial state and the dynamics: K0^{-1} of its
                # n_c + n_x right-hand sides, once
                a, b = qp.rows["dynamics"]
                nc, nx = qp.c.size, qp.n_state
                if self._n_eq == b:
                    rhs = np.zeros((n + self._n_eq, nc + nx))
                    rhs[:n, :nc] = -(qp.q_map * self.scale).toarray()
                    rhs[n + a: n + b, :nc] = qp.dyn_map
                    rhs[n: n + nx, nc:] = np.eye(nx)
                    self._Z0 = self._K0.solve(rhs)
        if self._K0 is False:
            return None
        if self._Z0 is not None:
            sol0 = self._Z0 @ np.r_[qp.c, qp.l[:qp.n_state]]
        else:
            sol0 = self._K0.solve(np.r_[-qp.q * self.scale, qp.l[eq]])
        x0, ye0 = sol0[:n], sol0[n:]
        if self._n_ineq == 0:
            y = np.zeros(qp.l.size)
            y[eq] = ye0
            return x0, y
        side = self._side()
        tol_u = 1e-9 * (1.0 + np.abs(np.where(np.isfinite(qp.u), qp.u, 0.0)))
        tol_l = 1e-9 * (1.0 + np.abs(np.where(np.isfinite(qp.l), qp.l, 0.0)))
        y = np.zeros(qp.l.size)
        x = x0
        for _ in range(rounds):
            act = np.flatnonzero((side == 1) | (side == -1))
            y[:] = 0.0
            if act.size:
                R = self._responses(act)
                G = self._Arows[act] @ R[:n]
                bnd = np.where(side[act] < 0, qp.l[act], qp.u[act])
                try:
                    yc = np.linalg.solve(G, self._Arows[act] @ x0 - bnd)
                except np.linalg.LinAlgError:  # dependent active rows
                    return None
                x = x0 - R[:n] @ yc
                y[eq] = ye0 - R[n:] @ yc
                y[act] = yc
            else:
                x = x0
                y[eq] = ye0
            if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
                return None
            Av = self._Arows @ x
            free = side == 0
            up = free & (Av > qp.u + tol_u)
            lo = free & (Av < qp.l - tol_l)
            ytol = 1e-12 * float(np.abs(y).max())
            wrong = ((side == 1) & (y < -ytol)) | ((side == -1) & (y > ytol))
            if not (up.any() or lo.any() or wrong.any()):
                break
            side = side.copy()
            side[up], side[lo], side[wrong] = 1, -1, 0
        return x, y

    def solve(self) -> CycleQPResult:
        """Re-solve the QP with the current data (see the class docstring)."""
        t0 = _time.perf_counter()
        pred = self._predict() if self.predict else None
        if pred is not None:
            self._m.warm_start(x=pred[0], y=pred[1])
        res = self._m.solve(raise_error=False)
        status = osqp_status(res.info.status_val, res.info.status)
        qp = self.qp
        N = self.n_steps
        if status.success:
            x = np.array(res.x, float)
            y = np.array(res.y, float)
            self._x, self._y = x, y
            X, U = qp.split(x)
            Av = qp.A @ x
            prim = float(np.max(np.maximum(np.maximum(qp.l - Av, Av - qp.u), 0.0)))
            cost = self._cost(X, U)
        else:
            x = np.full(qp.q.size, np.nan)
            y = np.full(qp.l.size, np.nan)
            X, U = np.full((qp.n_state, N + 1), np.nan), np.full(N, np.nan)
            prim, cost = float("nan"), float("nan")
        self.last = CycleQPResult(
            status=status, message=f"OSQP: {res.info.status} after {res.info.iter} iterations",
            impact_time=self.impact_time, target=qp.c[:-1].copy(), states=X, inputs=U,
            cost=cost, iterations=int(res.info.iter), solve_time=_time.perf_counter() - t0,
            primal_residual=prim, predicted=pred is not None, x=x, y=y / self.scale)
        return self.last

    def _cost(self, X: NDArray, U: NDArray) -> float:
        """Eq 7 on the grid through the factors of the stage and terminal weights."""
        N, n_imp = self.n_steps, min(self.grid.n_impact, self.n_steps)
        c = self.qp.c
        nx = self.qp.n_state
        nz = nx + c.size
        zu = np.empty((N, nz + 1))
        zu[:, :nx] = X[:, :N].T
        zu[:, nx:nz] = c
        zu[:, nz] = U
        total = float(np.sum((zu[:n_imp] @ self._F[0].T) ** 2)
                      + np.sum((zu[n_imp:] @ self._F[1].T) ** 2))
        return total + float(np.sum((self._F_term @ np.r_[X[:, N], c]) ** 2))

    def solution(self) -> CycleSolution:
        """The last solve as a :class:`~ocbounce.results.solution.CycleSolution` of the current
        statement, checked like the backend's (:meth:`Backend.certify`). With an imposed
        target the solution reports no Eq 6 target (its ``extras["target"]`` is the imposed
        one).

        Raises
        ------
        ProblemError
            If :meth:`solve` has not been called.
        """
        r = self.last
        if r is None:
            raise ProblemError("solution", None, "call solve() first")
        dt = self.grid.dt
        if not r.success:
            sol = self._backend.failure(self.problem, r.status, r.message, 0.0, r.solve_time)
            return sol
        s = _Solved(self.qp, r.x, r.y, r.status, r.message, r.iterations, r.cost,
                    r.solve_time)
        extras = {"impact_times": np.array([r.impact_time]), "cost_curve": np.array([r.cost]),
                  "n_qp": 1, "total_iterations": r.iterations, "certified": True,
                  "predicted": r.predicted}
        sol = _grid_solution("osqp", self.problem, self.grid, s, r.status, r.message, 0.0,
                             r.solve_time, extras,
                             impact_time_range=(self.n_steps * dt, self.n_steps * dt),
                             report_target=not self._imposed)
        return self._backend.certify(self.problem, sol, self.options)
