"""The figure of a backend comparison (:meth:`~ocbounce.studies.comparison.Comparison.plot`).

Panels, in a grid three wide: every state and input of the statement overlaid for every
backend that succeeded; the Q(T) landscape of each with each backend's T* (a marker of its
own, offset upwards so that coinciding T* stay visible); the cost by term of Eq 7; and the
differences against a reference backend: the trajectories over time and T*, the cost and each
cost term, on log scales (an exact zero is drawn at :data:`ZERO_FLOOR` and said so).
"""

from __future__ import annotations

import itertools
import os
import textwrap
from typing import Any

import numpy as np

from ocbounce.errors import ProblemError
from ocbounce.results.plot_layout import panel_axes, save_figure, unit_label
from ocbounce.statement.problem import STATE_NAMES
from ocbounce.studies.tolerances import Discretization, discretization

__all__ = ["plot_comparison", "ZERO_FLOOR", "TSTAR_OFFSET_PT"]

Comparison = Any
"""A :class:`~ocbounce.studies.comparison.Comparison` (read here by its attributes)."""

ZERO_FLOOR = 1e-17
"""Where a difference of exactly zero is drawn on the log scales (below double precision's
relative resolution, 2.2e-16)."""

TSTAR_OFFSET_PT = 9.0
"""Upward offset (points) between the T* markers of successive backends on the landscape."""

_TSTAR_MARKERS = [("*", 12), ("X", 9), ("P", 9), ("d", 8), ("v", 8), ("h", 8)]

TIME_LABEL = "time since impact (s)"


def _styles(items: list[tuple[str, Discretization]]) -> dict[str, dict[str, Any]]:
    """Plot styles per backend: lines of distinct styles and widths for the others, open
    markers without a line for grid-only backends."""
    lines = itertools.cycle([("-", 2.4), ("--", 1.6), ("-.", 1.3), (":", 1.2)])
    markers = itertools.cycle(["o", "s", "^", "D"])
    out = {}
    for i, (n, d) in enumerate(items):
        color = f"C{i % 10}"
        if d.grid_only:
            kw = dict(color=color, ls="none", marker=next(markers), mfc="none", ms=4)
        else:
            ls, lw = next(lines)
            kw = dict(color=color, ls=ls, lw=lw)
        out[n] = {"grid_only": d.grid_only, "kw": kw}
    return out


def _signal_labels(comp: Comparison) -> list[str]:
    """``name (unit)`` of every state and input of the statement; the racket's input is the
    neural command of Eq 9."""
    sym = comp.problem.symbols
    units = dict(comp.problem.signal_units)
    labels = [unit_label(n, units.get(n, "")) for n in sym.state_names]
    racket = tuple(sym.state_names) == tuple(STATE_NAMES)
    labels += ["u, neural command of Eq 9 (N)" if racket and n == "u"
               else unit_label(n, units.get(n, "")) for n in sym.input_names]
    return labels


