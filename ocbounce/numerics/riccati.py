r"""The Riccati recursion of the LQ grid methods, and the public face of their numerics.

Shared by every backend that needs it: the backward recursion of Todorov (2005) for
control-multiplicative noise (Eqs 10-11 of Ronsse et al. 2010),

.. math::
    H_t = R + (1 + \kappa) B^\top S_{t+1} B,\quad
    L_t = H_t^{-1}(B^\top S_{t+1} A + N^\top),\quad
    S_t = Q + A^\top S_{t+1} A - (B^\top S_{t+1} A + N^\top)^\top L_t,

from which :func:`backward_sweep` gives the cost-to-go and gain with every number of steps
remaining and :func:`head_recursion` the recursion over a list of steps. The exact evaluation
of a policy lives in :mod:`ocbounce.numerics.policy`, the cost of every candidate horizon in
:mod:`ocbounce.numerics.horizons` and the compiled kernels in
:mod:`ocbounce.numerics.lq_kernels`; their public names are importable from here too.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ocbounce.numerics.discretize import DiscreteStep
from ocbounce.numerics.horizons import (
    FORM_ERROR_FACTOR,
    HorizonCosts,
    PartialStepModel,
    expected_costs,
    horizon_costs,
    horizon_forms,
    impact_phase,
)
from ocbounce.numerics.lq_kernels import (
    RiccatiBreakdown,
    _c,
    _k_descending_time,
    _k_plan_on_grid,
    _k_riccati_tables,
    _k_sweep,
    _steps_back,
)
from ocbounce.numerics.policy import PolicyEvaluation, evaluate_policy, monte_carlo_cost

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


def compiled_planner() -> tuple[Any, Any, Any]:
    """The compiled kernels of the grid planner, for a compiled caller (the simulation loop):
    ``(riccati_tables, plan_on_grid, descending_time)``, the kernels of
    :class:`ocbounce.backends.lqg.LQGController`."""
    return _k_riccati_tables, _k_plan_on_grid, _k_descending_time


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


def head_recursion(S_start: NDArray, steps: Sequence[DiscreteStep]) -> tuple[NDArray, NDArray]:
    """The backward recursion over ``steps`` (in time order) from ``S_start`` (by the compiled
    Riccati step).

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


