"""Every figure of the package: drawn into given axes or figures (as pandas and python-control
plot), saved when asked, names and units on every axis, and no legend entry without visible
data; the comparison's difference panels and T* markers, the trial's window, and the
reproduction report's uncertainty and sampling rule."""

import re

import matplotlib
import numpy as np
import pandas as pd
import pytest
from matplotlib.collections import Collection
from matplotlib.container import BarContainer, ErrorbarContainer
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

import ocbounce
from formulations import muscle2005 as M
from formulations import point_mass as PM
from formulations import ronsse2010 as R
from ocbounce.errors import ProblemError
from ocbounce.results import figures as F
from ocbounce.statement.formulation import get_formulation
from ocbounce.studies.comparison_plot import ZERO_FLOOR
from ocbounce.studies.reproduce import _check_ablation
from ocbounce.studies.sweep import plot_sweep
from ocbounce.studies.uncertainty import bootstrap_intervals, impacts_needed, sampling_warnings

matplotlib.use("Agg")

UNIT = re.compile(r"[(\[][^()\[\]]+[)\]]")


@pytest.fixture(scope="module")
def solutions():
    return {name: ocbounce.solve(p, backend="lqg") for name, p in
            [("point_mass", PM.build("g7")), ("ronsse2010", R.build("g4")),
             ("muscle2005", M.build("g7"))]}


@pytest.fixture(scope="module")
def comparison():
    return ocbounce.compare(R.build("g4"), ["lqg", "osqp", "cvxpy"])


@pytest.fixture(scope="module")
def trial():
    return ocbounce.simulate(gravity="g7", impacts=30, seed=0)


def _runs(n_bins=50, eq13_nan=False, one=False):
    """Runs of two conditions (or ``one``) as `reproduce` hands them to the figures (made up
    numbers)."""
    conds = [("g1", 0.61), ("g7", 9.81)][:1 if one else 2]
    x = np.linspace(0, 1, n_bins)
    runs = []
    for i in range(len(conds)):
        m = dict(mean_he_mm=10.0, sd_he_mm=150.0 - 100 * i, mean_period_ms=3000 - 2300 * i,
                 sd_period_ms=300 - 270 * i, vhe_gain=-0.3 - 0.4 * i,
                 vhe_gain_eq13=np.nan if eq13_nan else -0.25 - 0.8 * i, ac1=0.05,
                 ra_cm=6.5 + 6 * i, ap_pct=45 + 49 * i)
        runs.append({"metrics": m, "gains": np.vstack([np.sin(x * k) for k in range(1, 7)]),
                     "profiles": {k: np.cos(x * (i + 1)) for k in (
                         "position_mean", "velocity_mean", "position_sd", "velocity_sd")},
                     "ci": {"sd_he_mm": (m["sd_he_mm"] * 0.9, m["sd_he_mm"] * 1.1)}})
    return conds, runs


def _reproduction_figures(tmp_path, **kw):
    drawn = []
    save = F._Figures.save

    def keep(self, fig, name):
        drawn.append(fig)
        return save(self, fig, name)

    conds, runs = _runs(**kw)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(F._Figures, "save", keep)
        paths = F.reproduction_figures(conds, runs, get_formulation("ronsse2010"), tmp_path)
    assert len(paths) == len(drawn) == 7 and all(p.stat().st_size > 0 for p in paths)
    return drawn


@pytest.fixture(scope="module")
def reproduction(tmp_path_factory):
    return _reproduction_figures(tmp_path_factory.mktemp("figures"))


@pytest.fixture(scope="module")
def reproduction_without_eq13(tmp_path_factory):
    return _reproduction_figures(tmp_path_factory.mktemp("figures"), eq13_nan=True)


@pytest.fixture(scope="module")
def reproduction_of_one(tmp_path_factory):
    return _reproduction_figures(tmp_path_factory.mktemp("figures"), one=True)


def _sweep_df():
    rows = [dict(run_id=f"r{i}{j}{k}", param_w_energy=w, gravity=g, replicate=k,
                 status="completed", sd_he_mm=50 + w * 1e4, mean_period_ms=700 + j,
                 vhe_gain=-0.5) for i, w in enumerate([1e-3, 2e-3]) for j, g in
            enumerate([1.57, 9.81]) for k in range(2)]
    return pd.DataFrame(rows)


@pytest.fixture(scope="module")
def every_figure(solutions, comparison, trial, tmp_path_factory):
    figs = {f"solution {n}": s.plot() for n, s in solutions.items()}
    figs["trial"] = trial.plot()
    figs["trial whole"] = trial.plot(window=None)
    figs["comparison"] = comparison.plot()
    figs["sweep"] = plot_sweep(_sweep_df(), "w_energy")
    return figs


def _visible(ax):
    return ax.get_visible() and ax.axison


def test_every_axis_of_every_figure_has_names_and_units(every_figure, reproduction):
    figs = dict(every_figure)
    figs.update({f"reproduction {i}": f for i, f in enumerate(reproduction)})
    for name, fig in figs.items():
        for ax in fig.axes:
            if not _visible(ax):
                continue
            for label in (ax.get_xlabel(), ax.get_ylabel()):
                assert label.strip(), (name, ax.get_title(), "an axis without a name")
                assert UNIT.search(label), (name, label, "no unit in brackets")


