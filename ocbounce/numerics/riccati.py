r"""Riccati recursion, policy evaluation and the cost of every grid horizon (pure numerics).

The kernels of the LQ grid methods, shared by every backend that needs them: the backward
recursion of Todorov (2005) for control-multiplicative noise (Eqs 10-11 of Ronsse et al. 2010),

.. math::
    H_t = R + (1 + \kappa) B^\top S_{t+1} B,\quad
    L_t = H_t^{-1}(B^\top S_{t+1} A + N^\top),\quad
    S_t = Q + A^\top S_{t+1} A - (B^\top S_{t+1} A + N^\top)^\top L_t,

exact first- and second-moment evaluation of a linear policy, and :func:`horizon_costs`, the
expected cost of every candidate horizon of a free-time cycle.

**Why two cost formulas.** The optimal cost of a horizon is the quadratic form
:math:`z_0^\top S_0 z_0`, but its terms cancel: optimal costs are ~1e-4 to 1e-6 while the
entries of :math:`z_0 z_0^\top S_0` can be many orders larger (with terminal weights of 1e15
the form is pure rounding noise). :func:`horizon_costs` therefore bounds the rounding error of
every form, and wherever the bound leaves the minimum undecided it evaluates the candidate
horizons by propagating the moments forward and summing the expected stage costs — every term
non-negative, so nothing cancels — and decides on those.

**Compiled kernels.** The loops over time steps (the backward sweep, the impact phase of every
candidate horizon at once, the forward moment propagation with its square-root covariance
update, the cost of sub-grid horizons) are compiled with numba on first use and cached on disk
(``cache=True``), so a later process loads them instead of compiling. They do the arithmetic of
the formulas above in the order of a dense implementation; the batched impact phase skips the
structural zeros of ``A`` and ``B`` and the forward pass keeps the covariance to the states the
noise reaches (adding an exact zero changes no sum). Without numba the same functions run as
plain Python.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ocbounce.errors import SolverFailed
from ocbounce.numerics.discretize import DiscreteStep, psd_factor
from ocbounce.numerics.jit import kernel

__all__ = [
    "RiccatiBreakdown",
    "riccati_step",
    "backward_sweep",
    "PolicyEvaluation",
    "evaluate_policy",
    "monte_carlo_cost",
    "HorizonCosts",
    "horizon_costs",
    "expected_costs",
    "impact_phase",
    "head_recursion",
    "PartialStepModel",
    "horizon_forms",
    "FORM_ERROR_FACTOR",
    "compiled_planner",
]


# --------------------------------------------------------------------------------------------
# Compiled kernels (numba, compiled on first use and cached; plain Python without numba)
# --------------------------------------------------------------------------------------------


@kernel
def _k_step(S: NDArray, A: NDArray, B: NDArray, W: NDArray, kappa: float, SA: NDArray,
            X: NDArray, G: NDArray, S_out: NDArray, L_out: NDArray) -> float:
    """One Riccati step ``S_{t+1} -> (S_t, L_t)`` into ``S_out``, ``L_out``; returns ``H_t``.
    ``SA``, ``X`` (``n_z x n_z``) and ``G`` (``n_z``) are work arrays. (Dense loops: faster
    than skipping the zeros of ``A``, and the same bits.)"""
    n = S.shape[0]
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += S[i, k] * A[k, j]
            SA[i, j] = acc
    bsb = 0.0
    for k in range(n):
        sb = 0.0
        for q in range(n):
            sb += S[k, q] * B[q]
        bsb += B[k] * sb
    H = W[n, n] + (1.0 + kappa) * bsb
    for j in range(n):
        acc = 0.0
        for k in range(n):
            acc += B[k] * SA[k, j]
        G[j] = acc + W[j, n]
        L_out[j] = G[j] / H
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += A[k, i] * SA[k, j]
            X[i, j] = W[i, j] + acc - G[i] * L_out[j]
    for i in range(n):
        for j in range(n):
            S_out[i, j] = 0.5 * (X[i, j] + X[j, i])
    return H


@kernel
def _k_sweep(A: NDArray, B: NDArray, W: NDArray, kappa: float, S_T: NDArray, n_steps: int,
             S_all: NDArray, L_all: NDArray) -> int:
    """``n_steps`` backward steps from ``S_T`` into ``S_all`` ``(n+1, n_z, n_z)`` and ``L_all``
    ``(n, n_z)``; returns the index of the first step whose curvature is not positive, or -1."""
    nz = S_T.shape[0]
    SA = np.empty((nz, nz))
    X = np.empty((nz, nz))
    G = np.empty(nz)
    for i in range(nz):
        for k in range(nz):
            S_all[0, i, k] = S_T[i, k]
    for j in range(n_steps):
        H = _k_step(S_all[j], A, B, W, kappa, SA, X, G, S_all[j + 1], L_all[j])
        if not H > 0.0:
            return j
    return -1


@kernel(inline=True)
def _k_sqrt_update(Mt: NDArray, nr: int, U: NDArray) -> None:
    """Square-root covariance update: ``U`` (lower triangular, its leading ``nr x nr`` block)
    with ``U U^T = M M^T`` from the Householder QR of ``Mt[:nr + 1, :nr] = M^T`` (overwritten).
    """
    m = nr + 1
    for j in range(nr):
        s = 0.0
        for i in range(j, m):
            s += Mt[i, j] * Mt[i, j]
        if s == 0.0:
            continue
        nrm = math.sqrt(s)
        alpha = -nrm if Mt[j, j] >= 0.0 else nrm
        v0 = Mt[j, j] - alpha
        vn2 = v0 * v0
        for i in range(j + 1, m):
            vn2 += Mt[i, j] * Mt[i, j]
        for c in range(j + 1, nr):
            dot = v0 * Mt[j, c]
            for i in range(j + 1, m):
                dot += Mt[i, j] * Mt[i, c]
            f = 2.0 * dot / vn2
            Mt[j, c] -= f * v0
            for i in range(j + 1, m):
                Mt[i, c] -= f * Mt[i, j]
        Mt[j, j] = alpha
        for i in range(j + 1, m):
            Mt[i, j] = 0.0
    for i in range(nr):
        for j in range(nr):
            U[i, j] = Mt[j, i] if j <= i else 0.0


@kernel(inline=True)
def _k_term_cost(F: NDArray, rows: int, m: NDArray, u: float, L: NDArray, U: NDArray, nr: int,
                 noisy: bool, FK: NDArray) -> tuple[float, float]:
    """The cost of the mean, :math:`|F [m; u]|^2`, and of the spread, :math:`|F K U|^2` with
    :math:`K = [I; -L]`, of the first ``rows`` rows of a running-term factor ``F``."""
    nz = m.shape[0]
    e_nom = 0.0
    e_cov = 0.0
    for r in range(rows):
        fz = F[r, nz] * u
        for i in range(nz):
            fz += F[r, i] * m[i]
        e_nom += fz * fz
        if noisy:
            for i in range(nr):
                FK[i] = F[r, i] - F[r, nz] * L[i]
            for c in range(nr):
                acc = 0.0
                for i in range(c, nr):  # U is lower triangular
                    acc += FK[i] * U[i, c]
                e_cov += acc * acc
    return e_nom, e_cov


@kernel(inline=True)
def _k_terminal_cost(F: NDArray, rows: int, m: NDArray, U: NDArray, nr: int, noisy: bool
                     ) -> tuple[float, float]:
    """:math:`|F m|^2` and :math:`|F U|^2` of the first ``rows`` rows of a terminal factor."""
    nz = m.shape[0]
    e_nom = 0.0
    e_cov = 0.0
    for r in range(rows):
        fz = 0.0
        for i in range(nz):
            fz += F[r, i] * m[i]
        e_nom += fz * fz
        if noisy:
            for c in range(nr):
                acc = 0.0
                for i in range(c, nr):
                    acc += F[r, i] * U[i, c]
                e_cov += acc * acc
    return e_nom, e_cov


@kernel(inline=True)
def _k_propagate(A: NDArray, B: NDArray, L: NDArray, u: float, kappa: float, fe: float,
                 nr: int, noisy: bool, m: NDArray, U: NDArray, Acl: NDArray, Mt: NDArray,
                 mn: NDArray) -> None:
    """One step of the mean ``m`` and of the square root ``U`` of the covariance under
    ``u = -L (z + e)`` (in place; ``Acl``, ``Mt``, ``mn`` are work arrays)."""
    nz = m.shape[0]
    for i in range(nz):
        acc = 0.0
        for j in range(nz):
            Acl[i, j] = A[i, j] - B[i] * L[j]
            acc += Acl[i, j] * m[j]
        mn[i] = acc
    if noisy:
        Eu2 = u * u + fe
        for c in range(nr):
            acc = 0.0
            for i in range(c, nr):
                acc += L[i] * U[i, c]
            Eu2 += acc * acc
        for c in range(nr):
            for i in range(nr):
                acc = 0.0
                for j in range(c, nr):
                    acc += Acl[i, j] * U[j, c]
                Mt[c, i] = acc
        col = math.sqrt(kappa * Eu2 + fe)
        for i in range(nr):
            Mt[nr, i] = col * B[i]
        _k_sqrt_update(Mt, nr, U)
    for i in range(nz):
        m[i] = mn[i]


@kernel(inline=True)
def _k_store(m: NDArray, U: NDArray, nr: int, m_row: NDArray, P: NDArray) -> None:
    """``m_row = m`` and ``P = U U^T`` (its leading ``nr x nr`` block; zeros elsewhere)."""
    nz = m.shape[0]
    for i in range(nz):
        m_row[i] = m[i]
        for j in range(nz):
            P[i, j] = 0.0
    for i in range(nr):
        for j in range(i + 1):
            acc = 0.0
            for c in range(j + 1):
                acc += U[i, c] * U[j, c]
            P[i, j] = acc
            P[j, i] = acc


@kernel
def _k_moments(Ak: NDArray, Bk: NDArray, kapk: NDArray, idx: NDArray, G: NDArray, z0: NDArray,
               feL: NDArray, Fs: NDArray, rs: NDArray, w66: NDArray, Ft: NDArray, rt: NDArray,
               noisy: bool, nr: int, store: bool, m_out: NDArray, P_out: NDArray,
               exp_out: NDArray, nom_out: NDArray) -> None:
    """Forward propagation of the mean and square-root covariance of the policy
    ``u_t = -G_t (z_t + e_t)`` with the expected (``exp_out``) and nominal (``nom_out``) cost of
    each running term (factors ``Fs[term, kind, :rs[term, kind]]`` of ``[z; u]``) and terminal
    term (``Ft[term, :rt[term]]``). ``feL[t]`` is ``G_t Se G_t^T`` of the estimate error.

    The noise reaches only the first ``nr`` states (the others, the target and the constant,
    evolve on their own: ``A[nr:, :nr] = 0``, ``B[nr:] = 0``), so the covariance and its square
    root ``U`` live in the leading ``nr x nr`` block; the arithmetic left out is on exact zeros.
    With ``store`` the moments are written to ``m_out`` ``(n+1, 6)`` and ``P_out``
    ``(n+1, 6, 6)``.
    """
    n = idx.shape[0]
    nz = z0.shape[0]
    n_terms = Fs.shape[0]
    m = z0.copy()
    mn = np.empty(nz)
    U = np.zeros((nz, nz))
    Acl = np.empty((nz, nz))
    Mt = np.zeros((nz + 1, nz))
    FK = np.empty(nz)
    for a in range(exp_out.shape[0]):
        exp_out[a] = 0.0
        nom_out[a] = 0.0
    if store:
        _k_store(m, U, nr, m_out[0], P_out[0])  # U = 0: P_0 = 0
    for t in range(n):
        k = idx[t]
        L = G[t]
        u = 0.0
        for i in range(nz):
            u -= L[i] * m[i]
        for term in range(n_terms):
            e_nom, e_cov = _k_term_cost(Fs[term, k], rs[term, k], m, u, L, U, nr, noisy, FK)
            nom_out[term] += e_nom
            exp_out[term] += e_nom + e_cov + w66[term, k] * feL[t]
        _k_propagate(Ak[k], Bk[k], L, u, kapk[k], feL[t], nr, noisy, m, U, Acl, Mt, mn)
        if store:
            _k_store(m, U, nr, m_out[t + 1], P_out[t + 1])
    for term in range(Ft.shape[0]):
        e_nom, e_cov = _k_terminal_cost(Ft[term], rt[term], m, U, nr, noisy)
        nom_out[n_terms + term] = e_nom
        exp_out[n_terms + term] = e_nom + e_cov


def _noise_states(Ak: NDArray, Bk: NDArray) -> int:
    """The number ``nr`` of leading states the noise can reach: the smallest with
    ``A[nr:, :nr] = 0`` and ``B[nr:] = 0`` in every step."""
    nz = Bk.shape[1]
    for nr in range(1, nz):
        if not np.any(Bk[:, nr:]) and not np.any(Ak[:, nr:, :nr]):
            return nr
    return nz


@kernel
def _k_expected_costs(Ak: NDArray, Bk: NDArray, kapk: NDArray, n_imp: int, L_imp: NDArray,
                      L_free: NDArray, Ns: NDArray, Z0: NDArray, Fs: NDArray, rs: NDArray,
                      Ft: NDArray, rt: NDArray, noisy: bool, nr: int, out: NDArray) -> None:
    """Expected cost of each candidate horizon ``Ns[c]`` (kind 0 = impact, 1 = free) with the
    impact-phase gains ``L_imp[:, c]`` and the free-phase gains by steps remaining."""
    C = Ns.shape[0]
    nz = Z0.shape[1]
    w66 = np.zeros((1, Ak.shape[0]))
    exp = np.empty(2)
    nom = np.empty(2)
    dm = np.empty((1, nz))
    dP = np.empty((1, nz, nz))
    J = L_free.shape[0]
    for c in range(C):
        N = Ns[c]
        idx = np.empty(N, dtype=np.int64)
        G = np.empty((N, nz))
        for t in range(N):
            idx[t] = 0 if t < n_imp else 1
            j = min(max(N - 1 - t, 0), J - 1)
            for i in range(nz):
                G[t, i] = L_imp[t, c, i] if t < n_imp else L_free[j, i]
        feL = np.zeros(N)
        _k_moments(Ak, Bk, kapk, idx, G, Z0[c], feL, Fs, rs, w66, Ft, rt, noisy, nr, False, dm,
                   dP, exp, nom)
        out[c] = exp[0] + exp[1]


@kernel
def _k_forms(Z: NDArray, S: NDArray, Sabs: NDArray, out: NDArray, err: NDArray) -> None:
    """``z^T S z`` and ``|z|^T Sabs |z|`` of each candidate (``Z`` ``(C, 6)``, ``S`` and
    ``Sabs`` ``(C, 6, 6)``)."""
    n = Z.shape[1]
    for c in range(Z.shape[0]):
        f = 0.0
        e = 0.0
        for i in range(n):
            zi = Z[c, i]
            ai = abs(zi)
            for j in range(n):
                f += zi * S[c, i, j] * Z[c, j]
                e += ai * Sabs[c, i, j] * abs(Z[c, j])
        out[c] = f
        err[c] = e


@kernel
def _k_riccati_tables(Af: NDArray, Bf: NDArray, Wf: NDArray, Ai: NDArray, Bi: NDArray,
                      Wi: NDArray, S_terminal: NDArray, kf: float, ki: float, n_imp: int,
                      J0: int, S_free: NDArray, L_free: NDArray, S_imp: NDArray,
                      L_imp: NDArray) -> int:
    """Fill rows ``J0..J`` of the gain tables of every horizon (rows below ``J0`` are kept) with
    :func:`_k_step`: ``S_free[j]`` the cost-to-go with ``j`` free steps remaining,
    ``L_free[j - 1]`` its gain, ``S_imp[j]`` and ``L_imp[j]`` the same with the impact phase
    before them. Returns 0 on success, else the first step whose curvature ``H`` is not positive
    (``j`` free steps before the impact, or ``-(j + 1)`` in the impact phase)."""
    J = S_free.shape[0] - 1
    nz = S_terminal.shape[0]
    S = np.empty((nz, nz))
    S_next = np.empty((nz, nz))
    SA = np.empty((nz, nz))
    X = np.empty((nz, nz))
    G = np.empty(nz)
    for j in range(J0, J + 1):
        src = S_terminal if j == 0 else S_free[j - 1]
        for a in range(nz):
            for b in range(nz):
                S[a, b] = src[a, b]
                if j == 0:
                    S_free[0, a, b] = src[a, b]
        # stage 0: the free step that makes S_free[j]; stages 1..n_imp: the impact phase
        for stage in range(0 if j > 0 else 1, n_imp + 1):
            if stage == 0:
                H = _k_step(S, Af, Bf, Wf, kf, SA, X, G, S_next, L_free[j - 1])
            else:
                H = _k_step(S, Ai, Bi, Wi, ki, SA, X, G, S_next, L_imp[j, n_imp - stage])
            if not H > 0:
                return j if stage == 0 else -(j + 1)
            for a in range(nz):
                for b in range(nz):
                    S[a, b] = S_next[a, b]
                    if stage == 0:
                        S_free[j, a, b] = S_next[a, b]
        for a in range(nz):
            for b in range(nz):
                S_imp[j, a, b] = S[a, b]
    return 0


@kernel
def _k_descending_time(b: float, v: float, g: float, height: float) -> float:
    """:func:`ocbounce.statement.ball.time_at_height` on the descending branch (nan if never)."""
    disc = v * v + 2.0 * g * (b - height)
    if disc < 0:
        return np.nan
    t = (v + np.sqrt(disc)) / g
    return t if t >= 0 else np.nan


@kernel
def _k_plan_on_grid(S_imp: NDArray, S_free: NDArray, b: float, v: float, x: NDArray, g: float,
                    alpha: float, apex: float, floor: float, t_imp: float, dt: float,
                    n_imp: int, after_impact: bool, impact_time: float, fixed: bool,
                    r_fix: float, rd_fix: float, bounded: bool, lo_b: float,
                    hi_b: float, z: NDArray) -> tuple[int, int, float, float]:
    """The discrete layer on the grid: the horizon minimizing ``z0' S0 z0`` (Eqs 1, 6, 7),
    ``z0 = [x, r_des, r_dot_des, 1]`` for the plant state ``x`` and the target of Eq 6
    (``z``: a work array of ``n_x + 3`` entries, so that a plan allocates nothing).

    Returns ``(status, N, r_des, r_dot_des)``; status 0 planned, 1 empty admissible range, 2 no
    grid horizon in it, 3 the tables must cover ``N`` free steps, 4 a target above the apex.
    """
    n0 = n_imp if after_impact else 0
    if not np.isnan(impact_time):
        N_lo = max(int(np.rint(impact_time / dt)), n0 + 1)
        N_hi = N_lo
    else:
        # ocbounce.statement.problem.admissible_range, with the same operations
        lo = v / g
        if 0.0 > lo:
            lo = 0.0
        min_time = t_imp if after_impact else dt
        if min_time > lo:
            lo = min_time
        # ocbounce.statement.ball.time_at_height (descending) of the target apex and of the floor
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
    nx = x.shape[0]
    nz = nx + 3
    for r in range(nx):
        z[r] = x[r]
    z[nx], z[nx + 1], z[nz - 1] = r_fix, rd_fix, 1.0
    best, q_best, r_best, rd_best = -1, np.inf, 0.0, 0.0
    for N in range(N_lo, N_hi + 1):
        if not fixed:  # Eqs 1 and 6 (ocbounce.statement.ball.impact_target)
            T = N * dt
            bT = b + v * T - 0.5 * g * T * T
            if bT > tol:
                return 4, 0, 0.0, 0.0
            b6 = bT if bT < apex else apex
            z[nx] = bT
            z[nx + 1] = (alpha * (v - g * T) + np.sqrt(2.0 * g * (apex - b6))) / (1.0 + alpha)
        i = N - n0
        if nz == 6:  # the racket, z = [r, r_dot, f, r_des, r_dot_des, 1]: _k_form written out
            z0, z1, z2, z3, z4 = z[0], z[1], z[2], z[3], z[4]
            q = (tab[i, 0, 0] * z0 * z0 + tab[i, 1, 1] * z1 * z1 + tab[i, 2, 2] * z2 * z2
                 + tab[i, 3, 3] * z3 * z3 + tab[i, 4, 4] * z4 * z4 + tab[i, 5, 5]
                 + 2.0 * (z0 * (tab[i, 0, 1] * z1 + tab[i, 0, 2] * z2 + tab[i, 0, 3] * z3
                                + tab[i, 0, 4] * z4 + tab[i, 0, 5])
                          + z1 * (tab[i, 1, 2] * z2 + tab[i, 1, 3] * z3 + tab[i, 1, 4] * z4
                                  + tab[i, 1, 5])
                          + z2 * (tab[i, 2, 3] * z3 + tab[i, 2, 4] * z4 + tab[i, 2, 5])
                          + z3 * (tab[i, 3, 4] * z4 + tab[i, 3, 5]) + z4 * tab[i, 4, 5]))
        else:
            # z' S z, S symmetric: the diagonal, then twice the upper triangle row by row
            diag = 0.0
            for r in range(nz):
                diag += tab[i, r, r] * z[r] * z[r]
            off = 0.0
            for r in range(nz - 1):
                row = 0.0
                for c in range(r + 1, nz):
                    row += tab[i, r, c] * z[c]
                off += z[r] * row
            q = diag + 2.0 * off
        if best < 0 or q < q_best or np.isnan(q):  # numpy's argmin: first minimum or nan
            best, q_best, r_best, rd_best = N, q, z[nx], z[nx + 1]
            if np.isnan(q):
                break
    return 0, best, r_best, rd_best


def compiled_planner() -> tuple[Any, Any, Any]:
    """The compiled kernels of the grid planner, for a compiled caller (the simulation loop):
    ``(riccati_tables, plan_on_grid, descending_time)``, the kernels of
    :class:`ocbounce.backends.lqg.LQGController`."""
    return _k_riccati_tables, _k_plan_on_grid, _k_descending_time


def _c(a: NDArray, dtype: type = float) -> NDArray:
    return np.ascontiguousarray(a, dtype=dtype)


# --------------------------------------------------------------------------------------------
# The recursion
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
    nz = step.A.shape[-1]
    A, B, W = step.A, step.B, step.W
    Q, N, R = W[:nz, :nz], W[:nz, nz:], W[nz:, nz:]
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
    """``n`` backward steps of a time-invariant step from ``S_terminal`` (compiled).

    Returns
    -------
    (S, L)
        ``S[j]`` is the cost-to-go with ``j`` steps remaining (``S[0] = S_terminal``), shape
        ``(n+1, 6, 6)``; ``L[j]`` is the gain applied when ``j+1`` steps remain, ``(n, 1, 6)``.

    Raises
    ------
    RiccatiBreakdown
        If a curvature ``H`` is not positive.
    """
    nz = step.A.shape[0]
    n = int(n)
    S = np.empty((n + 1, nz, nz))
    L = np.empty((n, nz))
    fail = _k_sweep(_c(step.A), _c(step.B[:, 0]), _c(step.W), float(step.kappa),
                    _c(S_terminal), n, S, L)
    if fail >= 0:
        _, _, H = riccati_step(S[fail], step)
        raise RiccatiBreakdown(f"the Riccati curvature H={H[0, 0]:.3g} is not positive "
                               f"{fail + 1} steps before the impact (is the energy weight "
                               "zero?)")
    return S, L.reshape(n, 1, nz)


class RiccatiBreakdown(SolverFailed, ArithmeticError):
    """The Riccati recursion broke down: its curvature ``H_t`` is not positive (e.g. every
    weight on the input is zero and the input cannot be chosen uniquely)."""


def _pack_steps(steps: Sequence[DiscreteStep]) -> tuple[list[DiscreteStep], NDArray]:
    """The distinct steps of a step list (by identity, in order of appearance) and the kind
    index of every step."""
    ids = np.array([id(st) for st in steps], dtype=np.int64)
    pos = {key: j for j, key in enumerate(dict.fromkeys(ids.tolist()))}
    idx = np.empty(ids.size, dtype=np.int64)
    first: list[DiscreteStep] = []
    for key, j in pos.items():
        sel = ids == key
        idx[sel] = j
        first.append(steps[int(np.argmax(sel))])
    return first, idx


def _step_arrays(kinds: Sequence[DiscreteStep]) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    nz = kinds[0].A.shape[0]
    Ak = np.array([st.A for st in kinds], dtype=float).reshape(-1, nz, nz)
    Bk = np.array([st.B[:, 0] for st in kinds], dtype=float).reshape(-1, nz)
    Wk = np.array([st.W for st in kinds], dtype=float).reshape(-1, nz + 1, nz + 1)
    kap = np.array([st.kappa for st in kinds], dtype=float)
    return Ak, Bk, Wk, kap


def _factors(weights: Sequence[Sequence[NDArray]], size: int) -> tuple[NDArray, NDArray]:
    """``psd_factor`` of ``weights[term][kind]``, padded: ``(n_terms, n_kinds, size, size)``
    and the row counts ``(n_terms, n_kinds)``."""
    n_t = len(weights)
    n_k = len(weights[0]) if n_t else 0
    F = np.zeros((n_t, n_k, size, size))
    r = np.zeros((n_t, n_k), dtype=np.int64)
    for a, row in enumerate(weights):
        for b, W in enumerate(row):
            f = psd_factor(W)
            F[a, b, : f.shape[0]] = f
            r[a, b] = f.shape[0]
    return F, r


def head_recursion(S_start: NDArray, steps: Sequence[DiscreteStep]) -> tuple[NDArray, NDArray]:
    """The backward recursion over ``steps`` (in time order) from ``S_start`` (compiled).

    Returns
    -------
    (S0, gains)
        The cost-to-go before the first step and the gains ``(len(steps), 6)``.

    Raises
    ------
    RiccatiBreakdown
        If a curvature is not positive.
    """
    nz = np.shape(S_start)[-1]
    gains = np.empty((len(steps), nz))
    arrays = {id(st): (_c(st.A), _c(st.B[:, 0]), _c(st.W), float(st.kappa)) for st in steps}
    S = _c(S_start).copy()
    if not _steps_back(S, [arrays[id(st)] for st in steps], gains):
        raise RiccatiBreakdown("the Riccati curvature is not positive")
    return S, gains


def _steps_back(S: NDArray, steps: Sequence[tuple[NDArray, NDArray, NDArray, float]],
                gains: NDArray) -> bool:
    """Riccati steps (:func:`_k_step`) over ``steps`` ``(A, B, W, kappa)``, in time order, from
    the last to the first, on ``S`` in place with the gain of step ``t`` into ``gains[t]``;
    False if a curvature is not positive (``S`` is then the cost-to-go before the failing
    step)."""
    nz = S.shape[0]
    SA, X, S_out = np.empty((nz, nz)), np.empty((nz, nz)), np.empty((nz, nz))
    G = np.empty(nz)
    for t in range(len(steps) - 1, -1, -1):
        A, B, W, kappa = steps[t]
        if not _k_step(S, A, B, W, kappa, SA, X, G, S_out, gains[t]) > 0.0:
            return False
        S[:, :] = S_out
    return True


# --------------------------------------------------------------------------------------------
# Policy evaluation
# --------------------------------------------------------------------------------------------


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
    r"""Exact policy evaluation of ``u_t = -L_t (z_t + e_t)`` by moment propagation (compiled).

    .. math::
        m_{t+1} = (A - BL)m_t,\quad
        P_{t+1} = (A-BL)P_t(A-BL)^\top + BL\Sigma_eL^\top B^\top
                  + \kappa\,B B^\top\,\mathbb E[u_t^2]

    with :math:`\mathbb E[u_t^2] = L(P_t + m_tm_t^\top)L^\top + L\Sigma_eL^\top`. Each expected
    stage cost is :math:`\operatorname{tr}(K^\top W K (P_t + m_tm_t^\top)) +
    \operatorname{tr}(W_{uu} L\Sigma_e L^\top)` with :math:`K = [I; -L]`, evaluated through the
    factor :math:`W = F^\top F` as :math:`|F K m|^2 + |F K U|^2` with the square root
    :math:`P = U U^\top` (propagated by a QR update, never :math:`P` itself), so nothing
    cancels.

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
    nz = np.size(z0)
    n = len(steps)
    G = np.ascontiguousarray(np.asarray(gains, float).reshape(n, nz))
    if estimate_cov is None:
        feL = np.zeros(n)
        has_e = False
    else:
        Se = np.asarray(estimate_cov, float)
        feL = np.einsum("ti,ij,tj->t", G, Se, G)
        has_e = bool(np.any(Se != 0))
    kinds, idx = _pack_steps(steps)
    names = list(steps[0].W_terms) if n else []
    term_names = list(terminal_terms)
    m = np.empty((n + 1, nz))
    P = np.empty((n + 1, nz, nz))
    exp = np.zeros(len(names) + len(term_names))
    nom = np.zeros_like(exp)
    if n:
        Fs, rs = _factors([[st.W_terms[k] for st in kinds] for k in names], nz + 1)
        w66 = np.array([[st.W_terms[k][nz, nz] for st in kinds] for k in names],
                       dtype=float).reshape(len(names), len(kinds))
        Ft, rt = _factors([[terminal_terms[k]] for k in term_names], nz)
        Ak, Bk, _, kap = _step_arrays(kinds)
        noisy = bool(np.any(kap > 0) or has_e)
        _k_moments(Ak, Bk, kap, idx, G, _c(z0), feL,
                   Fs.reshape(len(names), len(kinds), nz + 1, nz + 1),
                   rs.reshape(len(names), len(kinds)), w66, Ft.reshape(len(term_names), nz, nz),
                   rt.reshape(len(term_names)), noisy, _noise_states(Ak, Bk), True, m, P,
                   exp, nom)
    else:
        m[0] = z0
        P[0] = 0.0
        for a, k in enumerate(term_names):
            F = psd_factor(terminal_terms[k])
            nom[len(names) + a] = exp[len(names) + a] = float(np.sum((F @ m[0]) ** 2))
    u = -np.sum(G * m[:n], axis=1)
    keys = names + term_names
    return PolicyEvaluation(mean=m, cov=P, inputs=u,
                            expected_terms={k: float(exp[a]) for a, k in enumerate(keys)},
                            nominal_terms={k: float(nom[a]) for a, k in enumerate(keys)})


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
    nz = np.size(z0)
    rng = np.random.default_rng(rng)
    z = np.tile(np.asarray(z0, float), (n_samples, 1))
    J = np.zeros(n_samples)
    chol = None if estimate_cov is None else np.linalg.cholesky(
        np.asarray(estimate_cov) + 1e-300 * np.eye(nz))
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
# The cost of every candidate horizon of a free-time cycle
# --------------------------------------------------------------------------------------------

