"""A figure and a short summary of one simulated trial (:class:`ocbounce.results.trial.Trial`).

:func:`plot_trial` draws the racket and ball heights with every impact, the racket velocity
against the velocity each plan aimed at (Eq 6), and the height error HE of each impact
(Eq 2: the apex of the flight that follows minus the target apex), every axis with its unit.
:func:`trial_repr` is the one-line ``repr`` of a trial.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ocbounce._validate import option_int
from ocbounce.errors import ProblemError
from ocbounce.outputs import atomic_path
from ocbounce.results.metrics import periods
from ocbounce.results.plot_layout import panel_axes

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure

Trial = Any
"""A :class:`~ocbounce.results.trial.Trial`, read here by its attributes (``impacts``,
``series``, ...): this module sits below :mod:`ocbounce.results.trial`."""

__all__ = ["plot_trial", "trial_repr"]

#: Axis labels, each with its unit.
LABELS = {
    "time": "time (s)",
    "height": "height (m)",
    "velocity": "racket velocity (m/s)",
    "he": "height error HE (m)",
}


def _time_range(trial: Trial, time_range: Sequence[float] | None) -> tuple[float, float]:
    times = [np.asarray(d["time"], dtype=float) for d in (trial.series, trial.impacts)
             if "time" in d and len(d)]
    t = np.concatenate(times) if times else np.empty(0)
    full = (float(t.min()), float(t.max())) if t.size else (0.0, 0.0)  # every sample, impact
    if time_range is None:
        return full
    try:
        lo, hi = (float(v) for v in time_range)
    except (TypeError, ValueError):
        raise ProblemError("time_range", time_range, "must be two numbers (s): (start, end)")\
            from None
    if isinstance(time_range, (str, bytes)) or any(isinstance(v, bool) for v in time_range) \
            or not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
        raise ProblemError("time_range", time_range,
                           "must be two finite numbers (s), start < end")
    return lo, hi


def plot_trial(trial: Trial, *, time_range: Sequence[float] | None = None,
               window: int | str | None = "auto", drop_first: int = 6,
               path: str | Path | None = None, fig: Any = None, axes: Any = None) -> Figure:
    """A figure of one simulated trial, every axis with its unit.

    Three panels over a common time axis (s):

    1. the ball and racket heights (m), each impact marked, the target apex dashed;
    2. the racket velocity (m/s), and at each impact the velocity the plan aimed at
       (``target_velocity``, Eq 6);
    3. the height error HE (m) of each impact (Eq 2: apex of the next flight minus the target
       apex); the first ``drop_first`` impacts, which the paper's measures leave out, hollow.

    Parameters
    ----------
    trial
        The trial, from :func:`ocbounce.simulate`.
    time_range
        ``(start, end)`` in seconds: draw only this part of the trial (overrides ``window``).
    window
        The cycles drawn when no ``time_range`` is given: ``"auto"`` (default) draws the
        whole trial up to :data:`AUTO_WINDOW_MAX` impacts and the last
        :data:`AUTO_WINDOW` cycles of a longer one (a trial of hundreds of impacts drawn
        whole is a solid band); an integer ``N`` the last ``N`` cycles; ``None`` or
        ``"all"`` the whole trial.
    drop_first
        Impacts drawn hollow in the HE panel (default 6, as :meth:`Trial.metrics`).
    path
        Also save the figure there (any format matplotlib writes, by the suffix).
    fig
        A matplotlib Figure or SubFigure to lay the three panels out in.
    axes
        Three matplotlib Axes to draw the panels into (excludes ``fig``).

    Returns
    -------
    matplotlib.figure.Figure
        The figure, not registered with pyplot (it does not stay open in a script). In
        Jupyter, with ``%matplotlib inline`` (or once pyplot is imported), a figure that is
        the value of a cell is shown.

    Raises
    ------
    ProblemError
        For a ``time_range`` that is not two finite numbers in increasing order, a
        ``window`` that is not ``"auto"``, ``"all"``, ``None`` or a positive integer, a
        ``drop_first`` that is not a non-negative integer, or ``axes`` that are not three
        Axes.
    """
    drop_first = option_int("drop_first", drop_first, minimum=0)
    if time_range is not None:
        lo, hi = _time_range(trial, time_range)
        shown = ""
    else:
        lo, hi, shown = _window(trial, window)
    root, (ax_h, ax_v, ax_he), new = panel_axes(3, fig=fig, axes=axes, max_cols=1,
                                                panel_size=(11, 2.3), sharex=True)
    _plot_series(trial, ax_h, ax_v, lo, hi)
    _plot_impacts(trial, ax_h, ax_v, lo, hi)
    _plot_height_errors(trial, ax_he, lo, hi, drop_first)
    _label_axes((ax_h, ax_v, ax_he), lo, hi, shared=new or fig is not None)
    g = float(trial.gravity)
    if new or fig is not None:
        (fig if fig is not None else root).suptitle(
            f"simulated trial: g = {g:g} m/s^2, {len(trial.impacts)} impacts{shown}, seed "
            f"{trial.seed}, {trial.status}")
    if path is not None:
        target = Path(path)
        with atomic_path(target) as tmp:
            root.savefig(tmp, dpi=120, format=target.suffix.lstrip(".") or "png")
    return root


AUTO_WINDOW = 10
"""Cycles drawn by :func:`plot_trial` (``window="auto"``) of a trial longer than
:data:`AUTO_WINDOW_MAX` impacts: the last ones, where the cycle has settled."""

AUTO_WINDOW_MAX = 20
"""Impacts up to which ``window="auto"`` draws the whole trial."""


def _window(trial: Trial, window: int | str | None) -> tuple[float, float, str]:
    """The time range of the last ``N`` cycles (``window``), and how the title says it."""
    lo, hi = _time_range(trial, None)
    n_imp = len(trial.impacts)
    if isinstance(window, str) and window not in ("all", "auto"):
        raise ProblemError("window", window, 'must be "auto", "all", None or a positive '
                           "integer (cycles)")
    if window is None or isinstance(window, str):
        n = AUTO_WINDOW if window == "auto" and n_imp > AUTO_WINDOW_MAX else None
    else:
        n = option_int("window", window, minimum=1)
    if n is None or n >= n_imp or "time" not in trial.impacts:
        return lo, hi, ""
    ti = np.asarray(trial.impacts["time"], dtype=float)
    return float(ti[n_imp - n - 1]), hi, f" (the last {n} cycles drawn)"


def _label_axes(axes: tuple[Any, Any, Any], lo: float, hi: float, shared: bool) -> None:
    """Units on every axis, the time under the lowest panel (of a shared axis), the legends
    beside them."""
    for ax, key in zip(axes, ("height", "velocity", "he"), strict=True):
        ax.set_ylabel(LABELS[key])
        ax.set_xlabel(LABELS["time"])  # shown under the lowest panel only (shared axis)
        ax.xaxis.label.set_visible(ax is axes[-1] or not shared)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    if hi > lo:
        for ax in axes:
            ax.set_xlim(lo, hi)


def _plot_series(trial: Trial, ax_h: Any, ax_v: Any, lo: float, hi: float) -> None:
    """The ball and racket heights and the racket velocity over time (the series' position
    and velocity columns, ``r`` and ``r_dot``, where it has them), the target apex dashed."""
    series = trial.series
    if len(series):
        t = np.asarray(series["time"], dtype=float)
        keep = (t >= lo) & (t <= hi)
        if "ball" in series:
            ax_h.plot(t[keep], np.asarray(series["ball"])[keep], color="C1", lw=1.2,
                      label="ball")
        if "r" in series:
            ax_h.plot(t[keep], np.asarray(series["r"])[keep], color="C0", lw=1.2,
                      label="racket r")
        if "r_dot" in series:
            ax_v.plot(t[keep], np.asarray(series["r_dot"])[keep], color="C0", lw=1.0,
                      label="racket velocity r_dot")
    target_apex = trial.parameters.get("target_apex")
    if target_apex is not None:
        ax_h.axhline(float(target_apex), color="0.4", ls="--", lw=0.9,
                     label=f"target apex ({float(target_apex):g} m)")


def _plot_impacts(trial: Trial, ax_h: Any, ax_v: Any, lo: float, hi: float) -> None:
    """Each impact: the ball's height, the racket velocity and the velocity planned (Eq 6)."""
    imp = trial.impacts
    if not len(imp):
        return
    ti = np.asarray(imp["time"], dtype=float)
    sel = (ti >= lo) & (ti <= hi)
    ax_h.plot(ti[sel], np.asarray(imp["ball_position"], dtype=float)[sel], ls="none",
              marker="v", color="k", ms=5, label="impact")
    ax_v.plot(ti[sel], np.asarray(imp["racket_velocity"], dtype=float)[sel], ls="none",
              marker="o", color="C0", ms=4, label="racket velocity at impact")
    if "target_velocity" in imp:
        ax_v.plot(ti[sel], np.asarray(imp["target_velocity"], dtype=float)[sel],
                  ls="none", marker="x", color="C3", ms=6,
                  label="planned velocity at impact (Eq 6)")


