"""Fitting the model to a user's own per-impact data (ocbounce.studies.fitting)."""

import json

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from ocbounce.cli import main
from ocbounce.errors import ProblemError
from ocbounce.exitcodes import ExitCode
from ocbounce.simulation.driver import simulate
from ocbounce.studies.fitting import cycles_of, fit_data, read_impacts


@pytest.fixture(scope="module")
def recording():
    """A synthetic recording: 300 impacts at g7 with n_vel = 0.05 m/s (Table 2: 0.08)."""
    tr = simulate("ronsse2010", gravity="g7", impacts=300, seed=101, n_vel=0.05,
                  record_series=False, progress=False)
    return tr.impacts.iloc[6:].reset_index(drop=True)


@pytest.mark.slow
def test_parameter_recovery_fast(recording):
    # the known n_vel lies inside its 95 % interval, and the Table 2 value the fit started
    # from (0.08, i.e. 60 % higher) does not: the interval is informative, not just wide
    # (over 10 synthetic data sets of this size all 10 intervals held 0.05, width ~ +-10 %)
    res = fit_data(recording, ["n_vel"], gravity="g7", bootstrap=40, impacts=400, seed=1, n_jobs=1,
                   progress=False)
    assert res.success, res.message
    row = res.table.set_index("parameter").loc["n_vel"]
    assert row.ci_low <= 0.05 <= row.ci_high
    assert not row.ci_low <= 0.08 <= row.ci_high
    assert row.ci_low <= row.estimate <= row.ci_high or abs(np.log(row.estimate / 0.05)) < 0.2
    assert row.unit == "m/s" and row.start == 0.08
    assert len(res.bootstrap) == 40 and res.bootstrap.n_vel.notna().all()
    m = res.measures.set_index("measure")
    assert set(m.index) == {"sd_he_mm", "mean_period_ms", "sd_period_ms", "vhe_gain", "ac1"}
    assert (m.data_bootstrap_sd > 0).all()
    # J is the mean of the squared, bootstrap-scaled residuals of the table
    z = m.weight * ((m.model - m.data) / m.data_bootstrap_sd) ** 2
    assert res.objective == pytest.approx(z.mean(), rel=1e-12)


@pytest.mark.slow
def test_parameter_recovery_two_parameters_two_conditions():
    # n_vel and c (signal_noise) at two gravities, recovered within their intervals
    truth = {"n_vel": 0.05, "signal_noise": 1.0}
    frames = []
    for g, seed in (("g7", 7), ("g4", 8)):
        tr = simulate("ronsse2010", gravity=g, impacts=400, seed=seed, record_series=False,
                      progress=False, **truth)
        frames.append(tr.impacts.iloc[6:].assign(condition=g))
    data = pd.concat(frames, ignore_index=True)
    res = fit_data(data, ["n_vel", "c"], bootstrap=100, seed=3, n_jobs=2, progress=False)
    assert res.success, res.message
    t = res.table.set_index("parameter")
    for p, v in truth.items():
        assert t.loc[p, "ci_low"] <= v <= t.loc[p, "ci_high"], (p, t.loc[p].to_dict())