FORM_ERROR_FACTOR = 256.0
"""Multiple of the unit roundoff in the bound :math:`|fl(z^\\top S z) - z^\\top S z| \\le
c\\,\\epsilon\\,|z|^\\top |S|\\,|z|` used to decide whether a quadratic form can be trusted. The
form itself contributes ``2 * 6`` roundings; the rest covers the rounding accumulated in ``S``
by the (contractive) recursion, measured below 10 eps on the paper's cycles."""


def impact_phase(S_end: NDArray, impact: DiscreteStep, n_impact: int
                 ) -> tuple[NDArray, NDArray]:
    """The ``n_impact`` impact-phase steps applied to a batch of cost-to-go matrices (compiled,
    all candidates at once).

    Returns
    -------
    (S0, L)
        ``S0`` ``(n, 6, 6)`` at the cycle start and the impact-phase gains ``L`` of shape
        ``(n_impact, n, 6)`` (``L[i]`` applied at step ``i``).

    Raises
    ------
    RiccatiBreakdown
        If a curvature is not positive.
    """
    S0 = np.array(S_end, dtype=float, order="C")  # a copy, overwritten candidate by candidate
    steps = [(_c(impact.A), _c(impact.B[:, 0]), _c(impact.W), float(impact.kappa))] * n_impact
    L = np.empty((S0.shape[0], n_impact, S0.shape[-1]))
    for c in range(S0.shape[0]):
        if not _steps_back(S0[c], steps, L[c]):
            raise RiccatiBreakdown("the Riccati curvature is not positive in the impact phase")
    return S0, np.ascontiguousarray(np.moveaxis(L, 0, 1))


