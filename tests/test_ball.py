"""Closed forms of the ball physics (Eqs 1-6, 13) and the passive stability of the impact map."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from formulations import ronsse2010 as R
from ocbounce.errors import ProblemError
from ocbounce.statement import ball


@pytest.mark.parametrize("cond", list(R.GRAVITY_CONDITIONS))
def test_table1_periods_follow_from_eq5_with_a_0p6_m_drop(cond):
    # Table 1 rounds the periods to 50 ms steps of 350 ms; with a 0.6 m drop Eq 5 gives them
    # to within 0.2 % (the largest gap is g1: 2805 vs 2800 ms).
    T = ball.steady_period(R.GRAVITY_CONDITIONS[cond], 0.6)
    assert T == pytest.approx(R.TABLE1_PERIODS[cond], rel=2e-3)
    # and the 0.8 m drop of the text does not reproduce them (off by ~15 %)
    assert abs(ball.steady_period(R.GRAVITY_CONDITIONS[cond], 0.8) / R.TABLE1_PERIODS[cond]
               - 1) > 0.1


@pytest.mark.parametrize("g", [0.61, 2.45, 9.81])
def test_eq4_eq5_and_eq2_are_consistent(g):
    drop = 0.6
    v = np.sqrt(2 * g * drop)  # release velocity that reaches the apex drop above (Eq 2)
    assert ball.apex(0.2, v, g) == pytest.approx(0.8, rel=1e-14)
    assert ball.period_from_velocity(v, g) == pytest.approx(ball.steady_period(g, drop), 1e-14)
    # the flight returns to the release height after one period (Eq 1)
    b, bd = ball.flight(ball.steady_period(g, drop), 0.2, v, g)
    assert b == pytest.approx(0.2, abs=1e-12) and bd == pytest.approx(-v, rel=1e-12)
    assert ball.steady_drop(g, ball.steady_period(g, drop)) == pytest.approx(drop, rel=1e-14)


@given(
    g=st.floats(0.3, 20), a=st.floats(0.0, 1.0), b=st.floats(-0.1, 0.7),
    v_before=st.floats(-6, -0.01),
)
def test_eq6_then_eq3_sends_the_ball_to_the_target_apex(g, a, b, v_before):
    apex = 0.8
    rd = ball.desired_racket_velocity(b, v_before, g, a, apex)
    v_after = ball.impact(v_before, rd, a)
    assert ball.apex(b, v_after, g) == pytest.approx(apex, abs=1e-9)


@pytest.mark.parametrize("cond", list(R.GRAVITY_CONDITIONS))
@pytest.mark.parametrize("alpha", [0.3, 0.6, 0.9])
def test_eq13_is_the_derivative_of_eq6_along_the_flight(cond, alpha):
    # A height error HE in cycle k raises the apex; the ball then falls HE further to the same
    # impact height, and Eq 6 responds. dr_dot_des/dHE at HE=0 is Eq 13.
    g, drop, apex = R.GRAVITY_CONDITIONS[cond], 0.6, 0.8

    def rdes(he):
        return ball.desired_racket_velocity(apex - drop, -np.sqrt(2 * g * (drop + he)), g,
                                            alpha, apex)

    h = 1e-5
    fd = (rdes(h) - rdes(-h)) / (2 * h)  # central difference: error ~ h^2 * f''' ~ 1e-10
    assert fd == pytest.approx(ball.vhe_gain_optimal(g, alpha, drop), rel=1e-7)


def test_eq13_at_g7_is_near_the_human_gain():
    # RESULTS: the human V/HE at g7 is -0.84; Eq 13 (drop 0.6 m) predicts a similar value.
    assert -1.2 < ball.vhe_gain_optimal(9.81, 0.6, 0.6) < -0.6


@pytest.mark.parametrize("ra", [-15.0, -5.0, -0.5, 0.5, -25.0])
@pytest.mark.parametrize("alpha", [0.3, 0.6])
def test_fixed_point_jacobian_matches_numerical_differentiation_of_the_map(ra, alpha):
    g, T = 9.81, 0.7
    fp = ball.period_one_fixed_point(T, ra, g, alpha)
    kw = dict(period=T, racket_velocity=fp.racket_velocity, racket_acceleration=ra, g=g,
              restitution=alpha)
    # the fixed point is a fixed point of the map
    d1, v1 = ball.impact_map(0.0, fp.ball_velocity, **kw)
    assert d1 == pytest.approx(0.0, abs=1e-12) and v1 == pytest.approx(fp.ball_velocity, 1e-12)
    J = np.zeros((2, 2))
    steps = (1e-6, 1e-6)
    for j, h in enumerate(steps):
        e = np.zeros(2)
        e[j] = h
        plus = np.array(ball.impact_map(e[0], fp.ball_velocity + e[1], **kw))
        minus = np.array(ball.impact_map(-e[0], fp.ball_velocity - e[1], **kw))
        J[:, j] = (plus - minus) / (2 * h)
    np.testing.assert_allclose(J, fp.jacobian, rtol=1e-6, atol=1e-8)
    assert np.prod(fp.eigenvalues).real == pytest.approx(alpha**2, rel=1e-12)


@pytest.mark.parametrize("g", [0.61, 9.81])
@pytest.mark.parametrize("alpha", [0.2, 0.6, 0.95])
def test_passive_stability_holds_exactly_inside_the_bound(g, alpha):
    lo, hi = ball.passive_stability_bounds(g, alpha)
    assert lo == pytest.approx(-2 * g * (1 + alpha**2) / (1 + alpha) ** 2) and hi == 0.0
    for ra in np.linspace(1.5 * lo, 0.5 * abs(lo), 61):
        if min(abs(ra - lo), abs(ra - hi)) < 1e-9:
            continue
        fp = ball.period_one_fixed_point(0.7, ra, g, alpha)
        assert fp.stable == (lo < ra < hi), ra
    # just inside / outside either bound
    eps = 1e-3 * abs(lo)
    assert ball.period_one_fixed_point(0.7, lo + eps, g, alpha).stable
    assert not ball.period_one_fixed_point(0.7, lo - eps, g, alpha).stable
    assert ball.period_one_fixed_point(0.7, -eps, g, alpha).stable
    assert not ball.period_one_fixed_point(0.7, eps, g, alpha).stable


def test_time_at_height_returns_both_branches():
    t_dn = ball.time_at_height(0.2, 3.0, 9.81, 0.3, "descending")
    t_up = ball.time_at_height(0.2, 3.0, 9.81, 0.3, "ascending")
    assert t_up < 3.0 / 9.81 < t_dn
    for t in (t_up, t_dn):
        assert ball.flight(t, 0.2, 3.0, 9.81)[0] == pytest.approx(0.3, abs=1e-12)
    assert np.isnan(ball.time_at_height(0.2, 1.0, 9.81, 5.0))
    with pytest.raises(ValueError, match="branch"):
        ball.time_at_height(0.2, 1.0, 9.81, 0.1, "sideways")


@pytest.mark.parametrize("g", [0.0, -9.81, float("nan"), float("inf")])
def test_bad_gravity_raises(g):
    with pytest.raises(ProblemError, match="gravity"):
        ball.flight(0.1, 0.2, 1.0, g)
    with pytest.raises(ProblemError, match="gravity"):
        ball.steady_period(g, 0.6)


@pytest.mark.parametrize("a", [-0.1, 1.01, float("nan")])
def test_bad_restitution_raises(a):
    with pytest.raises(ProblemError, match="restitution"):
        ball.impact(-2.0, 0.5, a)
    with pytest.raises(ProblemError, match="restitution"):
        ball.desired_racket_velocity(0.2, -2.0, 9.81, a, 0.8)


def test_target_below_the_impact_raises():
    with pytest.raises(ProblemError, match="target_apex"):
        ball.desired_racket_velocity(0.9, -2.0, 9.81, 0.6, 0.8)


# --- inputs are checked under the caller's parameter names ---------------------------------


@pytest.mark.parametrize("bad", [True, np.bool_(True), "9.81", None, [9.81]])
def test_gravity_must_be_a_number_not_a_bool_string_or_list(bad):
    with pytest.raises(ProblemError, match=r"invalid g="):
        ball.apex(0.2, 3.0, bad)


def test_restitution_true_is_not_one():
    with pytest.raises(ProblemError, match="restitution=True.*boolean"):
        ball.impact(-2.0, 0.5, True)


@pytest.mark.parametrize("call,name", [
    (lambda: ball.apex(0.0, 1e300, 9.81), "velocity"),      # v^2 overflows
    (lambda: ball.apex(0.0, 1.0, 1e-320), "g"),              # 1 / (2 g) overflows
    (lambda: ball.flight(1e300, 0.2, 1.0, 9.81), "t"),
    (lambda: ball.time_at_height(1e308, 1.0, 9.81, 0.0), "position"),
    (lambda: ball.steady_drop(9.81, 1e300), "period"),
    (lambda: ball.period_one_fixed_point(1e300, -5.0, 1e300, 0.6), "period"),
])
def test_overflowing_inputs_are_refused_naming_the_input(call, name):
    # an IEEE overflow would return inf or NaN as if it were an answer
    with pytest.raises(ProblemError, match=rf"invalid {name}=.*overflows"):
        call()


def test_a_branch_that_is_not_a_branch_is_named():
    with pytest.raises(ProblemError, match="branch=3"):
        ball.time_at_height(0.2, 1.0, 9.81, 0.1, 3)


def test_arrays_still_work_and_are_checked_elementwise():
    b, v = ball.flight(np.array([0.0, 0.1]), 0.2, 1.0, 9.81)
    assert b.shape == (2,) and np.isfinite(b).all()
    with pytest.raises(ProblemError, match="invalid t="):
        ball.flight(np.array([0.0, np.nan]), 0.2, 1.0, 9.81)
