"""Results of solving one cycle: :class:`Status` and :class:`CycleSolution`."""

from __future__ import annotations

import enum
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .problem import STATE_NAMES

__all__ = ["Status", "CycleSolution"]


class Status(enum.Enum):
    """Outcome of a solve, in one vocabulary for every backend; values are the messages."""

    OPTIMAL = "solved to the requested tolerance"
    INACCURATE = "solved, but not to the requested tolerance"
    INFEASIBLE = "no trajectory satisfies the constraints"
    MAX_ITER = "iteration limit reached; raise max_iter or improve the initial guess"
    FAILED = "the solver failed; see message"

    @property
    def success(self) -> bool:
        """True for a usable answer (``OPTIMAL`` or ``INACCURATE``)."""
        return self in (Status.OPTIMAL, Status.INACCURATE)


@dataclass(frozen=True)
class CycleSolution:
    """The solution of one cycle by one backend.

    Array shapes follow python-control: ``time`` is ``(n_t,)``, ``states`` is ``(3, n_t)``
    (``r``, ``r_dot``, ``f``), ``inputs`` is ``(1, n_t - 1)`` (the input held over each step, or
    sampled at the step start for continuous-input backends).

    Attributes
    ----------
    backend
        Name of the backend that produced it.
    status, message
        Outcome and the backend's explanation.
    impact_time
        ``T*``, the planned impact time after the last impact (s).
    cost
        Optimal cost (the expected cost when the backend models noise).
    cost_terms
        The cost by term name; sums to ``cost``.
    time, states, inputs
        The (nominal) optimal trajectory.
    setup_time, solve_time
        Wall-clock seconds spent transcribing and solving.
    extras
        Backend-specific results (gains, Q(T) curve, iterations, duals, ...).
    problem_name
        Label of the problem solved.
    """

    backend: str
    status: Status
    message: str
    impact_time: float
    cost: float
    cost_terms: Mapping[str, float]
    time: NDArray
    states: NDArray
    inputs: NDArray
    setup_time: float = 0.0
    solve_time: float = 0.0
    extras: Mapping[str, Any] = field(default_factory=dict)
    problem_name: str = ""

    @property
    def success(self) -> bool:
        """True when :attr:`status` is ``OPTIMAL`` or ``INACCURATE``."""
        return self.status.success

    @property
    def impact_state(self) -> NDArray:
        """Racket state ``[r, r_dot, f]`` at the planned impact."""
        return np.asarray(self.states)[:, -1]

    def summary(self) -> dict[str, Any]:
        """A JSON-serializable summary (the ``--json`` output of the CLI)."""
        return {
            "backend": self.backend,
            "status": self.status.name.lower(),
            "success": self.success,
            "message": self.message,
            "impact_time": _num(self.impact_time),
            "cost": _num(self.cost),
            "cost_terms": {k: _num(v) for k, v in self.cost_terms.items()},
            "setup_time": self.setup_time,
            "solve_time": self.solve_time,
            "problem": self.problem_name,
        }

    def to_json(self, **kw: Any) -> str:
        """:meth:`summary` as a JSON string."""
        return json.dumps(self.summary(), **kw)

    def to_dataframe(self):
        """The trajectory as a :class:`pandas.DataFrame` (``u`` is NaN at the last sample)."""
        import pandas as pd

        data = {"time": np.asarray(self.time)}
        for i, n in enumerate(STATE_NAMES):
            data[n] = np.asarray(self.states)[i]
        u = np.full(len(self.time), np.nan)
        u[:-1] = np.asarray(self.inputs)[0]
        data["u"] = u
        return pd.DataFrame(data)

    def __repr__(self) -> str:
        return (f"CycleSolution(backend={self.backend!r}, status={self.status.name}, "
                f"impact_time={self.impact_time:.6g}, cost={self.cost:.6g})")


def _num(x: float) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None
