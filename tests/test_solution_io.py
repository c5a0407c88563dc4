"""Saving, loading, xarray conversion and plots of a CycleSolution, for every backend."""

import numpy as np
import pytest

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.errors import OutputError, ProblemError
from ocbounce.results.solution import CycleSolution


@pytest.fixture(scope="module")
def solutions():
    p = R.build("g7", signal_noise=0.0)
    return {b: ocbounce.solve(p, b) for b in ("lqg", "osqp", "collocation")}


def _equal(a, b):
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and np.isnan(a):
        return np.isnan(b)
    return a == b


@pytest.mark.parametrize("backend", ["lqg", "osqp", "collocation"])
def test_save_and_load_round_trip_every_field(solutions, backend, tmp_path):
    s = solutions[backend]
    path = s.save(tmp_path / "sol")
    assert path.name == "sol.npz" and path.is_file()
    back = CycleSolution.load(path)
    for f in ("backend", "status", "message", "impact_time", "cost", "cost_terms", "time",
              "states", "inputs", "dt", "grid_only", "refined", "target", "landscape",
              "on_bound", "impact_time_range", "iterations", "nodes", "residuals"):
        assert _equal(getattr(back, f), getattr(s, f)), f
    assert _equal(dict(back.extras), dict(s.extras))
    # the loaded solution samples and checks itself like the original
    t = np.linspace(0, s.impact_time, 17)
    assert np.array_equal(back.sample(t)[0], s.sample(t)[0])
    assert back.check(s.problem).passed


def test_load_refuses_other_files_and_save_a_missing_folder(tmp_path, solutions):
    bad = tmp_path / "x.npz"
    np.savez(bad, a=np.zeros(3))
    with pytest.raises(ProblemError, match="not a saved CycleSolution"):
        CycleSolution.load(bad)
    with pytest.raises(OutputError, match="does not exist"):
        solutions["lqg"].save(tmp_path / "nope" / "sol.npz")
    assert not list(tmp_path.glob(".*"))  # no temporary file left behind


def test_to_xarray_has_units_and_the_landscape(solutions):
    ds = solutions["lqg"].to_xarray()
    assert ds["r"].attrs["units"] == "m" and ds["u"].attrs["units"] == "N"
    assert ds["time"].attrs["units"] == "s" and np.isnan(ds["u"].values[-1])
    assert ds.attrs["status"] == "OPTIMAL" and ds.attrs["impact_time_s"] > 0
    assert "landscape_cost" in ds and "gains" in ds and ds["gains"].shape[1] == 6


def test_plot_has_units_on_every_axis(solutions, tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    fig = solutions["collocation"].plot()
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert all("(" in lab and ")" in lab for lab in labels), labels
    out = solutions["osqp"].plot(tmp_path / "cycle.png")
    assert (tmp_path / "cycle.png").stat().st_size > 0 and out is not None
