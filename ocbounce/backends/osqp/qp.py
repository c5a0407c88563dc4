"""The QP of one horizon in OSQP's form, and its exact start from the Riccati gains."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from ocbounce.numerics.discretize import (
    AugmentedLayout,
    CycleGrid,
    DiscreteStep,
    augmented_layout,
    trajectory_cost_terms,
)
from ocbounce.numerics.qp.bounds import Sweep
from ocbounce.numerics.qp.constraints import affine_functions, horizon_rows
from ocbounce.numerics.riccati import RiccatiBreakdown, impact_phase
from ocbounce.statement.problem import CycleProblem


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


def _phases(grid: CycleGrid, N: int) -> NDArray:
    """The kind of each step of a horizon: 0 in the impact phase, then 1 (free)."""
    ph = np.ones(N, dtype=np.intp)
    ph[: min(grid.n_impact, N)] = 0
    return ph


def step_arrays(grid: CycleGrid, N: int) -> tuple[NDArray, NDArray]:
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
        The compiled affine coefficients of the constraints (:func:`affine_functions`), to
        build them once for a search over many horizons.
    """
    N = n_steps
    lay = augmented_layout(problem)
    c = np.r_[problem.target_at(N * grid.dt), 1.0]
    A_all, B_all = step_arrays(grid, N)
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
        nx, nX = self.nx, self.nX
        nodes: dict[str, NDArray] = {}
        if constraint_functions is None:
            constraint_functions = affine_functions(problem)
        for r in horizon_rows(problem, constraint_functions, self.N, dt, c):
            n = r.k.size
            rws = self.n + np.arange(n)
            for j in range(nx + 1):
                nz = r.J[:, j] != 0
                if not np.any(nz):
                    continue
                self.Ar.append(rws[nz])
                self.Ac.append(nx * r.k[nz] + j if j < nx else nX + r.k[nz])
                self.Av.append(r.J[nz, j])
            self.lo.append(r.lower)
            self.hi.append(r.upper)
            self.blocks[r.name] = (self.n, self.n + n)
            nodes[r.name] = r.k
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


def qp_terms(qp: CycleQP, v: NDArray) -> dict[str, float]:
    """The cost terms of a QP solution on the stable, factored form (see
    :func:`ocbounce.numerics.discretize.trajectory_cost_terms`); their sum is what the free-time
    search
    compares, and the solution reports them."""
    X, U = qp.split(v)
    z = np.hstack([X.T, np.repeat(qp.c[None, :], X.shape[1], axis=0)])
    return trajectory_cost_terms(qp.steps, z, U, qp.terminal)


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


def riccati_start(grid: CycleGrid, sweep: Sweep, qp: CycleQP) -> tuple[NDArray, NDArray]:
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
    A_all, B_all = step_arrays(grid, N)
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
