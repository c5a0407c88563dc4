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
from collections.abc import Mapping
from typing import Any, ClassVar

from ..errors import BackendNotFound, BackendUnavailable, UnsupportedProblem
from ..problem import CycleProblem
from ..solution import CycleSolution

__all__ = [
    "Backend",
    "register_backend",
    "available_backends",
    "registered_backends",
    "get_backend",
    "make_options",
]


class Backend(abc.ABC):
    """Base class of every backend.

    Subclasses set :attr:`name`, :attr:`requires` and :attr:`Options`, and implement
    :meth:`unsupported_reason` and :meth:`_solve`.
    """

    name: ClassVar[str]
    requires: ClassVar[tuple[str, ...]] = ()
    Options: ClassVar[type]
    description: ClassVar[str] = ""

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
        return self._solve(problem, opts, warm_start)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r}>"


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
        raise TypeError(f"unknown option(s) {', '.join(map(repr, unknown))} for "
                        f"{cls.__name__}; valid options: {', '.join(sorted(fields))}")
    return cls(**base)


_REGISTRY: dict[str, type[Backend]] = {}


def register_backend(cls: type[Backend]) -> type[Backend]:
    """Class decorator: register a backend under ``cls.name`` (insertion order = preference)."""
    if not getattr(cls, "name", None):
        raise TypeError("a backend class needs a non-empty 'name'")
    _REGISTRY[cls.name] = cls
    return cls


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