def _plot_height_errors(trial: Trial, ax_he: Any, lo: float, hi: float,
                        drop_first: int) -> None:
    """HE of each impact (Eq 2); the first ``drop_first`` hollow."""
    imp = trial.impacts
    if not len(imp):
        return
    ti = np.asarray(imp["time"], dtype=float)
    sel = (ti >= lo) & (ti <= hi)
    he = np.asarray(imp["height_error"], dtype=float)
    index = np.arange(len(imp))
    early = sel & (index < drop_first)
    late = sel & (index >= drop_first)
    ax_he.vlines(ti[sel], 0.0, he[sel], color="C2", lw=1.0)
    if late.any():
        ax_he.plot(ti[late], he[late], ls="none", marker="o", color="C2", ms=5,
                   label="HE of an impact")
    if early.any():
        ax_he.plot(ti[early], he[early], ls="none", marker="o", mfc="none", color="C2",
                   ms=5, label=f"first {drop_first} impacts (not in the measures)")
    ax_he.axhline(0.0, color="0.4", lw=0.8)


def _fmt(v: Any, spec: str) -> str:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return "n/a"
    return format(f, spec) if np.isfinite(f) else "n/a"


def trial_repr(trial: Trial) -> str:
    """One line: status, gravity, impacts, duration, seed, controller and feedback, and the
    trial's SD of HE and mean period over the impacts the measures use (the first 6 left out,
    as :meth:`Trial.metrics`).

    Examples
    --------
    ``<Trial completed: g=9.81 m/s^2, 20 impacts over 13.86 s, seed=0, controller=lqg,
    feedback=full; SD HE 0.0266 m, mean period 0.711 s (impacts 6-19)>``
    """
    imp = trial.impacts
    n = len(imp)
    t = trial.series["time"] if "time" in trial.series and len(trial.series) else None
    duration = _fmt(t.iloc[-1] - t.iloc[0], ".2f") if t is not None else "n/a"
    opts = dict(trial.options or {})
    head = (f"<Trial {trial.status}: g={_fmt(trial.gravity, 'g')} m/s^2, {n} impacts over "
            f"{duration} s, seed={trial.seed!r}, controller={opts.get('controller', '?')}, "
            f"feedback={opts.get('feedback', '?')}")
    drop = 6
    if n > drop + 2 and "height_error" in imp and "time" in imp:
        he = np.asarray(imp["height_error"], dtype=float)[drop:]
        period = periods(np.asarray(imp["time"], dtype=float)[drop:])
        head += (f"; SD HE {_fmt(np.nanstd(he, ddof=1), '.3g')} m, mean period "
                 f"{_fmt(np.nanmean(period), '.3g')} s (impacts {drop}-{n - 1})")
    if trial.status != "completed" and trial.message:
        msg = " ".join(str(trial.message).split())
        head += f"; {msg[:80]}{'...' if len(msg) > 80 else ''}"
    return head + ">"
