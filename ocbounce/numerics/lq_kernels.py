r"""The compiled kernels of the LQ grid methods, and the arrays they take.

The loops over time steps are compiled with numba (:func:`ocbounce.numerics.jit.kernel`, cached
on disk): the Riccati step :func:`_k_step` and the sweep of a time-invariant step, the forward
propagation of the moments of a linear policy with its square-root covariance update
(:func:`_k_moments`), the expected cost of candidate horizons, the quadratic forms and the
grid planner of the simulation loop. They do the arithmetic in the order of a dense
implementation; the forward pass keeps the covariance to the states the noise reaches (adding
an exact zero changes no sum). The work done once per problem (a few Riccati steps, the
discretization of a partial step) runs in Python around them: a kernel pays only in loops run
many times.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ocbounce.errors import SolverFailed
from ocbounce.numerics.discretize import DiscreteStep, psd_factor
from ocbounce.numerics.jit import kernel

__all__ = ["RiccatiBreakdown", "norm_1"]


# --------------------------------------------------------------------------------------------
# The Riccati step and the sweep
# --------------------------------------------------------------------------------------------


@kernel(inline=True)
def norm_1(M):  # pragma: no cover - compiled
    """The 1-norm of the square matrix ``M`` (its largest absolute column sum)."""
    n = M.shape[0]
    norm = 0.0
    for c in range(n):
        col = 0.0
        for r in range(n):
            col += abs(M[r, c])
        norm = max(norm, col)
    return norm


def _step_kernel(size: int) -> Any:
    """The Riccati step kernel, for any ``n_z`` (``size=0``) or on loops of the literal size
    ``size`` (the racket's ``n_z = 6``: the compiler unrolls them, 2x faster; the same
    arithmetic, so the same bits). The code is written once; ``size`` is a constant of the
    closure, which numba freezes (and keys the disk cache on)."""

    @kernel
    def step(S: NDArray, A: NDArray, B: NDArray, W: NDArray, kappa: float, SA: NDArray,
             X: NDArray, G: NDArray, S_out: NDArray, L_out: NDArray) -> float:
        """One Riccati step ``S_{t+1} -> (S_t, L_t)`` (Eqs 10-11) into ``S_out``, ``L_out``;
        returns ``H_t``. ``SA``, ``X`` (``n_z x n_z``) and ``G`` (``n_z``) are work arrays.
        (Dense loops: faster than skipping the zeros of ``A``, and the same bits.)"""
        n = S.shape[0] if size == 0 else size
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

    return step


_k_step = _step_kernel(0)
"""One Riccati step for any size of the augmented state."""
_k_step6 = _step_kernel(6)
"""One Riccati step for ``n_z = 6`` (the racket of Eqs 8-9 with its target), unrolled."""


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
        if nz == 6:
            H = _k_step6(S_all[j], A, B, W, kappa, SA, X, G, S_all[j + 1], L_all[j])
        else:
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


@kernel(inline=True)
def _k_grid_range(b: float, v: float, g: float, apex: float, floor: float, t_imp: float,
                  dt: float, n0: int, after_impact: bool, impact_time: float, bounded: bool,
                  lo_b: float, hi_b: float) -> tuple[int, int, int]:
    """``(status, N_lo, N_hi)``: the grid horizons the planner searches, the one of a fixed
    ``impact_time``, else those of the admissible range (status 1 if it is empty, 2 if it holds
    no grid horizon)."""
    if not np.isnan(impact_time):
        N_lo = max(int(np.rint(impact_time / dt)), n0 + 1)
        return 0, N_lo, N_lo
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
        return 1, 0, 0
    N_lo = max(int(np.ceil(lo / dt - 1e-9)), n0 + 1)
    N_hi = int(np.floor(hi / dt + 1e-9))
    if N_hi < N_lo:
        return 2, 0, 0
    return 0, N_lo, N_hi


@kernel(inline=True)
def _k_form_z(tab: NDArray, i: int, z: NDArray, nz: int) -> float:
    """``z' tab[i] z`` over the first ``nz`` entries, for a symmetric ``tab[i]``: the diagonal,
    then twice the upper triangle row by row (written out for the racket's ``n_z = 6`` with
    ``z[5] = 1``: the same operations, on loops the compiler need not run)."""
    if nz == 6:  # the racket, z = [r, r_dot, f, r_des, r_dot_des, 1]
        z0, z1, z2, z3, z4 = z[0], z[1], z[2], z[3], z[4]
        return (tab[i, 0, 0] * z0 * z0 + tab[i, 1, 1] * z1 * z1 + tab[i, 2, 2] * z2 * z2
                + tab[i, 3, 3] * z3 * z3 + tab[i, 4, 4] * z4 * z4 + tab[i, 5, 5]
                + 2.0 * (z0 * (tab[i, 0, 1] * z1 + tab[i, 0, 2] * z2 + tab[i, 0, 3] * z3
                               + tab[i, 0, 4] * z4 + tab[i, 0, 5])
                         + z1 * (tab[i, 1, 2] * z2 + tab[i, 1, 3] * z3 + tab[i, 1, 4] * z4
                                 + tab[i, 1, 5])
                         + z2 * (tab[i, 2, 3] * z3 + tab[i, 2, 4] * z4 + tab[i, 2, 5])
                         + z3 * (tab[i, 3, 4] * z4 + tab[i, 3, 5]) + z4 * tab[i, 4, 5]))
    diag = 0.0
    for r in range(nz):
        diag += tab[i, r, r] * z[r] * z[r]
    off = 0.0
    for r in range(nz - 1):
        row = 0.0
        for c in range(r + 1, nz):
            row += tab[i, r, c] * z[c]
        off += z[r] * row
    return diag + 2.0 * off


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
    status, N_lo, N_hi = _k_grid_range(b, v, g, apex, floor, t_imp, dt, n0, after_impact,
                                       impact_time, bounded, lo_b, hi_b)
    if status:
        return status, 0, 0.0, 0.0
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
        q = _k_form_z(tab, i, z, nz)
        if best < 0 or q < q_best or np.isnan(q):  # numpy's argmin: first minimum or nan
            best, q_best, r_best, rd_best = N, q, z[nx], z[nx + 1]
            if np.isnan(q):
                break
    return 0, best, r_best, rd_best


def _c(a: NDArray, dtype: type = float) -> NDArray:
    return np.ascontiguousarray(a, dtype=dtype)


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


@kernel(inline=True)
def _k_nonzeros(A: NDArray) -> tuple[NDArray, NDArray]:
    """Row indices of the nonzero entries of each column of ``A`` (``idx[j, :cnt[j]]``)."""
    n = A.shape[0]
    idx = np.zeros((A.shape[1], n), dtype=np.int64)
    cnt = np.zeros(A.shape[1], dtype=np.int64)
    for j in range(A.shape[1]):
        for k in range(n):
            if A[k, j] != 0.0:
                idx[j, cnt[j]] = k
                cnt[j] += 1
    return idx, cnt


@kernel(inline=True)
def _k_vec_nonzeros(b: NDArray) -> tuple[NDArray, int]:
    """Indices of the nonzero entries of a vector (``idx[:count]``) and their count."""
    idx = np.zeros(b.shape[0], dtype=np.int64)
    c = 0
    for k in range(b.shape[0]):
        if b[k] != 0.0:
            idx[c] = k
            c += 1
    return idx, c


@kernel(inline=True)
def _k_lanes_times(row: NDArray, a: NDArray, nz: NDArray, cnt: int, M: NDArray, fixed: int,
                   left: bool) -> None:
    """``row = sum_k a[k] M[fixed, k]`` (``left``) or ``sum_k a[k] M[k, fixed]``, lane by lane,
    over the nonzero entries ``k = nz[:cnt]`` of the vector ``a``: one entry of ``S A``,
    ``A^T (S A)``, ``S b`` or ``b^T (S A)`` for every candidate at once."""
    C = row.shape[0]
    for c in range(C):
        row[c] = 0.0
    for q in range(cnt):
        k = nz[q]
        w = a[k]
        src = M[fixed, k] if left else M[k, fixed]
        for c in range(C):
            row[c] += src[c] * w


@kernel
def _k_impact_batch(A: NDArray, B: NDArray, W: NDArray, kappa: float, S: NDArray, n_imp: int,
                    L_out: NDArray) -> int:
    """``n_imp`` Riccati steps applied to ``C`` cost-to-go matrices at once: the operations of
    :func:`_k_step` (skipping the exact zeros of ``A`` and ``B``: the same sums), with the
    candidates innermost so that the loops run over contiguous memory. It pays for itself:
    the impact phase of the g1 scan (about 830 candidates x 15 steps) takes 0.9 ms against
    5.7 ms for :func:`_k_step` candidate by candidate (``benchmarks/bench_lqg.py``).

    ``S`` is ``(6, 6, C)`` (candidates last, so the inner loops run over contiguous memory) and
    is overwritten with the result; ``L_out`` is ``(n_imp, 6, C)``. Returns -1, or the step at
    which a curvature is not positive."""
    n = S.shape[0]
    C = S.shape[2]
    nzA, cA = _k_nonzeros(A)
    nzB, cB = _k_vec_nonzeros(B)
    SA = np.empty((n, n, C))
    X = np.empty((n, n, C))
    G = np.empty((n, C))
    H = np.empty(C)
    sb = np.empty(C)
    for step in range(n_imp - 1, -1, -1):
        for i in range(n):
            for j in range(n):
                _k_lanes_times(SA[i, j], A[:, j], nzA[j], cA[j], S, i, True)
        for c in range(C):
            H[c] = 0.0
        for q in range(cB):
            k = nzB[q]
            _k_lanes_times(sb, B, nzB, cB, S, k, True)
            bk = B[k]
            for c in range(C):
                H[c] += bk * sb[c]
        for c in range(C):
            H[c] = W[n, n] + (1.0 + kappa) * H[c]
        bad = False
        for c in range(C):
            if not H[c] > 0.0:
                bad = True
        if bad:
            return step
        for j in range(n):
            g = G[j]
            _k_lanes_times(g, B, nzB, cB, SA, j, False)
            wj = W[j, n]
            lo = L_out[step, j]
            for c in range(C):
                g[c] = g[c] + wj
                lo[c] = g[c] / H[c]
        for i in range(n):
            for j in range(n):
                row = X[i, j]
                _k_lanes_times(row, A[:, i], nzA[i], cA[i], SA, j, False)
                wij = W[i, j]
                gi = G[i]
                lj = L_out[step, j]
                for c in range(C):
                    row[c] = wij + row[c] - gi[c] * lj[c]
        for i in range(n):
            for j in range(n):
                dst = S[i, j]
                a = X[i, j]
                b = X[j, i]
                for c in range(C):
                    dst[c] = 0.5 * (a[c] + b[c])
    return -1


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


