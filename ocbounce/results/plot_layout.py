"""Where a plot method draws: the axes the caller passes, a figure it passes, or a new figure.

Every plot method of the package (:meth:`CycleSolution.plot`, :meth:`Trial.plot`,
:meth:`Comparison.plot`) follows the convention of pandas and python-control: it draws into
the ``ax``/``axes`` given (or lays its panels out in the ``fig`` given: a
:class:`~matplotlib.figure.Figure` or :class:`~matplotlib.figure.SubFigure`), else into a new
figure, and returns the figure; with a ``path`` it also saves the figure there.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ocbounce.errors import ProblemError
from ocbounce.outputs import write_figure

__all__ = ["grid_shape", "panel_axes", "save_figure", "root_figure", "unit_label"]


def grid_shape(n: int, max_cols: int = 3) -> tuple[int, int]:
    """``(rows, cols)`` of a readable grid of ``n`` panels, at most ``max_cols`` wide (four
    panels as two by two)."""
    cols = 2 if n == 4 and max_cols >= 2 else max(1, min(max_cols, n))
    return max(1, math.ceil(n / cols)), cols


def root_figure(obj: Any) -> Any:
    """The top-level :class:`~matplotlib.figure.Figure` of an Axes, Figure or SubFigure."""
    fig = obj if not hasattr(obj, "get_figure") or hasattr(obj, "savefig") else obj.get_figure()
    while getattr(fig, "figure", fig) is not fig:  # a SubFigure's parent chain
        fig = fig.figure
    return fig


def panel_axes(n: int, *, fig: Any = None, axes: Any = None, max_cols: int = 3,
               panel_size: tuple[float, float] = (3.8, 2.7), pyplot: bool = False,
               sharex: bool = False) -> tuple[Any, list[Any], bool]:
    """The ``n`` axes a multi-panel plot draws into.

    Parameters
    ----------
    n
        Panels needed.
    fig
        A Figure or SubFigure to lay the panels out in (a grid of :func:`grid_shape`).
    axes
        ``n`` (or more) matplotlib Axes to draw into, in any array shape; extra ones are
        hidden (the unused cells of a new grid are removed).
        Excludes ``fig``.
    max_cols, panel_size
        The grid's width in panels and the size of one panel (inches) for a new figure.
    pyplot
        Make a new figure with pyplot (registered, shown by ``plt.show()``) rather than a
        bare :class:`~matplotlib.figure.Figure`.
    sharex
        Share the x axis between the panels of a new layout.

    Returns
    -------
    (figure, axes, new)
        The top-level figure, the ``n`` axes, and whether the figure was made here.

    Raises
    ------
    ProblemError
        For ``fig`` and ``axes`` both given, or fewer than ``n`` axes.
    """
    if fig is not None and axes is not None:
        raise ProblemError("axes", "given with fig", "pass fig or axes, not both")
    if axes is not None:
        flat = list(np.ravel(np.asarray(axes, dtype=object))) if not hasattr(
            axes, "plot") else [axes]
        if len(flat) < n or not all(hasattr(a, "plot") for a in flat):
            raise ProblemError("axes", f"{len(flat)} object(s)",
                               f"must be at least {n} matplotlib Axes")
        for extra in flat[n:]:
            extra.set_visible(False)
        return root_figure(flat[0]), flat[:n], False
    rows, cols = grid_shape(n, max_cols)
    new = fig is None
    if new:
        size = (panel_size[0] * cols, panel_size[1] * rows + 0.6)
        if pyplot:
            import matplotlib.pyplot as plt

            fig = plt.figure(figsize=size, layout="constrained")
        else:
            from matplotlib.figure import Figure

            fig = Figure(figsize=size, layout="constrained")
    grid = fig.subplots(rows, cols, squeeze=False, sharex=sharex)
    flat = list(grid.ravel())
    for extra in flat[n:]:
        extra.remove()
    return root_figure(fig), flat[:n], new


def save_figure(fig: Any, path: str | os.PathLike | None, dpi: float = 130) -> Path | None:
    """Save ``fig`` to ``path`` (written whole, the format from the suffix); ``None`` passes."""
    if path is None:
        return None
    return write_figure(Path(path), root_figure(fig), dpi=dpi)


def unit_label(text: str, unit: str | None) -> str:
    """``"text (unit)"``; a quantity without unit is marked ``(1)``."""
    return f"{text} ({unit or '1'})"


def visible_ticks(ax: Any, values: Sequence[float], labels: Sequence[str]) -> None:
    """Major ticks at ``values`` with ``labels``, no minor ticks (a log axis of conditions)."""
    ax.set_xticks(list(values), list(labels))
    ax.minorticks_off()
