"""The paper's measures on synthetic signals with known answers."""

import numpy as np
import pytest

from ocbounce.errors import ProblemError
from ocbounce.results import metrics as M


def cycles(period=0.7, n=5, fs=2000.0):
    ti = period * np.arange(n + 1)
    t = np.arange(0, ti[-1] + 1e-12, 1 / fs)
    return t, ti


def test_height_error_and_periods():
    np.testing.assert_allclose(M.height_error([0.81, 0.79], 0.8), [0.01, -0.01])
    np.testing.assert_allclose(M.periods([0.0, 0.7, 1.45, 2.1]), [0.7, 0.75, 0.65])
    with pytest.raises(ProblemError, match="increasing"):
        M.periods([0.0, 0.7, 0.7])


def test_racket_amplitude_of_a_sinusoid():
    t, ti = cycles()
    r = 0.1 + 0.05 * np.cos(2 * np.pi * t / 0.7)
    ra = M.racket_amplitude(t, r, ti)
    assert ra.shape == (5,)
    np.testing.assert_allclose(ra, 0.1, rtol=1e-4)


def test_activity_period_with_a_known_dwell():
    # velocity a half-sine over the first 40 % of each cycle, zero (dwell) after: the share
    # above 5 % of the peak is 0.4 (1 - 2 asin(0.05)/pi)
    t, ti = cycles(period=2.0, n=4, fs=20000.0)
    ph = (t % 2.0) / 2.0
    v = np.where(ph < 0.4, np.sin(np.pi * ph / 0.4), 0.0)
    ap = M.activity_period(t, v, ti)
    expected = 100 * 0.4 * (1 - 2 * np.arcsin(0.05) / np.pi)
    np.testing.assert_allclose(ap, expected, rtol=2e-3)
    # a pure sinusoid is active except near its zero crossings
    v2 = np.sin(2 * np.pi * t / 2.0)
    expected2 = 100 * (1 - 2 * np.arcsin(0.05) / np.pi)
    np.testing.assert_allclose(M.activity_period(t, v2, ti), expected2, rtol=2e-3)


def test_vhe_gain_is_the_regression_slope():
    rng = np.random.default_rng(0)
    he = rng.normal(0, 0.05, 500)
    assert M.vhe_gain(he, 0.9 - 0.84 * he) == pytest.approx(-0.84, rel=1e-12)
    noisy = 0.9 - 0.84 * he + rng.normal(0, 0.01, 500)
    se = 0.01 / (he.std() * np.sqrt(500))
    assert abs(M.vhe_gain(he, noisy) + 0.84) < 4 * se
    with pytest.raises(ProblemError):
        M.vhe_gain([0.1, 0.2], [1.0, 2.0])


def test_lag1_autocorrelation():
    x = np.array([1.0, 2.0, 1.5, 3.0, 2.0, 2.5])
    assert M.lag1_autocorrelation(x) == pytest.approx(np.corrcoef(x[:-1], x[1:])[0, 1])
    rng = np.random.default_rng(1)
    e = rng.standard_normal(20000)
    ar = np.zeros_like(e)
    for k in range(1, e.size):
        ar[k] = 0.6 * ar[k - 1] + e[k]
    assert M.lag1_autocorrelation(ar) == pytest.approx(0.6, abs=0.02)  # ~4 SE
    assert abs(M.lag1_autocorrelation(e)) < 0.03


def test_time_normalized_profiles_and_their_sd():
    ti = np.array([0.0, 0.5, 1.3, 2.0])
    t = np.linspace(0, 2.0, 4001)
    # within cycle k: (k + 1) sin^2(pi s), s the normalized time (continuous at impacts)
    y = np.zeros_like(t)
    for k in range(3):
        m = (t >= ti[k]) & (t <= ti[k + 1])
        y[m] = (k + 1) * np.sin(np.pi * (t[m] - ti[k]) / (ti[k + 1] - ti[k])) ** 2
    P = M.time_normalized(t, y, ti, n=500)
    assert P.shape == (3, 500)
    shape = np.sin(np.pi * np.linspace(0, 1, 500)) ** 2
    for k in range(3):
        np.testing.assert_allclose(P[k], (k + 1) * shape, atol=1e-4)
    np.testing.assert_allclose(M.sd_profile(P), shape, atol=1e-4)  # SD of {1, 2, 3} = 1