def expected_costs(impact: DiscreteStep, free: DiscreteStep, n_impact: int, L_imp: NDArray,
                   L_free: NDArray, Ns: NDArray, Z0: NDArray, terminal: NDArray) -> NDArray:
    r"""Expected cost of the optimal policy of each horizon, by forward moment propagation
    (compiled).

    Horizon ``Ns[c]`` starts with the ``n_impact`` impact-phase steps (gains ``L_imp[:, c]``)
    and continues with free steps whose gain depends only on the steps remaining
    (``L_free[j]`` with ``j + 1`` steps remaining). The cost is
    :math:`\sum_t \operatorname{tr}(K_t^\top W K_t M_t) + \operatorname{tr}(W_f M_N)`,
    :math:`M_t = P_t + m_t m_t^\top`, a sum of non-negative terms (no cancellation).

    Parameters
    ----------
    impact, free
        The two discrete steps.
    n_impact
        Impact-phase steps.
    L_imp
        ``(n_impact, C, 6)`` impact-phase gains of each candidate.
    L_free
        ``(J, 6)`` or ``(J, 1, 6)`` free-phase gains by steps remaining.
    Ns
        ``(C,)`` horizons.
    Z0
        ``(C, 6)`` initial augmented states.
    terminal
        6x6 total terminal weight.

    Returns
    -------
    ndarray
        ``(C,)`` expected costs.
    """
    nz = impact.A.shape[0]
    Ns = np.asarray(Ns, dtype=np.int64)
    Lf = _c(np.asarray(L_free, float).reshape(-1, nz))
    Ak, Bk, _, kap = _step_arrays([impact, free])
    noisy = bool(impact.kappa > 0 or free.kappa > 0)
    Fs, rs = _factors([[impact.W, free.W]], nz + 1)
    Ft, rt = _factors([[terminal]], nz)
    out = np.empty(Ns.size)
    _k_expected_costs(Ak, Bk, kap, int(n_impact), _c(L_imp), Lf, Ns, _c(Z0), Fs, rs,
                      Ft[:, 0], rt[:, 0], noisy, _noise_states(Ak, Bk), out)
    return out


