r"""The compiled closed loop of one cycle with the estimator (numba, cached on disk).

One cycle of the plant of :mod:`ocbounce.numerics.estimation` run on sampled noise: the true plant
with
control-multiplicative motor noise (and optional additive motor noise), delayed noisy
observations (additive and state-dependent noise), the filter update with the gains ``K_t``
and internal estimation noise, and the law ``u_t = -L_t \hat x_t``:

* ``current``: :math:`u_t = -L_t\hat x_t`, :math:`x_{t+1} = A x_t + B u_t + \sum_i
  \varepsilon_i C_i u_t + \xi_t`, prior :math:`\bar x_{t+1} = A\hat x_t + B u_t`, update
  :math:`\hat x_{t+1} = \bar x_{t+1} + K_{t+1}(y_{t+1} - H\bar x_{t+1}) + \eta_{t+1}`
  (``y_0`` updates the initial estimate with ``K_0``; no update at the horizon ``N``);
* ``predictor``: :math:`\hat x_{t+1} = A\hat x_t + B u_t + K_t(y_t - H\hat x_t) + \eta_t`.

In Todorov's (2005) terms: the plant step is his dynamics with control-dependent and additive
noise, the observation his observation with additive and state-dependent noise
(:math:`y_t = H x_t + \omega_t + \sum_j \epsilon^j_t D_j x_t`), the ``predictor`` update his
estimator with internal noise and the command his law :math:`u_t = -L_t\hat x_t`; the
``current`` update corrects the prior with ``y_t`` before the command instead (the estimation
page, ``docs/estimation.md``, writes the equations out). The realized cost is his quadratic
cost on one trajectory (with the cross and terminal weights of the grid), so its mean over
trials estimates his expected cost of the law and filter pair.

Every dimension is taken from the array shapes. The random numbers are drawn from a
``numpy.random.Generator`` (a seed makes one), inside the compiled loop, so a seed gives the
same trajectories in every process.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from ocbounce.errors import ProblemError
from ocbounce.numerics.jit import kernel
from ocbounce.statement.sensing import AugmentedSystem

EPS = 2.220446049250313e-16
"""Machine precision of float64 (``numpy.finfo(float).eps``)."""

__all__ = ["CycleNoise", "cycle_noise", "closed_loop_cycle", "closed_loop_batch"]


# --------------------------------------------------------------------------------------------
# Kernels (compiled on first call, cached on disk)
# --------------------------------------------------------------------------------------------


@kernel(inline=True)
def _k_spmv(idx: NDArray, val: NDArray, cnt: NDArray, x: NDArray, out: NDArray,
            add: bool) -> None:
    """``out (+)= M x`` for a row-sparse ``M`` (``idx[i, :cnt[i]]``, ``val[i, :cnt[i]]``)."""
    for i in range(cnt.shape[0]):
        acc = 0.0
        for q in range(cnt[i]):
            acc += val[i, q] * x[idx[i, q]]
        if add:
            out[i] += acc
        else:
            out[i] = acc


@kernel(inline=True)
def _k_noise(rng: Any, F: Any, w: NDArray, out: NDArray) -> None:
    """``out += F w`` with ``w`` standard normal: ``F = (idx, val, cnt, n_cols)`` row-sparse on
    its ``n_cols`` nonzero columns (``w`` a work vector of at least that size)."""
    for j in range(F[3]):
        w[j] = rng.standard_normal()
    _k_spmv(F[0], F[1], F[2], w, out, True)


@kernel(inline=True)
def _k_observe(rng: Any, Hs: Any, Ds: Any, Os: Any, x: NDArray, y: NDArray, w: NDArray,
               tmp: NDArray) -> None:
    """``y = H x + omega + sum_j eps_j D_j x`` (Todorov 2005, his observation equation)."""
    _k_spmv(Hs[0], Hs[1], Hs[2], x, y, False)
    _k_noise(rng, Os, w, y)
    for j in range(Ds[2].shape[0]):
        e = rng.standard_normal()
        _k_spmv(Ds[0][j], Ds[1][j], Ds[2][j], x, tmp, False)
        for i in range(y.shape[0]):
            y[i] += e * tmp[i]


@kernel(inline=True)
def _k_correct(Kt: NDArray, y: NDArray, r: NDArray, base: NDArray, xh: NDArray) -> None:
    """``xh = base + Kt (y - r)``, with ``r`` the predicted observation (overwritten by the
    innovation)."""
    for i in range(r.shape[0]):
        r[i] = y[i] - r[i]
    for i in range(xh.shape[0]):
        acc = 0.0
        for j in range(r.shape[0]):
            acc += Kt[i, j] * r[j]
        xh[i] = base[i] + acc


@kernel(inline=True)
def _k_copy(src: NDArray, dst: NDArray) -> None:
    for i in range(src.shape[0]):
        dst[i] = src[i]


@kernel(inline=True)
def _k_stage_cost(Wi: NDArray, Wv: NDArray, Wc: NDArray, x: NDArray, u: NDArray, xu: NDArray,
                  wu: NDArray) -> float:
    """``[x; u]' W [x; u]`` for a row-sparse ``W``."""
    n = x.shape[0]
    for i in range(n):
        xu[i] = x[i]
    for a in range(u.shape[0]):
        xu[n + a] = u[a]
    _k_spmv(Wi, Wv, Wc, xu, wu, False)
    c = 0.0
    for i in range(xu.shape[0]):
        c += xu[i] * wu[i]
    return c


