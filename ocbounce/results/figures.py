"""Figures like the paper's Figs 5-10, model beside the reference data where there is some.

All functions write each figure in the formats asked for (PNG by default; SVG or PDF for a
manuscript) and return the paths of the first format; they use matplotlib's Agg backend. What
is drawn beside the model comes from the formulation
(:class:`ocbounce.statement.formulation.Formulation`):
its reference data per condition (``reference``) and its annotations per measure
(``figure_annotations``: reference points ``{"condition", "value", "marker", "label"}``, with
``"bound": "lower"`` or ``"upper"`` for a bound such as "> 90 %", drawn as a bar and an arrow
from the value, or a note), drawn only for the conditions that were run. The gravity axis is
logarithmic (Table 1's conditions span 16x), ticked at the conditions; the model's SD of HE
carries its 95 % bootstrap interval when the runs have one (``run["ci"]``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ocbounce.errors import ProblemError
from ocbounce.results.plot_layout import root_figure

__all__ = ["reproduction_figures", "reproduction_figure", "reproduction_figure_names",
           "write_reproduction_figure", "warm_up", "FIGURES"]

GAIN_LABELS = ["$L_1$ (r)", r"$L_2$ ($\dot r$)", "$L_3$ (f)", r"$L_4$ ($r_{des}$)",
               r"$L_5$ ($\dot r_{des}$)", "offset (1)"]
"""Labels of the six gains of the 3-state racket's augmented state; a formulation may give its
own as ``figure_annotations["gains"]`` (a list of labels)."""

GAIN_UNITS = ["N/m", "N s/m", "N/N", "N/m", "N s/m", "N"]
"""Units of the six gains of :data:`GAIN_LABELS` (``u = -L z``, u in N: per m of position, per
m/s of velocity, per N of force, N for the constant entry); a formulation may give its own as
``figure_annotations["gain_units"]``."""

GRAVITY_LABEL = "gravity g (m/s$^2$, log scale)"
NORMALIZED_TIME = "normalized time, impact to impact (1)"


def _gravity_axis(ax: Any, f: _Figures) -> None:
    """The gravity axis on a log scale (Table 1's conditions span 16x), ticks at the
    conditions run, named."""
    ax.set_xscale("log")
    ax.set_xticks(list(f.g), [f"{c}\n{g:g}" for c, g in zip(f.names, f.g, strict=True)],
                  fontsize=7)
    ax.minorticks_off()
    ax.set_xlabel(GRAVITY_LABEL)


def _legend(ax: Any, **kw: Any) -> None:
    """A legend of the labelled artists, none when there is none."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kw)


def _finite_plot(ax: Any, x: Any, y: Any, *args: Any, **kw: Any) -> None:
    """``ax.plot`` of the finite points only; nothing (no legend entry) when there is none,
    and a marker on a lone point of a line without one (a line of one point draws nothing)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    keep = np.isfinite(x) & np.isfinite(y)
    fmt = str(args[0]) if args else ""
    if keep.sum() == 1 and "marker" not in kw and not set(fmt) & set("os^vD*xX+.dph<>"):
        kw["marker"] = "o"
    if keep.any():
        ax.plot(x[keep], y[keep], *args, **kw)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


@dataclass(frozen=True)
class _Layout:
    """A fixed layout of a figure's panels, in inches: the margins around the grid and the
    gaps between its panels (room for the tick labels, names and titles that
    ``tight_layout`` would measure, without the cost of measuring them)."""

    left: float = 0.85
    right: float = 0.15
    bottom: float = 0.72
    top: float = 0.38
    wgap: float = 0.9
    hgap: float = 0.75

    def apply(self, fig: Any, rows: int, cols: int) -> None:
        """Place the ``rows x cols`` panels of ``fig``."""
        w, h = fig.get_size_inches()
        aw = (w - self.left - self.right - (cols - 1) * self.wgap) / cols
        ah = (h - self.bottom - self.top - (rows - 1) * self.hgap) / rows
        fig.subplots_adjust(left=self.left / w, right=1 - self.right / w,
                            bottom=self.bottom / h, top=1 - self.top / h,
                            wspace=self.wgap / aw, hspace=self.hgap / ah)


def _new_figure(figsize: tuple[float, float], pyplot: bool) -> Any:
    """A new figure: a pyplot one (shown by ``plt.show()``), or a bare
    :class:`~matplotlib.figure.Figure` on an Agg canvas (to be written, without pyplot)."""
    if pyplot:
        return _plt().figure(figsize=figsize)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


def warm_up() -> None:
    """Import matplotlib's Agg backend and load what its first figure loads (the font, the
    mathtext parser): once, e.g. in a process before it forks those that draw figures."""
    fig = _new_figure((1, 1), pyplot=False)
    fig.text(0.5, 0.5, GRAVITY_LABEL)
    fig.canvas.draw()


_TITLE_AT_TOP = {"axes.titley": 1.0}
"""Titles just above the axes, where matplotlib would place them for axes without ticks on
top, without measuring the x axis at each draw to find out."""


FORMATS = ("png", "svg", "pdf", "eps")


def check_formats(formats: Sequence[str]) -> tuple[str, ...]:
    """Validated figure formats (lower case, without dots)."""
    out = tuple(str(f).lower().lstrip(".") for f in formats)
    bad = [f for f in out if f not in FORMATS]
    if bad or not out:
        raise ProblemError("figure formats", list(formats), f"must be among {', '.join(FORMATS)}")
    return out


@dataclass
class _Figures:
    """What every figure of a reproduction draws from."""

    ok: list[tuple[str, float, dict[str, Any]]]
    names: list[str]
    g: NDArray
    m: dict[str, NDArray]
    human: Mapping[str, Mapping[str, float]]
    hg: NDArray
    colors: list[Any]
    form: Any
    outdir: Path | None
    """Where :meth:`save` writes; ``None``: it writes nothing and returns the figure."""
    formats: tuple[str, ...]
    into: Any = None
    """A Figure or SubFigure to draw into (else a new pyplot figure)."""

    def subplots(self, rows: int = 1, cols: int = 1, *, figsize: tuple[float, float],
                 layout: _Layout = _Layout(), **kw: Any) -> tuple[Any, Any]:
        """``(figure, axes)`` of a figure's panels: in :attr:`into`, or a new figure (a
        pyplot one when nothing is written) with the fixed ``layout``."""
        if self.into is not None:
            return self.into, self.into.subplots(rows, cols, **kw)
        import matplotlib

        fig = _new_figure(figsize, pyplot=self.outdir is None)
        with matplotlib.rc_context(_TITLE_AT_TOP):
            axes = fig.subplots(rows, cols, **kw)
        layout.apply(fig, rows, cols)
        return fig, axes

    def ci(self, metric: str) -> NDArray | None:
        """``(n_conditions, 2)``: the 95 % bootstrap interval of ``metric`` per condition
        (``run["ci"]``), or ``None`` when the runs have none."""
        rows = [r.get("ci", {}).get(metric) for _, _, r in self.ok]
        if any(v is None for v in rows):
            return None
        return np.asarray(rows, dtype=float)

    def save(self, fig: Any, name: str) -> Any:
        """Write in every format; the path in the first format (without an :attr:`outdir`:
        the figure)."""
        if self.into is not None:
            return root_figure(fig)
        if self.outdir is None:
            return fig
        stem = Path(name).stem
        paths = []
        for fmt in self.formats:
            p = self.outdir / f"{stem}.{fmt}"
            # zlib's fastest level for PNG: the same pixels, a slightly larger file
            fig.savefig(p, dpi=150, **({"pil_kwargs": {"compress_level": 1}}
                                       if fmt == "png" else {}))
            paths.append(p)
        return paths[0]


def reproduction_figures(conds: Sequence[tuple[str, float]], runs: Sequence[dict[str, Any]],
                         form: Any, outdir: Path, formats: Sequence[str] = ("png",),
                         n_jobs: int = 1) -> list[Path]:
    """Write Figs 5-10 (and the Table 3 periods) for a reproduction.

    With ``n_jobs > 1`` (on Linux) the figures are drawn by that many processes forked from
    this one (matplotlib imported once, here); the files are the same.

    Returns the paths in the first of ``formats``; every figure is also written in the others.
    """
    formats = check_formats(formats)
    ctx = _context(conds, runs, form, Path(outdir), formats)
    if ctx is None:
        return []
    drawers = [FIGURES[name] for name in reproduction_figure_names(conds, runs)]
    import multiprocessing
    import sys

    if (n_jobs > 1 and sys.platform.startswith("linux")
            and not multiprocessing.current_process().daemon):  # a daemon may have no children
        return _draw_in_processes(ctx, drawers, n_jobs)
    return [draw(ctx) for draw in drawers]


def reproduction_figure_names(conds: Sequence[tuple[str, float]],
                              runs: Sequence[dict[str, Any]]) -> list[str]:
    """The figures of :data:`FIGURES` a reproduction's runs draw, in the report's order: none
    when no run has measures, Fig 9 only when one has the steady cycle's gains."""
    ok = [r for _, r in zip(conds, runs, strict=True) if "metrics" in r]
    return [name for name in FIGURES if ok and (name != "fig9_gains" or any(
        "gains" in r for r in ok))]


