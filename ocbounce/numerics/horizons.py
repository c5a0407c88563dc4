r"""The expected cost of every candidate horizon of a free-time cycle, and sub-grid horizons.

**Why two cost formulas.** The optimal cost of a horizon is the quadratic form
:math:`z_0^\top S_0 z_0`, but its terms cancel: optimal costs are ~1e-4 to 1e-6 while the
entries of :math:`z_0 z_0^\top S_0` can be many orders larger (with terminal weights of 1e15
the form is pure rounding noise). :func:`horizon_costs` therefore bounds the rounding error of
every form, and wherever the bound leaves the minimum undecided it evaluates the candidate
horizons by propagating the moments forward and summing the expected stage costs — every term
non-negative, so nothing cancels — and decides on those.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ocbounce.numerics.discretize import DiscreteStep
from ocbounce.numerics.jit import kernel
from ocbounce.numerics.lq_kernels import (
    RiccatiBreakdown,
    _c,
    _factors,
    _k_expected_costs,
    _k_forms,
    _k_impact_batch,
    _k_step,
    _noise_states,
    _step_arrays,
    norm_1,
)

__all__ = ["FORM_ERROR_FACTOR", "impact_phase", "expected_costs", "HorizonCosts",
           "horizon_costs", "PartialStepModel", "horizon_forms"]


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
    """The ``n_impact`` impact-phase steps applied to a batch of cost-to-go matrices (the
    compiled Riccati step, candidate by candidate).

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
    nz = impact.A.shape[0]
    S_end = np.asarray(S_end, dtype=float)
    S = np.ascontiguousarray(np.moveaxis(S_end, 0, -1))  # (6, 6, C): candidates innermost
    L = np.empty((n_impact, nz, S_end.shape[0]))
    if _k_impact_batch(_c(impact.A), _c(impact.B[:, 0]), _c(impact.W), float(impact.kappa),
                       S, int(n_impact), L) >= 0:
        raise RiccatiBreakdown("the Riccati curvature is not positive in the impact phase")
    return np.ascontiguousarray(np.moveaxis(S, -1, 0)), np.ascontiguousarray(np.moveaxis(L, 1, 2))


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
    """Quadratic forms ``z^T S_0 z`` of sub-grid horizons (by the compiled Riccati step).

    Horizon ``p`` is the ``n_impact`` impact-phase steps, a partial free step of
    ``deltas[p]`` seconds (none when 0) discretized from ``partial``, then ``js[p]`` free grid
    steps whose cost-to-go is ``S_free[js[p]]``.

    Returns
    -------
    ndarray
        The forms; NaN where a curvature is not positive.
    """
    n_z = S_free.shape[1]
    P = len(js)
    hs = np.asarray(deltas, dtype=float)
    Ap, Bp = np.zeros((P, n_z, n_z)), np.zeros((P, n_z))
    Wp, kp = np.zeros((P, n_z + 1, n_z + 1)), np.zeros(P)
    for p in np.flatnonzero(hs > 0.0):
        Ap[p], Bp[p], Wp[p], kp[p] = _partial_step(partial, float(hs[p]))
    S0 = np.empty((P, n_z, n_z))
    ok = np.ones(P, dtype=bool)
    _k_sub_grid_heads(_c(S_free), np.asarray(js, dtype=np.int64), hs > 0.0, Ap, Bp, Wp, kp,
                      _c(impact.A), _c(impact.B[:, 0]), _c(impact.W), float(impact.kappa),
                      int(n_impact), S0, ok)
    out = np.empty(P)
    _k_forms(_c(Z), S0, np.abs(S0), out, np.empty(len(js)))
    out[~ok] = np.nan
    return out


@kernel
def _k_sub_grid_heads(S_free: NDArray, js: NDArray, has_partial: NDArray, Ap: NDArray,
                      Bp: NDArray, Wp: NDArray, kp: NDArray, Ai: NDArray, Bi: NDArray,
                      Wi: NDArray, ki: float, n_impact: int, S0: NDArray, ok: NDArray) -> None:
    """The cost-to-go ``S0[p]`` at the start of sub-grid horizon ``p``: from ``S_free[js[p]]``
    back through its partial free step (where ``has_partial[p]``: ``Ap[p]``, ``Bp[p]``,
    ``Wp[p]``, ``kp[p]``) and the ``n_impact`` impact-phase steps, by :func:`_k_step`;
    ``ok[p]`` False where a curvature is not positive."""
    n = S0.shape[1]
    S, S_out, SA, X = np.empty((n, n)), np.empty((n, n)), np.empty((n, n)), np.empty((n, n))
    G, gain = np.empty(n), np.empty(n)
    for p in range(js.shape[0]):
        for a in range(n):
            for b in range(n):
                S[a, b] = S_free[js[p], a, b]
        for t in range(n_impact, -1, -1):
            if t == n_impact:
                if not has_partial[p]:
                    continue
                H = _k_step(S, Ap[p], Bp[p], Wp[p], kp[p], SA, X, G, S_out, gain)
            else:
                H = _k_step(S, Ai, Bi, Wi, ki, SA, X, G, S_out, gain)
            if not H > 0.0:
                ok[p] = False
                break
            for a in range(n):
                for b in range(n):
                    S[a, b] = S_out[a, b]
        for a in range(n):
            for b in range(n):
                S0[p, a, b] = S[a, b]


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


@kernel(inline=True)
def _matmul_into(X: NDArray, Y: NDArray, out: NDArray) -> None:
    """``out = X @ Y`` summed in the order of the plain loop ``acc += X[i, p] * Y[p, j]``, ``p``
    ascending from 0.0 (no BLAS, no fused multiply-add): the same bits as that loop."""
    for i in range(X.shape[0]):
        for j in range(Y.shape[1]):
            acc = 0.0
            for p in range(X.shape[1]):
                acc += X[i, p] * Y[p, j]
            out[i, j] = acc


@kernel
def _ordered_matmul(X: NDArray, Y: NDArray) -> NDArray:
    """``X @ Y`` in the order of :func:`_matmul_into`."""
    out = np.empty((X.shape[0], Y.shape[1]))
    _matmul_into(X, Y, out)
    return out


@kernel
def _taylor_expm(M: NDArray) -> NDArray:
    """``expm(M)`` by scaling and squaring of the Taylor series, for small ``M``: the norm is
    scaled below 1/4 and the series summed until a term falls below 1e-18 of the sum. Compiled
    (plain loops, which compile fast): the sub-grid refinement discretizes a partial step for
    each horizon it tries."""
    n = M.shape[0]
    nrm = norm_1(M)
    sq = 0
    while nrm > 0.25 and sq < 1074:
        nrm *= 0.5
        sq += 1
    scale = 0.5 ** sq
    X, term, E, nxt = np.empty((n, n)), np.zeros((n, n)), np.zeros((n, n)), np.empty((n, n))
    for i in range(n):
        term[i, i] = 1.0
        E[i, i] = 1.0
        for j in range(n):
            X[i, j] = M[i, j] * scale
    for k in range(1, 30):
        _matmul_into(term, X, nxt)
        t_max, e_max = 0.0, 0.0
        for i in range(n):
            for j in range(n):
                term[i, j] = nxt[i, j] / k
                E[i, j] += term[i, j]
                t_max = max(t_max, abs(term[i, j]))
                e_max = max(e_max, abs(E[i, j]))
        if t_max <= 1e-18 * max(1.0, e_max):
            break
    for _ in range(sq):
        _matmul_into(E, E, nxt)
        for i in range(n):
            for j in range(n):
                E[i, j] = nxt[i, j]
    return E
