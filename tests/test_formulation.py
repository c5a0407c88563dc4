"""Formulations as plug-ins: the protocol, the registry, and a formulation without reference
data reproduced end to end."""

import json
import types

import pandas as pd
import pytest

from formulations import ronsse2010 as R
from ocbounce.errors import ProblemError
from ocbounce.statement import formulation as F
from ocbounce.studies.reproduce import evaluate_targets, reproduce


def test_ronsse2010_implements_the_protocol():
    form = F.get_formulation("ronsse2010")
    assert isinstance(form, F.Formulation)
    assert form.name == "ronsse2010"
    assert dict(form.conditions) == dict(R.GRAVITY_CONDITIONS)
    assert form.reference == dict(R.HUMAN_DATA)
    assert set(form.fidelity_targets) == {"mean_period", "sd_he", "vhe", "ac1", "ap", "ra",
                                          "ablation_sd", "ablation_ac1"}
    assert form.parameter("n_vel") == (0.08, "m/s")
    assert form.gravity_value("g3") == 1.09
    p = form.build(gravity="g7")
    assert p["gravity"] == 9.81
    assert F.get_formulation(form) is form  # an object is taken as it is
    assert "ronsse2010" in F.available_formulations()


def test_an_unknown_formulation_is_refused_with_the_closest_name():
    with pytest.raises(ProblemError, match="did you mean 'ronsse2010'") as e:
        F.get_formulation("ronse2010")
    assert e.value.parameter == "formulation"
    for bad in ("..", "os", 3.0, None):
        with pytest.raises(ProblemError, match="formulation"):
            F.get_formulation(bad)


def test_select_conditions():
    form = F.get_formulation("ronsse2010")
    assert F.select_conditions(form, "all") == list(R.GRAVITY_CONDITIONS.items())
    assert F.select_conditions(form, "g1, 9.81, 3") == [("g1", 0.61), ("g7", 9.81),
                                                        ("g=3", 3.0)]
    for bad in ("g9", "-2", "nan"):
        with pytest.raises(ProblemError, match="gravity"):
            F.select_conditions(form, bad)


def test_the_ablation_target_is_the_steady_state_of_eq6():
    # the steady state of a drop d below the target apex: the ball leaves b = apex - d at
    # sqrt(2 g d), the racket meets it with the velocity of Eq 6 (formulations.steady_state)
    for g, drop in ((9.81, 0.6), (0.61, 0.45)):
        p = R.build(gravity=g)
        ss = R.steady_state(g, drop)
        b, v = F.ablation_target(p, p["target_apex"] - drop)
        assert b == pytest.approx(ss["ball_position"], abs=1e-15)
        assert v == pytest.approx(ss["racket_velocity"], rel=1e-12)
    assert F.ablation_target(p, p["target_apex"]) is None  # no steady state at the apex


def test_a_trial_moves_the_default_ball_state_only_when_it_must():
    p = F.trial_problem("ronsse2010", {"gravity": 9.81, "target_apex": 0.5})
    assert p.options["default_drop"] == pytest.approx(0.25)  # half-way to the ground
    with pytest.raises(ProblemError, match="default_drop"):
        F.trial_problem("ronsse2010", {"gravity": 9.81, "target_apex": 0.5,
                                       "default_drop": 0.6})


def _targets_case(sd_he_g1, ap_g1):
    conds = [("g1", 0.61), ("g7", 9.81)]
    summary = pd.DataFrame({"gravity": [0.61, 9.81], "sd_he_mm": [sd_he_g1, 40.0],
                            "vhe_gain": [-0.5, -1.0], "vhe_gain_eq13": [-0.5, -1.1],
                            "ac1": [0.05, -0.02], "ap_pct": [ap_g1, 95.0],
                            "ra_cm": [10.0, 20.0]})
    comparison = pd.DataFrame({"condition": ["g1", "g7"], "model_sd_he_mm": [sd_he_g1, 40.0],
                               "human_sd_he_mm": [141.0, 43.0]})
    ablation = pd.DataFrame({"sd_he_increase_pct": [20.0, 30.0], "ac1": [0.6, 0.7]})
    targets = {k: R.FIDELITY_TARGETS[k] for k in ("vhe", "ac1", "ap", "ra", "ablation_sd",
                                                  "ablation_ac1")}
    targets["sd_he"] = dict(R.FIDELITY_TARGETS["sd_he"], conditions=("g1", "g7"))
    return evaluate_targets(targets, conds, summary, comparison, ablation)


