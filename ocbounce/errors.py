"""The exception hierarchy of ocbounce.

Every error a user can meet derives from :class:`OcbounceError`; each message says what was
wrong and what to do about it.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "OcbounceError",
    "ProblemError",
    "DataError",
    "UnknownParameter",
    "BackendNotFound",
    "BackendUnavailable",
    "UnsupportedProblem",
    "SolverFailed",
    "OutputError",
    "UnknownOption",
]


class OcbounceError(Exception):
    """Base class of every error raised by ocbounce."""


class ProblemError(OcbounceError, ValueError):
    """A problem statement or a physical input is invalid.

    Parameters
    ----------
    parameter
        Name of the offending parameter.
    value
        Its value.
    requirement
        What the value must satisfy, e.g. ``"must be > 0"``.
    hint
        Optional advice on what to do.
    """

    def __init__(self, parameter: str, value: Any, requirement: str, hint: str | None = None):
        self.parameter = parameter
        self.value = value
        self.requirement = requirement
        self.hint = hint
        msg = f"invalid {parameter}={value!r}: {requirement}"
        if hint:
            msg += f" ({hint})"
        super().__init__(msg)

    def __reduce__(self):  # picklable across worker processes
        return (type(self), (self.parameter, self.value, self.requirement, self.hint))


class DataError(ProblemError):
    """A data table holds values the model cannot have produced (a wrong unit, swapped
    columns, a duplicated header): ``parameter`` names the column, the message says what was
    seen and what was expected, the hint what would fit (e.g. ``"looks like ms"``)."""


class UnknownParameter(ProblemError):
    """A keyword argument of a formulation's ``build`` that names none of its parameters
    (``parameter`` is that keyword; the hint lists the known ones)."""


class BackendNotFound(OcbounceError, KeyError):
    """No backend is registered under the requested name."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class BackendUnavailable(OcbounceError, ImportError):
    """A registered backend cannot run because a dependency is missing."""


class UnsupportedProblem(OcbounceError):
    """A backend cannot solve this problem statement (the message names the reason)."""


class SolverFailed(OcbounceError, RuntimeError):
    """A numerical solver failed in a way that cannot be reported as a result status."""


class OutputError(OcbounceError, OSError):
    """An output folder or file cannot be written safely (it holds another run's files, is
    not writable, or an optional writer dependency is missing), or a saved file cannot be
    loaded as it was written (damaged, changed since, or not proven by its hashes); the
    message says what to do."""


class UnknownOption(OcbounceError, TypeError):
    """An option a backend does not have (a ``TypeError``, like an unknown keyword argument);
    the message lists the valid ones."""