def test_rescale_velocity_modes():
    v = np.array([0.0, 0.5, -1.0])
    np.testing.assert_allclose(M.rescale_velocity(v, 0.61, mode="gravity"), v * 9.81 / 0.61)
    np.testing.assert_allclose(M.rescale_velocity(v, 0.61), v * np.sqrt(9.81 / 0.61))
    np.testing.assert_allclose(M.rescale_velocity(v, 2.45, mode="period"), v * 2.0, rtol=1e-3)
    np.testing.assert_allclose(M.rescale_velocity(v, 2.45, mode="peak"), v)
    with pytest.raises(ProblemError, match="mode"):
        M.rescale_velocity(v, 1.0, mode="bogus")


def _time_normalized_per_cycle(t, y, ti, n):
    """The definition, one cycle at a time (one np.interp call per cycle)."""
    rows = [np.interp(np.linspace(ti[k], ti[k + 1], n), t, y) for k in range(ti.size - 1)
            if not (ti[k] < t[0] or ti[k + 1] > t[-1])]
    return np.array(rows).reshape(-1, n)


def test_time_normalized_is_the_per_cycle_interpolation():
    # one interp call over every cycle's sample times: the same sample times (np.linspace of
    # each cycle's end points) and the same interpolation, so the same numbers; cycles not
    # covered by the signal are left out as before. 1e-12 is the tolerance asked of the
    # vectorized form (the result is in fact equal bit for bit).
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.001, 0.003, 5000))
    y = np.sin(3 * t) + 0.1 * rng.standard_normal(t.size)
    ti = np.sort(rng.uniform(t[0] - 0.5, t[-1] + 0.5, 40))
    for n in (1, 2, 500):
        P = M.time_normalized(t, y, ti, n)
        Q = _time_normalized_per_cycle(t, y, ti, n)
        assert P.shape == Q.shape and P.shape[0] > 30
        np.testing.assert_allclose(P, Q, rtol=0, atol=1e-12)
    assert M.time_normalized(t, y, ti[:1]).shape == (0, 500)
    with pytest.raises(ProblemError, match="n"):
        M.time_normalized(t, y, ti, 0)
    with pytest.raises(ProblemError, match="signal"):
        M.time_normalized(t, y[:-1], ti)


def _per_cycle_definitions(t, r, v, ti, threshold=0.05):
    """RA and AP one cycle at a time, as written in the paper's terms."""
    edges = np.searchsorted(t, ti)
    ra, ap = [], []
    for k in range(edges.size - 1):
        a, b = edges[k], edges[k + 1]
        if b - a < 2:
            continue
        ra.append(r[a:b].max() - r[a:b].min())
        w = np.abs(v[a:b])
        dur = np.diff(np.r_[t[a:b], ti[k + 1]])
        ap.append(100.0 * dur[w > threshold * w.max()].sum() / dur.sum())
    return np.array(ra), np.array(ap)


def test_racket_amplitude_and_activity_period_are_the_per_cycle_definitions():
    # one reduceat over all cycles instead of a loop: RA (max and min are exact) equal, AP equal
    # up to the order of its sums (relative 1e-12 is ~1e4 ulps; a cycle has <= 2000 samples)
    import ocbounce

    tr = ocbounce.simulate(gravity="g5", impacts=60, seed=4)
    s, ti = tr.series, tr.impacts.time.to_numpy()
    t, r, v = s.time.to_numpy(), s.r.to_numpy(), s.r_dot.to_numpy()
    ra, ap = _per_cycle_definitions(t, r, v, ti)
    np.testing.assert_array_equal(M.racket_amplitude(t, r, ti), ra)
    np.testing.assert_allclose(M.activity_period(t, v, ti), ap, rtol=1e-12)
    # cycles with fewer than two samples and impacts outside the series are left out alike
    rng = np.random.default_rng(5)
    tt = np.sort(rng.uniform(0, 10, 300))
    rr, vv = rng.standard_normal(300), rng.standard_normal(300)
    tj = np.sort(np.r_[rng.uniform(-1, 11, 30), tt[10] + 1e-9, tt[10] + 2e-9])
    ra, ap = _per_cycle_definitions(tt, rr, vv, tj)
    assert 0 < ra.size < tj.size - 1
    np.testing.assert_array_equal(M.racket_amplitude(tt, rr, tj), ra)
    np.testing.assert_allclose(M.activity_period(tt, vv, tj), ap, rtol=1e-12)
    assert M.racket_amplitude(tt, rr, tj[:1]).shape == (0,)
    assert M.activity_period(tt, vv, [20.0, 21.0]).shape == (0,)