def write_reproduction_figure(name: str, conds: Sequence[tuple[str, float]],
                              runs: Sequence[dict[str, Any]], form: Any, outdir: Path,
                              formats: Sequence[str] = ("png",)) -> Path:
    """Write one figure of :func:`reproduction_figures` (``name``: one of
    :func:`reproduction_figure_names`) into ``outdir``; the path in the first format."""
    ctx = _context(conds, runs, form, Path(outdir), check_formats(formats))
    if name not in FIGURES or ctx is None:
        raise ProblemError("name", name, f"must be one of {', '.join(FIGURES)}, for runs "
                           "with measures")
    return FIGURES[name](ctx)


def _context(conds: Sequence[tuple[str, float]], runs: Sequence[dict[str, Any]], form: Any,
             outdir: Path | None, formats: tuple[str, ...], into: Any = None
             ) -> _Figures | None:
    """What the figures draw from: the runs that have measures (``None`` when none has)."""
    ok = [(c, g, r) for (c, g), r in zip(conds, runs, strict=True) if "metrics" in r]
    if not ok:
        return None
    human = form.reference or {}
    import matplotlib

    cmap = matplotlib.colormaps["viridis"]
    return _Figures(
        ok=ok, names=[c for c, _, _ in ok], g=np.array([x for _, x, _ in ok]),
        m={k: np.array([r["metrics"][k] for _, _, r in ok]) for k in ok[0][2]["metrics"]},
        human=human, hg=np.array([g for c, g, _ in ok if c in human]),
        colors=[cmap(i / max(1, len(ok) - 1)) for i in range(len(ok))], form=form,
        outdir=outdir, formats=formats, into=into)


