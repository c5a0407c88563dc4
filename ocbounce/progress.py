"""Progress bars of the long runs (simulation, reproduction, sweeps), in one place.

A bar is shown when asked (``show=True``), or by default when standard error is a terminal or
the code runs in a Jupyter notebook (:func:`stderr_is_tty`); otherwise a :class:`NoBar` that
does nothing stands in, so the callers never test for it. The bars are tqdm's (imported only
when one is shown).
"""

from __future__ import annotations

import importlib.util
import sys
from typing import Any, Protocol

import numpy as np

from ocbounce.errors import ProblemError

__all__ = ["Bar", "NoBar", "stderr_is_tty", "in_notebook", "should_show", "wanted",
           "progress_bar", "bar"]


class Bar(Protocol):
    """What the callers use of a progress bar."""

    def update(self, n: int = 1) -> Any:
        """Advance by ``n`` units."""
        ...

    def close(self) -> Any:
        """Finish the bar."""
        ...


class NoBar:
    """A progress bar that shows nothing."""

    def update(self, n: int = 1) -> None:
        """Nothing to advance."""

    def close(self) -> None:
        """Nothing to close."""


def stderr_is_tty() -> bool:
    """True when standard error is a terminal or a Jupyter notebook is running the code
    (where a progress bar is wanted by default: ``tqdm.auto`` draws it as a widget there)."""
    return bool(getattr(sys.stderr, "isatty", lambda: False)()) or in_notebook()


def in_notebook() -> bool:
    """True inside a Jupyter kernel (IPython's ZMQ shell), not in a terminal IPython."""
    shell = getattr(sys.modules.get("IPython"), "get_ipython", lambda: None)()
    return type(shell).__name__ == "ZMQInteractiveShell"


def should_show(progress: bool | None, long_enough: bool = True) -> bool:
    """Whether to show a bar: ``progress`` when given, else when the run is long enough and
    standard error is a terminal."""
    if progress is not None:
        return bool(progress)
    return long_enough and stderr_is_tty()


def progress_bar(total: int, show: bool, desc: str, unit: str, *, initial: int = 0,
                 leave: bool = True) -> Bar:
    """A tqdm bar of ``total`` units (``initial`` already done), or a :class:`NoBar` when
    ``show`` is False."""
    if not show:
        return NoBar()
    if in_notebook() and importlib.util.find_spec("ipywidgets") is not None:
        from tqdm.notebook import tqdm  # a widget
    else:  # a terminal, or a notebook without ipywidgets: text (tqdm.auto would warn there)
        from tqdm.std import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit=unit, leave=leave)


def wanted(progress: Any) -> bool:
    """``progress`` (True, False, or None for "when stderr is a terminal") as a bool.

    Raises
    ------
    ProblemError
        Unless ``progress`` is a bool or None.
    """
    if progress is not None and not isinstance(progress, (bool, np.bool_)):
        raise ProblemError("progress", progress, "must be True, False or None")
    return should_show(None if progress is None else bool(progress))


def bar(total: int | None, show: bool, desc: str, unit: str, initial: int = 0) -> Bar:
    """:func:`progress_bar` over ``total`` items (None: unknown)."""
    return progress_bar(total, show, desc, unit, initial=initial)  # type: ignore[arg-type]
