"""Bad input is refused by a library error that names the argument the user passed (and its
value), never a crash deep in a solver, a blame on an internal name, or a silent no-op."""

from __future__ import annotations

import math

import pytest
from click.testing import CliRunner

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.backends.osqp.options import OSQPOptions
from ocbounce.cli import main
from ocbounce.errors import ProblemError
from ocbounce.statement import constraints as C
from ocbounce.studies.reproduce import reproduce


@pytest.fixture(scope="module")
def det():
    return R.build(gravity="g7", signal_noise=0)


@pytest.mark.parametrize("kw, name", [
    (dict(signal_noise=1e300), "signal_noise"),  # its square overflowed in the discretization
    (dict(gravity=1e200), "gravity"),
    (dict(w_position=-1e150), "w_position"),
    (dict(target_apex=0.0), "target_apex"),  # was blamed on default_drop
    (dict(target_apex=-1.0), "target_apex"),
    (dict(sensory_noise={"velocity": -1}), "sensory_noise['velocity']"),  # was noise_sd[1]
    (dict(sensory_noise={"position": -1}), "sensory_noise"),  # the channel's own name
])
def test_build_names_the_parameter(kw, name):
    with pytest.raises(ProblemError) as e:
        R.build(**kw)
    assert e.value.parameter == name


def test_a_parameter_of_physical_size_is_accepted():
    assert R.build(w_position=1e30)["w_position"] == 1e30  # large, but squares stay finite


def test_an_impact_time_far_outside_the_flight_names_impact_time(det):
    for T in (1e300, -1.0, 5.0):
        with pytest.raises(ProblemError) as e:
            ocbounce.solve(det, "lqg", impact_time=T)
        assert e.value.parameter == "impact_time"  # was "t" (the flight overflowed first)


def test_constraints_that_constrain_nothing_are_refused(det):
    with pytest.raises(ProblemError, match="constrain nothing"):
        C.bound(det.symbols, "f", -math.inf, math.inf)
    with pytest.raises(ProblemError, match="leaves no time") as e:
        det.with_constraint(C.no_early_contact(det.symbols, end=5.0))  # T - 5 s < start
    assert "end" in e.value.parameter
    det.with_constraint(C.no_early_contact(det.symbols, end=0.02))  # a real window: accepted


@pytest.mark.parametrize("settings, reason", [({"rho": -1}, "rho must be positive"),
                                              ({"alpha": 5}, "alpha must be strictly"),
                                              ({"rho": math.nan}, "must be a finite number"),
                                              ({"sigma": math.inf}, "must be a finite number"),
                                              ({"rho": True}, "not a flag")])
def test_osqp_settings_go_through_osqps_own_validation(settings, reason):
    with pytest.raises(ProblemError, match=reason) as e:
        OSQPOptions(settings=settings)
    assert e.value.parameter == f"settings[{next(iter(settings))!r}]"
    OSQPOptions(settings={"rho": 0.2})  # a valid one passes


def test_a_collocation_step_too_small_names_step(det):
    with pytest.raises(ProblemError) as e:
        ocbounce.solve(det, "collocation", step=1e-6)
    assert e.value.parameter == "step"  # was impact_intervals


@pytest.mark.parametrize("kw, name", [
    (dict(perturbations={"x": 0.1}), "perturbations"),  # was ignored
    (dict(perturbations={99: 0.1}), "perturbations"),  # beyond the trial: was ignored
    (dict(perturbations={2.5: 0.1}), "perturbations"),
    (dict(open_loop_target=(0.1, 2.0)), "open_loop_target"),  # with feedback="full": ignored
    (dict(open_loop_target="ab", feedback="open_loop"), "open_loop_target"),
    (dict(seed=True), "seed"),
])
def test_simulate_refuses_what_it_would_ignore(kw, name):
    with pytest.raises(ProblemError) as e:
        ocbounce.simulate(R.build(gravity="g7"), impacts=5, progress=False, **kw)
    assert e.value.parameter == name


def test_simulate_accepts_whole_number_perturbation_keys():
    tr = ocbounce.simulate(R.build(gravity="g7"), impacts=5, seed=0, progress=False,
                           perturbations={2.0: 0.1}, record_series=False)
    assert tr.status == "completed"


@pytest.mark.parametrize("hook", [lambda k, b, v: "abc", lambda k, b, v: (b, math.nan),
                                  lambda k, b, v: None])
def test_an_on_impact_hook_must_return_two_numbers(hook):
    with pytest.raises(ProblemError) as e:
        ocbounce.simulate(R.build(gravity="g7"), impacts=5, seed=0, progress=False,
                          on_impact=hook, record_series=False)
    assert e.value.parameter == "on_impact"


def test_reproduce_refuses_too_few_impacts(tmp_path):
    with pytest.raises(ProblemError) as e:
        reproduce(tmp_path / "r", impacts=5, drop_first=6)  # was an all-NaN summary, exit 0
    assert e.value.parameter == "impacts"
    assert not (tmp_path / "r").exists()
    r = CliRunner().invoke(main, ["reproduce", "--impacts", "5", "--out", str(tmp_path / "c")])
    assert r.exit_code == 3 and "invalid impacts=5" in r.output


def test_a_parameter_with_its_own_option_is_refused_in_p():
    r = CliRunner().invoke(main, ["solve", "-p", "gravity=5"])
    assert r.exit_code == 2 and "use --gravity 5" in r.output  # was "multiple values"


def test_an_uncertified_t_star_is_not_optimal():
    # an extreme weight: osqp's search cannot certify its T* (cvxpy finds J = 1.4616 at
    # T = 0.748 s on the same grid); whatever it returns must not be marked OPTIMAL
    p = R.build(gravity="g7", signal_noise=0, w_position=1e30)
    sol = ocbounce.solve(p, "osqp")
    assert "not certified global" in sol.message  # the premise: the search could not certify
    assert sol.status == "inaccurate" and sol.success  # an answer, but not "the optimum"