@dataclass(frozen=True)
class HorizonCosts:
    """The expected optimal cost of every candidate horizon.

    Attributes
    ----------
    horizons
        ``(n,)`` grid horizons ``N`` (steps).
    form
        The quadratic forms :math:`z_0^\\top S_0^{(N)} z_0`.
    form_error
        Their rounding-error bounds.
    cost
        The cost used to choose: the form where its bound decides, else the forward
        evaluation (NaN for horizons the bounds rule out, which are never the minimum).
    evaluated
        Which horizons were evaluated forward.
    best
        Index of the minimum of ``cost``.
    """

    horizons: NDArray
    form: NDArray
    form_error: NDArray
    cost: NDArray
    evaluated: NDArray
    best: int

    @property
    def landscape(self) -> NDArray:
        """The cost of every horizon: ``cost`` where evaluated forward, else the form."""
        return np.where(self.evaluated, self.cost, self.form)


def horizon_costs(impact: DiscreteStep, free: DiscreteStep, n_impact: int, S_free: NDArray,
                  L_free: NDArray, Ns: NDArray, Z0: NDArray, terminal: NDArray,
                  evaluate_all: bool = False) -> HorizonCosts:
    """The expected cost of every horizon ``Ns`` and the best one, decided on a stable cost.

    The quadratic forms are computed for every horizon with their rounding-error bounds
    (:data:`FORM_ERROR_FACTOR`); the horizons whose interval ``form +- bound`` reaches below the
    smallest upper bound are candidates for the minimum, and when there is more than one they
    are all evaluated forward (:func:`expected_costs`) and the minimum taken on that stable
    cost. With ``evaluate_all`` every horizon is evaluated forward.

    Raises
    ------
    RiccatiBreakdown
        If a curvature is not positive or a cost is not finite.
    """
    Ns = np.asarray(Ns, dtype=int)
    S0, L_imp = impact_phase(S_free[Ns - n_impact], impact, n_impact)
    # the recursion subtracts matrices as large as the largest cost-to-go met on the way, so
    # the rounding of S is bounded by that magnitude, not by |S| itself
    running = np.maximum.accumulate(np.abs(S_free[: int(np.max(Ns)) - n_impact + 1]), axis=0)
    big = np.maximum(running[Ns - n_impact], np.abs(S0))
    form = np.empty(Ns.size)
    err = np.empty(Ns.size)
    _k_forms(_c(Z0), S0, big, form, err)
    err *= FORM_ERROR_FACTOR * np.finfo(float).eps
    if not (np.all(np.isfinite(form)) and np.all(np.isfinite(err))):
        raise RiccatiBreakdown("the cost-to-go is not finite on the grid")
    if evaluate_all:
        cand = np.ones(Ns.size, dtype=bool)
    else:
        cand = form - err <= np.min(form + err)
    cost = np.where(cand, np.nan, form)
    evaluated = np.zeros(Ns.size, dtype=bool)
    if cand.sum() == 1:
        cost = form.copy()
        best = int(np.flatnonzero(cand)[0])
    else:
        idx = np.flatnonzero(cand)
        cost[idx] = expected_costs(impact, free, n_impact, L_imp[:, idx], L_free, Ns[idx],
                                   Z0[idx], terminal)
        if not np.all(np.isfinite(cost[idx])):
            raise RiccatiBreakdown("the expected cost is not finite on the grid")
        evaluated[idx] = True
        best = int(idx[np.argmin(cost[idx])])
    return HorizonCosts(horizons=Ns, form=form, form_error=err, cost=cost, evaluated=evaluated,
                        best=best)


