"""The backend interface and registry.

A backend solves one cycle of a :class:`~ocbounce.problem.CycleProblem`. It declares the
modules it needs (checked without importing them), a typed options dataclass (unknown options
raise :class:`TypeError`), and :meth:`Backend.unsupported_reason`, which says — before any work
is done — why it cannot solve a given statement.
"""

from __future__ import annotations

import abc
import dataclasses
import importlib.util
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from ..errors import BackendNotFound, BackendUnavailable, UnsupportedProblem
from ..problem import CycleProblem
from ..solution import CheckTolerances, CycleSolution, Status

__all__ = [
    "Backend",
    "Plan",
    "Controller",
    "register_backend",
    "available_backends",
    "registered_backends",
    "get_backend",
    "make_options",
]


@dataclass(frozen=True)
class Plan:
    """The continuous layer's plan for one cycle, as a closed-loop policy on the grid.

    Attributes
    ----------
    n_steps
        Planned horizon (grid steps); the planned impact time is ``n_steps * dt``.
    impact_time
        Planned impact time after the cycle start (s).
    target
        ``[r_des, r_dot_des]`` to reach at the impact.
    dt
        Grid step (s).
    gains
        For a linear policy: ``(n_steps, 6)`` gains with ``u_k = -gains[k] @ [x, target, 1]``
        (Eq 11), which a compiled simulation loop can run; ``None`` otherwise.
    policy
        For any other policy: ``policy(k, x, target_estimate) -> u``.
    """

    n_steps: int
    impact_time: float
    target: NDArray
    dt: float
    gains: NDArray | None = None
    policy: Callable[[int, NDArray, NDArray], float] | None = None

    def control(self, k: int, x: NDArray, target_estimate: NDArray | None = None) -> float:
        """The input at step ``k`` for the measured racket state ``x``."""
        tgt = self.target if target_estimate is None else target_estimate
        if self.gains is not None:
            return float(-(self.gains[k, :3] @ x + self.gains[k, 3:5] @ tgt + self.gains[k, 5]))
        assert self.policy is not None
        return float(self.policy(k, np.asarray(x, float), np.asarray(tgt, float)))


class Controller(abc.ABC):
    """A closed-loop controller of the cycles of one problem (both layers' planning part).

    Built once per problem statement and parameter values (:meth:`Backend.controller`); each
    :meth:`plan` call plans one cycle from the current ball and racket states.
    """

    dt: float

    @abc.abstractmethod
    def plan(self, ball_position: float, ball_velocity: float, racket_state: NDArray, *,
             after_impact: bool = True, impact_time: float | None = None,
             target: NDArray | None = None,
             impact_time_bounds: tuple[float, float] | None = None) -> Plan:
        """Plan the cycle.

        Parameters
        ----------
        ball_position, ball_velocity
            Ball state now (just after the impact when ``after_impact``).
        racket_state
            ``[r, r_dot, f]`` now.
        after_impact
            The cycle starts with the impact phase (False for a re-plan during the flight).
        impact_time
            Impose the impact time (s) instead of choosing it.
        target
            Impose the impact target ``[r_des, r_dot_des]`` instead of Eq 6 (e.g. the open-loop
            ablation with a constant desired impact state).
        impact_time_bounds
            Restrict the impact time to this range (s from now), within the admissible range.
        """


class Backend(abc.ABC):
    """Base class of every backend.

    Subclasses set :attr:`name`, :attr:`requires` and :attr:`Options`, and implement
    :meth:`unsupported_reason` and :meth:`_solve`.
    """

    name: ClassVar[str]
    requires: ClassVar[tuple[str, ...]] = ()
    Options: ClassVar[type]
    description: ClassVar[str] = ""

    def check_tolerances(self, options: Any) -> CheckTolerances:
        """The residual tolerances this backend guarantees for its solutions (see
        :meth:`CycleSolution.check`); a solution outside them is not reported as a success."""
        return CheckTolerances()

    @classmethod
    def is_available(cls) -> bool:
        """True if every module in :attr:`requires` can be imported."""
        return all(importlib.util.find_spec(m) is not None for m in cls.requires)

    @classmethod
    def missing(cls) -> list[str]:
        """Modules of :attr:`requires` that cannot be found."""
        return [m for m in cls.requires if importlib.util.find_spec(m) is None]

    @abc.abstractmethod
    def unsupported_reason(self, problem: CycleProblem, options: Any = None) -> str | None:
        """Why this backend cannot solve ``problem`` (``None`` if it can)."""

    @abc.abstractmethod
    def _solve(self, problem: CycleProblem, options: Any, warm_start: Any) -> CycleSolution:
        """Solve a supported problem with validated options."""

    def solve(self, problem: CycleProblem, options: Any = None, *,
              warm_start: CycleSolution | None = None, **kwargs: Any) -> CycleSolution:
        """Solve one cycle.

        Parameters
        ----------
        problem
            The statement.
        options
            An instance of :attr:`Options`, a mapping, or ``None``; ``kwargs`` are merged in.
        warm_start
            A previous solution the backend may start from.

        Raises
        ------
        BackendUnavailable
            A dependency is missing.
        UnsupportedProblem
            The backend cannot solve this statement (the message says why).
        TypeError
            An unknown option.
        """
        if not self.is_available():
            raise BackendUnavailable(
                f"backend {self.name!r} needs {', '.join(self.missing())}; install it with "
                f"pip install {' '.join(self.missing())}")
        opts = make_options(self.Options, options, kwargs)
        reason = self.unsupported_reason(problem, opts)
        if reason:
            raise UnsupportedProblem(f"backend {self.name!r} cannot solve {problem.name!r}: "
                                     f"{reason}")
        if warm_start is not None and not isinstance(warm_start, CycleSolution):
            from ..errors import ProblemError

            raise ProblemError("warm_start", type(warm_start).__name__,
                               "must be a CycleSolution or None")
        sol = self._solve(problem, opts, warm_start)
        return self.certify(problem, sol, opts)

    def certify(self, problem: CycleProblem, sol: CycleSolution, options: Any
                ) -> CycleSolution:
        """Attach the problem and the residuals of :meth:`CycleSolution.check` to a solution;
        a success whose residuals exceed :meth:`check_tolerances` becomes ``CHECK_FAILED``,
        and a success with a non-finite number becomes ``FAILED``."""
        sol = dataclasses.replace(sol, problem=problem)
        if not sol.success:
            return sol
        numbers = [sol.impact_time, sol.cost, *sol.cost_terms.values()]
        if not np.all(np.isfinite(numbers)):
            return dataclasses.replace(sol, status=Status.FAILED,
                                       message=f"{sol.message}; a reported number is not finite")
        chk = sol.check(problem, self.check_tolerances(options))
        sol = dataclasses.replace(sol, residuals=chk)
        if not chk.passed:
            sol = dataclasses.replace(sol, status=Status.CHECK_FAILED,
                                      message=f"{sol.message}; check failed: "
                                              + "; ".join(chk.failures))
        return sol

    def controller(self, problem: CycleProblem, options: Any = None,
                   **kwargs: Any) -> Controller:
        """A closed-loop :class:`Controller` for repeated cycles of ``problem``.

        Raises
        ------
        UnsupportedProblem
            If this backend provides no closed-loop controller.
        """
        raise UnsupportedProblem(f"backend {self.name!r} provides no closed-loop controller; "
                                 "use 'lqg' or 'osqp'")

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r}>"


