"""The symbolic cycle problem and the paper's formulation: content, extension, validation."""

import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formulations import ronsse2010 as R
from ocbounce.errors import ProblemError
from ocbounce.statement import ball
from ocbounce.statement.problem import (
    Constraint,
    CostTerm,
    admissible_range,
    bound,
    no_early_contact,
)


def test_default_problem_is_the_steady_state_cycle():
    p = R.build()
    ss = R.steady_state(9.81)
    assert p["ball_position"] == pytest.approx(0.2) and p["gravity"] == 9.81
    assert p["ball_velocity"] == pytest.approx(math.sqrt(2 * 9.81 * 0.6))
    np.testing.assert_allclose(p.initial_state, [0.2, ss["racket_velocity"], 0.0])
    assert [t.name for t in p.cost_terms] == ["terminal_position", "terminal_velocity", "rest",
                                              "energy"]
    # the defaults of the ambiguous readings are recorded
    assert p.options["energy_cost"] == "per_step" and p.options["rest_cost"] == "integral"


@pytest.mark.parametrize("cond", list(R.GRAVITY_CONDITIONS))
def test_weights_follow_table2_and_the_per_step_reading(cond):
    p = R.build(cond)
    g = R.GRAVITY_CONDITIONS[cond]
    w = {t.name: p.evaluate(t.weight_expr(p.symbols)) for t in p.cost_terms}
    assert w["rest"] == pytest.approx(0.012 * math.sqrt(g), rel=1e-14)
    assert w["energy"] == pytest.approx(2e-5 / 0.002, rel=1e-14)  # per 2-ms step
    p2 = R.build(cond, energy_cost="integral", rest_cost="per_step")
    w2 = {t.name: p2.evaluate(t.weight_expr(p2.symbols)) for t in p2.cost_terms}
    assert w2["energy"] == pytest.approx(2e-5) and w2["rest"] == pytest.approx(
        0.012 * math.sqrt(g) / 0.002)


def test_symbolic_target_is_eq1_and_eq6():
    p = R.build("g4")
    f = ca.Function("tgt", [p.symbols.T, p.symbols.p], [p.target])
    for T in np.linspace(*p.admissible_impact_times(), 7):
        b, bd = ball.flight(T, p["ball_position"], p["ball_velocity"], p["gravity"])
        rd = ball.desired_racket_velocity(b, bd, p["gravity"], 0.6, 0.8)
        np.testing.assert_allclose(np.array(f(T, p.p)).ravel(), [b, rd], rtol=1e-14)
        np.testing.assert_allclose(p.target_at(T), [b, rd], rtol=1e-14)


def test_plant_is_eqs_8_and_9_with_the_impact_phase():
    p = R.build()
    s = p.symbols
    x, u = np.array([0.1, 0.5, 0.2]), 0.3
    free = np.array(ca.Function("f", [s.x, s.u, s.p], [p.dynamics("free")])(x, u, p.p)).ravel()
    imp = np.array(ca.Function("f", [s.x, s.u, s.p], [p.dynamics("impact")])(x, u, p.p)).ravel()
    np.testing.assert_allclose(free, [0.5, (0.2 - 0.25 * 0.5) / 0.05, (0.3 - 0.2) / 0.05])
    np.testing.assert_allclose(imp, [0.5, (0.2 - 2.5 * 0.5) / 0.05, (0.3 - 0.2) / 0.05])


def test_admissible_range_is_the_descending_branch():
    p = R.build()
    lo, hi = p.admissible_impact_times()
    assert lo == pytest.approx(p["ball_velocity"] / 9.81)  # the apex
    b_hi, _ = p.ball_at(hi)
    assert b_hi == pytest.approx(p["lowest_impact_height"], abs=1e-12)
    # a dropped ball: the whole fall is admissible, from the end of the impact phase
    q = R.build(ball=(0.8, 0.0), racket=(0.04, 0.0, 0.0))
    assert q.admissible_impact_times()[0] == pytest.approx(0.03)
    # user bounds intersect it
    r = p.with_impact_time_bounds(0.5, 0.6)
    assert r.admissible_impact_times() == (0.5, 0.6)