def _has_visible_data(artist):
    if isinstance(artist, Line2D):
        x, y = (np.asarray(v, dtype=float) for v in artist.get_data())
        points = int((np.isfinite(x) & np.isfinite(y)).sum())
        line = artist.get_linestyle() not in ("None", "", " ") and points >= 2
        marker = artist.get_marker() not in ("None", "", " ", None) and points >= 1
        return artist.get_visible() and (line or marker)  # a line of one point draws nothing
    if isinstance(artist, BarContainer):
        return any(np.isfinite(p.get_width()) and np.isfinite(p.get_height()) and
                   p.get_width() * p.get_height() != 0 for p in artist.patches)
    if isinstance(artist, ErrorbarContainer):
        return _has_visible_data(artist.lines[0])
    if isinstance(artist, Collection):
        return len(artist.get_paths()) > 0
    return True


def test_no_legend_entry_without_visible_data(every_figure, reproduction,
                                              reproduction_without_eq13, reproduction_of_one):
    figs = dict(every_figure)
    figs.update({f"reproduction {i}": f for i, f in enumerate(reproduction)})
    figs.update({f"reproduction {i} (one condition)": f for i, f in enumerate(
        reproduction_of_one)})  # Eq 13 as one point: a line of one point draws nothing
    figs.update({f"reproduction {i} (no Eq 13)": f for i, f in enumerate(
        reproduction_without_eq13)})
    for name, fig in figs.items():
        for ax in fig.axes:
            handles, labels = ax.get_legend_handles_labels()
            for h, lab in zip(handles, labels, strict=True):
                assert _has_visible_data(h), (name, ax.get_title(), lab)
    # Eq 13 without numbers: no entry at all
    fig6 = figs["reproduction 2 (no Eq 13)"]
    assert "Eq 13" not in fig6.axes[0].get_legend_handles_labels()[1]


@pytest.mark.parametrize("plant,n_signals", [("point_mass", 3), ("ronsse2010", 4),
                                             ("muscle2005", 5)])
