"""Plug-ins reach the workers: entry points, a study's ``plugins``, and the refusal of a
registration the workers would not make (never a NaN column in a run that says completed)."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from ocbounce import registry
from ocbounce.backends import base as B
from ocbounce.errors import ProblemError
from ocbounce.results import metrics as M
from ocbounce.statement import formulation as F
from ocbounce.studies.reproduce import reproduce
from ocbounce.studies.sweep import SweepSpec, sweep

EXAMPLES = Path(__file__).parents[1] / "docs" / "examples" / "plugins"
TINY = dict(parameters={"n_vel": [0.04, 0.12]}, gravities=["g7"], impacts=20)


def _forget(module: str, metrics=(), backends=(), formulations=()) -> None:
    """Undo a plug-in's registrations (the registries are per process)."""
    sys.modules.pop(module, None)
    for m in metrics:
        if m in M.registered_metrics():
            M.unregister_metric(m)
    for b in backends:
        B._REGISTRY.pop(b, None)
    for f in formulations:
        F._REGISTRY.pop(f, None)


@pytest.fixture
def plugin_metric():
    import plugin_metrics  # noqa: F401  (registers impacts_used)

    yield "plugin_metrics"
    _forget("plugin_metrics", metrics=["impacts_used"])


@pytest.mark.slow
def test_a_plugin_metric_gives_its_numbers_in_a_parallel_sweep(tmp_path, plugin_metric):
    spec = SweepSpec(**TINY, plugins=[plugin_metric])
    df = sweep(spec, tmp_path / "s", n_jobs=2, progress=False, report=False)
    assert (df.status == "completed").all(), df.message.tolist()
    # 20 impacts, the first 6 dropped: every run's measures use 14 impacts
    np.testing.assert_array_equal(df["impacts_used"].to_numpy(), [14.0, 14.0])
    assert np.isfinite(df["sd_he_mm"]).all()


def test_a_metric_the_workers_cannot_see_is_refused_by_name(tmp_path, plugin_metric):
    with pytest.raises(ProblemError, match="impacts_used.*plugin_metrics.*plugins") as e:
        sweep(SweepSpec(**TINY), tmp_path / "s", n_jobs=2, progress=False)
    assert e.value.parameter == "metric" and e.value.value == "impacts_used"
    assert not (tmp_path / "s").exists()  # before the first run
    # one job runs here, where the metric is known: nothing to refuse
    SweepSpec(**TINY)  # and the spec itself is fine


def test_a_registration_in_the_main_script_is_refused_before_the_first_run(tmp_path):
    script = ('from ocbounce.results.metrics import register_metric\n'
              '@register_metric("main_only", "1", "made in a script")\n'
              'def main_only(d):\n    return 1.0\n')
    exec(compile(script, "<script>", "exec"), {"__name__": "__main__"})
    try:
        with pytest.raises(ProblemError, match="main_only.*__main__ script") as e:
            sweep(SweepSpec(**TINY), tmp_path / "s", n_jobs=2, progress=False)
        assert "entry point" in str(e.value) and "plugins" in str(e.value)
    finally:
        M.unregister_metric("main_only")


def test_plugins_are_checked_and_a_missing_module_is_named(tmp_path):
    for bad in ("plugin_metrics", [1], ["not a module"]):
        with pytest.raises(ProblemError, match="plugins"):
            SweepSpec(**TINY, plugins=bad)
    with pytest.raises(ProblemError, match="no_such_plugin_xyz.*cannot be imported"):
        sweep(SweepSpec(**TINY, plugins=["no_such_plugin_xyz"]), tmp_path / "s", n_jobs=1)
    cfg = tmp_path / "s.toml"
    cfg.write_text('plugins = ["plugin_metrics"]\ngravities = ["g7"]\n[parameters]\n'
                   'n_vel = [0.04]\n')
    from ocbounce.studies.sweep import load_spec

    assert load_spec(cfg).plugins == ("plugin_metrics",)


# --------------------------------------------------------------------------------------------
# Entry points: a distribution on sys.path that declares a metric, a backend and formulations
# --------------------------------------------------------------------------------------------

ENTRY_POINTS = """\
[ocbounce.metrics]
ep_impacts = ep_demo:ep_impacts

[ocbounce.backends]
ep_lqg = ep_demo:EntryLQG
ep_gone = no_such_module_xyz:Backend

[ocbounce.formulations]
ep_paper = formulations.ronsse2010
ep_missing = no_such_module_xyz
"""

EP_MODULE = '''\
from ocbounce.backends.lqg import LQGBackend
from ocbounce.results.metrics import register_metric


@register_metric("ep_impacts", "1", "impacts the measures use (an entry point)")
def ep_impacts(d):
    return float(len(d.impacts))


class EntryLQG(LQGBackend):  # registered by the registry when asked for
    name = "ep_lqg"
'''


@pytest.fixture
def distribution(tmp_path, monkeypatch):
    site = tmp_path / "site"
    info = site / "ep_demo-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: ep-demo\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(ENTRY_POINTS)
    (site / "ep_demo.py").write_text(EP_MODULE)
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setenv("PYTHONPATH", str(site))  # for the workers' interpreters too
    registry.clear_cache()
    monkeypatch.setattr(M, "_ENTRY_POINTS_LOADED", False)
    yield site
    _forget("ep_demo", metrics=["ep_impacts"], backends=["ep_lqg"],
            formulations=["ep_paper"])
    registry.clear_cache()


