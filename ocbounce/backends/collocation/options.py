"""The options of the ``collocation`` backend, its IPOPT settings and the sizing of its mesh."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np

from ocbounce._validate import (
    option_bool,
    option_choice,
    option_float,
    option_int,
    option_interval,
    option_mapping,
)
from ocbounce.errors import ProblemError
from ocbounce.results.solution import Status
from ocbounce.statement.problem import CycleProblem

IPOPT_STATUS: Mapping[str, Status] = {
    "Solve_Succeeded": Status.OPTIMAL,
    "Solved_To_Acceptable_Level": Status.INACCURATE,
    "Feasible_Point_Found": Status.INACCURATE,
    "Infeasible_Problem_Detected": Status.INFEASIBLE,
    "Maximum_Iterations_Exceeded": Status.MAX_ITER,
    "Maximum_CpuTime_Exceeded": Status.TIME_LIMIT,
    "Maximum_WallTime_Exceeded": Status.TIME_LIMIT,
}
"""IPOPT's return statuses mapped to the package's vocabulary (anything else is ``FAILED``)."""


@dataclass(frozen=True)
class CollocationOptions:
    """Options of the ``collocation`` backend.

    Parameters
    ----------
    degree
        Degree of the collocation polynomial (number of collocation points per interval).
    scheme
        ``"radau"`` (default) or ``"legendre"``.
    step
        Target interval length of the free phase (s); the number of intervals is
        ``ceil((T_guess - impact_duration) / step)``.
    n_intervals
        Number of free-phase intervals (overrides ``step``).
    impact_intervals
        Number of intervals of the impact phase (default ``ceil(impact_duration / step)``).
    control
        ``"collocated"``: the input is a polynomial through the collocation points;
        ``"constant"``: constant over each interval.
    impact_time_guess
        Initial guess of ``T`` (s); default: from ``warm_start`` or the time the ball falls back
        to the racket's starting height, clipped to the bounds.
    impact_time_bounds
        Bounds on ``T`` (s) replacing the problem's admissible range (e.g. to include the rising
        branch); default: the admissible range.
    ignore_noise
        Solve the deterministic problem even if the statement has signal-dependent noise
        (otherwise such a statement is refused).
    objective_scale
        Factor (> 0) applied to the objective inside IPOPT (default: the inverse of the
        initial guess's cost, so the scaled optimum is O(1)).
    tol
        IPOPT's ``tol`` (> 0).
    max_iter
        IPOPT's ``max_iter`` (a positive integer).
    max_time
        Wall-time limit of one IPOPT solve (s); a solve that reaches it ends ``TIME_LIMIT``.
    global_search
        How T* is certified global over the admissible range (a free-time NLP can converge to
        a local minimum in T): ``"auto"`` (default) uses ``"scan"`` for a linear-quadratic
        unconstrained statement and ``"coarse"`` otherwise; ``"scan"``: start from, and verify
        against, the exact cost of every impact time of a 2-ms zero-order-hold grid (the
        Riccati scan of the deterministic problem): a ZOH input is an admissible continuous
        input, so a grid cost below the NLP's proves the NLP's minimum is local — the backend
        then re-solves from that impact time and reports ``LOCAL_OPTIMUM`` if it still loses;
        ``"coarse"``: fixed-T solves at ``coarse_points`` impact times across the range, the
        free-time solve started from the best; ``"none"``: a single local solve.
    coarse_points
        Impact times of the ``"coarse"`` search.
    ipopt_options
        Further IPOPT options, passed through (e.g. ``{"print_level": 5}``); unknown names or
        values of the wrong type are refused.
    """

    degree: int = 3
    scheme: Literal["radau", "legendre"] = "radau"
    step: float = 0.01
    n_intervals: int | None = None
    impact_intervals: int | None = None
    control: Literal["collocated", "constant"] = "collocated"
    impact_time_guess: float | None = None
    impact_time_bounds: tuple[float, float] | None = None
    ignore_noise: bool = False
    objective_scale: float | None = None
    tol: float = 1e-10
    max_iter: int = 500
    max_time: float = 60.0
    global_search: Literal["auto", "scan", "coarse", "none"] = "auto"
    coarse_points: int = 9
    ipopt_options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        option_int("degree", self.degree, minimum=1, maximum=9)
        option_choice("scheme", self.scheme, ("radau", "legendre"))
        option_float("step", self.step, positive=True)
        option_int("n_intervals", self.n_intervals, minimum=1, maximum=MAX_INTERVALS,
                   allow_none=True)
        option_int("impact_intervals", self.impact_intervals, minimum=1, maximum=MAX_INTERVALS,
                   allow_none=True)
        option_choice("control", self.control, ("collocated", "constant"))
        option_float("impact_time_guess", self.impact_time_guess, positive=True,
                      allow_none=True)
        object.__setattr__(self, "impact_time_bounds",
                           option_interval("impact_time_bounds", self.impact_time_bounds))
        option_bool("ignore_noise", self.ignore_noise)
        option_float("objective_scale", self.objective_scale, positive=True, allow_none=True)
        option_float("tol", self.tol, positive=True)
        option_int("max_iter", self.max_iter, minimum=1)
        option_float("max_time", self.max_time, positive=True)
        option_choice("global_search", self.global_search, ("auto", "scan", "coarse", "none"))
        option_int("coarse_points", self.coarse_points, minimum=2, maximum=200)
        opts = option_mapping("ipopt_options", self.ipopt_options,
                              forbidden={"tol": "tol", "max_iter": "max_iter",
                                         "max_wall_time": "max_time"})
        object.__setattr__(self, "ipopt_options", opts)
        if opts:
            _check_ipopt_options(opts)


MAX_INTERVALS = 4000
"""Most intervals of one phase (a mesh beyond it is refused by name before it is built)."""


def _check_ipopt_options(opts: Mapping[str, Any]) -> None:
    """Refuse IPOPT options IPOPT does not know or whose values have the wrong type, by
    building a one-variable NLP with them (IPOPT checks its options when it is created)."""
    x = ca.SX.sym("x")
    try:
        ca.nlpsol("probe", "ipopt", {"x": x, "f": x ** 2},
                  {"ipopt": {"print_level": 0, "sb": "yes", **dict(opts)},
                   "print_time": False})
    except RuntimeError as e:
        last = str(e).strip().splitlines()[-1]
        raise ProblemError("ipopt_options", dict(opts), f"are not valid IPOPT options ({last})",
                           "see the IPOPT options reference") from None


STIFFNESS_STEP = 0.5
"""Largest ``h * rho`` on the impact phase's intervals by default, ``rho`` the spectral radius
of its plant (the damping is multiplied there): on the paper's cycles (rho = 50 /s) it gives
the 3 intervals of ``step``; where the impact phase is stiffer it refines, so the collocation
defect stays ~1e-6 (measured: rho = 94 /s left a 3.3e-5 defect at 3 intervals, 8.7e-7 at 6)."""


def _impact_intervals(problem: CycleProblem, o: CollocationOptions) -> int:
    """Intervals of the impact phase: ``impact_intervals``, else enough for both
    ``duration / step`` and ``h * rho <= STIFFNESS_STEP`` (see :data:`STIFFNESS_STEP`)."""
    if o.impact_intervals:
        return o.impact_intervals
    D = problem.impact_duration
    n = max(1, int(math.ceil(D / o.step - 1e-9)))
    if n > MAX_STIFF_INTERVALS:  # the step asked for, not the plant
        raise ProblemError("step", o.step, f"would need {n} intervals for the {D:g}-s impact "
                           f"phase (at most {MAX_STIFF_INTERVALS} are chosen from step)",
                           f"use a step of at least {D / MAX_STIFF_INTERVALS:.3g} s, or set "
                           f"impact_intervals explicitly (at most {MAX_INTERVALS})")
    rho = _spectral_radius(problem, "impact")
    if math.isfinite(rho) and rho > 0:
        n = max(n, int(math.ceil(D * rho / STIFFNESS_STEP - 1e-9)))
    if n > MAX_STIFF_INTERVALS:
        raise ProblemError("impact_intervals", None,
                           f"would need {n} intervals for the impact phase: its plant is stiff "
                           f"(spectral radius {rho:.3g} 1/s over {D:g} s; check the damping, "
                           "inertia and time constant)",
                           f"set impact_intervals explicitly (at most {MAX_INTERVALS})")
    return n


MAX_STIFF_INTERVALS = 200
"""Most impact-phase intervals the stiffness rule chooses by itself (beyond, it asks)."""


_PLANT_JACOBIANS: dict[tuple, tuple[ca.Function, Any, Any]] = {}
"""The plant Jacobian's function by (symbols, plant, phase) ids, with the two objects kept alive
so that the ids stay unique (bounded in size)."""


def _plant_jacobian(problem: CycleProblem, phase: str) -> ca.Function:
    """``(x, u, p) -> df/dx`` of the plant in ``phase`` (built once per plant and symbols: a
    new cycle with new numbers reuses it)."""
    s = problem.symbols
    key = (id(s), id(problem.plant), phase)
    hit = _PLANT_JACOBIANS.get(key)
    if hit is not None:
        return hit[0]
    J = ca.Function("plant_jacobian", [s.x, s.u, s.p], [ca.jacobian(problem.dynamics(phase), s.x)])
    if len(_PLANT_JACOBIANS) >= 64:
        _PLANT_JACOBIANS.clear()
    _PLANT_JACOBIANS[key] = (J, s, problem.plant)
    return J


def _spectral_radius(problem: CycleProblem, phase: str) -> float:
    """Largest |eigenvalue| of the plant's Jacobian in ``phase`` at the initial state."""
    J = _plant_jacobian(problem, phase)
    A = np.array(J(problem.initial_state, 0.0, problem.p), dtype=float)
    if not np.all(np.isfinite(A)):
        return float("nan")
    return float(np.max(np.abs(np.linalg.eigvals(A))))


def _ipopt_options(o: CollocationOptions) -> dict[str, Any]:
    """IPOPT's options for the transcription: the backend's, then the user's."""
    ip = {"tol": o.tol, "max_iter": o.max_iter, "print_level": 0, "sb": "yes",
          "mu_strategy": "adaptive", "max_wall_time": float(o.max_time),
          # QAMD: the fastest of MUMPS's orderings on these KKT systems (measured at
          # 70-300 intervals; the solution is the same, the pivots' order differs)
          "mumps_pivot_order": 6}
    ip.update(dict(o.ipopt_options))
    return ip


WARM_LINEAR_ALGEBRA: Mapping[str, Any] = {
    "mu_oracle": "loqo", "mumps_scaling": 0, "mumps_permuting_scaling": 0,
    "min_refinement_steps": 0}
"""IPOPT options of a warm re-solve, which starts next to the optimum (its KKT systems are
those of a converged solve): the barrier parameter from the LOQO rule (no extra
backsolves for the quality function's affine and centring steps), MUMPS without its scaling
and permutation passes, and iterative refinement only where the residual asks for it
(``max_refinement_steps`` unchanged). ``benchmarks/bench_collocation.py --baseline COMMIT``
prints the re-solve times against a tree without them and the agreement of every cycle's T*
and cost: on the paper's cycles within 2e-14 s and 1e-13 relative (a cycle may take one more
IPOPT iteration); with the racket velocity bounded at impact within 3e-11 s and 1e-11 relative
(IPOPT's ``tol`` is 1e-10). A warm re-solve that does not end ``OPTIMAL`` is solved again by
the cold solver (:meth:`CollocationBackend._solve_on_mesh`)."""