def test_extending_the_cost_appending_a_term_and_replacing_a_weight():
    p = R.build()
    s = p.symbols
    rate = (s.u[0] - s.f) / s["time_constant"]
    q = p.with_cost_term(CostTerm("force_rate", "running", rate**2, "w_force_rate"),
                         w_force_rate=1e-4)
    assert q.term("force_rate").weight == "w_force_rate" and q["w_force_rate"] == 1e-4
    assert "force_rate" not in [t.name for t in p.cost_terms]  # immutable
    q2 = q.with_weight("rest", 0.5)
    assert q2.evaluate(q2.term("rest").weight_expr(q2.symbols)) == 0.5
    assert q2.without_cost_term("force_rate").cost_terms == q2.cost_terms[:-1]
    with pytest.raises(ProblemError, match="already exists"):
        q.with_cost_term(CostTerm("rest", "running", s.r**2))
    with pytest.raises(KeyError, match="no cost term"):
        p.with_weight("nope", 1.0)


def test_terms_with_foreign_symbols_or_u_at_impact_are_refused():
    p = R.build()
    z = ca.SX.sym("z")
    with pytest.raises(ProblemError, match="not part of the problem"):
        p.with_cost_term(CostTerm("bad", "running", z**2))
    with pytest.raises(ProblemError, match="depends on u"):
        p.with_cost_term(CostTerm("bad", "terminal", p.symbols.u[0] ** 2))
    with pytest.raises(ProblemError, match="names no parameter"):
        p.with_cost_term(CostTerm("bad", "running", p.symbols.r ** 2, "w_missing"))
    with pytest.raises(ProblemError, match="weight"):
        p.with_weight("rest", -1.0)


def test_constraints_are_stated_symbolically():
    p = R.build()
    q = p.with_constraint(no_early_contact(p.symbols, margin=0.01, end=0.02)).with_constraint(
        bound(p.symbols, "f", -2, 2))
    c = q.constraints[0]
    assert q.constraint_start(c) == pytest.approx(0.03) and c.end == 0.02
    with pytest.raises(ProblemError, match="end"):
        no_early_contact(p.symbols, margin=0.01)  # a clearance up to the impact
    # r - b(t): at t=0.1 with r=0.2
    val = q.evaluate(c.expr, x=np.array([0.2, 0, 0]), t=0.1)
    b, _ = q.ball_at(0.1)
    assert val == pytest.approx(0.2 - b)
    with pytest.raises(ProblemError, match="margin"):
        no_early_contact(p.symbols, margin=-1)


def test_unknown_override_is_refused():
    with pytest.raises(ProblemError, match="gravty=9.81: is not a parameter of ronsse2010"):
        R.build(gravty=9.81)


def test_human_data_table3():
    df = R.human_data()
    assert list(df.index) == list(R.GRAVITY_CONDITIONS)
    assert df.loc["g1", "sd_he_mm"] == 141 and df.loc["g7", "mean_period_ms"] == 714
    # SD HE rises as g falls (Table 3)
    assert np.all(np.diff(df["sd_he_mm"].to_numpy()) < 0)


# ------------------------------------------------------------------ bad input (hypothesis)

bad_number = st.one_of(st.just(float("nan")), st.just(float("inf")), st.just(-float("inf")))


@given(g=st.one_of(st.floats(max_value=0.0, allow_nan=False), bad_number))
def test_invalid_gravity_raises_naming_it(g):
    with pytest.raises(ProblemError, match="gravity"):
        R.build(gravity=g)


@given(a=st.one_of(st.floats(max_value=-1e-9, allow_nan=False, allow_infinity=False),
                   st.floats(min_value=1 + 1e-9, allow_nan=False, allow_infinity=False),
                   bad_number))
def test_invalid_restitution_raises_naming_it(a):
    with pytest.raises(ProblemError, match="restitution"):
        R.build(restitution=a)


