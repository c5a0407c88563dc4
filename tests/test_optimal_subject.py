"""The optimal subject of a trial with a sensory channel (ocbounce.simulation.joint): the
jointly optimal law and filter of Todorov's (2005) iteration run in the simulated cycle.

* one simulated cycle of the optimal subject (the trial's compiled cycle on the augmented
  estimate, ball out of reach) against the expected cost the iteration predicts for it: a
  Monte Carlo of the discretized Eq 7 over the same horizon, from the same initial state, the
  agreement asked max(1 %, 2 standard errors);
* the discrete layer's joint cost (the tables' cost-to-go form) equals the iteration's expected
  cost of each horizon at the nominal initial state;
* a channel that gives the state exactly makes the optimal subject's trial the fully observed
  trial, bit for bit;
* the argument is checked.
"""

from __future__ import annotations

import numpy as np
import pytest

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.errors import ProblemError
from ocbounce.numerics.discretize import augmented_initial_state, cycle_grid
from ocbounce.numerics.estimation import cycle_system
from ocbounce.simulation import joint
from ocbounce.statement.sensing import ObservationModel

NOISE = {"position": 0.002, "velocity": 0.02}


def _agrees(mc: joint.CycleMonteCarlo) -> None:
    mean, two_se = mc.summary(mc.optimal)
    assert abs(mean - mc.predicted) <= max(0.01 * mc.predicted, two_se), (mean, two_se,
                                                                          mc.predicted)


def test_the_optimal_cycle_costs_what_the_iteration_predicts_without_delay():
    problem = R.build(gravity="g7", sensory_noise=NOISE)
    mc = joint.cycle_monte_carlo(problem, 344, 600, seed=1, certainty_equivalent=False)
    _agrees(mc)


@pytest.mark.slow
@pytest.mark.parametrize(("delay", "N"), [(0.022, 344), (0.05, 120)], ids=["22 ms", "50 ms"])
def test_the_optimal_cycle_costs_what_the_iteration_predicts_with_a_delay(delay, N):
    """(At 50 ms a shorter cycle, 120 steps: the augmented state has 81 entries.)"""
    problem = R.build(gravity="g7", sensory_delay=delay, sensory_noise=NOISE)
    mc = joint.cycle_monte_carlo(problem, N, 1500, seed=2)
    _agrees(mc)
    # the certainty-equivalent subject on the same motor noise costs more
    assert mc.summary(mc.certainty_equivalent)[0] > mc.summary(mc.optimal)[0]


def test_the_joint_cost_of_the_discrete_layer_is_the_expected_cost_of_each_horizon():
    problem = R.build(gravity="g7", sensory_noise=NOISE)
    tb = joint.joint_tables(problem, 0.002, band=2)
    grid = cycle_grid(problem, 0.002)
    for i, N in enumerate(tb.horizons.tolist()):
        X0 = cycle_system(grid, N, problem.observation).initial_state(
            augmented_initial_state(problem, N * 0.002)[0])
        form = float(X0 @ tb.P[i] @ X0) + tb.c[i]
        assert form == pytest.approx(tb.cost[i], rel=1e-8)
    assert tb.sigma_change <= 1e-3
    assert joint.joint_tables(problem, 0.002, band=2) is tb  # cached per statement


def test_an_exact_channel_gives_the_fully_observed_trial_bit_for_bit():
    exact = ObservationModel(H=np.eye(3), outputs=("r", "r_dot", "f"), delay=0.0)
    problem = R.build(gravity="g7")
    a = ocbounce.simulate(problem, impacts=30, seed=4)
    b = ocbounce.simulate(problem.with_observation(exact), impacts=30, seed=4,
                          subject="optimal")
    assert a.status == b.status == "completed"
    np.testing.assert_array_equal(a.impacts.to_numpy(float), b.impacts.to_numpy(float))
    np.testing.assert_array_equal(a.series.to_numpy(float), b.series.to_numpy(float))


def test_a_short_trial_of_the_optimal_subject_keeps_the_ball():
    tr = ocbounce.simulate("ronsse2010", gravity="g7", sensory_noise=NOISE, impacts=20,
                           seed=5, subject="optimal", record_series=False)
    assert tr.status == "completed", tr.message
    assert tr.options["subject"] == "optimal"
    assert np.all(np.isfinite(tr.impacts["plan_racket_position"]))


def test_the_subject_is_checked():
    with pytest.raises(ProblemError, match="subject"):
        ocbounce.simulate("ronsse2010", impacts=2, seed=0, subject="bayesian")
    with pytest.raises(ProblemError, match="subject.*horizon_end"):
        ocbounce.simulate("ronsse2010", impacts=2, seed=0, subject="optimal", replan="hold",
                          sensory_noise=NOISE)