@kernel(inline=True)
def _k_plant_step(rng: Any, Ai: NDArray, Av: NDArray, Ac: NDArray, Bs: NDArray, Ct: NDArray,
                  u: NDArray, x: NDArray, xh: NDArray, xn: NDArray, xb: NDArray) -> None:
    """The plant's step with its control-multiplicative noise, ``xn = A x + B u + sum_q e_q
    C_q u``, and the prior of the estimate, ``xb = A xh + B u``."""
    _k_spmv(Ai, Av, Ac, x, xn, False)
    _k_spmv(Ai, Av, Ac, xh, xb, False)
    for i in range(x.shape[0]):
        acc = 0.0
        for a in range(u.shape[0]):
            acc += Bs[i, a] * u[a]
        xn[i] += acc
        xb[i] += acc
    for q in range(Ct.shape[0]):
        e = rng.standard_normal()
        Cq = Ct[q]
        for i in range(x.shape[0]):
            acc = 0.0
            for a in range(u.shape[0]):
                acc += Cq[i, a] * u[a]
            xn[i] += e * acc


@kernel
def _k_cycle(rng: Any, As: Any, Bt: NDArray, Cs: NDArray, Ps: Any, has_proc: bool, Hs: Any,
             Ds: Any, Os: Any, Es: Any, has_est: bool, L: NDArray, K: NDArray, Ws: Any,
             Wfs: Any, x0: NDArray, xh0: NDArray, current: bool, store: bool, X: NDArray,
             XH: NDArray, U: NDArray, x_end: NDArray, xh_end: NDArray) -> float:
    """One cycle; returns its realized cost (trajectories into ``X``, ``XH``, ``U`` when
    ``store``, the final state and estimate into ``x_end``, ``xh_end``).

    Row-sparse matrices are tuples ``(idx, val, cnt)``; ``As``, ``Ws`` and ``Ps`` are per step
    (a leading step axis), ``Ds`` per output."""
    N, n, m = Bt.shape
    k = Hs[2].shape[0]
    x = x0.copy()
    xh = xh0.copy()
    xn, xb, wn = np.empty(n), np.empty(n), np.empty(n)
    xu, wu = np.empty(n + m), np.empty(n + m)
    u = np.empty(m)
    y, r, tmp, wk = np.empty(k), np.empty(k), np.empty(k), np.empty(k)
    cost = 0.0
    if current:
        _k_observe(rng, Hs, Ds, Os, x, y, wk, tmp)
        _k_spmv(Hs[0], Hs[1], Hs[2], xh, r, False)
        _k_correct(K[0], y, r, xh, xh)
        if has_est:
            _k_noise(rng, Es, wn, xh)
    for t in range(N):
        Lt = L[t]
        for a in range(m):
            acc = 0.0
            for p in range(n):
                acc -= Lt[a, p] * xh[p]
            u[a] = acc
        if store:
            _k_copy(x, X[t])
            _k_copy(xh, XH[t])
            _k_copy(u, U[t])
        cost += _k_stage_cost(Ws[0][t], Ws[1][t], Ws[2][t], x, u, xu, wu)
        if not current:
            _k_observe(rng, Hs, Ds, Os, x, y, wk, tmp)
        _k_plant_step(rng, As[0][t], As[1][t], As[2][t], Bt[t], Cs[t], u, x, xh, xn, xb)
        if has_proc:
            _k_noise(rng, (Ps[0][t], Ps[1][t], Ps[2][t], Ps[3]), wn, xn)
        if current:
            if t + 1 < N:
                _k_observe(rng, Hs, Ds, Os, xn, y, wk, tmp)
                _k_spmv(Hs[0], Hs[1], Hs[2], xb, r, False)
                Kt = K[t + 1]
            else:
                Kt = K[t]
                for i in range(k):
                    r[i] = y[i] = 0.0
        else:
            _k_spmv(Hs[0], Hs[1], Hs[2], xh, r, False)
            Kt = K[t]
        _k_correct(Kt, y, r, xb, xh)
        if has_est and (t + 1 < N or not current):
            _k_noise(rng, Es, wn, xh)
        _k_copy(xn, x)
    _k_spmv(Wfs[0], Wfs[1], Wfs[2], x, xn, False)
    c = 0.0
    for i in range(n):
        c += x[i] * xn[i]
    cost += c
    if store:
        _k_copy(x, X[N])
        _k_copy(xh, XH[N])
    _k_copy(x, x_end)
    _k_copy(xh, xh_end)
    return cost