@given(b=st.floats(0.8, 5.0))
def test_target_apex_below_the_racket_raises(b):
    with pytest.raises(ProblemError, match="target_apex"):
        R.build(ball=(b, 1.0), racket=(b, 0.0, 0.0))


@settings(max_examples=60)
@given(name=st.sampled_from(["inertia", "time_constant", "damping", "impact_duration",
                             "signal_noise", "n_pos", "n_vel", "w_energy", "w_rest",
                             "impact_damping_factor"]),
       value=st.one_of(st.floats(max_value=-1e-6, allow_nan=False, allow_infinity=False),
                       bad_number))
def test_invalid_physical_parameters_raise_naming_them(name, value):
    with pytest.raises(ProblemError, match=name if name not in ("w_energy", "w_rest")
                       else "weight|" + name):
        R.build(**{name: value})


@given(hi=st.floats(0.0, 0.03))
def test_bounds_shorter_than_the_impact_phase_raise(hi):
    with pytest.raises(ProblemError, match="impact_time_bounds"):
        R.build(impact_time_bounds=(0.0 if hi > 0 else -1.0, hi))


def test_racket_above_the_ball_raises():
    with pytest.raises(ProblemError, match="racket_position"):
        R.build(ball=(0.2, 3.0), racket=(0.25, 0.0, 0.0))


@settings(max_examples=80, deadline=None)
@given(g=st.floats(0.3, 20), a=st.floats(0, 1), b=st.floats(0.0, 0.6), v=st.floats(-3, 6),
       apex=st.floats(0.65, 1.5))
def test_valid_problems_give_finite_targets(g, a, b, v, apex):
    try:
        p = R.build(gravity=g, ball=(b, v), racket=(b, 0.0, 0.0), restitution=a,
                    target_apex=apex)
    except ProblemError as e:  # only an empty admissible range may be refused here
        assert "admissible" in str(e)
        return
    lo, hi = p.admissible_impact_times()
    assert 0 <= lo < hi
    tg = p.target_at(np.linspace(lo, hi, 25))
    assert np.all(np.isfinite(tg))


def test_errors_survive_pickling_across_processes():
    import pickle

    e = ProblemError("gravity", -1.0, "must be > 0", "give the magnitude")
    f = pickle.loads(pickle.dumps(e))
    assert type(f) is ProblemError and str(f) == str(e) and f.parameter == "gravity"


def test_a_ball_state_below_the_ground_raises():
    with pytest.raises(ProblemError, match="ball_position"):
        R.build("g7", ball=(-0.1, 2.0), racket=(-0.1, 0.5, 0.0))
    with pytest.raises(ProblemError, match="default_drop"):
        R.build("g7", target_apex=0.3)  # default ball state 0.3 - 0.6 m
    assert R.build("g7", target_apex=0.3, default_drop=0.2)["ball_position"] == pytest.approx(0.1)


# --- validation at the boundary: the right name, no coercion -------------------------------


def test_nan_target_apex_is_reported_as_target_apex():
    # it used to be reported as "invalid position=nan" from deep in the ball module
    with pytest.raises(ProblemError, match=r"^invalid target_apex=nan"):
        R.build(target_apex=float("nan"))


@pytest.mark.parametrize("value", [True, np.bool_(False), "0.5", None, [0.5]])
def test_numbers_never_come_from_bools_strings_or_lists(value):
    with pytest.raises(ProblemError, match=r"^invalid restitution="):
        R.build(restitution=value)


def test_gravity_is_a_number_or_a_condition_name():
    assert R.build("g1")["gravity"] == 0.61
    assert R.gravity_value(1.57) == 1.57
    for bad in ("9.81", "g9", True, float("inf")):
        with pytest.raises(ProblemError, match=r"^invalid gravity="):
            R.build(bad)


