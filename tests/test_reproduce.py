"""`ocbounce reproduce`: the full reproduction (7 gravities x 846 impacts) against the paper.

The fidelity targets are those the formulation declares (see
formulations.ronsse2010.FIDELITY_TARGETS); each is asserted separately.
"""

import json

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from formulations import ronsse2010 as R
from ocbounce.cli import main
from ocbounce.studies.reproduce import SUMMARY_COLUMNS, reproduce


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    out = tmp_path_factory.mktemp("repro")
    return reproduce(out, seed=2010, n_jobs=2, progress=False)


@pytest.mark.slow
def test_outputs_are_written(full):
    out = full.out
    for f in ("summary.csv", "comparison.csv", "ablation.csv", "report.md", "checks.json",
              "fig5_sd_he.png", "fig6_regression.png", "fig7_profiles.png",
              "fig8_kinematics.png", "fig9_gains.png", "fig10_sd_velocity.png",
              "table3_periods.png"):
        assert (out / f).is_file(), f
    s = pd.read_csv(out / "summary.csv")
    assert list(s.columns) == SUMMARY_COLUMNS and len(s) == 7
    np.testing.assert_allclose(s.gravity, list(R.GRAVITY_CONDITIONS.values()))
    report = (out / "report.md").read_text()
    assert "energy_cost | per_step" in report and "Fidelity checks" in report
    assert set(json.loads((out / "checks.json").read_text())) == set(full.checks)


@pytest.mark.xfail(strict=True, reason="known deviation: at g6 the model's mean period is "
                   "3.6 % above Table 3 (1106 vs 1067 ms); 0.5-2.2 % elsewhere")
def test_mean_period_within_3_percent_of_table3(full):
    assert full.checks["mean_period"][0], full.checks["mean_period"][1]


@pytest.mark.parametrize("target", ["sd_he", "vhe", "ac1", "ap", "ra", "ablation_ac1"])
def test_fidelity_target(full, target):
    ok, msg = full.checks[target]
    assert ok, msg


def test_the_ablation_raises_the_sd_of_he_by_about_30_percent(full):
    # The per-condition increase is a ratio of two SD estimates of heavy-tailed HE series
    # (840 impacts each); over four root seeds (2010, 1, 7, 42) its per-condition values
    # scattered with an SD of ~7 points, the minimum over the 7 conditions ranging 14.6-20.9 %
    # and the mean over conditions 23-31 % (the paper: "about 30 % higher"). The per-condition
    # band 15-45 % is reported by `reproduce` (checks["ablation_sd"]); here: the mean lies in
    # that band and the ablation is noisier at every condition.
    inc = full.ablation["sd_he_increase_pct"]
    assert 15 <= inc.mean() <= 45
    assert (inc > 0).all()
    assert (inc < 45).all()


def test_comparison_with_table3(full):
    c = full.comparison.set_index("condition")
    assert (c["period_rel_diff"].abs() < 0.05).all()
    # SD HE rises as gravity falls, as in Table 3
    assert np.all(np.diff(full.summary.sort_values("gravity").sd_he_mm) < 0)


@pytest.mark.slow
def test_cli_reproduce_small_run(tmp_path):
    r = CliRunner().invoke(main, ["reproduce", "--out", str(tmp_path), "--gravity", "g7",
                                  "--impacts", "60", "--jobs", "1", "--no-ablation",
                                  "--figure-format", "png,pdf"])
    assert r.exit_code == 0, r.output
    s = pd.read_csv(tmp_path / "summary.csv")
    assert len(s) == 1 and s.gravity[0] == 9.81
    assert not (tmp_path / "ablation.csv").exists()
    for stem in ("fig5_sd_he", "fig8_kinematics", "table3_periods"):
        assert (tmp_path / f"{stem}.png").is_file() and (tmp_path / f"{stem}.pdf").is_file()
    assert "fig5_sd_he.png" in (tmp_path / "report.md").read_text()
    # a format matplotlib would refuse is caught before any simulation runs
    bad = CliRunner().invoke(main, ["reproduce", "--out", str(tmp_path / "b"), "-g", "g7",
                                    "--figure-format", "tiff"])
    assert bad.exit_code != 0 and "figure formats" in bad.output
    for g in ("g9", "-2"):  # an unknown condition or a negative gravity, named
        bad = CliRunner().invoke(main, ["reproduce", "--out", str(tmp_path / "b"), "-g", g])
        assert bad.exit_code != 0 and f"gravity='{g}'" in bad.output


def test_cli_simulate(tmp_path):
    r = CliRunner().invoke(main, ["simulate", "-g", "g7", "-n", "40", "--seed", "3", "--json",
                                  "--out", str(tmp_path / "t")])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["status"] == "completed" and out["n_impacts"] == 34
    assert (tmp_path / "t" / "impacts.csv").is_file()
    assert (tmp_path / "t" / "metrics.json").is_file()