def test_the_solution_plot_is_a_grid_for_any_plant(solutions, plant, n_signals):
    sol = solutions[plant]
    fig = sol.plot()
    assert len(fig.axes) == n_signals + 1
    cols = {round(ax.get_position().x0, 3) for ax in fig.axes}
    rows = {round(ax.get_position().y0, 3) for ax in fig.axes}
    assert len(cols) <= 3 and len(rows) == -(-(n_signals + 1) // 3)
    for ax, name in zip(fig.axes, (*sol.state_names, *sol.input_names), strict=False):
        assert f"({sol.signal_units[name]})" in ax.get_ylabel(), (name, ax.get_ylabel())


def test_plots_draw_into_the_axes_and_figures_given(solutions, comparison, trial, tmp_path):
    sol = solutions["ronsse2010"]
    fig = Figure()
    axes = fig.subplots(2, 3)
    assert sol.plot(axes=axes, path=tmp_path / "s.png") is fig
    assert axes[0, 0].get_lines() and axes[1, 1].get_yscale() == "log"  # landscape 5th
    assert not axes[1, 2].get_visible() and (tmp_path / "s.png").stat().st_size > 0
    big = Figure(figsize=(12, 12))
    top, bottom = big.subfigures(2, 1)
    assert comparison.plot(fig=top) is big and trial.plot(fig=bottom) is big
    assert len(top.axes) == 8 and len(bottom.axes) == 3
    three = Figure().subplots(3, 1)
    assert trial.plot(axes=three, path=tmp_path / "t.png") is three[0].figure
    with pytest.raises(ProblemError) as e:
        sol.plot(axes=three)
    assert e.value.parameter == "axes"
    with pytest.raises(ProblemError) as e:
        trial.plot(fig=Figure(), axes=three)
    assert e.value.parameter == "axes"


def test_a_long_trial_is_drawn_by_its_last_cycles(trial):
    t_imp = trial.impacts["time"].to_numpy()
    fig = trial.plot()  # 30 impacts: the last 10 cycles
    assert fig.axes[0].get_xlim()[0] == pytest.approx(t_imp[-11])
    assert "the last 10 cycles" in fig._suptitle.get_text()
    x = next(ln for ln in fig.axes[0].get_lines() if ln.get_label() == "impact").get_xdata()
    assert len(x) == 11
    assert trial.plot(window=3).axes[0].get_xlim()[0] == pytest.approx(t_imp[-4])
    assert trial.plot(window="all").axes[0].get_xlim()[0] <= t_imp[0]
    with pytest.raises(ProblemError) as e:
        trial.plot(window="some")
    assert e.value.parameter == "window"


def test_the_comparison_shows_each_t_star_and_the_differences(comparison):
    fig = comparison.plot()
    land, _terms, traj, cost = fig.axes[4:8]
    stars = [ln for ln in land.get_lines() if ": T* = " in ln.get_label()]
    assert len(stars) == 3 and len({ln.get_marker() for ln in stars}) == 3
    # offset upwards in the display: no two markers on the same spot
    ys = [ln.get_transform().transform(np.column_stack(ln.get_data()))[0, 1] for ln in stars]
    assert min(np.diff(ys)) > 5
    assert {ln.get_label() for ln in land.get_legend().get_lines()} >= {
        ln.get_label() for ln in stars} or len(land.get_legend().get_texts()) >= 3
    assert traj.get_yscale() == "log" and cost.get_xscale() == "log"
    assert {ln.get_label() for ln in traj.get_lines()} == {"osqp - lqg", "cvxpy - lqg"}


def test_exact_zero_differences_are_drawn_and_said(comparison):
    # osqp and cvxpy solve the same grid QP: the same T* exactly, states ~1e-10 apart
    fig = comparison.plot(reference="osqp")
    traj, cost = fig.axes[6:8]
    d = next(ln for ln in traj.get_lines() if ln.get_label() == "cvxpy - osqp").get_ydata()
    assert np.all(d >= ZERO_FLOOR) and np.median(d) < 1e-6
    labels = cost.get_legend_handles_labels()[1]
    assert any(lab.startswith("exact 0") for lab in labels)
    hatched = [p for p in cost.patches if p.get_hatch()]
    assert hatched and all(p.get_width() == ZERO_FLOOR for p in hatched)
    with pytest.raises(ProblemError) as e:
        comparison.plot(reference="collocation")
    assert e.value.parameter == "reference"


def test_the_reproduction_figures_use_a_log_gravity_axis_and_draw_bounds(reproduction):
    figs = reproduction
    for fig in (figs[0], figs[1], figs[2], figs[4]):
        for ax in fig.axes:
            assert ax.get_xscale() == "log" and [t.get_text().split("\n")[0] for t in
                                                 ax.get_xticklabels()] == ["g1", "g7"]
    fig8b = figs[4].axes[1]
    bound = next(ln for ln in fig8b.get_lines() if "> 90 %" in ln.get_label())
    y = bound.get_ydata()
    assert y[0] == 90 and y[1] == fig8b.get_ylim()[1]  # a bar from the bound up, not a point
    assert all("(" in ax.get_ylabel() for ax in figs[5].axes)  # the gains' units


def test_the_ablation_range_is_printed_with_its_signs():
    t = R.FIDELITY_TARGETS["ablation_sd"]
    ok, msg = _check_ablation(t, pd.DataFrame({"sd_he_increase_pct": [-16.5, 77.1]}))
    assert not ok and msg == "SD HE -16 % to +77 %"


def test_bootstrap_intervals_are_seeded_and_bracket_the_estimate():
    rng = np.random.default_rng(3)
    he, T = rng.normal(0, 0.05, 300), rng.normal(0.7, 0.02, 299)
    a = bootstrap_intervals(he, T, np.random.SeedSequence(1))
    assert a == bootstrap_intervals(he, T, np.random.SeedSequence(1))
    lo, hi = a["sd_he_mm"]
    assert lo < 1e3 * he.std(ddof=1) < hi
    # the half-width of an SD of n normal samples: about 1.96 / sqrt(2 (n - 1))
    assert (hi - lo) / 2 / (1e3 * he.std(ddof=1)) == pytest.approx(1.96 / np.sqrt(598),
                                                                    rel=0.25)


def test_the_impacts_a_verdict_needs():
    s = pd.DataFrame({"mean_period_ms": [3000.0, 700.0], "sd_period_ms": [330.0, 21.0]})
    assert impacts_needed(R.FIDELITY_TARGETS["sd_he"], s) == 124
    assert impacts_needed(R.FIDELITY_TARGETS["mean_period"], s) == 207  # CV 0.11 at 3 %
    assert impacts_needed(R.FIDELITY_TARGETS["ac1"], s) is None
    w = sampling_warnings(R.FIDELITY_TARGETS, s, 94)
    assert set(w) == {"sd_he", "mean_period"} and "needs >= 124" in w["sd_he"]
    assert sampling_warnings(R.FIDELITY_TARGETS, s, 840) == {}


def test_a_reproduction_figure_draws_into_the_figure_given():
    conds, runs = _runs()
    form = get_formulation("ronsse2010")
    big = Figure(figsize=(12, 8))
    left, right = big.subfigures(1, 2)
    assert F.reproduction_figure("fig5_sd_he", conds, runs, form, fig=left) is big
    assert F.reproduction_figure("fig8_kinematics", conds, runs, form, fig=right) is big
    assert len(left.axes) == 1 and len(right.axes) == 2
    assert left.axes[0].get_xscale() == "log" and "SD of HE (mm)" == left.axes[0].get_ylabel()
    with pytest.raises(ProblemError) as e:
        F.reproduction_figure("fig11", conds, runs, form)
    assert e.value.parameter == "name"
    without = [{k: v for k, v in r.items() if k != "gains"} for r in runs]
    with pytest.raises(ProblemError) as e:
        F.reproduction_figure("fig9_gains", conds, without, form)
    assert e.value.parameter == "runs"
