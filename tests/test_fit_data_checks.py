"""A lab's table checked before it is fitted (units, swapped or duplicated columns, separators)
and the fit checked after it (goodness of fit, wall-time limit)."""

import json

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from ocbounce.cli import main
from ocbounce.errors import DataError, ProblemError
from ocbounce.exitcodes import ExitCode
from ocbounce.simulation.driver import simulate
from ocbounce.studies.fit_gof import check_gof_options, goodness_of_fit
from ocbounce.studies.fitting import UNITS, fit_data, read_impacts

FAST = dict(gravity="g7", bootstrap=10, gof_replicates=39, alpha=0.05, seed=2, n_jobs=1,
            progress=False)


def _recording(seed: int, **kw) -> pd.DataFrame:
    tr = simulate("ronsse2010", gravity="g7", impacts=156, seed=seed, record_series=False,
                  progress=False, **kw)
    return tr.impacts.iloc[6:].reset_index(drop=True)


@pytest.fixture(scope="module")
def recording():
    """150 impacts at g7 simulated with n_vel = 0.05 m/s."""
    return _recording(21, n_vel=0.05)


@pytest.fixture(scope="module")
def lab(recording):
    """The recording in a lab's own column names (SI)."""
    return pd.DataFrame({"t": recording.time, "he": recording.height_error,
                         "v": recording.racket_velocity})


MAP = {"impact_time": "t", "height_error": "he", "racket_velocity": "v"}


@pytest.mark.parametrize("column, factor, name, seen, unit", [
    ("t", 1e3, "time", "mean period", "ms"),
    ("he", 1e3, "height_error", "RMS height error", "mm"),
    ("he", 1e2, "height_error", "RMS height error", "cm"),
    ("v", 1e3, "racket_velocity", "RMS racket velocity", "mm/s"),
])
def test_a_column_in_another_unit_is_refused_by_name(lab, column, factor, name, seen, unit):
    bad = lab.assign(**{column: lab[column] * factor})
    with pytest.raises(DataError, match=rf"data\.{name}=.*the {seen}.*column '{column}' read "
                       rf"in .*looks like {unit}: declare it with --column") as e:
        read_impacts(bad, MAP, gravity="g7")
    assert e.value.parameter == f"data.{name}" and "expected" in str(e.value)
    # declared, the same column is read in SI: the cycles of the SI table
    own = read_impacts(lab, MAP, gravity="g7")["g7"][1]
    ours = "impact_time" if name == "time" else name
    for declared in (dict(columns={**MAP, ours: f"{column}[{unit}]"}),
                     dict(columns=MAP, units={ours: unit})):
        c = read_impacts(bad, gravity="g7", **declared)["g7"][1]
        np.testing.assert_allclose(c.period, own.period, rtol=1e-12)
        np.testing.assert_allclose(c.he, own.he, rtol=1e-12)
        np.testing.assert_allclose(c.v_next, own.v_next, rtol=1e-12)


def test_the_period_in_ms_names_what_was_seen_and_expected(recording):
    ms = recording[["time", "height_error"]].assign(time=recording.time * 1e3)
    with pytest.raises(DataError) as e:
        read_impacts(ms, gravity="g7")
    text = str(e.value)
    mean = float(np.mean(np.diff(ms.time)))
    assert f"mean period of column 'time' read in s is {mean:.5g} s" in text
    assert "expected 0.202 to 1.62 s" in text and "lasts 0.808 s" in text  # 2 sqrt(2 b*/g)
    assert "looks like ms" in text
    # a column declared in ms that holds seconds is refused the other way
    with pytest.raises(DataError, match="read in ms.*looks like s:"):
        read_impacts(recording[["time", "height_error"]], units={"impact_time": "ms"},
                     gravity="g7")
    periods = recording[["period", "apex"]].assign(period=recording.period * 1e3,
                                                   apex=recording.apex * 1e2)
    with pytest.raises(DataError, match=r"data\.period=.*looks like ms"):
        read_impacts(periods, gravity="g7")
    with pytest.raises(DataError, match=r"data\.apex=.*mean apex.*looks like cm"):
        read_impacts(periods, units={"period": "ms"}, gravity="g7")