@pytest.mark.parametrize("kw,name", [
    (dict(default_drop=-1), "default_drop"),       # used to be a math domain error
    (dict(default_drop=1e-300), "default_drop"),   # the ball would start at the apex
    (dict(w_position=-1.0), "w_position"),
    (dict(gravity=1e300), "gravity"),              # flight shorter than the impact phase
    (dict(ball_velocity=1e300), "ball_velocity"),  # the flight overflows
    (dict(paper_dt=0.0), "paper_dt"),
    (dict(ball=(0.2,)), "ball"),
    (dict(ball=np.array(0.5)), "ball"),            # a 0-d array has no len()
    (dict(ball=[0.2, [3.4]]), "ball"),
    (dict(racket=(0.2, 1.0, "0")), "racket"),
    (dict(energy_cost=np.array([1, 2])), "energy_cost"),
])
def test_build_names_the_offending_input(kw, name):
    with pytest.raises(ProblemError, match=rf"^invalid {name}="):
        R.build(**kw)


def test_helpers_check_their_arguments_by_name():
    sym = R.build().symbols
    with pytest.raises(ProblemError, match="invalid lower=nan"):
        bound(sym, "f", float("nan"), 1.0)
    with pytest.raises(ProblemError, match="invalid upper=True"):
        bound(sym, "f", -1.0, True)
    with pytest.raises(ProblemError, match="invalid variable='x'"):
        bound(sym, "x", -1.0, 1.0)
    with pytest.raises(ProblemError, match="invalid sym="):
        bound("sym", "f", -1.0, 1.0)
    with pytest.raises(ProblemError, match="invalid margin=True"):
        no_early_contact(sym, margin=True, end=0.03)
    with pytest.raises(ProblemError, match="invalid start=-1"):
        no_early_contact(sym, start=-1.0)
    with pytest.raises(ProblemError, match="invalid gravity=0"):
        admissible_range(0.2, 3.4, 0.0, 0.8, 0.0)
    with pytest.raises(ProblemError, match="invalid impact_time_bounds=3"):
        admissible_range(0.2, 3.4, 9.81, 0.8, 0.0, bounds=3)


def test_cost_terms_and_constraints_are_checked_when_made():
    sym = R.build().symbols
    with pytest.raises(ProblemError, match="weight=True"):
        CostTerm("x", "running", sym.f ** 2, True)
    with pytest.raises(ProblemError, match="kind"):
        CostTerm("x", "sometimes", sym.f ** 2)
    with pytest.raises(ProblemError, match="expr"):
        CostTerm("x", "running", "f**2")
    with pytest.raises(ProblemError, match="lower=nan"):
        Constraint("c", sym.f, lower=float("nan"))
    with pytest.raises(ProblemError, match="start"):
        Constraint("c", sym.f, start="later")


def test_problem_fields_and_copies_are_checked():
    p = R.build()
    with pytest.raises(ProblemError, match="impact_time_bounds"):
        p.with_impact_time_bounds(0.4, float("nan"))
    with pytest.raises(ProblemError, match="impact_time_bounds"):
        p.replace(impact_time_bounds=(0.4,))
    with pytest.raises(ProblemError, match="constraint"):
        p.with_constraint("no")
    with pytest.raises(ProblemError, match="gravity=True"):
        p.with_parameters(gravity=True)
    with pytest.raises(ProblemError, match="invalid T="):
        p.target_at("0.5")
    # an unknown term is both a ProblemError and, as before, a KeyError
    with pytest.raises(ProblemError, match="no cost term"):
        p.with_weight("nope", 1.0)
    with pytest.raises(KeyError):
        p.term("nope")


def test_solve_takes_the_backend_by_keyword_and_reserved_option_names_are_refused():
    from dataclasses import dataclass

    import ocbounce
    from formulations import ronsse2010
    from ocbounce.backends.base import register_backend
    from ocbounce.backends.lqg import LQGBackend

    p = ronsse2010.build("g7", signal_noise=0.0)
    a = ocbounce.solve(p, backend="osqp")
    b = ocbounce.solve(p, "osqp")
    assert a.backend == b.backend == "osqp" and a.impact_time == b.impact_time

    @dataclass(frozen=True)
    class BadOptions:
        backend: str = "x"

    class Bad(LQGBackend):
        name = "bad_options"
        Options = BadOptions

    with pytest.raises(TypeError, match="collide"):
        register_backend(Bad)