@kernel
def _k_batch(rng: Any, As: Any, Bt: NDArray, Cs: NDArray, Ps: Any, has_proc: bool, Hs: Any,
             Ds: Any, Os: Any, Es: Any, has_est: bool, L: NDArray, K: NDArray, Ws: Any,
             Wfs: Any, x0: NDArray, xh0: NDArray, current: bool, costs: NDArray,
             x_end: NDArray, xh_end: NDArray) -> None:
    """``costs.shape[0]`` independent cycles from the same initial state and estimate."""
    n = x0.shape[0]
    m = Bt.shape[2]
    X = np.empty((1, n))
    XH = np.empty((1, n))
    U = np.empty((1, m))
    for trial in range(costs.shape[0]):
        costs[trial] = _k_cycle(rng, As, Bt, Cs, Ps, has_proc, Hs, Ds, Os, Es, has_est, L, K,
                                Ws, Wfs, x0, xh0, current, False, X, XH, U, x_end[trial],
                                xh_end[trial])


@kernel
def _k_one(rng: Any, As: Any, Bt: NDArray, Cs: NDArray, Ps: Any, has_proc: bool, Hs: Any,
           Ds: Any, Os: Any, Es: Any, has_est: bool, L: NDArray, K: NDArray, Ws: Any,
           Wfs: Any, x0: NDArray, xh0: NDArray, current: bool, X: NDArray, XH: NDArray,
           U: NDArray) -> float:
    x_end = np.empty(x0.shape[0])
    xh_end = np.empty(x0.shape[0])
    return _k_cycle(rng, As, Bt, Cs, Ps, has_proc, Hs, Ds, Os, Es, has_est, L, K, Ws, Wfs,
                    x0, xh0, current, True, X, XH, U, x_end, xh_end)


# --------------------------------------------------------------------------------------------
# The forward (filter) and backward (law) passes of ocbounce.numerics.estimation, in blocks of the
# joint
# state w = [x_hat; e]: every product is n x n (the 2n x 2n block matrices are never formed)
# --------------------------------------------------------------------------------------------


@kernel
def _k_psd_solve(S: NDArray, R: NDArray, floor: float) -> NDArray:
    """``X`` with ``X S = R`` for a symmetric positive semidefinite ``S`` (its pseudo-inverse
    on the null space, where the gain does not matter).

    Eigenvalues at most ``max(k eps lambda_max, floor)`` (``k`` the size of ``S``, ``eps`` the
    machine precision) count as zero: ``S`` is computed with a rounding error of that order
    (``floor`` the caller's bound of the rounding of the terms it summed), so a smaller
    eigenvalue is indistinguishable from zero and its inverse would divide rounding errors
    into the gain.
    """
    lam, V = np.linalg.eigh(S)
    top = 0.0
    for i in range(lam.shape[0]):
        top = max(top, lam[i])
    cut = max(lam.shape[0] * EPS * top, floor, 1e-300)
    RV = R @ V
    for j in range(lam.shape[0]):
        f = 1.0 / lam[j] if lam[j] > cut else 0.0
        for i in range(RV.shape[0]):
            RV[i, j] *= f
    return RV @ V.T


@kernel
def _k_sym(X: NDArray) -> None:
    n = X.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            s = 0.5 * (X[i, j] + X[j, i])
            X[i, j] = s
            X[j, i] = s


@kernel
def _k_gain(H: NDArray, D: NDArray, R: NDArray, S22: NDArray, Exx: NDArray) -> NDArray:
    """``S22 H' (H S22 H' + R + sum_j D_j Exx D_j')^{-1}``: Todorov's (2005) filter gain (his
    filter given the controller) without its leading ``A``, from the prior error covariance
    ``S22`` and ``Exx = E[x x']`` in the state-dependent noise term."""
    SH = S22 @ H.T
    Sn = H @ SH + R
    for j in range(D.shape[0]):
        Dj = np.ascontiguousarray(D[j])
        Sn += Dj @ Exx @ Dj.T
    _k_sym(Sn)
    # the rounding of H S22 H': n eps max_j (|H| |S22| |H|')_jj (eigenvalues below it are zero)
    Ha = np.abs(H)
    C = Ha @ np.abs(S22) @ Ha.T
    sc = 0.0
    for j in range(C.shape[0]):
        sc = max(sc, C[j, j])
    return _k_psd_solve(Sn, SH, S22.shape[0] * EPS * sc)


