"""The sensory channel in the statement, the lqg backend with the estimator, and the refusals.

The estimator's own mathematics (Kalman filter, certainty equivalence, Monte Carlo, the limits
of both information patterns) is tested in test_estimation.py; here: the wiring.
"""

import numpy as np
import pytest

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.errors import ProblemError, UnsupportedProblem
from ocbounce.numerics.discretize import cycle_grid
from ocbounce.numerics.estimation import solve_cycle

NOISE = {"position": 0.002, "velocity": 0.02}


@pytest.fixture(scope="module")
def observed():
    return R.build("g7", sensory_noise=NOISE)


def test_channel_off_by_default_and_named_in_the_options(observed):
    assert R.build("g7").observation is None
    assert R.build("g7", sensory_delay=0.0, sensory_noise=None).observation is None
    assert observed.observation is not None and observed.observation.outputs == ("r", "r_dot")
    p = R.build("g7", sensory_delay="apparatus")
    assert p.observation.delay == pytest.approx(0.022) and p.options["sensory_delay"] == 0.022


@pytest.mark.parametrize("kw", [dict(sensory_delay=-0.01), dict(sensory_delay="late"),
                                dict(sensory_noise={"pos": 0.1}), dict(sensory_noise=-1.0),
                                dict(sensory_delay=True), dict(sensory_delay=float("nan")),
                                dict(sensory_delay=1e300), dict(sensory_noise=1e300),
                                dict(sensory_noise={"position": "a"}),
                                dict(sensory_noise={"position": 0.001, "velocity": True})])
def test_bad_channel_is_named(kw):
    with pytest.raises(ProblemError) as e:
        R.build("g7", **kw)
    name = e.value.parameter.split(".")[0].split("[")[0]
    assert name in {"sensory_delay", "sensory_noise", "delay",
                                               "noise_sd", "position_sd"}


def test_a_delay_longer_than_the_grid_allows_is_refused_by_name():
    with pytest.raises(ProblemError, match="at most 1000 grid steps"):
        ocbounce.solve(R.build("g7", sensory_delay=10.0), "lqg")


@pytest.mark.parametrize("opt", [dict(estimator="x"), dict(estimator=True),
                                 dict(estimation_tol=float("nan")), dict(estimation_tol=0),
                                 dict(estimation_max_iter=0), dict(estimation_max_iter=1.5),
                                 dict(estimation_search="all")])
def test_bad_estimation_options_are_named(observed, opt):
    with pytest.raises(ProblemError) as e:
        ocbounce.solve(observed, "lqg", impact_time=0.7, **opt)
    assert e.value.parameter == next(iter(opt))


def test_a_delay_off_the_grid_is_refused_at_the_solve_by_name():
    p = R.build("g7", sensory_delay=0.021)  # the grid step is the backend's option
    with pytest.raises(ProblemError, match="0.02 s or 0.022 s"):
        ocbounce.solve(p, "lqg")


def test_observation_field_is_checked(observed):
    with pytest.raises(ProblemError, match="observation"):
        observed.replace(observation="r")


@pytest.mark.parametrize("backend", ["osqp", "collocation", "cvxpy"])
def test_backends_without_estimator_refuse_it_by_capability(observed, backend):
    with pytest.raises(UnsupportedProblem, match="observation=False.*lqg"):
        ocbounce.solve(observed, backend, ignore_noise=True)


@pytest.mark.slow
def test_lqg_with_estimator_is_checked_and_above_the_fully_observed_optimum(observed):
    sol = ocbounce.solve(observed, "lqg")
    assert sol.success and sol.residuals.passed
    assert sol.cost == pytest.approx(sum(sol.cost_terms.values()), rel=1e-12)
    full = ocbounce.solve(R.build("g7"), "lqg", refine=False, impact_time=sol.impact_time)
    # observations only remove information: the expected cost cannot be lower than with the
    # state observed exactly (same grid, same horizon); the channel is not negligible here
    assert sol.cost > full.cost * (1 + 1e-6)
    assert sol.extras["filter_gains"] is not None and sol.iterations >= 1


@pytest.mark.slow
def test_the_bound_search_finds_the_scan_minimum(observed):
    """Branch and bound over the horizons returns the minimum of solving every horizon (the
    fully observed optimum is a valid lower bound); on 31 horizons about T* (350 steps)."""
    grid = cycle_grid(observed, 0.002, include_noise=True)
    Ns = np.arange(320, 381, 2)
    b = solve_cycle(observed, grid, observed.observation, horizons=Ns, search="bound")
    s = solve_cycle(observed, grid, observed.observation, horizons=Ns, search="scan")
    assert b.n_steps == s.n_steps
    # both converge each horizon to tol 1e-12 (relative), from different starting laws
    assert b.cost == pytest.approx(s.cost, rel=1e-9)
    solved = np.isfinite(b.costs)
    assert solved.sum() < Ns.size  # the bound pruned some horizons (else the test is moot)
    np.testing.assert_allclose(b.costs[solved], s.costs[solved], rtol=1e-9)
    assert np.all(s.costs[~solved] >= s.cost)


def test_fixed_impact_time_with_estimator(observed):
    sol = ocbounce.solve(observed, "lqg", impact_time=0.7)
    assert sol.success and sol.impact_time == pytest.approx(0.7)
    assert sol.impact_time_range == (sol.impact_time, sol.impact_time)