# --------------------------------------------------------------------------------------------
# Sub-grid horizons
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PartialStepModel:
    """What a partial free step of any duration ``h`` needs, for :func:`horizon_forms`.

    Attributes
    ----------
    A, B
        Continuous-time free-phase matrices, 6x6 and ``(6,)``.
    W
        Continuous-time total running weight, 7x7.
    exact
        Integrate the running cost over the step (Van Loan) instead of ``W h``.
    c2
        Variance factor ``c^2`` of the signal-dependent noise (0 without noise).
    dt
        The grid step the per-step noise reading refers to.
    brownian
        Noise variance ``c^2 / h`` instead of ``c^2 h / dt``.
    """

    A: NDArray
    B: NDArray
    W: NDArray
    exact: bool
    c2: float
    dt: float
    brownian: bool


def horizon_forms(js: NDArray, deltas: NDArray, Z: NDArray, S_free: NDArray,
                  partial: PartialStepModel, impact: DiscreteStep, n_impact: int) -> NDArray:
    """Quadratic forms ``z^T S_0 z`` of sub-grid horizons (compiled).

    Horizon ``p`` is the ``n_impact`` impact-phase steps, a partial free step of
    ``deltas[p]`` seconds (none when 0) discretized from ``partial``, then ``js[p]`` free grid
    steps whose cost-to-go is ``S_free[js[p]]``.

    Returns
    -------
    ndarray
        The forms; NaN where a curvature is not positive.
    """
    n_z = S_free.shape[1]
    impact_arrays = (_c(impact.A), _c(impact.B[:, 0]), _c(impact.W), float(impact.kappa))
    S0 = np.empty((len(js), n_z, n_z))
    ok = np.ones(len(js), dtype=bool)
    gains = np.empty((n_impact + 1, n_z))
    for p, (j, h) in enumerate(zip(np.asarray(js, dtype=np.int64).tolist(),
                                   np.asarray(deltas, dtype=float).tolist(), strict=True)):
        steps = [impact_arrays] * int(n_impact)
        if h > 0.0:
            steps.append(_partial_step(partial, h))
        S = _c(S_free[j]).copy()
        ok[p] = _steps_back(S, steps, gains)
        S0[p] = S
    out = np.empty(len(js))
    _k_forms(_c(Z), S0, np.abs(S0), out, np.empty(len(js)))
    out[~ok] = np.nan
    return out