@kernel
def _k_update_noise(K: NDArray, D: NDArray, R: NDArray, E: NDArray, Exx: NDArray) -> NDArray:
    """``K (R + sum_j D_j Exx D_j') K' + E``: the noise an update adds to the estimate (the
    observation noise through the gain, and the internal noise ``E``, his ``Omega^eta``)."""
    Rt = R.copy()
    for j in range(D.shape[0]):
        Dj = np.ascontiguousarray(D[j])
        Rt += Dj @ Exx @ Dj.T
    V = K @ Rt @ K.T + E
    _k_sym(V)
    return V


@kernel
def _k_exx(mu1: NDArray, S11: NDArray, S12: NDArray, S22: NDArray) -> NDArray:
    """``E[x x']`` with ``x = x_hat + e`` (``e`` zero-mean)."""
    X = S11 + S12 + S12.T + S22 + np.outer(mu1, mu1)
    _k_sym(X)
    return X


@kernel
def _k_noise_free(H: NDArray, D: NDArray, R: NDArray, S22: NDArray, Exx: NDArray) -> bool:
    """An output whose noise variance is below the rounding of its predicted variance."""
    SH = S22 @ H.T
    for j in range(H.shape[0]):
        r = R[j, j]
        for q in range(D.shape[0]):
            Dx = np.ascontiguousarray(D[q, j]) @ Exx
            for i in range(Dx.shape[0]):
                r += Dx[i] * D[q, j, i]
        v = 0.0
        for i in range(H.shape[1]):
            v += H[j, i] * SH[i, j]
        if not r > H.shape[1] * EPS * abs(v):
            return True
    return False


@kernel
def _k_indefinite(S11: NDArray, S22: NDArray) -> bool:
    """A negative variance on the diagonal of ``S11`` or ``S22`` (surely not semidefinite)."""
    for i in range(S11.shape[0]):
        if S11[i, i] < 0.0 or S22[i, i] < 0.0:
            return True
    return False


@kernel
def _k_psd_project(S11: NDArray, S12: NDArray, S22: NDArray) -> None:
    """The joint covariance ``[[S11, S12], [S12', S22]]`` with its negative eigenvalues set to
    zero, in place."""
    n = S11.shape[0]
    S = np.empty((2 * n, 2 * n))
    _k_blocks(S11, S12, S22, S)
    _k_sym(S)
    lam, V = np.linalg.eigh(S)
    for j in range(2 * n):
        f = lam[j] if lam[j] > 0.0 else 0.0
        for i in range(2 * n):
            V[i, j] *= np.sqrt(f)
    P = V @ V.T
    for i in range(n):
        for j in range(n):
            S11[i, j] = P[i, j]
            S12[i, j] = P[i, n + j]
            S22[i, j] = P[n + i, n + j]


@kernel
def _k_correct_moments(H: NDArray, D: NDArray, R: NDArray, E: NDArray, mu: NDArray,
                       S11: NDArray, S12: NDArray, S22: NDArray
                       ) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """The ``current`` update of the moments by the observation: the gain ``K`` and the new
    ``S11``, ``S12``, ``S22`` (not yet symmetrized)."""
    n = S11.shape[0]
    Exx = _k_exx(mu, S11, S12, S22)
    K = _k_gain(H, D, R, S22, Exx)
    G = K @ H
    V = _k_update_noise(K, D, R, E, Exx)
    IG = np.eye(n) - G
    S11n = S11 + G @ S12.T + S12 @ G.T + G @ S22 @ G.T + V
    S12n = (S12 + G @ S22) @ IG.T - V
    S22n = IG @ S22 @ IG.T + V
    if _k_indefinite(S11n, S22n) and _k_noise_free(H, D, R, S22, Exx):
        _k_psd_project(S11n, S12n, S22n)
    return K, S11n, S12n, S22n


@kernel
def _k_copy2(src: NDArray, dst: NDArray) -> None:
    """``dst[:, :] = src`` (a loop: numba's slice assignment compiles string formatting)."""
    for i in range(src.shape[0]):
        for j in range(src.shape[1]):
            dst[i, j] = src[i, j]