# --------------------------------------------------------------------------------------------
# The registry
# --------------------------------------------------------------------------------------------

DEFAULT_METRICS = ["mean_he_mm", "sd_he_mm", "mean_period_ms", "sd_period_ms", "vhe_gain",
                   "vhe_gain_eq13", "ac1", "ra_cm", "ap_pct"]


@pytest.fixture
def max_he_metric():
    """A metric registered for one test: the largest |HE| of the trial (mm)."""

    @M.register_metric("max_abs_he_mm", "mm", "largest |height error|")
    def _max_abs_he(d):
        return 1e3 * float(np.max(np.abs(d.height_errors)))

    yield "max_abs_he_mm"
    M.unregister_metric("max_abs_he_mm")


def test_the_default_registry_is_the_summary_table():
    from ocbounce.studies.reproduce import SUMMARY_COLUMNS, summary_columns

    assert M.metric_names() == DEFAULT_METRICS
    assert SUMMARY_COLUMNS == summary_columns() == ["gravity", *DEFAULT_METRICS]
    units = M.metric_units()
    assert units["sd_he_mm"] == "mm" and units["vhe_gain"] == "1/s" and units["ap_pct"] == "%"
    assert all(m.description for m in M.registered_metrics().values())


def test_a_registered_metric_appears_in_summarize_sweeps_and_the_summary_table(
        max_he_metric, tmp_path):
    import ocbounce
    from ocbounce.studies.reproduce import reproduce, summary_columns
    from ocbounce.studies.sweep import SweepSpec, sweep, to_xarray

    tr = ocbounce.simulate(gravity="g7", impacts=30, seed=2)
    m = tr.metrics()
    he = tr.impacts.height_error.to_numpy()[6:]
    assert m[max_he_metric] == pytest.approx(1e3 * np.abs(he).max(), rel=1e-15)
    assert summary_columns()[-1] == max_he_metric
    rep = reproduce(tmp_path / "r", gravity="g7", impacts=30, n_jobs=1, progress=False,
                    ablation=False, figures=False)
    assert rep.summary[max_he_metric].iloc[0] > 0
    report = (tmp_path / "r" / "report.md").read_text()
    assert max_he_metric in report and f"{max_he_metric} mm" in report
    spec = SweepSpec(parameters={"n_vel": [0.08]}, gravities=["g7"], impacts=30)
    df = sweep(spec, tmp_path / "s", n_jobs=1, progress=False)
    assert df[max_he_metric].iloc[0] > 0
    assert max_he_metric in (tmp_path / "s" / "runs.csv").read_text().splitlines()[0]
    ds = to_xarray(df)
    assert ds[max_he_metric].attrs["units"] == "mm"
    assert max_he_metric in (tmp_path / "s" / "report.md").read_text()


def test_register_metric_refuses_bad_entries(max_he_metric):
    with pytest.raises(ProblemError, match="already a registered metric"):
        M.register_metric(max_he_metric, "mm", "again")
    with pytest.raises(ProblemError, match="identifier"):
        M.register_metric("sd he", "mm", "x")
    with pytest.raises(ProblemError, match="unit"):
        M.register_metric("x_metric", 1, "x")
    with pytest.raises(ProblemError, match="not a registered metric"):
        M.unregister_metric("nope")


def test_summarize_on_a_trial_data_without_series():
    # the measures of the impact table alone (RA, AP need the series: NaN)
    import ocbounce

    tr = ocbounce.simulate(gravity="g7", impacts=30, seed=2, record_series=False)
    m = M.summarize(tr)
    assert np.isnan(m["ra_cm"]) and np.isnan(m["ap_pct"])
    d = tr.impacts.iloc[6:]
    assert m["sd_period_ms"] == pytest.approx(1e3 * np.diff(d.time).std(ddof=1), rel=1e-15)
    with pytest.raises(ProblemError, match="drop_first"):
        M.summarize(tr, drop_first=True)
