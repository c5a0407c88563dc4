"""The tolerances of a backend comparison: what each pair of solutions must agree to.

Two grid-exact backends on the same ZOH grid solve the same LQ problem, so they agree to
:data:`SOLVER_PRECISION`; a grid against a continuous solution agrees to the O(dt^2) error of
the grid (see :mod:`ocbounce.studies.comparison`, whose
:func:`~ocbounce.studies.comparison.compare` applies them). The solutions' discretizations
and cost claims are read from the solutions themselves (:func:`discretization`,
:func:`cost_claims`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ocbounce._validate import _is_real
from ocbounce.backends import get_backend, registered_backends
from ocbounce.backends.base import Capabilities
from ocbounce.errors import ProblemError
from ocbounce.results.solution import CycleSolution
from ocbounce.statement.problem import CycleProblem

__all__ = ["Tolerance", "Discretization", "CostClaims", "default_tolerance", "discretization",
           "cost_claims", "state_tolerances", "SOLVER_PRECISION", "STATE_UNITS",
           "GRID_PAIR_STATES", "GRID_COLLOCATION_COST", "GRID_COLLOCATION_TIME",
           "GRID_COLLOCATION_INPUTS", "claims_gap"]

SOLVER_PRECISION = 1e-6
"""Relative precision to which two grid backends solve the same LQ problem at one horizon."""

STATE_UNITS = ("m", "m/s", "N")
"""Units of the racket state ``(r, r_dot, f)``; the neural command ``u`` of Eq 9 is in N."""


def _nonnegative(name: str, v: Any) -> float:
    if not (_is_real(v) and math.isfinite(float(v)) and float(v) >= 0):
        raise ProblemError(name, v, "must be a finite number >= 0 (not a bool)")
    return float(v)


@dataclass(frozen=True)
class Tolerance:
    """Agreement tolerances of one pair of backends.

    Attributes
    ----------
    impact_time
        Absolute |dT*| (s).
    cost
        Relative: |dJ|/J, or, for two backends on the same grid, the relative slack of the
        cost bounds each solution's claims give the other's (see :func:`cost_claims`).
    states
        Relative to each state's peak magnitude: ``(position, velocity, other)``, the racket
        position's, the racket velocity's and every other state's (``(r, r_dot, f)`` for the
        racket of Eqs 8-9; :func:`state_tolerances`).
    inputs
        Relative to the input's peak magnitude.
    same_horizon
        For two grid backends: relative tolerance of cost, states and inputs when both solve
        the same horizon.

    Raises
    ------
    ProblemError
        A tolerance that is not a finite number >= 0 (named ``tolerance.<field>``).
    """

    impact_time: float
    cost: float
    states: tuple[float, float, float]
    inputs: float
    same_horizon: float | None = None

    def __post_init__(self) -> None:
        for name in ("impact_time", "cost", "inputs"):
            object.__setattr__(self, name, _nonnegative(f"tolerance.{name}",
                                                        getattr(self, name)))
        st = self.states
        if isinstance(st, (str, bytes)) or not isinstance(st, Iterable) or len(tuple(st)) != 3:
            raise ProblemError("tolerance.states", st,
                               "must be three numbers relative to their peaks: the racket "
                               "position, its velocity and every other state (r, r_dot, f)")
        object.__setattr__(self, "states",
                           tuple(_nonnegative("tolerance.states", v) for v in tuple(st)))
        if self.same_horizon is not None:
            object.__setattr__(self, "same_horizon",
                               _nonnegative("tolerance.same_horizon", self.same_horizon))

    def describe(self, bounds: bool) -> str:
        """The tolerance in one line, as the pair table shows it (``bounds``: the costs are
        judged by their bounds, see :func:`cost_claims`)."""
        cost = (f"J within each other's bounds +- {self.cost:.0e}" if bounds
                else f"J {self.cost:.0e}")
        rest = (f"same horizon {self.same_horizon:.0e}" if self.same_horizon is not None
                else f"x {self.states}, u {self.inputs:.0e}")
        return f"T {self.impact_time:.3g} s, {cost}, {rest}"


@dataclass(frozen=True)
class Discretization:
    """What a solution states about how it was discretized (read from its typed fields).

    Attributes
    ----------
    dt
        The ZOH step (s), or ``None`` for a continuous-time solution.
    grid_only
        Its impact time can only be a grid time ``N dt``.
    refined
        Its impact time was refined below the grid (its cost is the least over every T, not
        only the grid horizons).
    landscape
        ``(impact_times, costs)``: Q(T) at two or more grid horizons of a free-time search
        (finite values only), or ``None``.
    fixed
        The solution solved one impact time only (its landscape holds a single horizon).
    """

    dt: float | None
    grid_only: bool
    refined: bool
    landscape: tuple[NDArray, NDArray] | None
    fixed: bool

    def same_grid(self, other: Discretization) -> bool:
        """True when both are on the same ZOH grid."""
        return (self.dt is not None and other.dt is not None
                and math.isclose(self.dt, other.dt, rel_tol=1e-9))

    def kind(self) -> str:
        """``"continuous"``, ``"grid"`` or ``"grid, refined T*"``."""
        if self.dt is None:
            return "continuous"
        return "grid, refined T*" if self.refined else "grid"


def discretization(s: CycleSolution) -> Discretization:
    """The :class:`Discretization` of a solution, from its typed attributes ``dt``,
    ``grid_only``, ``refined``, ``landscape`` and ``impact_time_range``.

    A solution that does not say whether it was refined counts as refined when it is not
    grid-only, carries a free-time landscape, and its T* is not a grid time.
    """
    dt = s.dt
    dt = float(dt) if _is_real(dt) and math.isfinite(float(dt)) and float(dt) > 0 else None
    grid_only = s.grid_only is True
    land = s.landscape
    landscape, fixed = None, False
    rng = s.impact_time_range
    if rng is not None:  # the range searched: one point for a fixed impact time
        fixed = bool(float(rng[1]) - float(rng[0]) <= 1e-9 * max(1.0, float(rng[1])))
    if land is not None:
        Ts, Q = (np.asarray(v, dtype=float).ravel() for v in land)
        if rng is None:
            fixed = Ts.size == 1
        keep = np.isfinite(Ts) & np.isfinite(Q) if Ts.size == Q.size else np.zeros(0, bool)
        Ts, Q = (Ts[keep], Q[keep]) if keep.size else (Ts[:0], Q[:0])
        on_grid = dt is not None and bool(np.all(np.abs(Ts / dt - np.round(Ts / dt)) < 1e-6))
        if Ts.size >= 2 and on_grid:
            landscape = (Ts, Q)
    T = float(s.impact_time)
    off_grid = dt is not None and math.isfinite(T) and abs(T / dt - round(T / dt)) > 1e-6
    refined = bool(s.refined is True or (not grid_only and landscape is not None and off_grid))
    return Discretization(dt=dt, grid_only=grid_only, refined=refined and not grid_only,
                          landscape=landscape, fixed=fixed)


@dataclass(frozen=True)
class CostClaims:
    """What a solution's cost states about the optimum of its discrete problem, as intervals.

    Attributes
    ----------
    grid
        ``(lo, hi)`` holding G, the least cost over the grid horizons, or ``None``.
    continuous
        ``(lo, hi)`` holding C, the least cost over every impact time (C <= G), or ``None``.
    basis
        In words, where the intervals come from.
    """

    grid: tuple[float, float] | None
    continuous: tuple[float, float] | None
    basis: str


def cost_claims(s: CycleSolution, d: Discretization | None = None) -> CostClaims:
    """The cost claims of a free-time grid solution (see :class:`CostClaims`).

    * grid-only (T* is the best grid horizon): G = J, and C <= J;
    * not grid-only, with a landscape: G = min of the landscape; C = J if refined, else C <= J;
    * refined without a landscape: C = J, and G >= J;
    * otherwise (continuous, or a fixed impact time): no claims.
    """
    d = discretization(s) if d is None else d
    J = float(s.cost)
    if d.dt is None or d.fixed or not math.isfinite(J):
        return CostClaims(None, None, "none")
    if d.grid_only:
        return CostClaims((J, J), (-math.inf, J), "grid-only: J is the best grid horizon's")
    if d.landscape is not None:
        G = float(np.min(d.landscape[1]))
        if d.refined:
            return CostClaims((G, G), (J, J), "refined: J is the least over T, "
                                              "G the least of its landscape")
        return CostClaims((G, G), (-math.inf, J), "G the least of its landscape")
    if d.refined:
        return CostClaims((J, math.inf), (J, J), "refined: J is the least over T")
    return CostClaims(None, None, "none")


def claims_gap(ca: CostClaims, cb: CostClaims, scale: float) -> float | None:
    """How far (relative to ``scale``) the two solutions' intervals miss each other; ``None``
    when they make no common claim."""
    gaps = []
    for ia, ib in ((ca.grid, cb.grid), (ca.continuous, cb.continuous)):
        if ia is not None and ib is not None:
            gaps.append(max(ia[0] - ib[1], ib[0] - ia[1], 0.0) / scale)
    return max(gaps) if gaps else None


# the tolerances of the module docstring: states (r, r_dot, f) and inputs relative to their
# peaks, and the O(dt^2) tolerances of a grid against a continuous solution
GRID_PAIR_STATES = (1e-3, 5e-3, 2e-3)
GRID_COLLOCATION_COST = 5e-3


def state_tolerances(problem: CycleProblem,
                     states: tuple[float, float, float] = GRID_PAIR_STATES) -> NDArray:
    """The three state tolerances ``(position, velocity, other)`` (:attr:`Tolerance.states`)
    as one per state of ``problem``: the racket position's and velocity's for the plant's
    racket outputs, the third for every other state (the racket's ``(r, r_dot, f)`` take
    them in order)."""
    pos, vel, other = states
    plant = problem.plant
    return np.array([pos if n == plant.position else vel if n == plant.velocity else other
                     for n in problem.symbols.state_names])
GRID_COLLOCATION_TIME = 1e-4
GRID_COLLOCATION_INPUTS = 5e-2


def _capabilities_of(s: CycleSolution) -> Capabilities:
    """The declared capabilities of the registered backend that produced ``s`` (the
    defaults, which claim nothing, for an unregistered one)."""
    if s.backend not in registered_backends():
        return Capabilities()
    return get_backend(s.backend).capabilities


def default_tolerance(sa: CycleSolution, sb: CycleSolution,
                      capabilities: tuple[Capabilities, Capabilities] | None = None
                      ) -> Tolerance:
    """The tolerance of a pair, from the backends' capabilities and the solutions'
    discretizations (see the module docstring).

    Two solutions of grid-exact backends (:attr:`Capabilities.grid_exact`) on the same ZOH
    grid: T* within one grid step, costs within each other's bounds to
    :data:`SOLVER_PRECISION`, and the same-horizon check to :data:`SOLVER_PRECISION`.
    Otherwise the O(dt^2) tolerances of a grid against a continuous solution, with one more
    grid step on T* when either T* is grid-only.

    Parameters
    ----------
    capabilities
        Of the backends of ``sa`` and ``sb``; default: those of the registered backends the
        solutions name.
    """
    ca, cb = capabilities or (_capabilities_of(sa), _capabilities_of(sb))
    da, db = discretization(sa), discretization(sb)
    states = GRID_PAIR_STATES
    if ca.grid_exact and cb.grid_exact and da.same_grid(db):
        return Tolerance(impact_time=da.dt * (1 + 1e-9), cost=SOLVER_PRECISION,
                         states=states, inputs=GRID_COLLOCATION_INPUTS,
                         same_horizon=SOLVER_PRECISION)
    step = max((d.dt for d in (da, db) if d.grid_only and d.dt is not None), default=0.0)
    return Tolerance(impact_time=GRID_COLLOCATION_TIME + step, cost=GRID_COLLOCATION_COST,
                     states=states, inputs=GRID_COLLOCATION_INPUTS)