def test_swapped_columns_are_refused_by_name(lab):
    swapped = {**MAP, "impact_time": "he", "height_error": "t"}
    with pytest.raises(DataError, match=r"data\.time=.*must increase.*look like a "
                       "height_error column.*swapped"):
        read_impacts(lab, swapped, gravity="g7")


def test_negative_values_are_refused_by_name(recording):
    p = recording[["period", "height_error"]].copy()
    p.loc[3, "period"] = -0.7
    with pytest.raises(DataError, match=r"data\.period=-0\.7: must be > 0 \(row 3"):
        read_impacts(p, gravity="g7")
    a = recording[["time", "apex"]].copy()
    a.loc[4, "apex"] = -0.1
    with pytest.raises(DataError, match=r"data\.apex=-0\.1: must be > 0 \(row 4"):
        read_impacts(a, gravity="g7")
    h = recording[["time", "height_error"]].copy()
    h.loc[5, "height_error"] = -0.9  # an apex 0.1 m below the ground
    with pytest.raises(DataError, match=r"data\.height_error=-0\.9: puts the apex below"):
        read_impacts(h, gravity="g7")


def test_two_names_on_one_column_are_refused_by_name(recording):
    with pytest.raises(DataError, match=r"columns\.period='time': maps a second name onto "
                       r"one column \(columns\.impact_time = 'time'\)"):
        read_impacts(recording, {"impact_time": "time", "period": "time"}, gravity="g7")
    with pytest.raises(DataError, match=r"columns\.impact_time='t': becomes the column "
                       "'time', which the data already have"):
        read_impacts(recording.assign(t=recording.time), {"impact_time": "t"}, gravity="g7")


def test_a_duplicated_header_is_refused(tmp_path, recording):
    f = tmp_path / "dup.csv"
    f.write_text("time,time,height_error\n" + "\n".join(
        f"{t},{t},{h}" for t, h in zip(recording.time, recording.height_error, strict=True)))
    with pytest.raises(DataError, match="has the column 'time' twice \\(columns 1 and 2"):
        read_impacts(f, gravity="g7")
    frame = pd.DataFrame(np.c_[recording.time, recording.time, recording.height_error],
                         columns=["time", "time", "height_error"])
    with pytest.raises(DataError, match="name the column 'time' twice"):
        read_impacts(frame, gravity="g7")


@pytest.mark.parametrize("sep, decimal", [("\t", "."), (";", ","), (";", "."), ("|", ".")])
def test_tab_and_semicolon_files_are_read(tmp_path, recording, sep, decimal):
    f = tmp_path / "impacts.txt"
    table = recording[["time", "height_error", "racket_velocity"]]
    table.to_csv(f, sep=sep, decimal=decimal, index=False)
    c = read_impacts(f, gravity="g7")["g7"][1]
    own = read_impacts(table, gravity="g7")["g7"][1]
    np.testing.assert_allclose(c.period, own.period, rtol=1e-12)
    np.testing.assert_allclose(c.he, own.he, rtol=1e-12)


def test_unit_declarations_are_checked_by_name(lab):
    with pytest.raises(ProblemError, match=r"columns\.impact_time='kg': is not a unit of "
                       "impact_time"):
        read_impacts(lab, {**MAP, "impact_time": "t[kg]"}, gravity="g7")
    with pytest.raises(ProblemError, match=r"units\.height_error='s'"):
        read_impacts(lab, MAP, units={"height_error": "s"}, gravity="g7")
    with pytest.raises(ProblemError, match=r"units\.impact_time='s': contradicts"):
        read_impacts(lab, {**MAP, "impact_time": "t[ms]"}, units={"impact_time": "s"},
                     gravity="g7")
    with pytest.raises(ProblemError, match=r"units\.condition.*has no unit"):
        read_impacts(lab, MAP, units={"condition": "s"}, gravity="g7")
    # a column whose own name has brackets is the column, not a unit
    odd = lab.rename(columns={"t": "t[s]"})
    assert len(read_impacts(odd, {**MAP, "impact_time": "t[s]"}, gravity="g7")["g7"][1]) == 149


def test_the_package_columns_are_in_the_units_a_trial_declares():
    tr = simulate("ronsse2010", gravity="g7", impacts=10, seed=1, record_series=False,
                  progress=False)
    ds = tr.to_xarray()
    for ours, var in (("time", "impact_time"), ("period", "period"), ("apex", "apex"),
                      ("height_error", "height_error"), ("racket_velocity", "racket_velocity")):
        unit = ds[var].attrs["units"]
        dim = {"s": "time", "m": "length", "m/s": "velocity"}[unit]
        assert UNITS[dim][unit] == 1.0, ours  # read as they are: SI


