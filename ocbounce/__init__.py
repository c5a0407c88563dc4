"""ocbounce: optimal control of hybrid rhythmic-discrete tasks (the bouncing ball)."""

from . import ball
from .errors import (
    BackendNotFound,
    BackendUnavailable,
    OcbounceError,
    ProblemError,
    SolverFailed,
    UnsupportedProblem,
)
from .problem import Constraint, CostTerm, CycleProblem, NoiseReadings

__version__ = "0.1.0"

__all__ = [
    "ball",
    "CycleProblem",
    "CostTerm",
    "Constraint",
    "NoiseReadings",
    "OcbounceError",
    "ProblemError",
    "BackendNotFound",
    "BackendUnavailable",
    "UnsupportedProblem",
    "SolverFailed",
]
