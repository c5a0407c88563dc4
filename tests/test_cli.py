"""The command line through click's CliRunner."""

import json

from click.testing import CliRunner

from ocbounce.cli import main


def test_solve_json_prints_one_object_with_the_documented_keys():
    res = CliRunner().invoke(main, ["solve", "--backend", "lqg", "--gravity", "9.81", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert {"backend", "status", "impact_time", "cost", "cost_terms"} <= set(out)
    assert out["backend"] == "lqg" and out["status"] == "optimal"
    assert 0.6 < out["impact_time"] < 0.8
    assert set(out["cost_terms"]) == {"terminal_position", "terminal_velocity", "rest",
                                      "energy"}


def test_solve_accepts_condition_names_params_and_options(tmp_path):
    csv = tmp_path / "traj.csv"
    res = CliRunner().invoke(main, ["solve", "-g", "g1", "-p", "signal_noise=0", "-o",
                                    "cost_discretization=exact", "--trajectory", str(csv)])
    assert res.exit_code == 0, res.output
    assert "impact time" in res.output and "ronsse2010 g1" in res.output
    assert csv.read_text().startswith("time,r,r_dot,f,u")


def test_bad_input_gives_a_clear_error_and_nonzero_exit():
    r = CliRunner().invoke(main, ["solve", "--gravity", "-1"])
    assert r.exit_code != 0 and "gravity" in r.output and "> 0" in r.output
    r = CliRunner().invoke(main, ["solve", "-o", "dtt=1"])
    assert r.exit_code != 0 and "unknown option" in r.output
    r = CliRunner().invoke(main, ["solve", "--backend", "nope"])
    assert r.exit_code != 0 and "no backend named 'nope'" in r.output
    r = CliRunner().invoke(main, ["solve", "-p", "restitution"])
    assert r.exit_code != 0 and "NAME=VALUE" in r.output


def test_help_and_backends():
    r = CliRunner().invoke(main, ["--help"])
    assert r.exit_code == 0 and "solve" in r.output
    r = CliRunner().invoke(main, ["solve", "--help"])
    assert r.exit_code == 0 and "--backend" in r.output and "--json" in r.output
    r = CliRunner().invoke(main, ["backends"])
    assert r.exit_code == 0 and "lqg" in r.output and "available" in r.output


def test_solve_with_the_collocation_backend():
    r = CliRunner().invoke(main, ["solve", "--backend", "collocation", "-g", "9.81"])
    assert r.exit_code != 0 and "ignore_noise" in r.output  # deterministic: refuses noise
    r = CliRunner().invoke(main, ["solve", "--backend", "collocation", "-g", "9.81", "--json",
                                  "-o", "ignore_noise=true", "-o",
                                  "impact_time_bounds=0.4,0.75"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.output)
    assert out["backend"] == "collocation" and out["status"] == "optimal"
    assert 0.6 < out["impact_time"] < 0.75
