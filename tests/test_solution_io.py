"""Saving, loading, xarray conversion and plots of a CycleSolution, for every backend."""

import json

import numpy as np
import pytest

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.errors import OutputError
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
    with pytest.raises(OutputError, match="not a saved CycleSolution"):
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


def test_a_file_written_before_the_signal_names_loads_with_the_racket_names(solutions,
                                                                           tmp_path):
    # files of format 1 written before the names were saved: the racket's names and units
    s = solutions["lqg"]
    path = s.save(tmp_path / "new")
    with np.load(path) as z:
        payload = {k: z[k] for k in z.files}
    meta = json.loads(bytes(payload["meta"]).decode())
    for f in ("state_names", "input_names", "signal_units", "sha256"):
        del meta[f]
    del payload["meta_sha256"]  # nor the content hashes
    payload["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    old = tmp_path / "old.npz"
    np.savez(old, **payload)
    with pytest.raises(OutputError, match="no content hashes.*verify=False"):
        CycleSolution.load(old)  # a file of an older version: its content is not proven
    back = CycleSolution.load(old, verify=False)
    assert back.state_names == ("r", "r_dot", "f") and back.input_names == ("u",)
    assert dict(back.signal_units) == {"r": "m", "r_dot": "m/s", "f": "N", "u": "N"}
    assert dict(back.signal_units) == s.problem.signal_units


def test_the_names_and_units_are_saved_with_the_solution(solutions, tmp_path):
    for s in solutions.values():
        assert s.state_names == s.problem.symbols.state_names
        back = CycleSolution.load(s.save(tmp_path / s.backend))
        assert (back.state_names, back.input_names) == (s.state_names, s.input_names)
        assert dict(back.signal_units) == dict(s.signal_units) == s.problem.signal_units