def test_goodness_of_fit_arithmetic():
    # the data and each replicate scored alike: the fit's objective against the mean of the
    # other data sets (the replicate that lost the ball, NaN, left out)
    d = np.array([[1.0, 2.0]])
    sims = np.array([[[0.5, 2.0]], [[2.0, 2.0]], [[np.nan, 2.0]], [[-1.5, 2.0]]])

    def J(a, b):
        return float(np.mean((a - b) ** 2))

    g = goodness_of_fit(J, d, sims, alpha=0.1)
    # means of the others: data (0.5 + 2 - 1.5)/3 = 1/3; replicates 0.5, 0, 3.5/3
    assert g.objective == pytest.approx((1 - 1 / 3) ** 2 / 2)
    np.testing.assert_allclose(g.null, [0.0, 2.0, (1.5 + 3.5 / 3) ** 2 / 2])
    assert g.replicates == 4 and len(g.null) == 3
    assert g.p_value == (1 + 2) / (1 + 3)  # two replicates as far as the data, or farther
    assert g.passed
    mu, sd = np.mean([0.5, 2.0, -1.5]), np.std([0.5, 2.0, -1.5], ddof=1)
    assert g.z[0, 0] == pytest.approx((1.0 - mu) / sd)
    # a data set 4x the replicates: their deviations from their mean halved
    h = goodness_of_fit(J, d, sims, alpha=0.1, scale=np.array([0.5]))
    assert h.null_sd[0, 0] == pytest.approx(sd / 2)
    with pytest.raises(ProblemError, match="gof_replicates=99: must be >= 100"):
        check_gof_options(99, 0.01)
    assert check_gof_options(0, 0.01) == (0, 0.01)
    with pytest.raises(ProblemError, match="alpha"):
        check_gof_options(100, 1.0)


@pytest.mark.slow
def test_a_fit_to_the_models_own_data_passes_its_check(recording):
    res = fit_data(recording, ["n_vel"], **FAST)
    assert res.status == "fitted" and res.success, res.message
    g = res.gof
    assert g is not None and g.passed and g.p_value >= 0.05 and len(g.null) == 39
    assert res.settings["gof_replicates"] == 39 and res.settings["alpha"] == 0.05
    m = res.measures
    assert {"null_mean", "null_sd", "z"} <= set(m.columns) and m.z.abs().max() < 3
    # each replicate's seed is fixed by its stream: worker processes change no number
    two = fit_data(recording, ["n_vel"], **{**FAST, "n_jobs": 2})
    np.testing.assert_array_equal(two.gof.null, g.null)
    assert two.gof.p_value == g.p_value


@pytest.mark.slow
def test_a_fit_to_another_models_data_is_a_misfit():
    # the open-loop ablation: no V/HE feedback, serially correlated height errors
    data = _recording(22, n_vel=0.05, feedback="open_loop")
    res = fit_data(data, ["n_vel"], **FAST)
    assert res.status == "misfit" and not res.success
    assert res.gof.p_value < 0.05 and "lie outside the model's own data sets" in res.message
    worst = res.measures.set_index("measure").z.abs()
    assert worst.idxmax() in ("vhe_gain", "ac1") and worst.max() > 4
    assert np.isfinite(res.table.estimate).all()  # the estimate and intervals are reported


def test_max_time_ends_the_fit_with_its_status(recording):
    res = fit_data(recording, ["n_vel"], **{**FAST, "max_time": 1e-3})
    assert res.status == "time_limit" and "wall-time limit of 0.001 s" in res.message
    assert res.gof is None
    with pytest.raises(ProblemError, match="max_time"):
        fit_data(recording, ["n_vel"], **{**FAST, "max_time": -1})


