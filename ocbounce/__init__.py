"""ocbounce: optimal control of hybrid rhythmic-discrete tasks (the bouncing ball).

The public names are imported on first use (PEP 562), so ``import ocbounce`` stays light: the
backends (and SciPy, CasADi and numba behind them) load when a name that needs them is first
touched, e.g. ``ocbounce.solve(...)`` or ``from ocbounce import CycleProblem``.
"""

from __future__ import annotations

import importlib
import logging
from typing import TYPE_CHECKING, Any

from ocbounce import errors as _errors
from ocbounce._version import __version__
from ocbounce.errors import BackendNotFound as BackendNotFound
from ocbounce.errors import BackendUnavailable as BackendUnavailable
from ocbounce.errors import OcbounceError as OcbounceError
from ocbounce.errors import ProblemError as ProblemError
from ocbounce.errors import SolverFailed as SolverFailed
from ocbounce.errors import UnsupportedProblem as UnsupportedProblem

if TYPE_CHECKING:  # pragma: no cover
    from ocbounce.backends import (
        Backend,
        available_backends,
        get_backend,
        register_backend,
        registered_backends,
        solve,
    )
    from ocbounce.results.control_interop import as_statespace
    from ocbounce.results.solution import CycleSolution, Status
    from ocbounce.results.trial import Trial
    from ocbounce.simulation.driver import simulate
    from ocbounce.statement import ball
    from ocbounce.statement.problem import (
        Constraint,
        CostTerm,
        CycleProblem,
        NoiseReadings,
        Plant,
    )
    from ocbounce.studies.comparison import compare


# public name -> the submodule that defines it (``None``: the name is the submodule itself)
_LAZY: dict[str, tuple[str, str | None]] = {
    "ball": ("ocbounce.statement.ball", None),
    "Backend": ("ocbounce.backends", "Backend"),
    "available_backends": ("ocbounce.backends", "available_backends"),
    "get_backend": ("ocbounce.backends", "get_backend"),
    "register_backend": ("ocbounce.backends", "register_backend"),
    "registered_backends": ("ocbounce.backends", "registered_backends"),
    "Constraint": ("ocbounce.statement.problem", "Constraint"),
    "CostTerm": ("ocbounce.statement.problem", "CostTerm"),
    "CycleProblem": ("ocbounce.statement.problem", "CycleProblem"),
    "Plant": ("ocbounce.statement.problem", "Plant"),
    "NoiseReadings": ("ocbounce.statement.problem", "NoiseReadings"),
    "CycleSolution": ("ocbounce.results.solution", "CycleSolution"),
    "Status": ("ocbounce.results.solution", "Status"),
    "solve": ("ocbounce.backends", "solve"),
    "simulate": ("ocbounce.simulation.driver", "simulate"),
    "compare": ("ocbounce.studies.comparison", "compare"),
    "Trial": ("ocbounce.results.trial", "Trial"),
    "as_statespace": ("ocbounce.results.control_interop", "as_statespace"),
}


def __getattr__(name: str) -> Any:
    """Import a public name on first use and keep it in the module namespace.

    The value is the object itself (no wrapper), so ``help()`` and ``inspect.signature`` show
    its real signature and docstring."""
    try:
        module, attr = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'ocbounce' has no attribute {name!r}") from None
    mod = importlib.import_module(module, __name__)
    value = mod if attr is None else getattr(mod, attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


logging.getLogger("ocbounce").addHandler(logging.NullHandler())

__all__ = [
    "__version__",
    "Trial",
    "as_statespace",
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
    "Plant",
    "CostTerm",
    "Constraint",
    "NoiseReadings",
]
__all__ += [name for name in _errors.__all__ if name in globals()]  # the exceptions imported above
