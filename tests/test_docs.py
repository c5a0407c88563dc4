"""The documentation cannot rot: every example runs, and the site builds without a warning."""

import os
import runpy
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "docs" / "examples").glob("*.py"))


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_example_runs(path, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    from ocbounce.backends import base

    before = dict(base._REGISTRY)
    try:
        runpy.run_path(str(path), run_name="__main__")
    finally:  # an example may register a backend
        base._REGISTRY.clear()
        base._REGISTRY.update(before)


def test_examples_exist():
    assert len(EXAMPLES) >= 5


def test_docs_build_strict(tmp_path):
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d",
                        str(tmp_path / "site")], cwd=ROOT, capture_output=True, text=True,
                       env=env, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "WARNING" not in r.stderr, r.stderr
    api = (tmp_path / "site" / "api" / "index.html").read_text()
    assert "admissible_impact_times" in api  # the docstrings were rendered