def test_declarative_targets_pass_and_fail_where_their_bounds_say():
    checks, skipped = _targets_case(sd_he_g1=150.0, ap_g1=50.0)
    assert not skipped
    assert all(ok for ok, _ in checks.values()), checks
    # |vhe / eq13 - 1| = 0.1/1.1 at g7 is the worst, 9.1 %
    assert checks["vhe"][1] == "max |rel diff| 9.1 % (g7)"
    assert checks["ra"][1] == "RA(g7)/RA(g1) = 2.00"
    assert checks["ap"][1] == "AP g7 95.0 %, g1 50.0 %"
    assert checks["ablation_sd"][1] == "SD HE +20 % to +30 %"
    # SD HE 200 mm at g1: |200/141 - 1| = 42 % > 25 %; AP 61 % at g1 > 60 %
    checks, _ = _targets_case(sd_he_g1=200.0, ap_g1=61.0)
    assert not checks["sd_he"][0] and not checks["ap"][0]
    assert checks["vhe"][0] and checks["ra"][0]


def test_targets_needing_what_was_not_run_are_skipped_with_a_note():
    conds = [("g7", 9.81)]
    summary = pd.DataFrame({"gravity": [9.81], "sd_he_mm": [40.0], "ac1": [0.0],
                            "ap_pct": [95.0], "ra_cm": [20.0]})
    checks, skipped = evaluate_targets(R.FIDELITY_TARGETS, conds, summary,
                                       pd.DataFrame({"condition": ["g7"]}), pd.DataFrame())
    assert set(checks) == {"ac1"}
    assert skipped["mean_period"].startswith("no reference data")
    assert skipped["ap"] == "needs the conditions g7, g1"
    assert skipped["ablation_sd"] == "no ablation was run"
    assert skipped["vhe"] == "the summary has no vhe_gain, vhe_gain_eq13"
    with pytest.raises(ProblemError, match="fidelity_targets.x.kind"):
        evaluate_targets({"x": {"kind": "nope"}}, conds, summary, pd.DataFrame(),
                         pd.DataFrame())


@pytest.fixture
def plain():
    """ronsse2010's model as a formulation without reference data or targets."""
    mod = types.ModuleType("plain")
    mod.build = R.build
    mod.PARAMETERS = R.PARAMETERS
    mod.GRAVITY_CONDITIONS = {"fast": 9.81, "slow": 1.57}
    form = F.register_formulation(mod, "plain")
    yield form
    F._REGISTRY.pop("plain", None)


@pytest.mark.slow
def test_a_formulation_without_reference_data_reproduces(plain, tmp_path):
    assert plain.reference is None and not plain.fidelity_targets
    rep = reproduce(tmp_path / "r", gravity="fast", impacts=40, n_jobs=1, progress=False,
                    ablation=False, formulation="plain")
    c = pd.read_csv(tmp_path / "r" / "comparison.csv")
    assert list(c.columns) == ["condition", "gravity", "model_mean_period_ms",
                               "model_sd_he_mm", "model_mean_he_mm", "model_sd_period_ms"]
    assert c.condition.tolist() == ["fast"]
    assert rep.checks == {} and rep.skipped == {}
    report = (tmp_path / "r" / "report.md").read_text()
    assert "no reference data" in report and "declares no fidelity targets" in report
    assert report.startswith("# Reproduction of the plain formulation")
    assert (tmp_path / "r" / "fig5_sd_he.png").is_file()


def test_reference_targets_are_skipped_with_a_note_without_reference_data(tmp_path):
    mod = types.ModuleType("plain_targets")
    mod.build = R.build
    mod.GRAVITY_CONDITIONS = {"g7": 9.81}
    mod.FIDELITY_TARGETS = {k: R.FIDELITY_TARGETS[k] for k in ("mean_period", "ac1")}
    F.register_formulation(mod, "plain_targets")
    try:
        rep = reproduce(tmp_path / "r", impacts=40, n_jobs=1, progress=False, ablation=False,
                        figures=False, formulation="plain_targets")
    finally:
        F._REGISTRY.pop("plain_targets", None)
    assert set(rep.checks) == {"ac1"}
    assert "no reference data" in rep.skipped["mean_period"]
    doc = json.loads((tmp_path / "r" / "checks.json").read_text())
    assert doc["mean_period"]["met"] is None and "skipped" in doc["mean_period"]
    assert "| skipped |" in (tmp_path / "r" / "report.md").read_text()


def test_register_refuses_what_is_not_a_formulation():
    with pytest.raises(ProblemError, match="build"):
        F.register_formulation(types.ModuleType("empty"))
    with pytest.raises(ProblemError, match="protocol"):
        F.register_formulation(object())


def test_cli_formulation_option(tmp_path):
    from click.testing import CliRunner

    from ocbounce.cli import main
    from ocbounce.exitcodes import ExitCode

    r = CliRunner().invoke(main, ["reproduce", "--formulation", "ronse2010", "--out",
                                  str(tmp_path / "o")])
    assert r.exit_code == ExitCode.INVALID_INPUT, r.output
    assert "invalid formulation='ronse2010'" in r.output
    assert "did you mean 'ronsse2010'" in r.output
    assert not (tmp_path / "o").exists()
