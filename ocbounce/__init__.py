"""ocbounce: optimal control of hybrid rhythmic-discrete tasks (the bouncing ball)."""

from . import ball
from .backends import (
    Backend,
    available_backends,
    get_backend,
    register_backend,
    registered_backends,
)
from .errors import (
    BackendNotFound,
    BackendUnavailable,
    OcbounceError,
    ProblemError,
    SolverFailed,
    UnsupportedProblem,
)
from .problem import Constraint, CostTerm, CycleProblem, NoiseReadings
from .solution import CycleSolution, Status

__version__ = "0.1.0"



def solve(problem: CycleProblem, backend: str | Backend | type[Backend] = "lqg",
          *, warm_start: CycleSolution | None = None, **options) -> CycleSolution:
    """Solve one cycle with a backend (a name, an instance or a class).

    Parameters
    ----------
    problem
        The cycle, e.g. ``formulations.ronsse2010.build(gravity=9.81)``.
    backend
        ``"lqg"`` (default), or any name of :func:`available_backends`, an instance or a
        class; positionally or by keyword (``solve(p, backend="osqp")``, like scipy's
        ``method=``).
    warm_start
        A previous solution the backend may start from.
    **options
        Fields of the backend's options dataclass (unknown ones raise ``TypeError``).

    Returns
    -------
    CycleSolution
    """
    return get_backend(backend).solve(problem, warm_start=warm_start, **options)


def simulate(*args, **kwargs):
    """Simulate the two-layer controller over many impacts.

    See :func:`ocbounce.simulation.simulate` (imported on first use: it compiles its loop).
    """
    from .simulation import simulate as _simulate

    return _simulate(*args, **kwargs)


def compare(problem, backends=None, **kwargs):
    """Solve with several backends and check that they agree (see :mod:`ocbounce.comparison`)."""
    from .comparison import compare as _compare

    return _compare(problem, backends, **kwargs)


__all__ = [
    "compare",
    "solve",
    "simulate",
    "available_backends",
    "registered_backends",
    "get_backend",
    "register_backend",
    "Backend",
    "CycleSolution",
    "Status",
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
