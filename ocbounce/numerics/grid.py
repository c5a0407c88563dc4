"""The grid and horizon rules every backend shares, each stated once: the impact times a
statement admits, the grid horizons of an admissible range and their cap.

Backends derive their candidate horizons with :func:`grid_horizons`, which refuses a horizon
longer than :data:`MAX_HORIZON_STEPS` with an error that says which inputs made it that long.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ocbounce._validate import option_float, option_interval
from ocbounce.errors import ProblemError
from ocbounce.statement import ball as ballmod

__all__ = [
    "MAX_HORIZON_STEPS",
    "grid_horizons",
    "check_horizon",
    "check_impact_time",
    "check_impact_time_bounds",
    "fixed_grid_horizon",
    "physical_impact_times",
]

MAX_HORIZON_STEPS = 100_000
"""Longest planning horizon (grid steps, or collocation points) a backend accepts: 200 s at
the paper's 2 ms step. A longer one is refused by name before memory or time runs out."""


def physical_impact_times(problem: Any) -> tuple[float, float]:
    """Impact times the ball flight allows at all (Eq 1): after the impact phase and before the
    ball falls below ``lowest_impact_height`` (rising branch included)."""

    p = problem.parameters
    hi = ballmod.time_at_height(p["ball_position"], p["ball_velocity"], p["gravity"],
                                p["lowest_impact_height"], "descending")
    return float(problem.impact_duration), float(hi) if math.isfinite(hi) else 0.0


def check_impact_time(problem: Any, value: Any, name: str = "impact_time") -> float:
    """A fixed impact time: a real number the ball flight allows (Eqs 1 and 6).

    It must come after the impact phase, before the ball falls below
    ``lowest_impact_height``, and at a ball height not above the target apex (Eq 6 sends the
    ball up to the apex from there). The rising branch is allowed: a fixed impact time there is
    a valid (if costly) cycle; the free-time search excludes it by default.

    Raises
    ------
    ProblemError
        Naming ``name``, its value and the impact times the flight allows.
    """

    T = option_float(name, value, positive=True)
    plo, phi = physical_impact_times(problem)
    p = problem.parameters
    slack = 1e-9 * max(1.0, phi)
    inside = plo < T <= phi + slack  # first: the flight of a time far outside may overflow
    if not inside or ballmod.flight(T, p["ball_position"], p["ball_velocity"],
                                    p["gravity"])[0] > p["target_apex"] + 1e-9:
        lo, hi = problem.admissible_impact_times()
        raise ProblemError(name, value, f"is not an impact time this flight allows: it must lie "
                           f"in ({plo:.6g}, {phi:.6g}] s (after the impact phase, before the "
                           f"ball falls below lowest_impact_height) with the ball not above "
                           f"the target apex; the free search uses [{lo:.6g}, {hi:.6g}] s",
                           "see problem.admissible_impact_times() (Eq 1)")
    return float(min(T, phi))


def fixed_grid_horizon(problem: Any, value: Any, dt: float, n_impact: int,
                       name: str = "impact_time") -> int:
    """The grid horizon of a fixed impact time: ``value`` checked by :func:`check_impact_time`,
    rounded to the nearest grid step but at least one step longer than the impact phase
    (``n_impact`` steps), the grid time itself an allowed impact time.

    The one rule of the grid backends (``lqg`` without refinement, ``osqp`` and its
    re-solve); the free search's horizons are :func:`grid_horizons`.

    Raises
    ------
    ProblemError
        Naming ``name`` (or ``"<name> (on the grid)"``) and its value.
    """
    T = check_impact_time(problem, value, name)
    N = max(int(round(T / dt)), n_impact + 1)
    check_impact_time(problem, N * dt, f"{name} (on the grid)")
    return N


def check_impact_time_bounds(problem: Any, value: Any, name: str = "impact_time_bounds"
                             ) -> tuple[float, float]:
    """Bounds on a free impact time that may include the rising branch but stay inside the
    flight: after the impact phase and before the ball reaches ``lowest_impact_height``."""
    lo, hi = option_interval(name, value, allow_none=False)
    plo, phi = physical_impact_times(problem)
    if hi <= plo or lo >= phi or lo < 0:
        raise ProblemError(name, value, f"must overlap the impact times the flight allows, "
                           f"({plo:.6g}, {phi:.6g}] s (after the impact phase, before the "
                           "ball falls below lowest_impact_height)")
    if lo < plo - 1e-12 or hi > phi + 1e-9 * max(1.0, phi):
        raise ProblemError(name, value, f"must lie inside ({plo:.6g}, {phi:.6g}] s, the impact "
                           "times the flight allows (after the impact phase, before the ball "
                           "falls below lowest_impact_height)")
    return lo, hi


def grid_horizons(problem: Any, dt: float, n_impact: int, lo: float, hi: float,
                  max_steps: int = MAX_HORIZON_STEPS) -> NDArray:
    """The grid horizons ``N`` (steps of ``dt``) with ``N dt`` in ``[lo, hi]``, at least one
    step longer than the impact phase (``n_impact`` steps): the one rule of the grid backends'
    free searches (the compiled planner of :func:`ocbounce.numerics.riccati.compiled_planner`
    applies
    the same arithmetic).

    Raises
    ------
    ProblemError
        If no grid horizon lies in the range, or the longest needs more than ``max_steps``
        steps (the message names the gravity, apex, ball state and ``dt`` that make it long).
    """
    N_lo = max(int(math.ceil(lo / dt - 1e-9)), n_impact + 1)
    n_hi = check_horizon(problem, dt, hi, max_steps)
    N_hi = int(math.floor(n_hi + 1e-9))
    if N_hi < N_lo:
        raise ProblemError("dt", dt, f"leaves no grid horizon in the admissible impact times "
                           f"[{lo:.6g}, {hi:.6g}] s", "use a smaller dt")
    return np.arange(N_lo, N_hi + 1)


def check_horizon(problem: Any, dt: float, hi: float, max_steps: int = MAX_HORIZON_STEPS
                  ) -> float:
    """``hi / dt``, the steps a horizon reaching ``hi`` needs, if it is within ``max_steps``.

    Raises
    ------
    ProblemError
        Naming ``dt`` and the gravity, apex and ball state that make the horizon long.
    """
    n_hi = hi / dt
    if not math.isfinite(n_hi) or n_hi > max_steps:
        p = problem.parameters
        need = f"{n_hi:.3g}" if math.isfinite(n_hi) else "unbounded"
        raise ProblemError(
            "dt", dt, f"would need a horizon of {need} steps to reach the admissible impact "
            f"times up to {hi:.6g} s (gravity={p['gravity']:g} m/s^2, target_apex="
            f"{p['target_apex']:g} m, ball_position={p['ball_position']:g} m, ball_velocity="
            f"{p['ball_velocity']:g} m/s); the limit is {max_steps} steps",
            "use a larger dt, a larger gravity or a lower apex, or restrict the impact times "
            "with impact_time_bounds")
    return n_hi
