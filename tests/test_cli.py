"""The command line through click's CliRunner."""

import json
import math

from click.testing import CliRunner

from ocbounce.cli import main


def test_solve_json_prints_one_object_with_the_documented_keys():
    res = CliRunner().invoke(main, ["solve", "--backend", "lqg", "--gravity", "9.81", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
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
    out = json.loads(r.stdout)
    assert out["backend"] == "collocation" and out["status"] == "optimal"
    assert 0.6 < out["impact_time"] < 0.75


# --- one line per input error, one exit code per meaning -----------------------------------

import pytest  # noqa: E402

from ocbounce.cli import _parse_value  # noqa: E402
from ocbounce.errors import OutputError  # noqa: E402
from ocbounce.exitcodes import ExitCode  # noqa: E402


def _one_error_line(res, *words):
    lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    assert len(lines) == 1 and lines[0].startswith("Error: "), res.output
    for w in words:
        assert w in lines[0], res.output


@pytest.mark.parametrize("args,words", [
    (["compare", "--gravity", "g9"], ["gravity='g9'"]),
    (["solve", "-p", "restitution=abc"], ["restitution='abc'", "not a string"]),
    (["solve", "-p", "default_drop=-1"], ["default_drop=-1"]),
    (["solve", "-p", "restitution=True"], ["restitution='True'"]),  # not the word true
    (["solve", "-g", "abc"], ["gravity='abc'"]),
    (["solve", "-g", "nan"], ["gravity=nan"]),
    (["solve", "-b", "nope"], ["nope"]),
    (["solve", "-o", "dtt=1"], ["dtt"]),
    (["simulate", "-n", "3", "-p", "n_vel=abc"], ["n_vel='abc'"]),
    (["fit", "-g", "g9", "--out", "unused"], ["gravity='g9'"]),
])
def test_input_errors_print_one_line_and_exit_invalid_input(args, words):
    res = CliRunner().invoke(main, args)
    assert res.exit_code == ExitCode.INVALID_INPUT, res.output
    _one_error_line(res, *words)


def test_usage_errors_keep_click_code():
    res = CliRunner().invoke(main, ["solve", "--no-such-flag"])
    assert res.exit_code == ExitCode.USAGE
    res = CliRunner().invoke(main, ["simulate", "-n", "abc"])
    assert res.exit_code == ExitCode.USAGE and "impacts" in res.output


def test_a_sweep_config_that_is_not_a_sweep_is_named(tmp_path):
    cfg = tmp_path / "spec.toml"
    cfg.write_text('parameters = "n_vel"\nimpacts = 8\n')
    res = CliRunner().invoke(main, ["sweep", str(cfg), "--out", str(tmp_path / "o")])
    assert res.exit_code == ExitCode.INVALID_INPUT
    _one_error_line(res, "sweep config")


@pytest.mark.parametrize("exc,words", [
    (ImportError("No module named 'distributed'"), ["--scheduler", "dask"]),
    (OSError("Timed out trying to connect"), ["--scheduler", "cannot connect"]),
])
def test_a_scheduler_that_cannot_be_used_is_named(tmp_path, monkeypatch, exc, words):
    import ocbounce.studies.sweep

    def fail(*args, **kwargs):
        raise exc

    monkeypatch.setattr(ocbounce.studies.sweep, "sweep", fail)
    cfg = tmp_path / "spec.toml"
    cfg.write_text('impacts = 20\ngravities = ["g7"]\n[parameters]\nn_vel = [0.08]\n')
    res = CliRunner().invoke(main, ["sweep", str(cfg), "--out", str(tmp_path / "o"),
                                    "--scheduler", "tcp://127.0.0.1:1"])
    assert res.exit_code == ExitCode.INVALID_INPUT
    _one_error_line(res, *words)


def test_an_output_error_exits_output(tmp_path, monkeypatch):
    import ocbounce.simulation.driver

    def refuse(self, *args, **kwargs):
        raise OutputError(f"{tmp_path} holds another run's files; use --overwrite")

    monkeypatch.setattr(ocbounce.results.trial.Trial, "save", refuse)
    res = CliRunner().invoke(main, ["simulate", "-n", "3", "--out", str(tmp_path)])
    assert res.exit_code == ExitCode.OUTPUT
    assert res.output.strip().splitlines()[-1].startswith("Error: ")


def test_a_solve_that_runs_but_fails_exits_not_successful():
    zero = ["-p", "w_energy=0", "-p", "w_rest=0", "-p", "w_position=0", "-p", "w_velocity=0"]
    res = CliRunner().invoke(main, ["solve", "--json", *zero])
    assert res.exit_code == ExitCode.NOT_SUCCESSFUL, res.output
    assert json.loads(res.stdout)["success"] is False
    # simulate: the lqg controller refuses a statement whose input has no cost (its Riccati
    # recursion has no unique input), by name, before any impact: an invalid input
    res = CliRunner().invoke(main, ["simulate", "-n", "3", *zero])
    assert res.exit_code == ExitCode.INVALID_INPUT, res.output
    assert "Traceback" not in res.output and "w_energy" in res.output
    assert len(res.output.strip().splitlines()) == 1


def test_compare_with_one_backend_is_inconclusive():
    res = CliRunner().invoke(main, ["compare", "--backends", "lqg"])
    assert res.exit_code == ExitCode.INCONCLUSIVE, res.output


def test_values_are_parsed_without_coercion():
    assert _parse_value("true") is True and _parse_value("false") is False
    assert _parse_value("True") == "True" and _parse_value("1") == 1
    assert _parse_value("abc") == "abc"  # stays a string, for the library to refuse by name
    assert _parse_value("0.5") == 0.5 and _parse_value("0.4,0.75") == (0.4, 0.75)
    assert _parse_value("none") is None
    assert math.isnan(_parse_value("nan"))


def test_a_sweep_in_which_every_run_fails_exits_not_successful(tmp_path):
    cfg = tmp_path / "spec.toml"
    # n_vel = -1 is refused by every run (the runs report the error, the sweep goes on)
    cfg.write_text('impacts = 12\ngravities = ["g7"]\n[parameters]\nn_vel = [-1.0]\n')
    res = CliRunner().invoke(main, ["sweep", str(cfg), "--out", str(tmp_path / "o"), "-j", "1"])
    assert res.exit_code in (ExitCode.NOT_SUCCESSFUL, ExitCode.INVALID_INPUT), res.output
    assert "Traceback" not in res.output


# --- every backend from the command line; what the output says -------------------------------

from formulations import ronsse2010  # noqa: E402


@pytest.mark.parametrize("backend", ["lqg", "collocation", "osqp"])
def test_deterministic_solves_the_same_cycle_with_every_backend(backend):
    res = CliRunner().invoke(main, ["solve", "-b", backend, "-g", "g7", "--deterministic",
                                    "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["status"] == "optimal" and out["success"] is True
    assert out["signal_noise"] == 0.0 and out["deterministic"] is True
    # SI throughout: T* in s from the last impact, inside the admissible range of the ball's
    # flight (its bounds are in s too); gravity in m/s^2 with the condition named
    lo, hi = ronsse2010.build("g7", signal_noise=0).admissible_impact_times()
    assert lo <= out["impact_time"] <= hi
    assert out["gravity"] == ronsse2010.GRAVITY_CONDITIONS["g7"] and out["condition"] == "g7"
    assert out["problem"] == "ronsse2010 g7" and out["backend"] == backend
    assert out["setup_time"] >= 0 and out["solve_time"] > 0
    assert out["units"]["impact_time"] == "s" and out["units"]["gravity"] == "m/s^2"
    # the cost is the sum of its terms (to rounding: 1e-12 relative)
    assert math.isclose(sum(out["cost_terms"].values()), out["cost"], rel_tol=1e-12)


@pytest.mark.parametrize("backend", ["collocation", "osqp"])
def test_the_noise_refusal_names_the_switch_that_removes_it(backend):
    res = CliRunner().invoke(main, ["solve", "-b", backend])
    assert res.exit_code == ExitCode.INVALID_INPUT, res.output
    _one_error_line(res, "signal-dependent noise", "--deterministic")


def test_deterministic_and_a_nonzero_noise_contradict():
    res = CliRunner().invoke(main, ["solve", "--deterministic", "-p", "signal_noise=1.3"])
    assert res.exit_code == ExitCode.INVALID_INPUT, res.output
    _one_error_line(res, "signal_noise=1.3", "--deterministic")


def test_the_text_output_says_what_each_number_is():
    res = CliRunner().invoke(main, ["solve", "-g", "g4"])
    assert res.exit_code == 0, res.output
    text = res.stdout
    assert "1.57 m/s^2 (condition g4, Table 1)" in text
    assert "time from the last impact" in text
    problem = ronsse2010.build("g4")
    for term in problem.cost_terms:  # each term by name, with what it is
        line = next(ln for ln in text.splitlines() if ln.strip().startswith(term.name))
        assert term.description in line
    # the text's T* (ms, 3 decimals) is the JSON's (s)
    ms = float(next(ln for ln in text.splitlines() if ln.startswith("T*")).split()[1])
    js = json.loads(CliRunner().invoke(main, ["solve", "-g", "g4", "--json"]).stdout)
    assert abs(ms / 1e3 - js["impact_time"]) <= 0.5e-6
    res = CliRunner().invoke(main, ["solve", "-g", "2.0", "--deterministic"])
    assert "gravity      2 m/s^2\n" in res.stdout and "(deterministic)" in res.stdout


def test_verbose_logs_to_stderr_and_quiet_silences():
    res = CliRunner().invoke(main, ["-v", "solve", "--json"])
    assert res.exit_code == 0, res.output
    assert "INFO: solving ronsse2010 g7 with lqg" in res.stderr
    json.loads(res.stdout)  # the log stays off stdout
    res = CliRunner().invoke(main, ["-q", "solve"])
    assert res.exit_code == 0 and res.stderr == "", res.stderr
    res = CliRunner().invoke(main, ["solve"])
    assert "INFO" not in res.stderr
    res = CliRunner().invoke(main, ["-q", "-v", "solve"])
    assert res.exit_code == ExitCode.USAGE and "exclude" in res.output


@pytest.mark.slow
def test_compare_json_and_reports_name_the_gravity_and_show_the_figure(tmp_path):
    res = CliRunner().invoke(main, ["compare", "-g", "g7,g6", "-b", "lqg,osqp", "--json",
                                    "--out", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    for c in ("g7", "g6"):
        d = out[c]
        assert d["condition"] == c and d["gravity"] == ronsse2010.GRAVITY_CONDITIONS[c]
        assert d["deterministic"] is True and d["problem"] == f"ronsse2010 {c}"
        for row in d["backends"]:
            assert row["status"] == "optimal" and row["solve_s"] > 0
            assert 0 < row["impact_time_s"] < 4
        md = (tmp_path / "c" / f"report_{c}.md").read_text()
        assert f"![ronsse2010 {c}" in md and f"(report_{c}.png)" in md
        assert f"<img src='report_{c}.png'" in (tmp_path / "c" / f"report_{c}.html").read_text()
        assert (tmp_path / "c" / f"report_{c}.png").stat().st_size > 0
    index = (tmp_path / "c" / "report.md").read_text()
    assert "(report_g7.md)" in index and "![g6" in index


def test_compare_with_noise_lists_the_deterministic_backends_as_not_run():
    res = CliRunner().invoke(main, ["compare", "-b", "lqg,osqp", "--with-noise"])
    assert res.exit_code == ExitCode.INCONCLUSIVE, res.output
    assert "not run: osqp" in res.stdout and "--deterministic" in res.stdout


def test_json_says_deterministic_whenever_the_cycle_has_no_noise():
    for args, expected in [(["-p", "signal_noise=0"], True), ([], False)]:
        res = CliRunner().invoke(main, ["solve", "--json", *args])
        assert res.exit_code == 0, res.output
        assert json.loads(res.stdout)["deterministic"] is expected


def test_solve_reports_its_time_without_the_compilation_of_the_kernels():
    from types import SimpleNamespace

    from ocbounce.cli.solving import _timings

    sol = SimpleNamespace(setup_time=0.5, solve_time=2.0)
    # compiled during the solve: taken from the solve time
    assert _timings(sol, 1.5) == pytest.approx((0.5, 0.5))
    # more than the solve took: the rest from the set-up
    assert _timings(sol, 2.25) == pytest.approx((0.25, 0.0))
    assert _timings(sol, 0.0) == (0.5, 2.0)
    r = CliRunner().invoke(main, ["solve", "--gravity", "g7"])
    assert r.exit_code == 0, r.output
    line = [x for x in r.output.splitlines() if x.startswith("setup/solve")][0]
    assert line.endswith(" ms") or "compiling kernels once)" in line
