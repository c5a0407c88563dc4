"""Files that prove their content: a saved solution, trial or sweep store loads as it was
written, or is refused with OutputError naming the file, the array or field, and the bypass;
never a raw numpy, zip, JSON or KeyError exception, never a silently different load."""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import time
import zipfile

import numpy as np
import pandas as pd
import pytest

import ocbounce
from formulations import muscle2005, point_mass, ronsse2010
from ocbounce import outputs as O
from ocbounce.errors import OutputError
from ocbounce.results.integrity import array_sha256
from ocbounce.results.solution import CycleSolution
from ocbounce.results.trial import Trial
from ocbounce.simulation.driver import simulate
from ocbounce.studies import sweep as S
from ocbounce.studies.sweep import SweepSpec, runs_of, sweep

FORMULATIONS = {"ronsse2010": ronsse2010, "point_mass": point_mass, "muscle2005": muscle2005}


@pytest.fixture(scope="module")
def solutions():
    """One lqg solution of each shipped plant: 3 (racket), 2 (point mass), 4 (muscle) states."""
    return {name: ocbounce.solve(f.build("g7", signal_noise=0.0), "lqg")
            for name, f in FORMULATIONS.items()}


@pytest.fixture(scope="module")
def trial():
    return simulate(gravity="g7", impacts=10, seed=2)


# --------------------------------------------------------------------------------------------
# helpers: read and rewrite the members of a saved .npz
# --------------------------------------------------------------------------------------------


def _members(path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as zf:
        return {i.filename: zf.read(i) for i in zf.infolist()}


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.asarray(a), allow_pickle=True)
    return buf.getvalue()


def _rezip(path, members: dict[str, bytes]) -> None:
    """Write ``members`` as a valid (uncompressed, right CRCs) ZIP archive."""
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)


