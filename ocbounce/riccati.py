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
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .discretize import N_Z, DiscreteStep, psd_factor
from .errors import SolverFailed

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
    "FORM_ERROR_FACTOR",
]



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
            raise RiccatiBreakdown(f"the Riccati curvature H={H[0, 0]:.3g} is not positive "
                            f"{j + 1} steps before the impact (is the energy weight zero?)")
    return S, L


class RiccatiBreakdown(SolverFailed, ArithmeticError):
    """The Riccati recursion broke down: its curvature ``H_t`` is not positive (e.g. every
    weight on the input is zero and the input cannot be chosen uniquely)."""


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
    U = np.zeros((n + 1, N_Z, N_Z))  # square root of P, P = U U^T (propagated, never P)
    m[0] = z0
    Se = np.zeros((N_Z, N_Z)) if estimate_cov is None else np.asarray(estimate_cov, float)
    Fe = psd_factor(Se).T  # Se = Fe Fe^T
    G = np.asarray(gains, float).reshape(n, 1, N_Z)
    LSeL = np.einsum("tij,jk,tlk->t", G, Se, G)  # (n,)
    for t, st in enumerate(steps):
        L = G[t]
        BL = st.B @ L
        Acl = st.A - BL
        Eu2 = float(np.sum((L @ U[t]) ** 2) + (L @ m[t]).item() ** 2 + LSeL[t])
        m[t + 1] = Acl @ m[t]
        U[t + 1] = _sqrt_update(np.hstack([Acl @ U[t], BL @ Fe,
                                           math.sqrt(st.kappa * Eu2) * st.B]))
        P[t + 1] = U[t + 1] @ U[t + 1].T
    u = -np.einsum("tij,tj->t", G, m[:n])
    # stage costs, vectorized over t:  [z; u] = K z - [0; L e],  K = [I; -L]; each weight is
    # applied through its factor W = F'F, |F K m|^2 + tr(F K P K'F'), so nothing cancels
    K = np.concatenate([np.broadcast_to(np.eye(N_Z), (n, N_Z, N_Z)), -G], axis=1)
    zu = np.einsum("tij,tj->ti", K, m[:n])
    names = list(steps[0].W_terms) if n else []
    exp: dict[str, float] = {}
    nom: dict[str, float] = {}
    kinds: dict[int, int] = {}
    first: list[DiscreteStep] = []
    idx = np.empty(n, dtype=int)
    for t, st in enumerate(steps):
        idx[t] = kinds.setdefault(id(st), len(first))
        if idx[t] == len(first):
            first.append(st)
    for k in names:
        nom_k = exp_k = 0.0
        for j, st in enumerate(first):
            sel = idx == j
            F = psd_factor(st.W_terms[k])  # (r, 7)
            FK = np.einsum("ra,tai->tri", F, K[sel])
            Fm = np.einsum("tri,ti->tr", FK, m[:n][sel])
            FKU = np.einsum("tri,tij->trj", FK, U[:n][sel])
            nom_k += float(np.sum(np.einsum("ra,ta->tr", F, zu[sel]) ** 2))
            exp_k += float(np.sum(Fm ** 2) + np.sum(FKU ** 2)
                           + st.W_terms[k][N_Z, N_Z] * np.sum(LSeL[sel]))
        nom[k], exp[k] = nom_k, exp_k
    for k, Wf in terminal_terms.items():
        F = psd_factor(Wf)
        nom[k] = float(np.sum((F @ m[n]) ** 2))
        exp[k] = nom[k] + float(np.sum((F @ U[n]) ** 2))
    return PolicyEvaluation(mean=m, cov=P, inputs=u, expected_terms=exp, nominal_terms=nom)


def _sqrt_update(M: NDArray) -> NDArray:
    """A square ``(..., 6, 6)`` factor ``U`` with ``U U^T = M M^T`` for ``M`` of shape
    ``(..., 6, k)``, from the QR factorization of ``M^T``: the square-root covariance update,
    which keeps the covariance positive semidefinite and its small directions accurate."""
    R = np.linalg.qr(np.swapaxes(M, -1, -2), mode="r")
    U = np.swapaxes(R, -1, -2)
    if U.shape[-1] < N_Z:
        pad = np.zeros((*U.shape[:-1], N_Z - U.shape[-1]))
        U = np.concatenate([U, pad], axis=-1)
    return U[..., :N_Z, :N_Z]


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
# The cost of every candidate horizon of a free-time cycle
# --------------------------------------------------------------------------------------------