def _partial_step(partial: PartialStepModel, h: float) -> tuple[NDArray, NDArray, NDArray, float]:
    """The free step of duration ``h`` as :func:`_k_step` takes it: zero-order hold (``A``,
    ``B``), its stage weight (``W h``, or the Van Loan integral of ``W``) and its noise factor.

    Discretized by :func:`_taylor_expm`, the refinement's own exponential since it was first
    written (a compiled loop then): its numbers, which the refined impact times depend on,
    are kept to the last bit.
    """
    n = partial.A.shape[0]
    k = n + 1
    F = np.zeros((k, k))
    F[:n, :n] = partial.A
    F[:n, n] = partial.B
    E = _taylor_expm(F * h)
    if partial.exact:
        M = np.zeros((2 * k, 2 * k))
        M[:k, :k] = -F.T
        M[:k, k:] = partial.W
        M[k:, k:] = F
        E2 = _taylor_expm(M * h)
        Wd = _ordered_matmul(E2[k:, k:].T, E2[:k, k:])
        Wd = 0.5 * (Wd + Wd.T)
    else:
        Wd = partial.W * h
    kappa = partial.c2 / h if partial.brownian else partial.c2 * h / partial.dt
    return _c(E[:n, :n]), _c(E[:n, n]), _c(Wd), float(kappa)