def _arrays(path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _meta(path) -> dict:
    return json.loads(_arrays(path)["meta"].tobytes())


def _forge(path, edit_meta=None, edit_arrays=None, rehash=True, edit_text=None) -> None:
    """Rewrite a saved solution with its metadata and arrays edited; ``rehash`` records the
    edited content's hashes, so that only the field checks stand between it and a load."""
    arrays = _arrays(path)
    meta = json.loads(arrays.pop("meta").tobytes())
    arrays.pop("meta_sha256")
    if edit_arrays:
        edit_arrays(arrays)
    if edit_meta:
        edit_meta(meta)
    if rehash:
        meta["sha256"] = {k[2:]: array_sha256(v) for k, v in arrays.items()}
    text = json.dumps(meta).encode()
    if edit_text:
        text = edit_text(text)
    arrays["meta"] = np.frombuffer(text, np.uint8)
    arrays["meta_sha256"] = np.frombuffer(hashlib.sha256(text).hexdigest().encode(), np.uint8)
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def _same(a, b) -> bool:
    """Equal field by field, arrays bit for bit (dtype and shape included)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype
                and a.shape == b.shape and a.tobytes() == b.tobytes())
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(map(_same, a, b))
    numbers = (int, float, np.integer, np.floating)
    if isinstance(a, numbers) and not isinstance(a, bool):  # np.float64 saves as float
        return isinstance(b, numbers) and not isinstance(b, bool) and \
            np.float64(a).tobytes() == np.float64(b).tobytes()
    return type(a) is type(b) and a == b


_FIELDS = ("backend", "status", "message", "impact_time", "cost", "time", "states", "inputs",
           "setup_time", "solve_time", "problem_name", "dt", "grid_only", "refined",
           "grid_impact_time", "target", "landscape", "on_bound", "impact_time_range",
           "iterations", "nodes", "residuals", "state_names", "input_names")


def _identical(back: CycleSolution, sol: CycleSolution) -> bool:
    if not all(_same(getattr(back, f), getattr(sol, f)) for f in _FIELDS):
        return False
    fields = (dict(back.cost_terms), dict(sol.cost_terms), dict(back.extras), dict(sol.extras),
              dict(back.signal_units), dict(sol.signal_units))
    if not all(_same(fields[i], fields[i + 1]) for i in (0, 2, 4)):
        return False
    a, b = back.interpolant, sol.interpolant
    return (a is None) == (b is None) and (a is None or (
        a.kind == b.kind and _same(a.data(), b.data())))


def _saved(sol, tmp_path, name="sol"):
    return sol.save(tmp_path / name)


# --------------------------------------------------------------------------------------------
# round trips
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(FORMULATIONS))
def test_a_saved_solution_loads_bit_identical(solutions, name, tmp_path):
    sol = solutions[name]
    path = _saved(sol, tmp_path)
    back = CycleSolution.load(path)
    assert back.states.shape[0] == {"ronsse2010": 3, "point_mass": 2, "muscle2005": 4}[name]
    assert _identical(back, sol)
    t = np.linspace(0.0, sol.impact_time, 23)
    assert np.array_equal(back.sample(t)[0], sol.sample(t)[0])
    again = back.save(tmp_path / "again")  # saved again: the same content, hash for hash
    assert _meta(again)["sha256"] == _meta(path)["sha256"]
    assert _arrays(again)["meta_sha256"].tobytes() == _arrays(path)["meta_sha256"].tobytes()


def test_a_saved_trial_loads_bit_identical(trial, tmp_path):
    back = Trial.load(trial.save(tmp_path / "t"))
    pd.testing.assert_frame_equal(back.impacts, trial.impacts, check_exact=True)
    pd.testing.assert_frame_equal(back.series, trial.series, check_exact=True)
    assert (back.gravity, back.seed, back.status, back.steps) == (
        trial.gravity, trial.seed, trial.status, trial.steps)


# --------------------------------------------------------------------------------------------
# a tampered solution file
# --------------------------------------------------------------------------------------------


def test_an_empty_or_truncated_file_is_refused(solutions, tmp_path):
    path = _saved(solutions["ronsse2010"], tmp_path)
    data = path.read_bytes()
    path.write_bytes(b"")
    with pytest.raises(OutputError, match="empty"):
        CycleSolution.load(path)
    for cut in (len(data) // 2, len(data) - 30, 10):
        path.write_bytes(data[:cut])
        with pytest.raises(OutputError, match="not a readable saved CycleSolution"):
            CycleSolution.load(path)
        with pytest.raises(OutputError):
            CycleSolution.load(path, verify=False)


def test_an_edited_array_is_refused_naming_it_and_the_bypass(solutions, tmp_path):
    sol = solutions["ronsse2010"]
    path = _saved(sol, tmp_path)

    def nudge(arrays):
        arrays["a/states"] = arrays["a/states"].copy()
        arrays["a/states"][0, 5] += 1e-9

    _forge(path, edit_arrays=nudge, rehash=False)
    with pytest.raises(OutputError, match=r"array 'states' changed since it was written.*"
                                          r"verify=False"):
        CycleSolution.load(path)
    back = CycleSolution.load(path, verify=False)  # the user's choice: read as it is
    assert back.states[0, 5] == sol.states[0, 5] + 1e-9


def test_edited_metadata_and_a_removed_or_added_array_are_refused(solutions, tmp_path):
    path = _saved(solutions["ronsse2010"], tmp_path)
    good = _members(path)
    meta = json.loads(np.load(io.BytesIO(good["meta.npy"])).tobytes())
    meta["cost"] = meta["cost"] * 0.5
    _rezip(path, {**good, "meta.npy": _npy(np.frombuffer(json.dumps(meta).encode(), np.uint8))})
    with pytest.raises(OutputError, match="metadata changed since it was written"):
        CycleSolution.load(path)
    _rezip(path, {k: v for k, v in good.items() if k != "a/landscape.1.npy"})
    with pytest.raises(OutputError, match="array 'landscape.1' is missing"):
        CycleSolution.load(path)
    _rezip(path, {**good, "a/planted.npy": _npy(np.zeros(3))})
    with pytest.raises(OutputError, match="'planted' is not listed"):
        CycleSolution.load(path)


def test_a_file_without_hashes_needs_verify_false(solutions, tmp_path):
    sol = solutions["ronsse2010"]
    path = _saved(sol, tmp_path)
    members = _members(path)
    del members["meta_sha256.npy"]
    meta = json.loads(np.load(io.BytesIO(members["meta.npy"])).tobytes())
    del meta["sha256"]  # the layout of the files written before the hashes
    members["meta.npy"] = _npy(np.frombuffer(json.dumps(meta).encode(), np.uint8))
    _rezip(path, members)
    with pytest.raises(OutputError, match="records no content hashes.*older version.*"
                                          "verify=False"):
        CycleSolution.load(path)
    assert _identical(CycleSolution.load(path, verify=False), sol)


def test_object_arrays_and_pickles_are_never_loaded(solutions, tmp_path):
    path = _saved(solutions["ronsse2010"], tmp_path)
    good = _members(path)
    _rezip(path, {**good, "a/states.npy": _npy(np.array([{"x": 1}, None], dtype=object))})
    for verify in (True, False):
        with pytest.raises(OutputError, match="'a/states' has dtype object") as e:
            CycleSolution.load(path, verify=verify)
        assert "allow_pickle" not in str(e.value)
    pickled = tmp_path / "pickled.npz"
    pickled.write_bytes(pickle.dumps({"states": np.zeros(3)}))
    with pytest.raises(OutputError, match="not a readable saved CycleSolution") as e:
        CycleSolution.load(pickled)
    assert "allow_pickle" not in str(e.value)
    npy = tmp_path / "plain.npz"
    np.save(npy, np.zeros(3))
    (tmp_path / "plain.npz.npy").rename(npy)
    with pytest.raises(OutputError, match="not a readable saved CycleSolution"):
        CycleSolution.load(npy)


def test_deeply_nested_json_is_refused(solutions, tmp_path):
    path = _saved(solutions["ronsse2010"], tmp_path)
    deep = ("[" * 200_000 + "]" * 200_000).encode()
    _rezip(path, {**_members(path), "meta.npy": _npy(np.frombuffer(deep, np.uint8))})
    for verify in (True, False):
        with pytest.raises(OutputError, match="nested too deeply"):
            CycleSolution.load(path, verify=verify)
    # deep inside a field of a file whose hashes match
    path = _saved(solutions["ronsse2010"], tmp_path, "b")
    deep = ('{"__seq__": [' * 5000 + "1.0" + "]}" * 5000).encode()
    _forge(path, edit_meta=lambda m: m.__setitem__("extras", "DEEP"),
           edit_text=lambda t: t.replace(b'"DEEP"', deep))
    with pytest.raises(OutputError, match="nested too deeply"):
        CycleSolution.load(path)


@pytest.mark.parametrize("field, value, says", [
    ("status", "BOGUS", r"status='BOGUS' must be one of OPTIMAL"),
    ("impact_time", "abc", r"impact_time='abc' must be a real number"),
    ("cost", {"__float__": "nan"}, r"cost=nan must be finite for a OPTIMAL solution"),
    ("impact_time", {"__float__": "inf"}, r"impact_time=inf must be finite"),
    ("grid_only", 1, r"grid_only=1 must be true or false"),
    ("state_names", {"__seq__": ["r"], "tuple": True}, r"state_names=\('r',\) must be 3 names"),
    ("dt", -1.0, r"dt=-1.0 must be a positive number"),
    ("time", {"__array__": "nope"}, r"metadata cannot be decoded \(KeyError"),
    ("landscape", {"__seq__": [{"__array__": "time"}], "tuple": True}, "landscape"),
    ("residuals", {"dynamics": 0.0}, r"metadata cannot be decoded \(KeyError"),
])
def test_a_field_a_solution_cannot_have_is_refused(solutions, tmp_path, field, value, says):
    path = _saved(solutions["ronsse2010"], tmp_path)
    _forge(path, edit_meta=lambda m: m.__setitem__(field, value))  # hashes made to match
    for verify in (True, False):
        with pytest.raises(OutputError, match=says):
            CycleSolution.load(path, verify=verify)


@pytest.mark.parametrize("key, edit, says", [
    ("states", lambda a: a[:, :-1], r"states=.*must have one column per time node \(355\)"),
    ("inputs", lambda a: a[:, :-2], r"inputs=.*must have one column per step \(354\)"),
    ("states", lambda a: a[0], r"states=.*must be a 2-D real array"),
    ("states", lambda a: a.astype(complex), r"states=.*must be a 2-D real array"),
    ("time", lambda a: a[::-1].copy(), r"time=.*must increase strictly"),
    ("states", lambda a: np.where(np.arange(a.shape[1]) == 3, np.nan, a),
     r"states=.*must be finite for a OPTIMAL solution"),
    ("extras.__interpolant__.phase", lambda a: a + 7, "interpolant cannot be rebuilt"),
])
def test_arrays_of_the_wrong_shape_dtype_or_values_are_refused(solutions, tmp_path, key,
                                                               edit, says):
    path = _saved(solutions["ronsse2010"], tmp_path)
    _forge(path, edit_arrays=lambda arrays: arrays.__setitem__(
        f"a/{key}", np.ascontiguousarray(edit(arrays[f"a/{key}"]))))
    with pytest.raises(OutputError, match=says):
        CycleSolution.load(path)


def test_a_failed_solution_round_trips_with_its_nan_numbers(solutions, tmp_path):
    sol = solutions["ronsse2010"]
    failed = CycleSolution.failure("lqg", sol.problem, ocbounce.Status.FAILED, "broke down")
    back = CycleSolution.load(failed.save(tmp_path / "failed"))
    assert _identical(back, failed) and np.isnan(back.cost) and back.time.size == 0


# --------------------------------------------------------------------------------------------
# a tampered trial folder
# --------------------------------------------------------------------------------------------


def _edit_row(d):
    p = d / "impacts.csv"
    lines = p.read_text().splitlines(keepends=True)
    cells = lines[3].split(",")
    cells[2] = repr(float(cells[2]) + 0.001)
    lines[3] = ",".join(cells)
    p.write_text("".join(lines))


def test_an_edited_impact_row_is_refused_with_and_without_the_manifest(trial, tmp_path):
    d = trial.save(tmp_path / "t")
    _edit_row(d)
    with pytest.raises(OutputError, match=r"impacts.csv changed since it was written.*"
                                          "verify=False"):
        Trial.load(d)
    (d / "manifest.json").unlink()  # the checksum deleted with it: still refused
    with pytest.raises(OutputError, match=r"manifest.json is missing or unreadable.*"
                                          "verify=False"):
        Trial.load(d)
    back = Trial.load(d, verify=False)
    assert back.impacts.iloc[2, 2] != trial.impacts.iloc[2, 2]


@pytest.mark.parametrize("manifest", [b"{not json", b"", "[" * 100_000 + "]" * 100_000,
                                      json.dumps({"format": "ocbounce-manifest/1",
                                                  "files": {"../x": {}}}),
                                      json.dumps({"format": "ocbounce-manifest/1",
                                                  "files": {"impacts.csv": 3}})])
def test_a_corrupt_manifest_is_refused(trial, tmp_path, manifest):
    d = trial.save(tmp_path / "t")
    data = manifest.encode() if isinstance(manifest, str) else manifest
    (d / "manifest.json").write_bytes(data)
    with pytest.raises(OutputError, match="manifest.json is missing or unreadable"):
        Trial.load(d)
    Trial.load(d, verify=False)  # the files themselves are intact


def test_a_manifest_that_does_not_list_the_trial_is_refused(trial, tmp_path):
    d = trial.save(tmp_path / "t")
    doc = json.loads((d / "manifest.json").read_text())
    del doc["files"]["trial.json"]
    (d / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(OutputError, match="trial.json is not listed"):
        Trial.load(d)


@pytest.mark.parametrize("name, data, says", [
    ("trial.json", b"[" * 100_000, "nested too deeply"),
    ("trial.json", b'{"gravity": "abc"}', "gravity='abc' is not a int or float"),
    ("trial.json", b"\xff\xfe", "not valid JSON"),
    ("impacts.csv", b"impact,time\n0,abc\n", "column 'time' is missing or not numeric"),
    ("impacts.csv", b"", "impacts.csv is damaged"),
    ("impacts.csv", b'"\n', "impacts.csv is damaged"),
    ("series.npz", b"", "empty"),
    ("series.npz", b"PK\x03\x04garbage", "not a readable trial's series file"),
])
def test_damaged_trial_files_are_library_errors_even_unverified(trial, tmp_path, name, data,
                                                                says):
    d = trial.save(tmp_path / "t")
    (d / name).write_bytes(data)
    with pytest.raises(OutputError, match=f"{name} changed since it was written"):
        Trial.load(d)
    with pytest.raises(OutputError, match=says):
        Trial.load(d, verify=False)


def test_series_of_different_lengths_or_objects_are_refused(trial, tmp_path):
    d = trial.save(tmp_path / "t")
    np.savez(d / "series.npz", time=np.zeros(3), r=np.zeros(4))
    with pytest.raises(OutputError, match="1-D numeric arrays of one length"):
        Trial.load(d, verify=False)
    _rezip(d / "series.npz", {"time.npy": _npy(np.array([None, 1], dtype=object))})
    with pytest.raises(OutputError, match="dtype object"):
        Trial.load(d, verify=False)


# --------------------------------------------------------------------------------------------
# the sweep store
# --------------------------------------------------------------------------------------------

FAST = dict(parameters={"n_vel": [0.04, 0.08, 0.12]}, gravities=["g7"], replicates=1,
            impacts=20)


class StandIn:
    """Replaces the sweep's ``_execute``: a completed row whose measures identify the run."""

    def __init__(self):
        self.calls: list[str] = []

    def __call__(self, spec_data, run):
        self.calls.append(run["run_id"])
        k = run["spawn_key"][0]
        return S._row(run, "completed", "", 0.01,
                      {m: 10.0 * k + i for i, m in enumerate(S.METRICS)})


@pytest.fixture
def stand_in(monkeypatch):
    def install():
        s = StandIn()
        monkeypatch.setattr(S, "_execute", s)
        return s
    return install


def _sweep(out, **kw):
    return sweep(SweepSpec(**FAST), out, n_jobs=1, progress=False, report=False, **kw)


def test_an_edited_run_file_is_never_carried_nor_reblessed(tmp_path, stand_in):
    stand_in()
    first = _sweep(tmp_path)
    victim = runs_of(SweepSpec(**FAST))[1]["run_id"]
    p = tmp_path / "runs" / f"{victim}.json"
    doc = json.loads(p.read_text())
    doc["row"]["sd_he_mm"] = 999.0  # an edit that keeps the file valid JSON of this spec
    p.write_text(json.dumps(doc))
    again = stand_in()
    with pytest.warns(O.OutputWarning, match=r"SHA-256 mismatch"):
        df = _sweep(tmp_path)
    assert again.calls == [victim]  # recomputed, not carried
    assert 999.0 not in df.sd_he_mm.to_list() and 999.0 not in pd.read_csv(
        tmp_path / "runs.csv").sd_he_mm.to_list()
    pd.testing.assert_frame_equal(df, first)
    assert O.verify_manifest(tmp_path) == []


def test_a_run_file_of_the_old_format_is_redone(tmp_path, stand_in):
    stand_in()
    _sweep(tmp_path)
    victim = runs_of(SweepSpec(**FAST))[0]["run_id"]
    p = tmp_path / "runs" / f"{victim}.json"
    doc = json.loads(p.read_text())
    doc["format"] = "ocbounce-sweep-run/1"
    del doc["sha256"]
    p.write_text(json.dumps(doc))
    again = stand_in()
    with pytest.warns(O.OutputWarning, match="format 1.*manifest does not prove"):
        _sweep(tmp_path)
    assert again.calls == [victim]


def test_a_finished_store_of_format_1_is_carried_through_its_manifest(tmp_path, stand_in):
    import warnings

    stand_in()
    first = _sweep(tmp_path)
    for p in (tmp_path / "runs").glob("*.json"):  # the files as format 1 wrote them
        doc = json.loads(p.read_text())
        doc["format"] = "ocbounce-sweep-run/1"
        del doc["sha256"]
        O.write_json(p, doc)
    m = json.loads((tmp_path / "manifest.json").read_text())
    O.write_manifest(tmp_path, m["kind"], m["spec"], seed=m["seed"])
    again = stand_in()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        df = _sweep(tmp_path)
    assert again.calls == [] and df.equals(first)


def test_a_symlinked_store_folder_is_refused(tmp_path, stand_in):
    stand_in()
    out, elsewhere = tmp_path / "out", tmp_path / "elsewhere"
    _sweep(out)
    runs = out / "runs"
    runs.rename(elsewhere)
    runs.symlink_to(elsewhere, target_is_directory=True)
    before = sorted(p.name for p in elsewhere.iterdir())
    calls = stand_in()
    with pytest.raises(OutputError, match=r"symbolic links \(runs\).*outside the folder"):
        _sweep(out)
    assert calls.calls == [] and sorted(p.name for p in elsewhere.iterdir()) == before
    fresh = tmp_path / "fresh"  # a link planted before the first run: refused as well
    fresh.mkdir()
    (fresh / "runs").symlink_to(tmp_path / "other", target_is_directory=True)
    (tmp_path / "other").mkdir()
    with pytest.raises(OutputError, match="symbolic links"):
        _sweep(fresh)
    assert list((tmp_path / "other").iterdir()) == []
    (out / "runs.csv").unlink()
    (out / "runs.csv").symlink_to(tmp_path / "victim.csv")
    with pytest.raises(OutputError, match=r"symbolic links \(runs, runs.csv\)"):
        _sweep(out)
    assert not (tmp_path / "victim.csv").exists()
    _sweep(out, overwrite=True)  # replaced whole: the links go with the old folder
    assert not (out / "runs").is_symlink() and sorted(
        p.name for p in elsewhere.iterdir()) == before


# --------------------------------------------------------------------------------------------
# stale partial folders of killed runs
# --------------------------------------------------------------------------------------------


def _partial(parent, name, suffix, age=3600.0):
    p = parent / f".{name}.partial-{suffix}"
    p.mkdir()
    (p / "impacts.csv").write_text("half")
    old = time.time() - age
    os.utime(p, (old, old))
    return p


def test_stale_partials_of_killed_runs_are_removed_on_the_next_run(tmp_path):
    fcntl = pytest.importorskip("fcntl")  # advisory locks: POSIX
    stale = _partial(tmp_path, "D", "abc_1234")
    young = _partial(tmp_path, "D", "young123", age=0.0)  # a run just starting
    other = _partial(tmp_path, "E", "abc_1234")  # another output's
    odd = _partial(tmp_path, "D", "toolongsuffix")  # not our naming
    kept = _partial(tmp_path, "D", "finished")  # a finished run kept by a refused commit
    (kept / "manifest.json").write_text("{}")
    live = _partial(tmp_path, "D", "live1234")  # a run in progress holds its lock
    fd = os.open(live, os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    try:
        folder = O.OutputFolder(tmp_path / "D", "test", {"a": 1})
        with folder.write() as stage:
            O.write_text(stage / "x.txt", "x")
    finally:
        os.close(fd)
    assert not stale.exists()
    assert all(p.exists() for p in (young, other, odd, kept, live))
    assert O.verify_manifest(tmp_path / "D") == []
    assert O.remove_stale_partials(tmp_path, "D") == [live]  # its run has ended


def test_a_killed_run_leaves_a_partial_that_the_next_run_removes(tmp_path):
    pytest.importorskip("fcntl")  # Windows keeps the partials (no advisory locks)
    import subprocess
    import sys

    d = tmp_path / "D"
    killed = ("import os, sys; from ocbounce.outputs import OutputFolder, write_text; "
              "cm = OutputFolder(sys.argv[1], 'test', {'a': 1}).write(); s = cm.__enter__(); "
              "write_text(s / 'x.txt', 'x'); os._exit(9)")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    r = subprocess.run([sys.executable, "-c", killed, str(d)], env=env, timeout=120)
    assert r.returncode == 9
    (left,) = tmp_path.glob(".D.partial-*")
    old = time.time() - 3600
    os.utime(left, (old, old))
    with O.OutputFolder(d, "test", {"a": 1}).write() as stage:
        O.write_text(stage / "x.txt", "y")
    assert not left.exists() and (d / "x.txt").read_text() == "y"
    assert [p.name for p in tmp_path.iterdir()] == ["D"]


# --------------------------------------------------------------------------------------------
# the solve command's trajectory file
# --------------------------------------------------------------------------------------------


def test_solve_refuses_an_existing_trajectory_and_writes_none_for_a_failed_solve(tmp_path):
    from click.testing import CliRunner

    from ocbounce.cli import main

    t = tmp_path / "traj.csv"
    t.write_text("mine")
    r = CliRunner().invoke(main, ["solve", "-g", "g7", "--trajectory", str(t)])
    assert r.exit_code != 0 and "exists; pass --overwrite" in r.output
    assert t.read_text() == "mine"
    failed = tmp_path / "failed.csv"
    r = CliRunner().invoke(main, ["solve", "-g", "g7", "-b", "collocation", "--deterministic",
                                  "-o", "max_iter=1", "--trajectory", str(failed)])
    assert r.exit_code != 0 and not failed.exists(), r.output
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


# --------------------------------------------------------------------------------------------
# fuzz: random damage to a saved solution
# --------------------------------------------------------------------------------------------

FUZZ_CASES = 200


def _damage(data: bytes, rng: np.random.Generator) -> bytes:
    b = bytearray(data)
    kind = rng.integers(3)
    if kind in (0, 2):  # flip 1..8 bytes
        for i in rng.integers(0, len(b), rng.integers(1, 9)):
            b[i] ^= int(rng.integers(1, 256))
    if kind in (1, 2):  # truncate
        b = b[:int(rng.integers(0, len(b)))]
    return bytes(b)


def _fuzz(path, sol, damage, verify, rng) -> dict[str, int]:
    counts = {"refused": 0, "identical": 0, "loaded_different": 0}
    good = path.read_bytes()
    for _ in range(FUZZ_CASES):
        path.write_bytes(damage(good, rng))
        try:
            back = CycleSolution.load(path, verify=verify)
        except OutputError:
            counts["refused"] += 1
            continue
        key = "identical" if _identical(back, sol) else "loaded_different"
        counts[key] += 1
    path.write_bytes(good)
    return counts


def test_fuzz_random_byte_damage_is_refused_or_loads_identical(solutions, tmp_path):
    sol = solutions["ronsse2010"]
    counts = _fuzz(_saved(sol, tmp_path), sol, _damage, True, np.random.default_rng(20100))
    print("byte flips / truncations:", counts)
    assert counts["loaded_different"] == 0
    assert sum(counts.values()) == FUZZ_CASES and counts["refused"] > FUZZ_CASES // 2


def _damage_members(rng: np.random.Generator):
    """Damage one member's bytes and re-zip with valid CRCs: the damage reaches numpy's
    header parser, the JSON parser and the field checks instead of stopping at the CRC."""
    def damage(data: bytes, _rng=rng) -> bytes:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            members = {i.filename: zf.read(i) for i in zf.infolist()}
        name = sorted(members)[int(rng.integers(len(members)))]
        members[name] = _damage(members[name], rng)
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as zf:
            for k, v in members.items():
                zf.writestr(k, v)
        return buf.getvalue()
    return damage


def test_fuzz_damaged_members_with_valid_crcs(solutions, tmp_path):
    sol = solutions["ronsse2010"]
    path = _saved(sol, tmp_path)
    rng = np.random.default_rng(2482)
    verified = _fuzz(path, sol, _damage_members(rng), True, rng)
    print("members damaged, verified:", verified)
    assert verified["loaded_different"] == 0 and verified["identical"] <= 1
    unverified = _fuzz(path, sol, _damage_members(rng), False, rng)  # no raw exception
    print("members damaged, verify=False:", unverified)
    assert sum(unverified.values()) == FUZZ_CASES


def _trial_same(back: Trial, tr: Trial) -> bool:
    return back.impacts.equals(tr.impacts) and back.series.equals(tr.series) and (
        back.gravity, back.seed, back.status, back.message, back.steps, back.options,
        dict(back.parameters)) == (tr.gravity, tr.seed, tr.status, tr.message, tr.steps,
                                   tr.options, dict(tr.parameters))


def test_fuzz_random_damage_to_a_trial_folder(trial, tmp_path):
    d = trial.save(tmp_path / "t")
    names = ["impacts.csv", "series.npz", "trial.json", "manifest.json"]
    good = {n: (d / n).read_bytes() for n in names}
    rng = np.random.default_rng(1993)
    counts = {v: {"refused": 0, "identical": 0, "loaded_different": 0} for v in (True, False)}
    for i in range(2 * FUZZ_CASES):
        verify = i % 2 == 0
        name = names[int(rng.integers(len(names)))]
        (d / name).write_bytes(_damage(good[name], rng))
        try:
            back = Trial.load(d, verify=verify)
        except OutputError:
            counts[verify]["refused"] += 1
        else:
            same = _trial_same(back, trial)
            counts[verify]["identical" if same else "loaded_different"] += 1
        (d / name).write_bytes(good[name])
    print("trial folder, verified:", counts[True], "verify=False:", counts[False])
    assert counts[True]["loaded_different"] == 0  # the manifest proves every file
    assert sum(counts[False].values()) == FUZZ_CASES  # never a raw exception


def test_a_header_that_lies_about_its_size_is_refused_before_reading(solutions, tmp_path):
    path = _saved(solutions["ronsse2010"], tmp_path)
    good = _members(path)
    for shape in ((10**12,), (2**62, 4), (-1,)):
        buf = io.BytesIO()
        np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False,
                                                   "shape": shape})
        _rezip(path, {**good, "a/time.npy": buf.getvalue() + b"\0" * 64})
        with pytest.raises(OutputError, match="not a readable saved CycleSolution"):
            CycleSolution.load(path, verify=False)