FORM_ERROR_FACTOR = 256.0
"""Multiple of the unit roundoff in the bound :math:`|fl(z^\\top S z) - z^\\top S z| \\le
c\\,\\epsilon\\,|z|^\\top |S|\\,|z|` used to decide whether a quadratic form can be trusted. The
form itself contributes ``2 * 6`` roundings; the rest covers the rounding accumulated in ``S``
by the (contractive) recursion, measured below 10 eps on the paper's cycles."""


def impact_phase(S_end: NDArray, impact: DiscreteStep, n_impact: int
                 ) -> tuple[NDArray, NDArray]:
    """The ``n_impact`` impact-phase steps applied to a batch of cost-to-go matrices.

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
    S = np.array(S_end, dtype=float, copy=True)
    L = np.empty((n_impact, S.shape[0], N_Z))
    for i in range(n_impact - 1, -1, -1):
        S, Li, H = riccati_step(S, impact)
        if not np.all(H > 0):
            raise RiccatiBreakdown("the Riccati curvature is not positive in the impact phase")
        L[i] = Li[:, 0, :]
    return S, L


def expected_costs(impact: DiscreteStep, free: DiscreteStep, n_impact: int, L_imp: NDArray,
                   L_free: NDArray, Ns: NDArray, Z0: NDArray, terminal: NDArray) -> NDArray:
    r"""Expected cost of the optimal policy of each horizon, by forward moment propagation.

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
    Ns = np.asarray(Ns, dtype=int)
    C = Ns.size
    Lf = np.asarray(L_free, float).reshape(-1, N_Z)
    m = np.array(Z0, dtype=float, copy=True)
    noisy = impact.kappa > 0 or free.kappa > 0
    U = np.zeros((C, N_Z, N_Z)) if noisy else None  # covariance square roots
    J = np.zeros(C)
    eye = np.eye(N_Z)
    F_step = {id(impact): psd_factor(impact.W), id(free): psd_factor(free.W)}
    F_term = psd_factor(terminal)
    for t in range(int(Ns.max())):
        act = Ns > t
        st = impact if t < n_impact else free
        if t < n_impact:
            L = L_imp[t]
        else:
            L = Lf[np.clip(Ns - 1 - t, 0, Lf.shape[0] - 1)]
        # [z; u] = K z with K = [I; -L]
        K = np.concatenate([np.broadcast_to(eye, (C, N_Z, N_Z)), -L[:, None, :]], axis=1)
        F = F_step[id(st)]
        FK = np.einsum("ra,cai->cri", F, K)
        stage = np.sum(np.einsum("cri,ci->cr", FK, m) ** 2, axis=1)
        Acl = st.A[None] - st.B[None] @ L[:, None, :]
        if noisy:
            stage = stage + np.sum(np.einsum("cri,cij->crj", FK, U) ** 2, axis=(1, 2))
            Eu2 = np.sum(np.einsum("ci,cij->cj", L, U) ** 2, axis=1) + (L * m).sum(1) ** 2
            col = np.sqrt(st.kappa * Eu2)[:, None, None] * st.B[None]
            U = _sqrt_update(np.concatenate([Acl @ U, col], axis=2))
        J += np.where(act, stage, 0.0)
        m_next = np.einsum("cij,cj->ci", Acl, m)
        m = np.where(act[:, None], m_next, m)
        ends = Ns == t + 1
        if np.any(ends):
            term = np.sum((m[ends] @ F_term.T) ** 2, axis=1)
            if noisy:
                term = term + np.sum(np.einsum("ri,cij->crj", F_term, U[ends]) ** 2,
                                     axis=(1, 2))
            J[ends] += term
    return J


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
    form = np.einsum("ni,nij,nj->n", Z0, S0, Z0)
    # the recursion subtracts matrices as large as the largest cost-to-go met on the way, so
    # the rounding of S is bounded by that magnitude, not by |S| itself
    big = np.maximum.accumulate(np.abs(S_free), axis=0)[Ns - n_impact]
    big = np.maximum(big, np.abs(S0))
    err = FORM_ERROR_FACTOR * np.finfo(float).eps * np.einsum(
        "ni,nij,nj->n", np.abs(Z0), big, np.abs(Z0))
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
