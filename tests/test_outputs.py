"""Safe outputs: atomic files, whole-run folders, manifests, the folder guard, checks first."""

import errno
import hashlib
import importlib.util
import json

import pandas as pd
import pytest
from click.testing import CliRunner

from ocbounce import outputs as O
from ocbounce.cli import main
from ocbounce.errors import OutputError, ProblemError
from ocbounce.results.trial import Trial
from ocbounce.simulation.driver import simulate


def _snapshot(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _no_leftovers(parent):
    """No temporary file or partial folder is left anywhere under ``parent``."""
    left = [p for p in parent.rglob(".*") if O._TMP_MARK in p.name or ".partial-" in p.name
            or ".old-" in p.name]
    assert left == []


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------


def test_an_atomic_write_replaces_the_file_only_when_complete(tmp_path):
    p = tmp_path / "fig.png"
    p.write_text("old")
    with pytest.raises(RuntimeError), O.atomic_path(p) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".png"  # the writer's format
        tmp.write_text("half")
        raise RuntimeError("the writer died")
    assert p.read_text() == "old"
    _no_leftovers(tmp_path)
    with O.atomic_path(p) as tmp:
        tmp.write_text("new")
    assert p.read_text() == "new"
    _no_leftovers(tmp_path)


def test_a_full_disk_leaves_the_previous_file_and_no_partial_one(tmp_path, monkeypatch):
    p = tmp_path / "summary.csv"
    O.write_text(p, "a,b\n1,2\n")
    df = pd.DataFrame({"a": [3], "b": [4]})

    def enospc(self, path, **kw):
        with open(path, "w") as f:
            f.write("a,")  # what a full disk leaves
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(pd.DataFrame, "to_csv", enospc)
    with pytest.raises(OutputError, match="No space left on device.*nothing was changed"):
        O.write_csv(p, df)
    assert p.read_text() == "a,b\n1,2\n"
    _no_leftovers(tmp_path)


def test_an_appended_line_arrives_whole(tmp_path):
    p = tmp_path / "log.csv"
    O.append_line(p, "a,b")
    O.append_line(p, "1,2\n")
    assert p.read_text() == "a,b\n1,2\n"


# --------------------------------------------------------------------------------------------
# Folders, manifests, the guard
# --------------------------------------------------------------------------------------------


def _run(dest, spec, files, **kw):
    folder = O.OutputFolder(dest, "demo", spec, seed=spec.get("seed"), **kw)
    with folder.write() as stage:
        for name, text in files.items():
            O.write_text(stage / name, text)
    return folder


def test_the_manifest_lists_every_file_with_its_sha256(tmp_path):
    d = tmp_path / "run"
    _run(d, {"seed": 3}, {"a.txt": "alpha", "b.csv": "x\n1\n"})
    doc = json.loads((d / "manifest.json").read_text())
    assert doc["kind"] == "demo" and doc["spec"] == {"seed": 3} and doc["seed"] == 3
    assert doc["versions"]["ocbounce"] and doc["versions"]["numpy"]
    for name in ("a.txt", "b.csv"):
        data = (d / name).read_bytes()
        assert doc["files"][name] == {"sha256": hashlib.sha256(data).hexdigest(),
                                      "bytes": len(data)}
    assert set(doc["files"]) == {"a.txt", "b.csv"}
    assert O.verify_manifest(d) == []
    (d / "a.txt").write_text("changed")
    (d / "extra").write_text("")
    assert O.verify_manifest(d) == ["a.txt changed since it was written (size or SHA-256)",
                                    "extra is not listed in manifest.json"]


def test_a_folder_with_another_runs_files_is_refused_and_overwrite_replaces_it_whole(
        tmp_path):
    d = tmp_path / "run"
    _run(d, {"seed": 0}, {"impacts.parquet": "seed 0", "trial.json": "{}"})
    before = _snapshot(d)
    with pytest.raises(OutputError) as e:  # before any work: at construction
        O.OutputFolder(d, "demo", {"seed": 1})
    assert str(d) in str(e.value) and "--overwrite" in str(e.value)
    assert "different seed" in str(e.value)
    assert _snapshot(d) == before
    with pytest.raises(OutputError, match="another command"):
        O.OutputFolder(d, "other", {"seed": 0})
    _run(d, {"seed": 1}, {"impacts.csv": "seed 1", "trial.json": "{}"}, overwrite=True)
    assert sorted(_snapshot(d)) == ["impacts.csv", "manifest.json", "trial.json"]
    _no_leftovers(tmp_path)


def test_the_same_run_again_replaces_the_folder_but_a_foreign_file_is_refused(tmp_path):
    d = tmp_path / "run"
    _run(d, {"seed": 0}, {"a.txt": "1", "b.txt": "2"})
    _run(d, {"seed": 0}, {"a.txt": "one"})  # the same spec: replaced whole
    assert sorted(_snapshot(d)) == ["a.txt", "manifest.json"]
    (d / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match=r"not this run's \(notes.txt\)"):
        O.OutputFolder(d, "demo", {"seed": 0})
    legacy = tmp_path / "legacy"  # written before manifests existed
    legacy.mkdir()
    (legacy / "summary.csv").write_text("x")
    with pytest.raises(OutputError, match="no ocbounce manifest lists"):
        O.OutputFolder(legacy, "demo", {})
    empty = tmp_path / "empty"
    empty.mkdir()
    _run(empty, {}, {"a.txt": "1"})  # an empty folder is fine
    assert (empty / "a.txt").is_file()


def test_a_run_that_fails_or_is_killed_while_writing_leaves_the_folder_as_it_was(tmp_path):
    d = tmp_path / "run"
    _run(d, {"seed": 0}, {"summary.csv": "old", "report.md": "old"})
    before = _snapshot(d)
    for exc in (OSError(errno.ENOSPC, "No space left on device"), KeyboardInterrupt()):
        folder = O.OutputFolder(d, "demo", {"seed": 0})
        with pytest.raises(OutputError if isinstance(exc, OSError) else KeyboardInterrupt):
            with folder.write() as stage:
                O.write_text(stage / "summary.csv", "new")
                raise exc
        assert _snapshot(d) == before
        _no_leftovers(tmp_path)


def test_a_folder_changed_during_the_run_is_not_overwritten_and_the_run_is_kept(tmp_path):
    d = tmp_path / "run"
    folder = O.OutputFolder(d, "demo", {})
    with pytest.raises(OutputError, match="finished run is kept in") as e:
        with folder.write() as stage:
            O.write_text(stage / "a.txt", "mine")
            d.mkdir()
            (d / "theirs.txt").write_text("theirs")  # another process wrote meanwhile
    kept = str(e.value).rsplit("kept in ", 1)[1]
    assert (tmp_path / kept.split("/")[-1] / "a.txt").read_text() == "mine"
    assert (d / "theirs.txt").read_text() == "theirs"


def test_an_unwritable_destination_is_refused_before_the_work(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(OutputError, match="is a file, not a folder"):
        O.OutputFolder(blocker / "sub", "demo", {})
    with pytest.raises(OutputError, match="is a file, not a folder"):
        O.OutputFolder(blocker, "demo", {})

    # a read-only folder (root ignores permission bits, so the probe is made to fail)
    def read_only(*a, **kw):
        raise PermissionError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(O.tempfile, "mkstemp", read_only)
    with pytest.raises(OutputError, match="Read-only file system"):
        O.OutputFolder(tmp_path / "out", "demo", {})
    assert not (tmp_path / "out").exists()


def test_the_current_directory_is_never_moved_or_replaced(tmp_path, monkeypatch):
    d = tmp_path / "here"
    d.mkdir()
    monkeypatch.chdir(d)
    inode = d.stat().st_ino
    _run(d, {}, {"a.txt": "1"})  # empty: written in place, file by file
    assert d.stat().st_ino == inode and sorted(_snapshot(d)) == ["a.txt", "manifest.json"]
    assert O.verify_manifest(d) == []
    for target in (d, tmp_path):  # not empty: refused, even the same run, even overwrite
        for kw in ({}, {"overwrite": True}):
            with pytest.raises(OutputError, match="current, home or root directory"):
                O.OutputFolder(target, "demo", {}, **kw)
    with pytest.raises(ProblemError, match="overwrite"):
        O.OutputFolder(tmp_path / "x", "demo", {}, overwrite="yes")
    assert (d / "a.txt").read_text() == "1" and d.stat().st_ino == inode


def test_a_missing_writer_dependency_is_refused_before_the_work(tmp_path, monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda n, *a: None if n == "pyarrow" else real(n, *a))
    with pytest.raises(OutputError, match="parquet tables need pyarrow"):
        O.OutputFolder(tmp_path / "o", "demo", {},
                       needs=[("pyarrow", "parquet tables", "pip install pyarrow")])


# --------------------------------------------------------------------------------------------
# The commands
# --------------------------------------------------------------------------------------------


def _simulate(args):
    return CliRunner().invoke(main, ["simulate", "-g", "g7", "-n", "20", *args])


def test_simulate_into_another_runs_folder_is_refused_and_overwrite_replaces_it(tmp_path):
    pytest.importorskip("pyarrow")
    d = tmp_path / "D"
    r = _simulate(["--seed", "0", "--out", str(d), "--table", "parquet"])
    assert r.exit_code == 0, r.output
    before = _snapshot(d)
    r = _simulate(["--seed", "1", "--out", str(d)])
    assert r.exit_code != 0 and f"output folder {d}" in r.output and "--overwrite" in r.output
    assert _snapshot(d) == before  # the seed-0 run, whole
    r = _simulate(["--seed", "1", "--out", str(d), "--overwrite"])
    assert r.exit_code == 0, r.output
    assert sorted(_snapshot(d)) == ["impacts.csv", "manifest.json", "metrics.json",
                                    "series.npz", "trial.json"]  # no seed-0 impacts.parquet
    back = Trial.load(d)
    assert back.seed == 1
    assert O.verify_manifest(d) == []
    assert json.loads((d / "manifest.json").read_text())["spec"]["seed"] == 1
    r = _simulate(["--seed", "1", "--out", str(d)])  # the same run again: replaced
    assert r.exit_code == 0, r.output


def test_simulate_checks_the_folder_and_pyarrow_before_simulating(tmp_path, monkeypatch):
    import ocbounce.simulation.driver

    def must_not_run(*a, **kw):
        raise AssertionError("the simulation ran")

    monkeypatch.setattr(ocbounce.simulation.driver, "simulate", must_not_run)
    blocker = tmp_path / "file"
    blocker.write_text("")
    r = _simulate(["--out", str(blocker / "D")])
    assert r.exit_code != 0 and "is a file, not a folder" in r.output
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda n, *a: None if n == "pyarrow" else real(n, *a))
    r = _simulate(["--out", str(tmp_path / "D"), "--table", "parquet"])
    assert r.exit_code != 0 and "need pyarrow" in r.output and "the simulation ran" not in \
        r.output
    assert not (tmp_path / "D").exists()


def test_trial_save_and_load_through_the_manifest(tmp_path):
    tr = simulate(gravity="g7", impacts=10, seed=2)
    d = tr.save(tmp_path / "t")
    assert O.verify_manifest(d) == [] and Trial.load(d).seed == 2
    with pytest.raises(OutputError, match="another trial run"):
        simulate(gravity="g7", impacts=10, seed=3).save(d)
    (d / "impacts.csv").write_text((d / "impacts.csv").read_text().replace("1", "2"))
    with pytest.raises(OutputError, match="impacts.csv changed since it was written"):
        Trial.load(d)
    legacy = tmp_path / "legacy"  # an old folder holding two tables: which one is ambiguous
    legacy.mkdir()
    for n in ("impacts.csv", "trial.json", "series.npz"):
        (legacy / n).write_bytes((d / n).read_bytes())
    (legacy / "impacts.parquet").write_bytes(b"old")
    with pytest.raises(OutputError, match="manifest.json is missing.*verify=False"):
        Trial.load(legacy)
    with pytest.raises(OutputError, match="mixes two runs"):
        Trial.load(legacy, verify=False)


def _reproduce(out, **kw):
    from ocbounce.studies.reproduce import reproduce

    return reproduce(out, gravity="g7", impacts=20, n_jobs=1, progress=False, figures=False,
                     **kw)


def test_reproduce_into_an_old_folder_is_refused_and_a_killed_run_leaves_it_whole(
        tmp_path, monkeypatch):
    import ocbounce.studies.reproduce as R

    d = tmp_path / "R"
    rep = _reproduce(d)
    assert (d / "ablation.csv").is_file() and rep.out == d and O.verify_manifest(d) == []
    before = _snapshot(d)
    calls = []
    real = R.run_condition
    monkeypatch.setattr(R, "run_condition", lambda *a, **k: calls.append(1) or real(*a, **k))
    with pytest.raises(OutputError, match="different ablation"):
        _reproduce(d, ablation=False)
    assert calls == [] and _snapshot(d) == before  # refused before any simulation

    def killed(*a, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(R, "_report", killed)  # killed after summary.csv was written
    with pytest.raises(KeyboardInterrupt):
        _reproduce(d)
    assert _snapshot(d) == before
    _no_leftovers(tmp_path)
    monkeypatch.undo()
    _reproduce(d, ablation=False, overwrite=True)
    assert not (d / "ablation.csv").exists()  # replaced whole, not mixed
    assert json.loads((d / "manifest.json").read_text())["spec"]["ablation"] is False


def test_compare_fit_and_solve_check_their_destination_first(tmp_path, monkeypatch):
    import ocbounce.studies.comparison
    import ocbounce.studies.sweep

    def must_not_run(*a, **kw):
        raise AssertionError("the work ran")

    d = tmp_path / "taken"
    d.mkdir()
    (d / "notes.txt").write_text("mine")
    monkeypatch.setattr(ocbounce.studies.comparison, "compare", must_not_run)
    monkeypatch.setattr(ocbounce.studies.sweep, "fit_noise", must_not_run)
    for args in (["compare", "-b", "lqg,osqp", "--out", str(d)], ["fit", "--out", str(d)]):
        r = CliRunner().invoke(main, args)
        assert r.exit_code != 0 and "notes.txt" in r.output and "--overwrite" in r.output
    blocker = tmp_path / "file"
    blocker.write_text("")
    r = CliRunner().invoke(main, ["solve", "--trajectory", str(blocker / "t.csv")])
    assert r.exit_code != 0 and "is a file, not a folder" in r.output
    assert (d / "notes.txt").read_text() == "mine"


def test_solve_trajectory_is_written_whole(tmp_path):
    t = tmp_path / "traj.csv"
    t.write_text("previous")
    r = CliRunner().invoke(main, ["solve", "-g", "g7", "--trajectory", str(t)])
    assert r.exit_code != 0 and "--overwrite" in r.output and t.read_text() == "previous"
    r = CliRunner().invoke(main, ["solve", "-g", "g7", "--trajectory", str(t), "--overwrite"])
    assert r.exit_code == 0, r.output
    assert t.read_text().startswith("time,r,r_dot,f,u")
    _no_leftovers(tmp_path)


@pytest.mark.slow
def test_compare_writes_one_whole_folder_with_a_manifest(tmp_path):
    d = tmp_path / "C"
    r = CliRunner().invoke(main, ["compare", "-g", "g6,g7", "-b", "lqg,osqp", "--out", str(d)])
    assert r.exit_code in (0, 1, 4, 5), r.output  # the verdict is compare's; the files are ours
    assert sorted(_snapshot(d)) == sorted(
        ["manifest.json", "report.md", "report.html"]
        + [f"report_{c}.{x}" for c in ("g6", "g7") for x in ("md", "html", "json", "png")])
    assert O.verify_manifest(d) == []
    r = CliRunner().invoke(main, ["compare", "-g", "g7", "-b", "lqg,osqp", "--out", str(d)])
    assert r.exit_code != 0 and "different gravity" in r.output
