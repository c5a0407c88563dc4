r"""Exact evaluation of a linear policy on a cycle: the moments and the expected cost.

The mean and the square root of the covariance of the augmented state are propagated forward
(compiled, :func:`ocbounce.numerics.lq_kernels._k_moments`) and every expected stage cost is a
sum of non-negative terms, so nothing cancels; :func:`monte_carlo_cost` samples the same
policy.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ocbounce.numerics.discretize import DiscreteStep, psd_factor
from ocbounce.numerics.lq_kernels import (
    _c,
    _factors,
    _k_moments,
    _noise_states,
    _pack_steps,
    _step_arrays,
)

__all__ = ["PolicyEvaluation", "evaluate_policy", "monte_carlo_cost"]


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
    names = list(steps[0].W_terms) if n else []
    term_names = list(terminal_terms)
    m = np.empty((n + 1, nz))
    P = np.empty((n + 1, nz, nz))
    exp = np.zeros(len(names) + len(term_names))
    nom = np.zeros_like(exp)
    if n:
        _moments(steps, names, [terminal_terms[k] for k in term_names], G, _c(z0), feL, has_e,
                 m, P, exp, nom)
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


def _moments(steps: Sequence[DiscreteStep], names: list[str], terminal: list[NDArray],
             G: NDArray, z0: NDArray, feL: NDArray, has_e: bool, m: NDArray, P: NDArray,
             exp: NDArray, nom: NDArray) -> None:
    """:func:`_k_moments` of the policy ``G`` on ``steps``: the factors of the running terms
    ``names`` and of the ``terminal`` weights, the moments into ``m``, ``P`` and the costs by
    term into ``exp``, ``nom``."""
    nz = z0.size
    kinds, idx = _pack_steps(steps)
    Fs, rs = _factors([[st.W_terms[k] for st in kinds] for k in names], nz + 1)
    w66 = np.array([[st.W_terms[k][nz, nz] for st in kinds] for k in names],
                   dtype=float).reshape(len(names), len(kinds))
    Ft, rt = _factors([[W] for W in terminal], nz)
    Ak, Bk, _, kap = _step_arrays(kinds)
    noisy = bool(np.any(kap > 0) or has_e)
    _k_moments(Ak, Bk, kap, idx, G, z0, feL, Fs.reshape(len(names), len(kinds), nz + 1, nz + 1),
               rs.reshape(len(names), len(kinds)), w66, Ft.reshape(len(terminal), nz, nz),
               rt.reshape(len(terminal)), noisy, _noise_states(Ak, Bk), True, m, P, exp, nom)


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