@kernel
def _k_blocks(S11: NDArray, S12: NDArray, S22: NDArray, S_blk: NDArray) -> None:
    """``S_blk = [[S11, S12], [S12', S22]]``."""
    n = S11.shape[0]
    for i in range(n):
        for j in range(n):
            S_blk[i, j] = S11[i, j]
            S_blk[i, n + j] = S12[i, j]
            S_blk[n + i, j] = S12[j, i]
            S_blk[n + i, n + j] = S22[i, j]


@kernel
def _k_store_moments(mu: NDArray, S11: NDArray, S12: NDArray, S22: NDArray, mu_row: NDArray,
                     S_blk: NDArray) -> None:
    """``mu_row = [mu; 0]`` and ``S_blk = [[S11, S12], [S12', S22]]``."""
    n = mu.shape[0]
    for i in range(n):
        mu_row[i] = mu[i]
        mu_row[n + i] = 0.0
    _k_blocks(S11, S12, S22, S_blk)


@kernel
def _k_expected_stage(Fxt: NDArray, P: NDArray, mu: NDArray, S11: NDArray, S12: NDArray,
                      S22: NDArray) -> float:
    r"""The expected stage cost :math:`|F [\hat x + e; -L\hat x]|^2` with ``P = Fx - Fu L``:
    ``|P mu|^2 + tr(P S11 P') + 2 tr(P S12 Fx') + tr(Fx S22 Fx')``."""
    Pm = P @ mu
    c = 0.0
    for i in range(Pm.shape[0]):
        c += Pm[i] * Pm[i]
    PS = P @ S11
    QS = Fxt @ S22
    PS12 = P @ S12
    for i in range(P.shape[0]):
        for j in range(S11.shape[0]):
            c += PS[i, j] * P[i, j] + 2.0 * PS12[i, j] * Fxt[i, j] + QS[i, j] * Fxt[i, j]
    return c


@kernel
def _k_terminal_moments(Ffx: NDArray, mu: NDArray, S11: NDArray, S12: NDArray,
                        S22: NDArray) -> float:
    r"""The expected terminal cost :math:`|F_f(\hat x + e)|^2`."""
    Fm = Ffx @ mu
    c = 0.0
    for i in range(Fm.shape[0]):
        c += Fm[i] * Fm[i]
    FS = Ffx @ (S11 + S12 + S12.T + S22)
    for i in range(Ffx.shape[0]):
        for j in range(mu.shape[0]):
            c += FS[i, j] * Ffx[i, j]
    return c


@kernel
def _k_forward(A: NDArray, B: NDArray, C: NDArray, Pc: NDArray, H: NDArray, D: NDArray,
               R: NDArray, E: NDArray, L: NDArray, Fx: NDArray, Fu: NDArray, Ffx: NDArray,
               x0: NDArray, S0: NDArray, current: bool, K_out: NDArray, mu_out: NDArray,
               S_out: NDArray, cost_out: NDArray) -> None:
    """The filter given the law and the moments of ``w``: see :func:`forward_pass`."""
    N, n, m = B.shape
    mu = x0.copy()
    S11 = np.zeros((n, n))
    S12 = np.zeros((n, n))
    S22 = S0.copy()
    if current:
        K, S11, S12, S22 = _k_correct_moments(H, D, R, E, mu, S11, S12, S22)
        _k_copy2(K, K_out[0])
        _k_sym(S11)
        _k_sym(S22)
    for t in range(N):
        At = np.ascontiguousarray(A[t])
        Bt = np.ascontiguousarray(B[t])
        Lt = np.ascontiguousarray(L[t])
        _k_store_moments(mu, S11, S12, S22, mu_out[t], S_out[t])
        # the stage cost: F [x_hat + e; -L x_hat] = (Fx - Fu L) x_hat + Fx e
        Fxt = np.ascontiguousarray(Fx[t])
        cost_out[t] = _k_expected_stage(Fxt, Fxt - np.ascontiguousarray(Fu[t]) @ Lt, mu, S11,
                                        S12, S22)
        Mx = S11 + np.outer(mu, mu)
        uu = Lt @ Mx @ Lt.T
        motor = np.ascontiguousarray(Pc[t]).copy()
        for q in range(C.shape[1]):
            Cq = np.ascontiguousarray(C[t, q])
            motor += Cq @ uu @ Cq.T
        Acl = At - Bt @ Lt
        if current:
            S11 = Acl @ S11 @ Acl.T
            S12 = Acl @ S12 @ At.T
            S22 = At @ S22 @ At.T + motor
            mu = Acl @ mu
            if t + 1 < N:
                K, S11, S12, S22 = _k_correct_moments(H, D, R, E, mu, S11, S12, S22)
                _k_copy2(K, K_out[t + 1])
        else:
            Exx = _k_exx(mu, S11, S12, S22)
            K = At @ _k_gain(H, D, R, S22, Exx)
            _k_copy2(K, K_out[t])
            G = K @ H
            V = _k_update_noise(K, D, R, E, Exx)
            AG = At - G
            AS12 = Acl @ S12
            S11n = Acl @ S11 @ Acl.T + AS12 @ G.T + G @ AS12.T + G @ S22 @ G.T + V
            S12 = (AS12 + G @ S22) @ AG.T - V
            S22 = AG @ S22 @ AG.T + V + motor
            S11 = S11n
            mu = Acl @ mu
        _k_sym(S11)
        _k_sym(S22)
    _k_store_moments(mu, S11, S12, S22, mu_out[N], S_out[N])
    cost_out[N] = _k_terminal_moments(Ffx, mu, S11, S12, S22)


