"""Independent reference models of the cycle, for checks and benchmarks.

:func:`cvxpy_cycle_qp` models the grid cycle in cvxpy directly from the discrete steps (its own
least-squares form of the stage costs, its own dynamics constraints), so that agreement with the
hand-assembled OSQP matrices of :mod:`ocbounce.backends.osqp` is a real check.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ocbounce.numerics.discretize import CycleGrid
from ocbounce.statement.problem import CycleProblem

__all__ = ["psd_factor", "cvxpy_cycle_qp"]


def psd_factor(W: NDArray) -> NDArray:
    """``F`` with ``F.T @ F == W`` for a positive semidefinite ``W`` (round-off clipped)."""
    w, V = np.linalg.eigh(0.5 * (W + W.T))
    return (V * np.sqrt(np.clip(w, 0, None))).T


def cvxpy_cycle_qp(problem: CycleProblem, grid: CycleGrid, n_steps: int):
    """The unconstrained cycle QP of a horizon of ``n_steps`` as a cvxpy problem.

    Returns
    -------
    (problem, X, U)
        The :class:`cvxpy.Problem`, the state variable ``(N+1, 3)`` and the input ``(N,)``.
    """
    import cvxpy as cp

    N = n_steps
    steps = grid.steps(N)
    c = np.r_[problem.target_at(N * grid.dt), 1.0]
    X = cp.Variable((N + 1, 3))
    U = cp.Variable(N)
    groups: dict[int, tuple] = {}
    for t, st in enumerate(steps):
        groups.setdefault(id(st), (st, []))[1].append(t)
    obj = 0
    cons = [X[0] == problem.initial_state]
    for st, ts in groups.values():
        ts = np.array(ts)
        Ucol = cp.reshape(U[ts], (len(ts), 1), order="C")
        Z = cp.hstack([X[ts], np.tile(c, (len(ts), 1)), Ucol])
        obj += cp.sum_squares(Z @ psd_factor(st.W).T)
        cons.append(X[ts + 1] == X[ts] @ st.A[:3, :3].T + Ucol @ st.B[:3].T
                    + np.tile(st.A[:3, 3:] @ c, (len(ts), 1)))
    obj += cp.sum_squares(psd_factor(grid.model.terminal_total) @ cp.hstack([X[N], c]))
    return cp.Problem(cp.Minimize(obj), cons), X, U
