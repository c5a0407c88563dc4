"""Branch and bound over the grid horizons of a free-time QP search.

Every grid horizon ``N`` of the admissible range has a lower bound of its QP's optimum
(:mod:`ocbounce.numerics.qp.bounds`). The horizons are solved in increasing order of their
bound until the next bound is not below the best cost found (relative slack
:data:`~ocbounce.numerics.qp.bounds.BOUND_RTOL`): every horizon left out provably costs more.
After each solved QP the bounds of the horizons still open may be raised (the Lagrangian dual
bound of its multipliers), which can only shorten the search.
"""

from __future__ import annotations

import math
import time as _time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ocbounce.numerics.qp.bounds import BOUND_RTOL

__all__ = ["Tried", "BoundSearch", "branch_and_bound"]


@dataclass(frozen=True)
class Tried:
    """What the search needs of one solved horizon: whether its QP was ``solved`` (then
    ``cost`` is its optimum), proved ``infeasible`` (its bound becomes ``inf``), or stopped at
    the time limit (``time_up``: the search stops)."""

    solved: bool
    cost: float
    infeasible: bool = False
    time_up: bool = False


@dataclass
class BoundSearch:
    """The outcome of :func:`branch_and_bound`: the best cost, whether the time ran out, and
    how often (and for how long, s) the bounds were raised."""

    best: float = math.inf
    timed_out: bool = False
    bound_updates: int = 0
    bound_time: float = 0.0


def ruled_out(lb: NDArray, best: float) -> NDArray:
    """The horizons whose lower bound is at least ``best * (1 - BOUND_RTOL)``."""
    return lb >= best * (1 - BOUND_RTOL) - 1e-300


def branch_and_bound(lb: NDArray, solve: Callable[[int], Tried | None],
                     tighten: Callable[[int, NDArray], NDArray | None] | None = None,
                     time_left: Callable[[], float] = lambda: math.inf) -> BoundSearch:
    """Solve horizons in increasing order of their lower bound until the next bound is not
    below the best cost.

    Parameters
    ----------
    lb
        Lower bound of each horizon's QP, updated in place (a solved horizon's bound becomes
        its cost, an infeasible one's ``inf``); ``-inf`` everywhere solves the horizons in
        order (an exhaustive search).
    solve
        ``solve(i)`` solves horizon ``i``; None when the time is up.
    tighten
        ``tighten(i, open)`` after a solved horizon ``i``: new lower bounds of the horizons
        ``open`` (indices, at least two) still open, or None.
    time_left
        Seconds left; the bounds are not raised once it is not positive.
    """
    done = np.zeros(lb.size, dtype=bool)
    out = BoundSearch()
    while True:
        open_ = ~done & ~ruled_out(lb, out.best)
        if not open_.any():
            break
        i = int(np.flatnonzero(open_)[np.argmin(lb[open_])])
        r = solve(i)
        if r is None:
            out.timed_out = True
            break
        done[i] = True
        if r.solved:
            out.best = min(out.best, r.cost)
            lb[i] = max(lb[i], r.cost)
        elif r.infeasible:
            lb[i] = math.inf
        if r.time_up:
            out.timed_out = True
            break
        cand = np.flatnonzero(~done & ~(lb >= out.best * (1 - BOUND_RTOL)))
        if tighten is None or not r.solved or cand.size < 2:
            continue
        if time_left() <= 0:
            out.timed_out = True
            break
        tb = _time.perf_counter()
        g = tighten(i, cand)
        if g is not None:
            lb[cand] = np.maximum(lb[cand], g)
            out.bound_updates += 1
            out.bound_time += _time.perf_counter() - tb
    return out