def _ordered_matmul(X: NDArray, Y: NDArray) -> NDArray:
    """``X @ Y`` summed in the order of the plain loop ``acc += X[i, p] * Y[p, j]``, ``p``
    ascending from 0.0 (no BLAS, no fused multiply-add): the same bits as that loop."""
    out = np.zeros((X.shape[0], Y.shape[1]))
    for p in range(X.shape[1]):
        out += np.multiply.outer(X[:, p], Y[p])
    return out


def _taylor_expm(M: NDArray) -> NDArray:
    """``expm(M)`` by scaling and squaring of the Taylor series, for small ``M``: the norm is
    scaled below 1/4 and the series summed until a term falls below 1e-18 of the sum."""
    nrm = 0.0
    col = np.zeros(M.shape[1])
    for i in range(M.shape[0]):
        col += np.abs(M[i])
    nrm = float(np.max(col))
    sq = 0
    while nrm > 0.25 and sq < 1074:
        nrm *= 0.5
        sq += 1
    X = M * 0.5 ** sq
    term = np.eye(M.shape[0])
    E = np.eye(M.shape[0])
    for k in range(1, 30):
        term = _ordered_matmul(term, X) / k
        E += term
        if np.abs(term).max() <= 1e-18 * max(1.0, np.abs(E).max()):
            break
    for _ in range(sq):
        E = _ordered_matmul(E, E)
    return E
