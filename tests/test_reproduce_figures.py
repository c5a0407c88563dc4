"""The reproduction's figures as tasks: which figures a reproduction's runs draw, each written
alone, laid out with every label inside the canvas (the fixed layouts), and the ablation's runs
reduced to their measures."""

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from test_figures_compose import _runs

from ocbounce.errors import ProblemError
from ocbounce.results import figures as F
from ocbounce.statement.formulation import get_formulation
from ocbounce.studies.reproduce import _run_args, run_condition


def test_the_figures_a_reproduction_draws():
    conds, runs = _runs()
    assert F.reproduction_figure_names(conds, runs) == list(F.FIGURES)
    for r in runs:
        del r["gains"]
    assert "fig9_gains" not in F.reproduction_figure_names(conds, runs)
    assert F.reproduction_figure_names(conds, [{}, {}]) == []


@pytest.mark.parametrize("name", list(F.FIGURES))
def test_each_figure_is_written_alone_with_every_label_inside(name, tmp_path):
    conds, runs = _runs()
    form = get_formulation("ronsse2010")
    path = F.write_reproduction_figure(name, conds, runs, form, tmp_path, ("png", "svg"))
    assert path == tmp_path / f"{name}.png" and path.stat().st_size > 0
    assert (tmp_path / f"{name}.svg").stat().st_size > 0
    drawn = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(F._Figures, "save", lambda self, fig, name: drawn.append(fig))
        F.write_reproduction_figure(name, conds, runs, form, tmp_path)
    fig, = drawn
    assert isinstance(fig.canvas, FigureCanvasAgg)
    fig.canvas.draw()  # places the axis labels beside the tick labels
    renderer = fig.canvas.get_renderer()
    box = fig.bbox
    # each panel with its title, axis names and tick labels, and the figure's title
    extents = [ax.get_tightbbox(renderer) for ax in fig.axes]
    if fig._suptitle is not None:
        extents.append(fig._suptitle.get_window_extent(renderer))
    for ext in extents:
        assert box.x0 - 1 <= ext.x0 and ext.x1 <= box.x1 + 1, (name, ext)
        assert box.y0 - 1 <= ext.y0 and ext.y1 <= box.y1 + 1, (name, ext)
    # no panel's labels over its neighbour's
    for i, a in enumerate(extents):
        for b in extents[i + 1:]:
            assert not a.overlaps(b), (name, a, b)
    with pytest.raises(ProblemError):
        F.write_reproduction_figure("fig11", conds, runs, form, tmp_path)


def test_the_ablation_run_carries_its_measures_only():
    form = get_formulation("ronsse2010")
    conds = [("g7", 9.81)]
    args = _run_args(form, conds, 40, 2010, {}, 6)[0]
    full = run_condition(*args)
    assert {"metrics", "ci", "profiles", "ablation_target"} <= set(full)
    abl = run_condition(*args, "open_loop", full["ablation_target"])
    assert "metrics" in abl and not {"ci", "profiles", "gains"} & set(abl)
    assert np.isfinite(abl["metrics"]["sd_he_mm"])