def reproduction_figure(name: str, conds: Sequence[tuple[str, float]],
                        runs: Sequence[dict[str, Any]], form: Any, *, fig: Any = None) -> Any:
    """One figure of a reproduction, drawn into ``fig`` (a Figure or SubFigure) or a new
    pyplot figure, and returned (nothing is written).

    Parameters
    ----------
    name
        One of :data:`FIGURES` (``"fig5_sd_he"``, ``"fig6_regression"``, ...).
    conds, runs, form
        As :func:`reproduction_figures` (``Reproduction.runs``: the full model's runs first).
    fig
        Where to draw the figure's panels.

    Raises
    ------
    ProblemError
        For an unknown ``name``, or runs of which none has measures.
    """
    if name not in FIGURES:
        raise ProblemError("name", name, f"must be one of {', '.join(FIGURES)}")
    ctx = _context(conds, list(runs)[:len(conds)], form, None, ("png",), into=fig)
    if ctx is None or (name == "fig9_gains" and not any("gains" in r for _, _, r in ctx.ok)):
        raise ProblemError("runs", "no measures" if ctx is None else "no gains",
                           f"need a run with what {name} draws")
    return FIGURES[name](ctx)


_JOB: tuple[_Figures, list[Callable[[_Figures], Path]]] | None = None


def _draw_job(i: int) -> Path:
    assert _JOB is not None
    ctx, drawers = _JOB
    return drawers[i](ctx)