@pytest.mark.slow
def test_cli_fit_data_units_gof_and_exit_codes(tmp_path, recording):
    f = tmp_path / "lab.csv"
    pd.DataFrame({"t_ms": recording.time * 1e3, "he_mm": recording.height_error * 1e3}
                 ).to_csv(f, sep=";", index=False)
    base = ["fit", "--data", str(f), "-g", "g7", "-B", "10", "--jobs", "1",
            "--gof-replicates", "39", "--alpha", "0.05"]
    r = CliRunner().invoke(main, [*base, "--column", "impact_time=t_ms", "--column",
                                  "height_error=he_mm", "--out", str(tmp_path / "a")])
    assert r.exit_code == ExitCode.INVALID_INPUT and "looks like ms" in r.output
    assert not (tmp_path / "a").exists()
    r = CliRunner().invoke(main, [*base, "--column", "impact_time=t_ms[ms]", "--column",
                                  "height_error=he_mm", "--units", "height_error=mm",
                                  "--out", str(tmp_path / "b")])
    assert r.exit_code == 0, r.output
    assert "goodness of fit: Q = " in r.output and "status fitted" in r.output
    doc = json.loads((tmp_path / "b" / "fit.json").read_text())
    assert doc["goodness_of_fit"]["passed"] and doc["settings"]["units"] == {
        "height_error": "mm"}
    several = CliRunner().invoke(main, [*base, "--seed", "1,2", "--out", str(tmp_path / "c")])
    assert several.exit_code == ExitCode.INVALID_INPUT and "one seed" in several.output


@pytest.mark.slow
def test_cli_misfit_has_its_exit_code(tmp_path):
    f = tmp_path / "open_loop.csv"
    _recording(22, n_vel=0.05, feedback="open_loop").to_csv(f, index=False)
    r = CliRunner().invoke(main, ["fit", "--data", str(f), "-g", "g7", "-B", "10", "--jobs",
                                  "1", "--gof-replicates", "39", "--alpha", "0.05", "--seed",
                                  "2", "--out", str(tmp_path / "o")])
    assert r.exit_code == ExitCode.POOR_FIT == 7, r.output
    assert "status misfit" in r.output
    assert json.loads((tmp_path / "o" / "fit.json").read_text())["status"] == "misfit"


def test_cli_old_seeds_spelling_still_works(tmp_path, monkeypatch):
    seen = {}

    class _Res:
        table = fits = pd.DataFrame({"parameter": ["n_vel"]})

    def fake_fit_noise(parameters, **kw):
        seen.update(kw)
        return _Res()

    import ocbounce.studies.sweep as nf

    monkeypatch.setattr(nf, "fit_noise", fake_fit_noise)
    r = CliRunner().invoke(main, ["fit", "--seeds", "4,5", "--out", str(tmp_path / "s")])
    assert r.exit_code == 0, r.output
    assert seen["seeds"] == (4, 5) and "--seeds is deprecated" in r.output
    r = CliRunner().invoke(main, ["fit", "--seed", "7", "--out", str(tmp_path / "t")])
    assert r.exit_code == 0 and seen["seeds"] == (7,)
    r = CliRunner().invoke(main, ["fit", "--seed", "7", "--seeds", "8", "--out",
                                  str(tmp_path / "u")])
    assert r.exit_code == ExitCode.INVALID_INPUT and "also given by --seed" in r.output
    r = CliRunner().invoke(main, ["fit", "--seed", "x", "--out", str(tmp_path / "v")])
    assert r.exit_code == ExitCode.INVALID_INPUT and "invalid seed='x'" in r.output


def test_a_trial_and_its_folder_are_read_at_their_gravity(tmp_path):
    tr = simulate("ronsse2010", gravity="g4", impacts=30, seed=3, record_series=False,
                  progress=False)
    tr.save(tmp_path / "trial")
    for data in (tr, tmp_path / "trial", str(tmp_path / "trial")):
        conds = read_impacts(data)
        assert list(conds) == ["g4"] and conds["g4"][0] == 1.57
        np.testing.assert_allclose(conds["g4"][1].he, tr.impacts.height_error[:-1], rtol=1e-15)


@pytest.mark.slow
def test_the_fits_workers_start_fresh_where_they_cannot_fork():
    # off Linux the pool's workers are fresh interpreters ("spawn"): they still run the
    # simulations (here a stand-in function of the standard library, picklable by name)
    from ocbounce.progress import NoBar
    from ocbounce.studies.fitting import _Pool

    pool = _Pool(2, "spawn")
    try:
        assert pool.pool is not None
        assert pool.map(abs, [-1, -2, 3], NoBar()) == [1, 2, 3]
    finally:
        pool.close()
