"""The zero-order-hold scan of the impact times: the exact cost of every grid horizon from one
Riccati sweep (the collocation backend's start and its check of a local minimum)."""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ocbounce.errors import ProblemError, UnsupportedProblem
from ocbounce.numerics.discretize import (
    augmented_initial_state,
    cycle_grid,
    impact_steps,
    linear_quadratic,
)
from ocbounce.numerics.grid import MAX_HORIZON_STEPS, grid_horizons
from ocbounce.numerics.riccati import (
    FORM_ERROR_FACTOR,
    RiccatiBreakdown,
    backward_sweep,
    expected_costs,
    impact_phase,
)
from ocbounce.results.solution import CycleSolution
from ocbounce.statement.problem import CycleProblem


@dataclass
class _ScanTables:
    """The Riccati tables of one grid, for every horizon up to ``n`` free steps: the free-phase
    sweep, and the cost-to-go at the cycle start with the impact-phase gains and the rounding
    magnitudes of :func:`ocbounce.numerics.riccati.horizon_costs` (so a re-scan with a new ball
    state
    only evaluates the quadratic forms)."""

    grid: Any
    S_free: NDArray
    L_free: NDArray
    S0: NDArray  # (n + 1, 6, 6): S0[j] for j free steps, filled on demand
    L_imp: NDArray  # (n_impact, n + 1, 6)
    big: NDArray  # (n + 1, 6, 6)
    done: NDArray  # (n + 1,) which j are filled

    @property
    def n(self) -> int:
        return self.S_free.shape[0] - 1

    def fill(self, j: NDArray) -> None:
        """The impact phase for the horizons of ``j`` free steps not computed yet."""

        todo = j[~self.done[j]]
        if todo.size:
            # a large batch on one BLAS thread; a few new horizons not worth the switch
            with _one_blas_thread() if todo.size > 64 else contextlib.nullcontext():
                S0, L = impact_phase(self.S_free[todo], self.grid.impact, self.grid.n_impact)
            self.S0[todo], self.L_imp[:, todo] = S0, L
            self.big[todo] = np.maximum(self.big[todo], np.abs(S0))
            self.done[todo] = True