def test_entry_points_are_loaded_on_lookup(distribution):
    assert "ep_demo" not in sys.modules
    assert {"ep_paper", "ep_missing", "ronsse2010"} <= set(F.available_formulations())
    assert "ep_lqg" in B.registered_backends()
    assert "ep_demo" not in sys.modules  # listing names loads nothing
    assert F.get_formulation("ep_paper").conditions["g7"] == pytest.approx(9.81)
    assert F.formulation_origin("ep_paper") == registry.ENTRY_POINT
    assert B.get_backend("ep_lqg").name == "ep_lqg"
    assert "ep_impacts" in M.metric_names()
    assert M.metric_origins()["ep_impacts"] == registry.ENTRY_POINT
    # an entry point whose module is missing is an error only when its name is asked for
    with pytest.raises(ProblemError, match="ep_missing.*no_such_module_xyz.*cannot be loaded"):
        F.get_formulation("ep_missing")
    # a backend's likewise: listed, not available, named when asked for
    assert "ep_gone" in B.registered_backends() and "ep_gone" not in B.available_backends()
    assert "ep_lqg" in B.available_backends()
    with pytest.raises(ProblemError, match="backend='ep_gone'.*cannot be loaded"):
        B.get_backend("ep_gone")


def test_the_built_in_formulations_are_entry_points():
    eps = registry.entry_points("formulation")
    assert eps["ronsse2010"].value == "formulations.ronsse2010"
    assert eps["muscle2005"].value == "formulations.muscle2005"
    assert "point_mass" in eps
    assert F.get_formulation("muscle2005").name == "muscle2005"


@pytest.mark.slow
def test_an_entry_point_metric_reaches_the_workers_of_a_parallel_sweep(tmp_path, distribution):
    spec = SweepSpec(**TINY)
    df = sweep(spec, tmp_path / "s", n_jobs=2, progress=False, report=False)
    assert (df.status == "completed").all(), df.message.tolist()
    np.testing.assert_array_equal(df["ep_impacts"].to_numpy(), [14.0, 14.0])


# --------------------------------------------------------------------------------------------
# The three extensions of docs/extending.md, one file each, in a parallel sweep
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_the_three_documented_extensions_work_in_a_parallel_sweep(tmp_path, monkeypatch):
    folder = tmp_path / "mine"
    folder.mkdir()
    for name in ("toy_backend.py", "two_state.py", "peak_he.py"):
        shutil.copy(EXAMPLES / name, folder / name)
    monkeypatch.syspath_prepend(str(folder))
    try:
        spec = SweepSpec(**TINY, formulation="two_state", controller="toy_lqg",
                         plugins=["toy_backend", "two_state", "peak_he"])
        df = sweep(spec, tmp_path / "s", n_jobs=2, progress=False, report=False)
        assert (df.status == "completed").all(), df.message.tolist()
        assert np.isfinite(df["peak_he_mm"]).all() and (df["peak_he_mm"] > 0).all()
        # the largest |HE| bounds the SD of HE
        assert (df["peak_he_mm"] >= df["sd_he_mm"]).all()
        # the same runs in this process give the same numbers (same seeds, same plug-ins)
        one = sweep(spec, tmp_path / "one", n_jobs=1, progress=False, report=False)
        np.testing.assert_array_equal(one["peak_he_mm"], df["peak_he_mm"])
    finally:
        for m in ("toy_backend", "two_state", "peak_he"):
            _forget(m, metrics=["peak_he_mm"], backends=["toy_lqg"], formulations=["two_state"])


def test_a_reproduction_takes_plugins(tmp_path, plugin_metric):
    rep = reproduce(tmp_path / "r", gravity="g7", impacts=20, n_jobs=1, progress=False,
                    figures=False, ablation=False, plugins=[plugin_metric])
    assert rep.summary["impacts_used"].tolist() == [14.0]


def test_the_command_line_takes_plugins(tmp_path):
    from click.testing import CliRunner

    from ocbounce.cli import main

    cfg = tmp_path / "s.toml"
    cfg.write_text('gravities = ["g7"]\nimpacts = 20\n[parameters]\nn_vel = [0.08]\n')
    try:
        r = CliRunner().invoke(main, ["sweep", str(cfg), "--out", str(tmp_path / "s"),
                                      "--jobs", "1", "--plugin", "plugin_metrics"])
        assert r.exit_code == 0, r.output
        runs = (tmp_path / "s" / "runs.csv").read_text().splitlines()
        header = runs[0].split(",")
        assert "impacts_used" in header
        assert runs[1].split(",")[header.index("impacts_used")] == "14.0"
        r = CliRunner().invoke(main, ["sweep", str(cfg), "--out", str(tmp_path / "t"),
                                      "--plugin", "no_such_plugin_xyz"])
        assert r.exit_code != 0 and "no_such_plugin_xyz" in r.output
        assert "Traceback" not in r.output
    finally:
        _forget("plugin_metrics", metrics=["impacts_used"])