def _draw_in_processes(ctx: _Figures, drawers: list[Callable[[_Figures], Path]],
                       n_jobs: int) -> list[Path]:
    """The figures drawn by this process and ``n_jobs - 1`` processes forked from it (which
    inherit the data and the imported matplotlib): the workers take figures from the end of
    the list, this process from the start; the paths in the order of ``drawers``."""
    import gc
    import multiprocessing as mp

    global _JOB
    _JOB = (ctx, drawers)
    todo = list(range(len(drawers)))
    paths: dict[int, Path] = {}
    gc.freeze()  # the collector then leaves the inherited objects (and pages) alone
    try:
        with mp.get_context("fork").Pool(min(n_jobs - 1, len(drawers) - 1)) as pool:
            gc.unfreeze()
            there = [(i, pool.apply_async(_draw_job, (i,)))
                     for i in todo[len(todo) - (len(todo) * (n_jobs - 1)) // n_jobs:]]
            here = todo[:len(todo) - len(there)]
            for i in here:
                paths[i] = drawers[i](ctx)
            for i, res in there:
                paths[i] = res.get()
    finally:
        gc.unfreeze()
        _JOB = None
    return [paths[i] for i in todo]


def _annotate(ax: Any, f: _Figures, metric: str) -> None:
    """The formulation's reference points for ``metric`` at the conditions that were run."""
    points = f.form.figure_annotations.get(metric, ())
    if isinstance(points, str):
        return
    for pt in points:
        if pt["condition"] in f.names:
            gv = dict((c, g) for c, g, _ in f.ok)[pt["condition"]]
            bound = pt.get("bound")
            if bound in ("lower", "upper"):  # "> value": a bar from the bound, an arrow
                lo, hi = ax.get_ylim()
                end = hi if bound == "lower" else lo
                fmt = pt.get("marker", "k^")
                gv *= 1.04  # beside the model's point at that condition (log axis)
                ax.plot([gv, gv], [pt["value"], end], "-", color=fmt[0], lw=2.5, alpha=0.6,
                        marker="_", ms=12, markevery=[0], label=pt.get("label"))
                ax.annotate("", xy=(gv, end), xytext=(gv, pt["value"]),
                            arrowprops=dict(arrowstyle="-|>", color=fmt[0], lw=1.2))
                ax.set_ylim(lo, hi)
            else:
                ax.plot([gv], [pt["value"]], pt.get("marker", "ko"), label=pt.get("label"))


def _reference_label(f: _Figures) -> str:
    """The legend of the formulation's reference data."""
    return f.form.report.get("reference_label", "reference data")


def _note(f: _Figures, metric: str) -> str:
    """The formulation's note (text) for ``metric``, or ``""``."""
    note = f.form.figure_annotations.get(metric, "")
    return note if isinstance(note, str) else ""


def _table3_periods(f: _Figures) -> Path:
    human, names, m = f.human, f.names, f.m
    fig, ax = f.subplots(figsize=(5, 3.5))
    if len(f.hg):
        ax.errorbar(f.hg, [human[n]["mean_period_ms"] for n in names if n in human],
                    yerr=[human[n]["sd_period_ms"] for n in names if n in human], fmt="k-o",
                    capsize=3, label=_reference_label(f))
    ax.errorbar(f.g, m["mean_period_ms"], yerr=m["sd_period_ms"], fmt="--s", color="0.5",
                capsize=3, label="model (mean, bars: SD)")
    _gravity_axis(ax, f)
    ax.set(ylabel="period T (ms)", title="Cycle period")
    _legend(ax)
    return f.save(fig, "table3_periods.png")


def _fig5(f: _Figures) -> Path:
    """Fig 5: SD of HE."""
    human, names, m = f.human, f.names, f.m
    fig, ax = f.subplots(figsize=(5, 3.5))
    if len(f.hg):
        ax.plot(f.hg, [human[n]["sd_he_mm"] for n in names if n in human], "k-o",
                label=_reference_label(f))
    ci = f.ci("sd_he_mm")
    if ci is not None:
        err = np.abs(np.vstack([ci[:, 0], ci[:, 1]]) - m["sd_he_mm"])
        ax.errorbar(f.g, m["sd_he_mm"], yerr=err, fmt="--s", color="0.5", capsize=3,
                    label="model (bars: 95 % bootstrap CI)")
    else:
        ax.plot(f.g, m["sd_he_mm"], "--s", color="0.5", label="model")
    _gravity_axis(ax, f)
    ax.set(ylabel="SD of HE (mm)", title="Fig 5")
    _legend(ax)
    return f.save(fig, "fig5_sd_he.png")


def _fig6(f: _Figures) -> Path:
    """Fig 6: V/HE and AC-1."""
    m, g = f.m, f.g
    fig, (a, b) = f.subplots(1, 2, figsize=(9, 3.5))
    _finite_plot(a, g, m["vhe_gain_eq13"], "-", color="0.75", lw=3, label="Eq 13")
    _finite_plot(a, g, m["vhe_gain"], "--s", color="0.4", label="model")
    _annotate(a, f, "vhe_gain")
    a.set(ylabel="V/HE (1/s)", title="Fig 6A")
    _legend(a)
    note = _note(f, "ac1")
    if note:
        b.axhline(0, color="k", lw=1, label=note)
    _finite_plot(b, g, m["ac1"], "--s", color="0.4", label="model")
    b.set(ylabel="AC-1 of HE (1)", title="Fig 6B", ylim=(-0.5, 0.8))
    _legend(b)
    for ax in (a, b):
        _gravity_axis(ax, f)
    return f.save(fig, "fig6_regression.png")


def _fig7(f: _Figures) -> Path:
    """Fig 7: time-normalized profiles."""
    fig, (a, b) = f.subplots(2, 1, figsize=(6, 6), sharex=True,
                             layout=_Layout(left=0.95, bottom=0.6, hgap=0.25))
    for (c, gv, r), col in zip(f.ok, f.colors, strict=True):
        x = np.linspace(0, 1, r["profiles"]["position_mean"].size)
        a.plot(x, 100 * r["profiles"]["position_mean"], color=col, label=f"{c} ({gv:g})")
        b.plot(x, r["profiles"]["velocity_mean"], color=col)
    a.set(ylabel="racket position (cm)", title="Fig 7B/D (model)")
    b.set(ylabel=r"rescaled velocity $\dot r\,\sqrt{g_7/g_i}$ (m/s)")
    for ax in (a, b):
        ax.set_xlabel(NORMALIZED_TIME)
    a.xaxis.label.set_visible(False)  # the shared axis named under the lower panel
    _legend(a, fontsize=7, ncol=2)
    return f.save(fig, "fig7_profiles.png")


def _fig8(f: _Figures) -> Path:
    """Fig 8: RA and AP."""
    m, g = f.m, f.g
    fig, (a, b) = f.subplots(1, 2, figsize=(9, 3.5))
    _finite_plot(a, g, m["ra_cm"], "--s", color="0.4", label="model")
    note = _note(f, "ra_cm")
    a.set(ylabel="RA (cm)", title=f"Fig 8A ({note})" if note else "Fig 8A")
    _finite_plot(b, g, m["ap_pct"], "--s", color="0.4", label="model")
    b.set(ylabel="AP (%)", title="Fig 8B", ylim=(0, 105))
    _annotate(b, f, "ap_pct")
    _legend(b, fontsize=8, loc="lower right")
    for ax in (a, b):
        _gravity_axis(ax, f)
    return f.save(fig, "fig8_kinematics.png")


def _fig9(f: _Figures) -> Path:
    """Fig 9: the gains of the steady cycle."""
    with_gains = [(c, gv, r, col) for (c, gv, r), col in zip(f.ok, f.colors, strict=True)
                  if "gains" in r]
    n = max(r["gains"].shape[0] for _, _, r, _ in with_gains)
    rows = -(-n // 3)
    labels = list(f.form.figure_annotations.get("gains", GAIN_LABELS if n == 6 else []))
    labels += [f"$L_{{{i + 1}}}$" for i in range(len(labels), n)]
    units = list(f.form.figure_annotations.get("gain_units", GAIN_UNITS if n == 6 else []))
    units += ["u per unit of z"] * (n - len(units))
    fig, axes = f.subplots(rows, 3, figsize=(11, 2.75 * rows), sharex=True, squeeze=False,
                           layout=_Layout(left=0.8, bottom=0.6, top=0.72, hgap=0.68))
    for (c, _gv, r, col) in with_gains:
        L = r["gains"]
        x = np.linspace(0, 1, L.shape[1])
        for i, ax in enumerate(axes.ravel()[: L.shape[0]]):
            ax.plot(x, L[i], color=col, label=f"{c}")
    for i, ax in enumerate(axes.ravel()):
        if i >= n:
            ax.remove()
            continue
        ax.set_title(labels[i])
        ax.set(xlabel=NORMALIZED_TIME, ylabel=f"gain ({units[i]})")
    _legend(axes[0, 0], fontsize=7)
    fig.suptitle("Fig 9: gains $L_t$ of the steady cycle (u = -L z)")
    return f.save(fig, "fig9_gains.png")


def _fig10(f: _Figures) -> Path:
    """Fig 10: SD profiles."""
    fig, ax = f.subplots(figsize=(6, 3.5), layout=_Layout(bottom=0.6))
    for (c, _gv, r), col in zip(f.ok, f.colors, strict=True):
        sd = r["profiles"]["velocity_sd"]
        ax.plot(np.linspace(0, 1, sd.size), sd, color=col, label=c)
    ax.set(xlabel=NORMALIZED_TIME, ylabel="SD of rescaled velocity (m/s)",
           title="Fig 10B (model)")
    _legend(ax, fontsize=7, ncol=2)
    return f.save(fig, "fig10_sd_velocity.png")


FIGURES: dict[str, Callable[[_Figures], Any]] = {
    "table3_periods": _table3_periods, "fig5_sd_he": _fig5, "fig6_regression": _fig6,
    "fig7_profiles": _fig7, "fig8_kinematics": _fig8, "fig9_gains": _fig9,
    "fig10_sd_velocity": _fig10,
}
"""The reproduction's figures by name (the stem of each file), in the report's order."""