@kernel(inline=True)
def _k_filter_noise(K: NDArray, D: NDArray, R: NDArray, E: NDArray, Pd: NDArray,
                    X1: NDArray, X2: NDArray, X3: NDArray, s: float) -> float:
    """What the filter's noise adds to a cost-to-go through the error block ``Pd``: returns
    ``s`` plus the constant :math:`\\mathrm{tr}(P_d (K R K^T + E))` of the additive noise
    (summed onto ``s`` term by term), and adds
    :math:`(K D_j)^T P_d (K D_j)` of each signal-dependent sensory noise to ``X1, X2, X3``."""
    n = Pd.shape[0]
    V0 = K @ R @ K.T + E
    for i in range(n):
        for j in range(n):
            s += Pd[i, j] * V0[i, j]
    for j in range(D.shape[0]):
        KD = K @ np.ascontiguousarray(D[j])
        X = KD.T @ Pd @ KD
        X1 += X
        X2 += X
        X3 += X
    return s


@kernel
def _k_update_adjoint(K: NDArray, H: NDArray, D: NDArray, R: NDArray, E: NDArray,
                      P11: NDArray, P12: NDArray, P22: NDArray) -> float:
    """The cost-to-go before an update from the one after it, in place; returns the constant
    the additive noise adds."""
    n = P11.shape[0]
    G = K @ H
    IG = np.eye(n) - G
    Pd = P11 - P12 - P12.T + P22
    _k_sym(Pd)
    P11G = P11 @ G
    P12n = P11G + P12 @ IG
    P22n = G.T @ P11G + G.T @ P12 @ IG + IG.T @ P12.T @ G + IG.T @ P22 @ IG
    ds = _k_filter_noise(K, D, R, E, Pd, P11, P12n, P22n, 0.0)
    _k_copy2(P12n, P12)
    _k_copy2(P22n, P22)
    _k_sym(P11)
    _k_sym(P22)
    return ds


@kernel
def _k_backward(A: NDArray, B: NDArray, C: NDArray, Pc: NDArray, H: NDArray, D: NDArray,
                R: NDArray, E: NDArray, K: NDArray, Wxx: NDArray, Wxu: NDArray, Wuu: NDArray,
                Wf: NDArray, current: bool, L_out: NDArray, P_out: NDArray) -> float:
    """The law given the filter (see :func:`backward_pass`); ``P_out`` ``(2n, 2n)`` receives
    the cost-to-go at the start, the constant is returned (NaN if a curvature is not
    positive definite, with ``L_out[0, 0, 0]`` set to the failing step)."""
    N, n, m = B.shape
    P11 = Wf.copy()
    P12 = Wf.copy()
    P22 = Wf.copy()
    s = 0.0
    for t in range(N - 1, -1, -1):
        At = np.ascontiguousarray(A[t])
        Bt = np.ascontiguousarray(B[t])
        if current:
            if t + 1 < N:
                s += _k_update_adjoint(np.ascontiguousarray(K[t + 1]), H, D, R, E, P11, P12,
                                       P22)
            P11A = P11 @ At
            Zhh = At.T @ P11A
            Zhe = At.T @ P12 @ At
            Zee = At.T @ P22 @ At
            Zhu = P11A.T @ Bt
            Zeu = At.T @ P12.T @ Bt
        else:
            Kt = np.ascontiguousarray(K[t])
            G = Kt @ H
            AG = At - G
            P11A = P11 @ At
            Zhh = At.T @ P11A
            Zhe = P11A.T @ G + At.T @ P12 @ AG
            Zee = G.T @ P11 @ G + G.T @ P12 @ AG + AG.T @ P12.T @ G + AG.T @ P22 @ AG
            Zhu = P11A.T @ Bt
            Zeu = G.T @ P11 @ Bt + AG.T @ P12.T @ Bt
            Pd = P11 - P12 - P12.T + P22
            s = _k_filter_noise(Kt, D, R, E, Pd, Zhh, Zhe, Zee, s)
        Pct = np.ascontiguousarray(Pc[t])
        for i in range(n):
            for j in range(n):
                s += P22[i, j] * Pct[i, j]
        Zuu = Bt.T @ P11 @ Bt + np.ascontiguousarray(Wuu[t])
        for q in range(C.shape[1]):
            Cq = np.ascontiguousarray(C[t, q])
            Zuu += Cq.T @ P22 @ Cq
        Wx = np.ascontiguousarray(Wxx[t])
        Wu = np.ascontiguousarray(Wxu[t])
        Zhh += Wx
        Zhe += Wx
        Zee += Wx
        Zhu += Wu
        Zeu += Wu
        _k_sym(Zuu)
        lam = np.linalg.eigvalsh(Zuu)
        if not lam[0] > 0.0:
            L_out[0, 0, 0] = t
            return np.nan
        Lt = np.linalg.solve(Zuu, np.ascontiguousarray(Zhu.T))
        _k_copy2(Lt, L_out[t])
        P11 = Zhh - Zhu @ Lt
        P12 = Zhe - Lt.T @ Zeu.T
        P22 = Zee
        _k_sym(P11)
        _k_sym(P22)
    if current:
        s += _k_update_adjoint(np.ascontiguousarray(K[0]), H, D, R, E, P11, P12, P22)
    _k_blocks(P11, P12, P22, P_out)
    return s


