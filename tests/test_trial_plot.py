"""`Trial.plot` and `repr(Trial)` (ocbounce.results.trial_plot)."""

import numpy as np
import pytest

import ocbounce
from ocbounce.errors import ProblemError
from ocbounce.results.metrics import summarize


@pytest.fixture(scope="module")
def trial():
    return ocbounce.simulate(gravity="g7", impacts=12, seed=0)


def _line(ax, label):
    return next(ln for ln in ax.get_lines() if ln.get_label() == label)


def test_the_figure_shows_the_trajectories_every_impact_and_its_height_error(trial, tmp_path):
    fig = trial.plot(path=tmp_path / "trial.png")
    assert (tmp_path / "trial.png").stat().st_size > 0
    heights, velocity, he = fig.axes
    # units on every axis
    assert [a.get_ylabel() for a in fig.axes] == ["height (m)", "racket velocity (m/s)",
                                                 "height error HE (m)"]
    assert all(a.get_xlabel() == "time (s)" for a in fig.axes)
    imp = trial.impacts
    # every impact drawn where it happened, and its HE as the table has it (exact copies)
    x, y = _line(heights, "impact").get_data()
    np.testing.assert_array_equal(x, imp["time"]) and np.testing.assert_array_equal(
        y, imp["ball_position"])
    early = _line(he, "first 6 impacts (not in the measures)").get_data()
    late = _line(he, "HE of an impact").get_data()
    np.testing.assert_array_equal(np.concatenate([early[1], late[1]]), imp["height_error"])
    assert len(early[0]) == 6
    ball = _line(heights, "ball").get_ydata()
    np.testing.assert_array_equal(ball, trial.series["ball"])
    assert {ln.get_label() for ln in velocity.get_lines()} >= {
        "racket velocity r_dot", "planned velocity at impact (Eq 6)"}


def test_a_time_range_draws_that_part_only(trial):
    fig = trial.plot(time_range=(1.0, 3.0))
    heights = fig.axes[0]
    t = _line(heights, "racket r").get_xdata()
    assert t.min() >= 1.0 and t.max() <= 3.0
    ti = _line(heights, "impact").get_xdata()
    expected = trial.impacts["time"].between(1.0, 3.0)
    assert len(ti) == int(expected.sum()) > 0
    assert fig.axes[2].get_xlim() == (1.0, 3.0)


@pytest.mark.parametrize("kw,parameter", [
    ({"time_range": (3.0, 1.0)}, "time_range"),
    ({"time_range": (0.0, float("nan"))}, "time_range"),
    ({"time_range": "0,3"}, "time_range"),
    ({"time_range": (True, 3.0)}, "time_range"),
    ({"drop_first": True}, "drop_first"),
    ({"drop_first": -1}, "drop_first"),
])
def test_bad_arguments_are_named(trial, kw, parameter):
    with pytest.raises(ProblemError) as e:
        trial.plot(**kw)
    assert e.value.parameter == parameter


def test_the_repr_is_one_short_line_with_the_measures(trial):
    text = repr(trial)
    assert "\n" not in text and len(text) < 240, text
    assert text.startswith("<Trial completed: g=9.81 m/s^2, 12 impacts")
    m = summarize(trial)  # the same numbers as the paper's measures, to the printed digits
    assert f"SD HE {m['sd_he_mm'] / 1e3:.3g} m" in text
    assert f"mean period {m['mean_period_ms'] / 1e3:.3g} s" in text


def test_a_trial_without_its_series_still_shows_its_impacts(trial):
    import dataclasses

    import pandas as pd

    bare = dataclasses.replace(trial, series=pd.DataFrame())
    fig = bare.plot()
    heights, _, he = fig.axes
    assert len(_line(heights, "impact").get_xdata()) == len(trial.impacts)
    assert fig.axes[2].get_xlim() == (trial.impacts["time"].min(), trial.impacts["time"].max())
    assert "12 impacts over n/a s" in repr(bare)
