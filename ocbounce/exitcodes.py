"""Exit codes of the ``ocbounce`` command line, one meaning each."""

from __future__ import annotations

import enum

__all__ = ["ExitCode"]


class ExitCode(enum.IntEnum):
    """What an ``ocbounce`` command's exit status means."""

    OK = 0
    """The job ran and its result is successful."""
    NOT_SUCCESSFUL = 1
    """The job ran but its result is not a success (a solve that is not optimal or
    inaccurate, a trial that lost the ball, a sweep in which every run failed)."""
    USAGE = 2
    """The command line itself is wrong (unknown option, missing argument): click's code."""
    INVALID_INPUT = 3
    """An input value is invalid; the one-line message names it and its value."""
    DISAGREEMENT = 4
    """``compare``: the backends ran but at least one pair disagrees."""
    INCONCLUSIVE = 5
    """``compare``: fewer than two distinct backends succeeded, so nothing was compared."""
    OUTPUT = 6
    """An output folder cannot be written safely (another run's files, not writable, a
    missing optional writer); nothing was written."""
    POOR_FIT = 7
    """``fit --data``: the model was fitted, but the data lie outside what it produces at the
    estimate (goodness-of-fit p-value below ``--alpha``)."""