def noise_refusal(problem: Any, ignore_noise: bool, solver: str) -> str | None:
    """Why a deterministic backend refuses a statement with signal-dependent noise (or None).

    ``solver`` completes "... and {solver}", e.g. ``"the QP is deterministic"``.
    """
    c = problem["signal_noise"]
    if c > 0 and not ignore_noise:
        return (f"the statement has signal-dependent noise (signal_noise={c:g}) and {solver}; "
                "pass ignore_noise=True (CLI: -o ignore_noise=true) or set signal_noise=0 "
                "(CLI: -p signal_noise=0)")
    return None


def make_options(cls: type, options: Any, extra: Mapping[str, Any] | None = None) -> Any:
    """An instance of the options dataclass ``cls`` from an instance, a mapping and extras.

    Raises
    ------
    TypeError
        For a name that is not a field of ``cls`` (the message lists the valid ones).
    """
    extra = dict(extra or {})
    if isinstance(options, cls):
        base = dataclasses.asdict(options)
    elif options is None:
        base = {}
    elif isinstance(options, Mapping):
        base = dict(options)
    else:
        raise TypeError(f"options must be a {cls.__name__}, a mapping or None, "
                        f"not {type(options).__name__}")
    base.update(extra)
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(base) - fields)
    if unknown:
        from ..errors import UnknownOption

        raise UnknownOption(f"unknown option(s) {', '.join(map(repr, unknown))} for "
                            f"{cls.__name__}; valid options: {', '.join(sorted(fields))}")
    return cls(**base)


_REGISTRY: dict[str, type[Backend]] = {}


def register_backend(cls: type[Backend]) -> type[Backend]:
    """Class decorator: register a backend under ``cls.name`` (insertion order = preference)."""
    if not getattr(cls, "name", None):
        raise TypeError("a backend class needs a non-empty 'name'")
    opts = getattr(cls, "Options", None)
    if opts is not None and dataclasses.is_dataclass(opts):
        clash = sorted({f.name for f in dataclasses.fields(opts)} & RESERVED_OPTION_NAMES)
        if clash:
            raise TypeError(f"backend {cls.name!r}: option(s) {', '.join(clash)} collide with "
                            "the arguments of ocbounce.solve; rename them")
    _REGISTRY[cls.name] = cls
    return cls


RESERVED_OPTION_NAMES = frozenset({"problem", "backend", "warm_start", "options"})
"""Names a backend option may not take: they are the arguments of :func:`ocbounce.solve`."""


def registered_backends() -> list[str]:
    """Names of every registered backend, available or not."""
    return list(_REGISTRY)


def available_backends() -> list[str]:
    """Names of the registered backends whose dependencies are installed."""
    return [n for n, c in _REGISTRY.items() if c.is_available()]


def get_backend(backend: str | Backend | type[Backend]) -> Backend:
    """A backend instance from a name, an instance or a class.

    Raises
    ------
    BackendNotFound
        For an unknown name (the message lists the registered ones).
    """
    if isinstance(backend, Backend):
        return backend
    if isinstance(backend, type) and issubclass(backend, Backend):
        return backend()
    if isinstance(backend, str):
        try:
            return _REGISTRY[backend]()
        except KeyError:
            raise BackendNotFound(
                f"no backend named {backend!r}; registered backends: "
                f"{', '.join(_REGISTRY) or 'none'}") from None
    raise TypeError(f"backend must be a name, a Backend or a Backend class, not {backend!r}")