def test_mapped_columns_apex_and_periods_give_the_same_cycles(recording):
    own = read_impacts(recording, gravity="g7")["g7"][1]
    theirs = pd.DataFrame({"t_imp": recording.time, "peak": recording.apex,
                           "rv": recording.racket_velocity})
    mapped = read_impacts(theirs, {"impact_time": "t_imp", "apex": "peak",
                                   "racket_velocity": "rv"}, gravity=9.81)["g7"][1]
    # apex - target_apex (0.8 m) is the table's height error up to rounding
    np.testing.assert_allclose(mapped.he, own.he, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(mapped.period, own.period)
    np.testing.assert_array_equal(mapped.v_next, own.v_next)
    # periods only: the impact times are their running sum (same intervals up to rounding)
    only = pd.DataFrame({"period": np.r_[np.nan, np.diff(recording.time)],
                         "height_error": recording.height_error})
    c = cycles_of(only)
    np.testing.assert_allclose(c.period, own.period, rtol=1e-12)
    assert c.v_next is None


def test_conditions_from_a_column(recording):
    two = pd.concat([recording.assign(condition="g7"), recording.assign(condition="g4")])
    conds = read_impacts(two)
    assert {k: g for k, (g, _) in conds.items()} == {"g7": 9.81, "g4": 1.57}
    by_g = read_impacts(recording.assign(gravity=9.81))
    assert list(by_g) == ["g7"]
    with pytest.raises(ProblemError, match="data.condition='g9'"):
        read_impacts(recording.assign(condition="g9"))
    with pytest.raises(ProblemError, match="also given by the data's 'condition' column"):
        read_impacts(two, gravity="g7")


def test_the_package_format_of_a_saved_trial_is_read(tmp_path):
    tr = simulate("ronsse2010", gravity="g7", impacts=30, seed=4, progress=False)
    tr.save(tmp_path / "t")
    c = read_impacts(tmp_path / "t" / "impacts.csv", gravity="g7")["g7"][1]
    np.testing.assert_allclose(c.he, tr.impacts.height_error.to_numpy()[:-1], rtol=1e-15)


@pytest.mark.parametrize("frame, kw, match", [
    (pd.DataFrame({"x": [1.0] * 6}), {"gravity": "g7"}, "neither an impact time"),
    (pd.DataFrame({"time": np.arange(6.0)}), {"gravity": "g7"}, "neither a height error"),
    (pd.DataFrame({"time": [0, 1, 2, 2, 3, 4.0], "height_error": [0.0] * 6}),
     {"gravity": "g7"}, r"data.time.*must increase \(row 3"),
    (pd.DataFrame({"time": np.arange(6.0), "height_error": [0, 0, np.nan, 0, 0, 0]}),
     {"gravity": "g7"}, r"data.height_error.*row 2"),
    (pd.DataFrame({"time": np.arange(6.0), "height_error": [0.0] * 6}), {},
     "gravity.*no condition or gravity column"),
    (pd.DataFrame({"time": np.arange(3.0), "height_error": [0.0] * 3}), {"gravity": "g7"},
     "at least 5 impacts"),
    (pd.DataFrame({"time": np.arange(6.0), "height_error": [0.0] * 6}),
     {"gravity": "g7", "columns": {"impact_time": "t"}}, "columns.impact_time='t'"),
    (pd.DataFrame({"time": np.arange(6.0), "height_error": [0.0] * 6}),
     {"gravity": "g7", "columns": {"when": "time"}}, "columns='when'"),
])
def test_bad_data_is_refused_by_name(frame, kw, match):
    with pytest.raises(ProblemError, match=match):
        read_impacts(frame, **kw)


def test_bad_fit_options_are_refused_by_name(recording):
    no_v = recording.drop(columns="racket_velocity")
    cases = [
        (dict(parameters=["nope"]), "parameter='nope'"),
        (dict(parameters=["n_vel", "n_vel"]), "twice"),
        (dict(parameters=["n_vel"], start={"n_vel": -1.0}), "start.n_vel"),
        (dict(parameters=["n_vel"], measures=["sd_he"]), "measures='sd_he'"),
        (dict(parameters=["n_vel"], weights={"ac1": True}), "weights.ac1"),
        (dict(parameters=["n_vel"], bootstrap=1.5), "bootstrap"),
        (dict(parameters=["n_vel"], bootstrap=1), "bootstrap"),
        (dict(parameters=["n_vel"], confidence=95), "confidence"),
        (dict(parameters=["n_vel"], measures="ac1"), "measures"),
        (dict(parameters=["n_vel"], refit="some"), "refit"),
        (dict(parameters=["n_vel"], build_options={"n_vel": 0.1}), "build_options"),
    ]
    for kw, match in cases:
        with pytest.raises(ProblemError, match=match):
            fit_data(recording, gravity="g7", progress=False, **kw)
    with pytest.raises(ProblemError, match="racket_velocity"):
        fit_data(no_v, ["n_vel"], gravity="g7", measures=["vhe_gain"], progress=False)


@pytest.mark.slow
def test_cli_fit_data_with_mapped_columns(recording, tmp_path):
    f = tmp_path / "impacts.csv"
    recording.iloc[:150][["time", "apex"]].rename(
        columns={"time": "t_imp", "apex": "peak"}).to_csv(f, index=False)
    out = tmp_path / "fit"
    r = CliRunner().invoke(main, ["fit", "--data", str(f), "--column", "impact_time=t_imp",
                                  "--column", "apex=peak", "-g", "g7", "-B", "20",
                                  "--jobs", "1", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "n_vel" in r.output and "objective J" in r.output
    for name in ("fit.csv", "fit_measures.csv", "fit_bootstrap.csv", "fit.json"):
        assert (out / name).is_file()
    doc = json.loads((out / "fit.json").read_text())
    # no racket velocity in the data: V/HE is left out of the objective
    assert doc["status"] == "fitted" and "vhe_gain" not in doc["settings"]["measures"]
    bad = CliRunner().invoke(main, ["fit", "--data", str(f), "-g", "g7", "--out",
                                    str(tmp_path / "b")])
    assert bad.exit_code == ExitCode.INVALID_INPUT and "neither an impact time" in bad.output
    assert not (tmp_path / "b").exists()


@pytest.mark.slow
def test_worker_processes_do_not_change_the_result(recording):
    # every simulation's seed is fixed by its stream (the fit: 0, replicate b: b + 1) and
    # every resample by its own Generator, so --jobs cannot change a number
    small = recording.iloc[:80]
    kw = dict(gravity="g7", bootstrap=6, impacts=150, seed=5, progress=False)
    one = fit_data(small, ["n_vel"], n_jobs=1, **kw)
    two = fit_data(small, ["n_vel"], n_jobs=2, **kw)
    pd.testing.assert_frame_equal(one.table, two.table)
    pd.testing.assert_frame_equal(one.bootstrap, two.bootstrap)


@pytest.mark.slow
def test_full_refits(recording):
    res = fit_data(recording.iloc[:120], ["n_vel"], gravity="g7", bootstrap=4, impacts=200,
                   refit="full", seed=2, n_jobs=2, progress=False)
    assert res.success and res.bootstrap.n_vel.notna().all()
    row = res.table.iloc[0]
    assert 0 < row.ci_low <= row.ci_high
    assert res.settings["refit"] == "full"