def _one_blas_thread() -> Any:
    """A context in which BLAS runs on one thread (``threadpoolctl``; a no-op without it)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl is optional here
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


_SCANS: dict[tuple, _ScanTables] = {}
"""Scan tables by grid (step, impact steps and the exact LQ matrices), bounded in size."""


def _scan_tables(problem: CycleProblem, model: Any, dt: float, n_needed: int) -> _ScanTables:
    """The tables of ``problem``'s grid (``model`` its linear-quadratic data) reaching
    ``n_needed`` free steps (cached: a cycle whose plant and weights are unchanged, e.g. a new
    ball state, reuses them)."""
    n_imp = impact_steps(problem, dt)
    mats = [model.A["impact"], model.B["impact"], model.A["free"], model.B["free"],
            *model.running.values(), *model.terminal.values()]
    key = (dt, n_imp, problem.noise.signal_noise_scaling, tuple(model.running),
           tuple(model.terminal), tuple(np.asarray(M, float).tobytes() for M in mats))
    hit = _SCANS.get(key)
    if hit is not None and hit.n >= n_needed:
        return hit
    # a margin, so that the next cycles (a slightly different ball) fit the same tables
    n = max(n_needed + n_needed // 10, hit.n * 2 if hit is not None else 0)
    with _one_blas_thread():  # 6x6 matrices: threads only add latency (100x for expm)
        grid = cycle_grid(problem, dt, cost="exact", include_noise=False)
        S_free, L_free = backward_sweep(grid.free, grid.model.terminal_total, n)
    if len(_SCANS) >= 16:
        _SCANS.clear()
    tables = _SCANS[key] = _ScanTables(
        grid, S_free, L_free, np.full_like(S_free, np.nan),
        np.full((grid.n_impact, n + 1, S_free.shape[1]), np.nan),
        np.maximum.accumulate(np.abs(S_free), axis=0), np.zeros(n + 1, bool))
    return tables


def _zoh_scan(problem: CycleProblem, lo: float, hi: float
              ) -> tuple[float, float, float] | None:
    """The best impact time of ``[lo, hi]`` on a ~2-ms grid, its cost, and the vertex of the
    parabola through the costs of that horizon and its neighbours (a sub-grid estimate of the
    ZOH optimum's T, the start of a re-solve), for a linear-quadratic statement without
    constraints (else ``None``): the exact (Van Loan) cost of the optimal zero-order-hold input
    of every grid horizon, from one Riccati sweep. A ZOH input is an admissible continuous
    input, so each grid cost bounds the continuous optimum at that impact time from above.

    The minimum is decided as :func:`ocbounce.numerics.riccati.horizon_costs` decides it: on the
    quadratic forms where their rounding bounds single one horizon out, else on the forward
    (cancellation-free) costs of the candidates."""
    if problem.constraints:
        return None
    try:
        model = linear_quadratic(problem)
    except UnsupportedProblem:
        return None
    D = problem.impact_duration
    dt = D / max(1, math.ceil(D / 0.002 - 1e-9)) if D > 0 else 0.002
    while hi / dt > MAX_HORIZON_STEPS / 4:
        dt *= 2  # a coarser grid bounds the optimum all the same
    try:
        n_imp = int(round(D / dt))
        Ns = grid_horizons(problem, dt, n_imp, lo, hi)
        tb = _scan_tables(problem, model, dt, int(Ns[-1]) - n_imp + 1)
        grid = tb.grid
        j = Ns - grid.n_impact
        tb.fill(j)
        Z0 = augmented_initial_state(problem, Ns * dt)
        form = np.einsum("ni,nij,nj->n", Z0, tb.S0[j], Z0)
        err = FORM_ERROR_FACTOR * np.finfo(float).eps * np.einsum(
            "ni,nij,nj->n", np.abs(Z0), tb.big[j], np.abs(Z0))
        if not (np.all(np.isfinite(form)) and np.all(np.isfinite(err))):
            return None
        cand = np.flatnonzero(form - err <= np.min(form + err))
        landscape = form.copy()
        if cand.size == 1:
            best = int(cand[0])
        else:
            cost = expected_costs(grid.impact, grid.free, grid.n_impact, tb.L_imp[:, j[cand]],
                                  tb.L_free, Ns[cand], Z0[cand], grid.model.terminal_total)
            if not np.all(np.isfinite(cost)):
                return None
            landscape[cand] = cost
            best = int(cand[np.argmin(cost)])
    except (ProblemError, RiccatiBreakdown):
        return None
    T_best = float(Ns[best] * dt)
    return T_best, float(landscape[best]), _vertex(landscape, best, T_best, dt)


def _vertex(J: NDArray, k: int, T_k: float, dt: float) -> float:
    """The vertex of the parabola through ``J[k-1], J[k], J[k+1]`` (grid step ``dt``, ``J[k]``
    at ``T_k``), within one step of ``T_k``; ``T_k`` at the ends or without curvature."""
    if not 0 < k < J.size - 1:
        return T_k
    a, b, c = J[k - 1], J[k], J[k + 1]
    curv = a - 2 * b + c
    if not curv > 0:
        return T_k
    return T_k + dt * float(np.clip(0.5 * (a - c) / curv, -1.0, 1.0))


def _predicted_impact_time(warm_start: CycleSolution, scan: tuple[float, float, float]
                           ) -> float:
    """The start of a re-solve: this cycle's sub-grid ZOH optimum shifted by the previous
    cycle's offset between its T* and its own ZOH estimate (collocation and ZOH differ by
    microseconds; a start within ~0.1 ms saves IPOPT one to three iterations)."""
    prev = warm_start.extras.get("zoh_fit")
    offset = 0.0
    if prev is not None and np.isfinite(prev) and np.isfinite(warm_start.impact_time):
        offset = float(warm_start.impact_time) - float(prev)
        if abs(offset) > 0.004:  # not the same kind of estimate: do not trust it
            offset = 0.0
    return scan[2] + offset
