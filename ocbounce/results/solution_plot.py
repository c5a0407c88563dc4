"""The figure of one solved cycle (:meth:`~ocbounce.results.solution.CycleSolution.plot`).

One panel per state and per input of the statement, under its name and unit (any plant size:
``r, r_dot, u`` for the point mass, ``r, r_dot, f, u`` for the racket of Eqs 8-9, ``r, r_dot,
f, a, u`` for ``muscle2005``), and the Q(T) landscape with T* marked, in a grid at most three
panels wide.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from ocbounce.results.plot_layout import panel_axes, save_figure, unit_label
from ocbounce.results.solution_io import _LONG_NAMES, trajectory_units

__all__ = ["plot_solution", "TIME_LABEL"]

CycleSolution = Any
"""A :class:`~ocbounce.results.solution.CycleSolution` (read here by its attributes)."""

TIME_LABEL = "time since the last impact (s)"


def _target_states(sol: CycleSolution) -> tuple[str, str]:
    """The states the impact target ``[r_des, r_dot_des]`` is for: the plant's position and
    velocity (``r``, ``r_dot`` when the statement is not at hand)."""
    plant = getattr(sol.problem, "plant", None)
    return (plant.position, plant.velocity) if plant is not None else ("r", "r_dot")


def _plot_trajectory(sol: CycleSolution, axes: list[Any]) -> None:
    """Each state and input over the cycle, the impact target dotted."""
    t = np.linspace(0.0, float(sol.impact_time), 600)
    X, U = sol.sample(t)
    X, U = np.atleast_2d(X), np.atleast_2d(U)
    n_x = len(sol.state_names)
    for i in range(n_x):
        axes[i].plot(t, X[i], color="C0", label=sol.state_names[i])
    for j in range(len(sol.input_names)):
        axes[n_x + j].plot(t, U[j], color="C2", label=sol.input_names[j])
    if sol.target is not None:
        for name, value in zip(_target_states(sol), np.asarray(sol.target, float)[:2],
                               strict=False):
            if name in sol.state_names:
                ax = axes[sol.state_names.index(name)]
                unit = dict(sol.signal_units).get(name, "")
                ax.axhline(float(value), ls=":", color="0.4", lw=1,
                           label=f"target at impact ({float(value):.3g} {unit})".replace(
                               " )", ")"))
                ax.legend(fontsize=7)


def _plot_landscape(sol: CycleSolution, ax: Any) -> None:
    """Q(T) over the candidate impact times, T* marked (log scale when Q > 0)."""
    Ts, Q = (np.asarray(a, float).ravel() for a in sol.landscape)
    keep = np.isfinite(Ts) & np.isfinite(Q)
    ax.plot(Ts[keep], Q[keep], ".-" if keep.sum() < 40 else "-", color="C0",
            label="Q(T)")
    if np.isfinite(sol.impact_time) and np.isfinite(sol.cost):
        ax.plot([sol.impact_time], [sol.cost], ls="none", marker="*", ms=11, color="C3",
                label=f"T* = {sol.impact_time:.4g} s")
    ax.legend(fontsize=7)
    positive = Q[keep] > 0
    ax.set(xlabel="impact time T (s)", ylabel="cost Q(T) of Eq 7 (dimensionless)",
           yscale="log" if positive.size and positive.all() else "linear",
           title="Q(T) landscape")


def plot_solution(sol: CycleSolution, path: str | os.PathLike | None = None, *,
                  fig: Any = None, axes: Any = None, landscape: bool = True) -> Any:
    """Every state and input over the cycle and the Q(T) landscape with T* marked.

    Parameters
    ----------
    sol
        The solution.
    path
        Also save the figure there (the format from the suffix). A figure made here for a
        ``path`` is closed after saving.
    fig
        A matplotlib Figure or SubFigure to lay the panels out in (a grid three wide).
    axes
        Matplotlib Axes to draw into, one per state, one per input, then one for the
        landscape (when drawn); any array shape.
    landscape
        Draw the Q(T) panel (when the solution has a landscape).

    Returns
    -------
    matplotlib.figure.Figure
        The figure drawn into (registered with pyplot when made here).
    """
    import matplotlib

    if path is not None and fig is None and axes is None:
        matplotlib.use("Agg", force=False)
    n = len(sol.state_names) + len(sol.input_names)
    with_land = bool(landscape) and sol.landscape is not None
    root, ax, new = panel_axes(n + with_land, fig=fig, axes=axes, pyplot=True)
    units = trajectory_units(sol)
    for a, name in zip(ax, (*sol.state_names, *sol.input_names), strict=False):
        a.set(xlabel=TIME_LABEL, ylabel=unit_label(_LONG_NAMES.get(name, name), units[name]))
    if sol.time.size >= 2:
        _plot_trajectory(sol, ax)
    if with_land:
        _plot_landscape(sol, ax[n])
    title = (f"{sol.problem_name or 'cycle'}: {sol.backend}, {sol.status.name.lower()}, "
             f"T* = {sol.impact_time * 1e3:.1f} ms"
             + ("" if sol.time.size >= 2 else " (no trajectory)"))
    if new or fig is not None:
        (fig if fig is not None else root).suptitle(title)
    if path is not None:
        save_figure(root, path, dpi=150)
        if new:
            import matplotlib.pyplot as plt

            plt.close(root)
    return root