# --------------------------------------------------------------------------------------------
# Python interface
# --------------------------------------------------------------------------------------------


def _chol(S: NDArray) -> NDArray:
    """A lower-triangular ``F`` with ``F F' = S`` for a positive semidefinite ``S``."""
    S = 0.5 * (S + S.T)
    if not np.any(S):
        return np.zeros_like(S)
    lam, V = np.linalg.eigh(S)
    F = V * np.sqrt(np.clip(lam, 0.0, None))
    R = np.linalg.qr(F.T, mode="r")  # F F' = R' R
    return np.ascontiguousarray(R.T)


def _sparse(M: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """Row-sparse form ``(idx, val, cnt)`` of a stack of matrices ``(..., r, c)``: the
    nonzero entries of each row, padded to the longest row (the delay chain is a shift, so
    the delay-augmented matrices are mostly zeros)."""
    M = np.asarray(M, dtype=float)
    nz = M != 0
    cnt = nz.sum(axis=-1)
    width = max(int(cnt.max()) if cnt.size else 0, 1)
    order = np.argsort(~nz, axis=-1, kind="stable")[..., :width]
    idx = np.ascontiguousarray(order.astype(np.int64))
    val = np.ascontiguousarray(np.take_along_axis(M, order, axis=-1))
    keep = np.arange(width) < cnt[..., None]
    val = np.where(keep, val, 0.0)
    idx = np.where(keep, idx, 0)
    return idx, np.ascontiguousarray(val), np.ascontiguousarray(cnt.astype(np.int64))


def _factor(F: NDArray) -> tuple[NDArray, NDArray, NDArray, int]:
    """A noise factor ``(..., r, c)`` on its nonzero columns only (fewer random numbers):
    ``(idx, val, cnt, n_cols)`` of :func:`_sparse` of ``F[..., cols]``."""
    used = np.any(F != 0, axis=tuple(range(F.ndim - 1)))
    cols = np.flatnonzero(used)
    idx, val, cnt = _sparse(F[..., cols] if cols.size else F[..., :1] * 0.0)
    return idx, val, cnt, int(max(cols.size, 1))


class CycleNoise:
    """The compiled loop's form of an :class:`AugmentedSystem`: noise factors and row-sparse
    matrices (computed once per system, reused over the trials of one plan)."""

    def __init__(self, sys: AugmentedSystem):
        self.proc = _factor(np.array([_chol(P) for P in sys.process_cov]))
        self.has_proc = bool(np.any(sys.process_cov))
        self.obs = _factor(_chol(np.asarray(sys.obs_cov, float)))
        self.est = _factor(_chol(np.asarray(sys.est_cov, float)))
        self.has_est = bool(np.any(sys.est_cov))
        self.A = _sparse(sys.A)
        self.W = _sparse(sys.W)
        self.Wf = _sparse(sys.Wf)
        self.H = _sparse(sys.H)
        self.D = _sparse(sys.D)
        self.B = np.ascontiguousarray(sys.B)
        self.C = np.ascontiguousarray(sys.C)
        self.shape = (sys.N, sys.n, sys.m, sys.H.shape[0])


def cycle_noise(sys: AugmentedSystem) -> CycleNoise:
    """The compiled loop's data of ``sys`` (reuse it over the trials of one plan)."""
    return CycleNoise(sys)


def _args(sys: AugmentedSystem, L: NDArray, K: NDArray, noise: CycleNoise | None,
          x0: Any, xh0: Any, pattern: str) -> tuple:
    if pattern not in ("current", "predictor"):
        raise ProblemError("pattern", pattern, "must be 'current' or 'predictor'")
    n, m, N, k = sys.n, sys.m, sys.N, sys.H.shape[0]
    L = np.ascontiguousarray(L, dtype=float)
    K = np.ascontiguousarray(K, dtype=float)
    if L.shape != (N, m, n):
        raise ProblemError("L", L.shape, f"must be ({N}, {m}, {n})")
    if K.shape != (N, n, k):
        raise ProblemError("K", K.shape, f"must be ({N}, {n}, {k})")
    x0 = np.ascontiguousarray(x0, dtype=float)
    xh0 = np.ascontiguousarray(x0 if xh0 is None else xh0, dtype=float)
    for name, v in (("x0", x0), ("xhat0", xh0)):
        if v.shape != (n,) or not np.all(np.isfinite(v)):
            raise ProblemError(name, v, f"must be {n} finite numbers")
    nz = noise or CycleNoise(sys)
    if nz.shape != (N, n, m, k):
        raise ProblemError("noise", nz.shape, f"is not the data of this system {(N, n, m, k)}")
    return (nz.A, nz.B, nz.C, nz.proc, nz.has_proc, nz.H, nz.D, nz.obs, nz.est, nz.has_est, L,
            K, nz.W, nz.Wf, x0, xh0, pattern == "current")


def _rng(seed: Any) -> np.random.Generator:
    """A generator from a seed (an integer >= 0) or a generator, which is used as it is."""
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ProblemError("seed", seed, "must be an integer >= 0 or a numpy Generator")
    return np.random.default_rng(int(seed))


def closed_loop_cycle(sys: AugmentedSystem, L: NDArray, K: NDArray, x0: NDArray,
                      xhat0: NDArray | None = None, *, pattern: str = "current",
                      seed: int | np.random.Generator = 0, noise: CycleNoise | None = None
                      ) -> tuple[NDArray, NDArray, NDArray, float]:
    """One noisy cycle of the closed loop with the estimator (compiled).

    Parameters
    ----------
    sys
        The delay-augmented system (:func:`ocbounce.statement.sensing.delay_augmented_system`).
    L, K
        ``(N, m, n)`` law and ``(N, n, k)`` filter gains
        (:class:`ocbounce.numerics.estimation.EstimationResult`).
    x0, xhat0
        True initial augmented state and its estimate (default ``x0``).
    pattern
        The information pattern the gains were computed for.
    seed
        Seed of the random numbers, or a ``numpy.random.Generator`` (advanced by the call, so a
        trial loop can pass its own).
    noise
        :func:`cycle_noise` of ``sys``, when reused over trials.

    Returns
    -------
    (X, X_hat, U, cost)
        ``(N + 1, n)`` states and estimates (the estimate after the update of each time for
        ``current``), ``(N, m)`` inputs and the realized cost.
    """
    args = _args(sys, L, K, noise, x0, xhat0, pattern)
    N, n, m = sys.N, sys.n, sys.m
    X = np.empty((N + 1, n))
    XH = np.empty((N + 1, n))
    U = np.empty((N, m))
    cost = _k_one(_rng(seed), *args, X, XH, U)
    return X, XH, U, float(cost)


def closed_loop_batch(sys: AugmentedSystem, L: NDArray, K: NDArray, x0: NDArray,
                      n_trials: int, xhat0: NDArray | None = None, *, pattern: str = "current",
                      seed: int | np.random.Generator = 0, noise: CycleNoise | None = None
                      ) -> tuple[NDArray, NDArray, NDArray]:
    """``n_trials`` independent cycles (compiled): their realized costs ``(n_trials,)``, final
    states and final estimates ``(n_trials, n)``."""
    if isinstance(n_trials, (bool, np.bool_)) or not isinstance(n_trials, (int, np.integer)) \
            or n_trials < 1:
        raise ProblemError("n_trials", n_trials, "must be an integer >= 1")
    args = _args(sys, L, K, noise, x0, xhat0, pattern)
    costs = np.empty(int(n_trials))
    x_end = np.empty((int(n_trials), sys.n))
    xh_end = np.empty((int(n_trials), sys.n))
    _k_batch(_rng(seed), *args, costs, x_end, xh_end)
    return costs, x_end, xh_end
