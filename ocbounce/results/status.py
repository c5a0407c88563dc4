"""The vocabulary of a solve's outcome, below every module that reads a solution:
:class:`Status` (one for every backend), :class:`CheckTolerances` and :class:`SolutionCheck`
(the residuals of :meth:`~ocbounce.results.solution.CycleSolution.check`), and the names and
units of a solution's signals, taken from the statement (:func:`signal_names`).
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ocbounce.statement.problem import STATE_NAMES, STATE_UNITS

__all__ = ["Status", "SolutionCheck", "CheckTolerances", "signal_names", "json_number"]


class Status(str, enum.Enum):
    """Outcome of a solve, in one vocabulary for every backend.

    A ``str`` enum: each value is the lowercase name that the JSON, the CSV tables and the
    command line print (``Status.OPTIMAL == "optimal"``), so a status compares equal to its
    printed word as well as to its member; :attr:`description` says what it means.
    """

    OPTIMAL = "optimal"
    INACCURATE = "inaccurate"
    INFEASIBLE = "infeasible"
    MAX_ITER = "max_iter"
    TIME_LIMIT = "time_limit"
    LOCAL_OPTIMUM = "local_optimum"
    CHECK_FAILED = "check_failed"
    FAILED = "failed"

    def __str__(self) -> str:
        return self.value

    def __format__(self, spec: str) -> str:
        return format(self.value, spec)

    @property
    def description(self) -> str:
        """What the status means, in one phrase (the start of a solution's message)."""
        return _DESCRIPTIONS[self]

    @property
    def success(self) -> bool:
        """True for a usable answer (``OPTIMAL`` or ``INACCURATE``)."""
        return self in (Status.OPTIMAL, Status.INACCURATE)


_DESCRIPTIONS: Mapping[Status, str] = {
    Status.OPTIMAL: "solved to the requested tolerance",
    Status.INACCURATE: "solved, but not to the requested tolerance",
    Status.INFEASIBLE: "no trajectory satisfies the constraints",
    Status.MAX_ITER: ("iteration limit reached; the message names the backend's option that "
                      "raises it"),
    Status.TIME_LIMIT: ("wall-time limit reached; the message names the backend's option that "
                        "raises it"),
    Status.LOCAL_OPTIMUM: ("a local optimum: a better impact time was found (see message), "
                           "so this answer is not the global one"),
    Status.CHECK_FAILED: ("the solver reported success but the solution fails its own check "
                          "(see message)"),
    Status.FAILED: "the solver failed; see message",
}


@dataclass(frozen=True)
class CheckTolerances:
    """What a backend guarantees of its own solutions, checked by :meth:`CycleSolution.check`.

    Attributes
    ----------
    dynamics
        Largest defect of the plant (Eqs 8-9) over one sample interval, relative to each
        state's peak magnitude: the state at the interval end against the plant integrated from
        its start with the solution's own input.
    constraints
        Largest violation of a constraint, relative to ``max(1, |bound|)``.
    target
        Largest error of the reported impact target against Eq 6 at the reported T*.
    """

    dynamics: float = 1e-6
    constraints: float = 1e-6
    target: float = 1e-9


@dataclass(frozen=True)
class SolutionCheck:
    """The residuals of a solution, recomputed from its own trajectory.

    Attributes
    ----------
    dynamics
        Largest relative defect of the plant over a sample interval (see
        :class:`CheckTolerances`).
    constraints
        Worst relative violation of each constraint over every node in its window, the start
        and the impact instant included (0 when satisfied).
    target
        Error of the reported target against Eq 6 at T* (NaN when the solution reports none).
    admissible
        T* lies in the range of impact times the backend was asked to search.
    tolerances
        The backend's tolerances the residuals were judged against.
    """

    dynamics: float
    constraints: Mapping[str, float]
    target: float
    admissible: bool
    tolerances: CheckTolerances

    @property
    def failures(self) -> list[str]:
        """What failed, one phrase each (empty when the solution passes)."""
        tol = self.tolerances
        out = []
        if not self.dynamics <= tol.dynamics:
            out.append(f"dynamics residual {self.dynamics:.3g} > {tol.dynamics:.0e}")
        for k, v in self.constraints.items():
            if not v <= tol.constraints:
                out.append(f"constraint {k!r} violated by {v:.3g} (> {tol.constraints:.0e})")
        if np.isfinite(self.target) and not self.target <= tol.target:
            out.append(f"target error {self.target:.3g} > {tol.target:.0e}")
        if not self.admissible:
            out.append("T* outside the admissible impact times")
        return out

    @property
    def passed(self) -> bool:
        """True when every residual is within its tolerance."""
        return not self.failures

    def summary(self) -> dict[str, Any]:
        """JSON-serializable residuals."""
        return {"passed": self.passed, "dynamics": json_number(self.dynamics),
                "constraints": {k: json_number(v) for k, v in self.constraints.items()},
                "target": json_number(self.target), "admissible": self.admissible,
                "failures": self.failures}


def json_number(x: float) -> float | None:
    """``x`` as a float for JSON, ``None`` when it is not finite."""
    x = float(x)
    return x if np.isfinite(x) else None


def signal_names(problem: Any, n_x: int, n_u: int = 1
                 ) -> tuple[tuple[str, ...], tuple[str, ...], dict[str, str]]:
    """The names of a solution's states and inputs and the unit of each, from the statement.

    Parameters
    ----------
    problem
        The :class:`~ocbounce.statement.problem.CycleProblem` solved, or ``None``.
    n_x, n_u
        The number of states and inputs of the trajectory (used when ``problem`` is ``None``:
        the racket's ``r, r_dot, f`` for three states, ``x0, x1, ...`` otherwise; ``u`` for
        one input, ``u0, u1, ...`` otherwise).

    Returns
    -------
    (states, inputs, units)
        The names, and ``name -> unit`` for every state and input (``""``: none given).
    """
    if problem is not None:
        s = problem.symbols
        return tuple(s.state_names), tuple(s.input_names), dict(problem.signal_units)
    if n_x == len(STATE_NAMES):
        states, units = STATE_NAMES, dict(zip(STATE_NAMES, STATE_UNITS, strict=True))
    else:
        states, units = tuple(f"x{i}" for i in range(n_x)), {}
    inputs = ("u",) if n_u == 1 else tuple(f"u{i}" for i in range(n_u))
    if n_u == 1:
        units["u"] = "N"
    return states, inputs, {n: units.get(n, "") for n in (*states, *inputs)}