def test_simulate_with_a_vanishing_channel_tends_to_the_fully_observed_trial(monkeypatch):
    """Every state observed (r, r_dot and the force f: the fully observed model's information),
    no delay, observation noise SD 1e-9: the estimate is the state to ~1e-9, so the trial is
    the fully observed one run by the same Python loop (its motor and target noise are the
    same: the observation noise has its own stream). The premise that the channel is what
    differs: at SD 1e-4 the trial is measurably different. (Observing r and r_dot only leaves
    f to be inferred through the plant, with an error set by the motor noise, not by the
    observation noise.)"""
    from ocbounce.statement.sensing import ObservationModel

    base = R.build("g7")
    import ocbounce.simulation.driver as sim

    def python_loop(ctrl, plant, problem, opts, kicks, rng, ft, oi, bar, show):
        return sim._run_python(ctrl, plant, problem, opts, kicks, rng, ft, oi, bar)

    with monkeypatch.context() as m:
        m.setattr(sim, "_run_compiled", python_loop)
        full = ocbounce.simulate(gravity="g7", impacts=40, seed=3, record_series=False)
    tiny = ocbounce.simulate(base.with_observation(ObservationModel(H=np.eye(3), noise_sd=1e-9)),
                             impacts=40, seed=3, record_series=False)
    noisy = ocbounce.simulate(base.with_observation(ObservationModel(H=np.eye(3), noise_sd=1e-4)),
                              impacts=40, seed=3, record_series=False)
    he = full.impacts["height_error"].to_numpy()
    assert tiny.status == full.status == "completed"
    d_tiny = np.abs(tiny.impacts["height_error"].to_numpy() - he).max()
    assert d_tiny < 1e-5
    assert np.abs(tiny.impacts["time"].to_numpy() - full.impacts["time"].to_numpy()).max() < 1e-6
    assert np.abs(noisy.impacts["height_error"].to_numpy() - he).max() > 10 * d_tiny


def test_height_error_variability_rises_with_the_sensory_delay():
    """Same seeds (common motor and target noise), 300 impacts at g7: SD HE grows with the
    delay (0, 22, 100 ms) at a fixed observation noise; the effect measured is a factor ~2 per
    step, far beyond the trial's sampling error (~4 % for 294 impacts)."""
    from ocbounce.results.metrics import summarize

    sd = [summarize(ocbounce.simulate(gravity="g7", impacts=300, seed=5, record_series=False,
                                      sensory_delay=d, sensory_noise=NOISE))["sd_he_mm"]
          for d in (0.0, 0.022, 0.1)]
    assert sd[0] * 1.2 < sd[1] and sd[1] * 1.2 < sd[2]


def test_simulate_refuses_a_channel_with_a_controller_without_linear_plans():
    with pytest.raises(UnsupportedProblem, match="sensory channel"):
        ocbounce.simulate(gravity="g7", impacts=10, seed=0, controller="osqp",
                          sensory_delay="apparatus")


@pytest.mark.parametrize("kw, name", [
    (dict(sensory_delay=1e-6), "sensory_delay"),  # off the grid
    (dict(sensory_delay=150.0), "sensory_delay"),  # above the 1000-step cap
    (dict(sensory_noise=float("nan")), "sensory_noise"),
    (dict(sensory_noise=-1.0), "sensory_noise"),
    (dict(sensory_noise=[0.5, 0.5]), "sensory_noise"),
])
def test_a_bad_channel_option_is_named_as_the_formulation_takes_it(kw, name):
    """The channel's errors name the build option the user gave (not the channel's field),
    whether they come from build, the lqg solve or the simulation."""
    import ocbounce

    with pytest.raises(ProblemError) as e:
        ocbounce.simulate(gravity="g7", impacts=2, seed=0, progress=False, **kw)
    assert e.value.parameter == name
    if "sensory_delay" in kw:
        with pytest.raises(ProblemError) as e:
            ocbounce.solve(R.build("g7", **kw), "lqg")
        assert e.value.parameter == name


def test_a_delay_alone_shows_position_and_velocity_without_noise_and_keeps_the_ball():
    """With a delay and no noise the channel is the state seen late, exactly: both racket
    outputs at SD 0 (a noise-free position alone is not filterable: refused below)."""
    p = R.build("g7", sensory_delay="apparatus")
    assert p.observation.outputs == ("r", "r_dot")
    assert np.all(p.observation.observation_cov == 0)
    tr = ocbounce.simulate(gravity="g7", impacts=60, seed=0, progress=False,
                           sensory_delay="apparatus")
    assert tr.status == "completed", tr.message


@pytest.mark.parametrize("noise", [0.0, {"position": 0.0}])
def test_a_noise_free_position_alone_is_refused_by_name(noise):
    """Observed alone and without noise, the position's innovation variance vanishes after
    every update and the filter's gain divides rounding errors (the trial diverged, the lqg
    iteration broke down): refused before any solve."""
    with pytest.raises(ProblemError) as e:
        R.build("g7", sensory_delay="apparatus", sensory_noise=noise)
    assert e.value.parameter == "sensory_noise"
    R.build("g7", sensory_noise={"position": 1e-6})  # any SD > 0 is accepted