def _plot_trajectories(ax: list[Any], ok: list[tuple[str, Any]], styles: dict) -> None:
    for n, s in ok:
        st = styles[n]
        if st["grid_only"]:
            t = np.asarray(s.time, dtype=float)
            X, U = np.atleast_2d(s.states), np.atleast_2d(s.inputs)
            kw = dict(st["kw"], markevery=max(1, t.size // 30))
            tu = t[:U.shape[1]]
        else:
            t = np.linspace(0.0, s.impact_time, 800)
            X, U = (np.atleast_2d(a) for a in s.sample(t))
            kw, tu = st["kw"], t
        for i in range(X.shape[0]):
            ax[i].plot(t, X[i], label=n, **kw)
        for j in range(U.shape[0]):
            ax[X.shape[0] + j].plot(tu, U[j], label=n, **kw)


def plot_comparison(comp: Comparison, path: str | os.PathLike | None = None, *,
                    fig: Any = None, axes: Any = None, reference: str | None = None) -> Any:
    """The figure of :meth:`~ocbounce.studies.comparison.Comparison.plot`.

    Parameters
    ----------
    comp
        The comparison.
    path
        Also save the figure there (the format from the suffix).
    fig
        A matplotlib Figure or SubFigure to lay the panels out in.
    axes
        Matplotlib Axes to draw into: one per state and per input, the landscape, the cost
        by term, the trajectory differences, the cost differences.
    reference
        The backend the differences are taken against (default: the first that
        succeeded).

    Returns
    -------
    matplotlib.figure.Figure
        The figure drawn into (a bare Figure when made here, not registered with pyplot).

    Raises
    ------
    ProblemError
        For a ``reference`` that is not a backend that succeeded.
    """
    ok = [(n, s) for n, s in comp.solutions.items() if s.success]
    names = [n for n, _ in ok]
    if reference is not None and reference not in names:
        raise ProblemError("reference", reference,
                           f"must be a backend that succeeded: {', '.join(names) or 'none'}")
    ref = reference if reference is not None else (names[0] if names else None)
    labels = _signal_labels(comp)
    n_sig = len(labels)
    root, ax, new = panel_axes(n_sig + 4, fig=fig, axes=axes, panel_size=(4.4, 3.1))
    styles = _styles([(n, discretization(s)) for n, s in ok])
    _plot_trajectories(ax, ok, styles)
    for a, lab in zip(ax, labels, strict=False):
        a.set(xlabel=TIME_LABEL, ylabel=lab)
    if ok:
        ax[0].legend(fontsize=8)
    _plot_landscape(ax[n_sig], ok, styles)
    _plot_terms(ax[n_sig + 1], ok, styles)
    _plot_trajectory_differences(ax[n_sig + 2], ok, styles, ref)
    _plot_cost_differences(ax[n_sig + 3], ok, styles, ref)
    if new or fig is not None:
        target = fig if fig is not None else root
        target.suptitle(f"{comp.problem.name}: verdict {comp.verdict.value}")
        target.supxlabel(textwrap.fill(comp.reason, 180), fontsize=7, x=0.01, ha="left")
    save_figure(root, path, dpi=130)
    return root


def _landscape_points(s: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """The Q(T) points of a solution worth a curve (two or more), or ``None``."""
    land = discretization(s).landscape
    raw = getattr(s, "landscape", None)
    if land is None and raw is not None:  # the few horizons a search evaluated
        Ts, Q = (np.asarray(v, dtype=float).ravel() for v in raw)
        keep = np.isfinite(Ts) & np.isfinite(Q) if Ts.size == Q.size else None
        land = (Ts[keep], Q[keep]) if keep is not None and keep.any() else None
    if land is None or np.asarray(land[0]).size < 2:  # one point: the T* marker shows it
        return None
    return land


def _plot_landscape(ax: Any, ok: list[tuple[str, Any]], styles: dict) -> None:
    """Q(T) of each backend, and each T* as a marker of its own, offset upwards."""
    from matplotlib.transforms import offset_copy

    drawn = False
    for n, s in ok:
        land = _landscape_points(s)
        if land is None:
            continue
        st = styles[n]
        kw = dict(st["kw"], markevery=1) if st["grid_only"] else st["kw"]
        ax.plot(land[0], land[1], label=f"Q(T), {n}", **kw)
        drawn = True
    stars = itertools.cycle(_TSTAR_MARKERS)
    for i, (n, s) in enumerate(ok):
        color = styles[n]["kw"]["color"]
        ax.axvline(s.impact_time, color=color, lw=0.8,
                   ls=":" if styles[n]["grid_only"] else "--", label="_nolegend_")
        m, size = next(stars)
        shift = offset_copy(ax.transData, fig=ax.figure, x=0.0, y=TSTAR_OFFSET_PT * i,
                            units="points")
        ax.plot([s.impact_time], [s.cost], ls="none", marker=m, ms=size, mfc="none",
                mec=color, mew=1.4, transform=shift,
                label=f"{n}: T* = {s.impact_time:.5f} s")
    if drawn or (ok and all(s.cost > 0 for _, s in ok)):
        ax.set_yscale("log")
    ax.set(xlabel="impact time T (s)", ylabel="Q(T), cost of Eq 7 (dimensionless)",
           title="Q(T) landscape" + (f" (T* markers {TSTAR_OFFSET_PT:g} pt apart)"
                                     if len(ok) > 1 else ""))
    if ok:
        ax.legend(fontsize=7)


def _plot_terms(ax: Any, ok: list[tuple[str, Any]], styles: dict) -> None:
    """The cost by term of Eq 7, one bar per backend (log scale; a term <= 0 not drawn)."""
    ax.set(xlabel="cost term of Eq 7 (dimensionless)", ylabel="term of Eq 7 (name)",
           title="cost by term")
    if not ok:
        ax.text(0.02, 0.95, "no backend succeeded", va="top", fontsize=9,
                transform=ax.transAxes)
        return
    terms = list(ok[0][1].cost_terms)
    y = np.arange(len(terms))
    h = 0.8 / len(ok)
    for i, (n, s) in enumerate(ok):
        v = np.array([s.cost_terms.get(k, np.nan) for k in terms], dtype=float)
        shown = np.where(v > 0, v, np.nan)
        ax.barh(y + i * h, shown, height=h, color=styles[n]["kw"]["color"],
                label=n if np.isfinite(shown).any() else "_nolegend_")
    ax.set_yticks(y + 0.4 - h / 2, terms, fontsize=8)
    ax.set_xscale("log")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)


def _others(ax: Any, ok: list[tuple[str, Any]], ref: str | None) -> list[tuple[str, Any]]:
    """The backends compared with ``ref``; none (and the panel says why) without two."""
    others = [(n, s) for n, s in ok if n != ref] if ref is not None else []
    if not others:
        ax.text(0.02, 0.95, "needs two backends that succeeded", va="top", fontsize=9,
                transform=ax.transAxes)
    return others


def _plot_trajectory_differences(ax: Any, ok: list[tuple[str, Any]], styles: dict,
                                 ref: str | None) -> None:
    """Largest relative difference over the states against ``ref``, over time (both
    trajectories sampled on one time grid after the impact, whose state both are given, up to
    the earlier T*)."""
    ax.set(xlabel=TIME_LABEL, ylabel="max over states |x - x_ref| / max |x_ref| (1)",
           title=f"state difference from {ref}" if ref else "state difference")
    others = _others(ax, ok, ref)
    if not others:
        return
    r = dict(ok)[ref]
    zeros = False
    for k, (n, s) in enumerate(others):
        t = np.linspace(0.0, min(r.impact_time, s.impact_time), 401)[1:]  # x(0) is given
        Xr, Xs = np.atleast_2d(r.sample(t)[0]), np.atleast_2d(s.sample(t)[0])
        scale = np.max(np.abs(Xr), axis=1)
        d = np.max(np.abs(Xs - Xr) / np.where(scale > 0, scale, 1.0)[:, None], axis=0)
        zeros = zeros or bool(np.any(d == 0))
        st = styles[n]
        kw = (dict(st["kw"], markevery=(7 * k % 20, 20)) if st["grid_only"]
              else dict(st["kw"], lw=1.3))
        ax.plot(t, np.maximum(d, ZERO_FLOOR), label=f"{n} - {ref}", **kw)
    ax.set_yscale("log")
    if zeros:
        ax.axhline(ZERO_FLOOR, color="0.5", lw=0.8, ls=":",
                   label=f"exact 0 (drawn at {ZERO_FLOOR:.0e})")
    ax.legend(fontsize=7)


def _cost_rows(s: Any) -> dict[str, float]:
    return {"T*": float(s.impact_time), "cost Q": float(s.cost),
            **{k: float(v) for k, v in s.cost_terms.items()}}


def _plot_cost_differences(ax: Any, ok: list[tuple[str, Any]], styles: dict,
                           ref: str | None) -> None:
    """|v - v_ref| / |v_ref| of T*, the cost and each term, one bar per other backend."""
    ax.set(xlabel="|v - v_ref| / |v_ref| (dimensionless)", ylabel="quantity (name)",
           title=f"T* and cost difference from {ref}" if ref else "cost difference")
    others = _others(ax, ok, ref)
    if not others:
        return
    base = _cost_rows(dict(ok)[ref])
    rows = list(base)
    y = np.arange(len(rows))
    h = 0.8 / len(others)
    zeros = False
    shown: list[float] = []
    for i, (n, s) in enumerate(others):
        vals = _cost_rows(s)
        d = np.array([abs(vals.get(k, np.nan) - base[k]) / abs(base[k]) if base[k] else np.nan
                      for k in rows])
        exact = d == 0
        zeros = zeros or bool(exact.any())
        shown.extend(d)
        color = styles[n]["kw"]["color"]
        nonzero = np.where(exact, np.nan, d)
        ax.barh(y + i * h, nonzero, height=h, color=color, left=ZERO_FLOOR * 1e-2,
                label=f"{n} - {ref}" if np.isfinite(nonzero).any() else "_nolegend_")
        if exact.any():  # an exact zero: a hatched stub at the floor
            ax.barh((y + i * h)[exact], np.full(int(exact.sum()), ZERO_FLOOR), height=h,
                    left=ZERO_FLOOR * 1e-2, color=color, alpha=0.5, hatch="//",
                    label="_nolegend_" if np.isfinite(nonzero).any() else f"{n} - {ref}")
    ax.set_yticks(y + 0.4 - h / 2, rows, fontsize=8)
    ax.set_xscale("log")
    positive = [v for v in shown if np.isfinite(v) and v > 0]
    ax.set_xlim(left=ZERO_FLOOR / 10 if zeros or not positive else min(positive) / 10)
    if zeros:
        ax.axvline(ZERO_FLOOR, color="0.5", lw=0.8, ls=":",
                   label=f"exact 0 (hatched, drawn at {ZERO_FLOOR:.0e})")
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=2)
