"""The limits of the estimation layer: the noise-free outputs (the eigenvalue cutoff, an output
observed exactly, SDs far below the state's scale) against the SD -> 0 limit, the memory budget
of a long sensory delay, the wall-time limit and the one failure rule (statuses, not
exceptions)."""

from __future__ import annotations

import numpy as np
import pytest

import ocbounce
from formulations import ronsse2010
from ocbounce.backends.lqg import backend as lqg_backend
from ocbounce.backends.lqg.backend import LQGBackend, _estimator_status
from ocbounce.errors import ProblemError
from ocbounce.numerics import estimation as E
from ocbounce.numerics.discretize import augmented_initial_state
from ocbounce.results.status import Status
from ocbounce.statement.sensing import ObservationModel, delay_augmented_system

N = 352  # the grid horizon of T* = 0.704 s at g7 (fully observed and position-only)


@pytest.fixture(scope="module")
def g7():
    problem = ronsse2010.build(gravity="g7")
    return problem, LQGBackend().grid(problem)


def _position_only(problem, grid, sd: float, delay: float = 0.0) -> E.EstimationResult:
    obs = ObservationModel.racket(position_sd=sd, delay=delay)
    return E.solve_horizon(problem, grid, N, obs)


def test_noise_free_position_is_the_limit(g7):
    """Position only at SD 0 (and SDs whose variance is below the rounding of the innovation
    variance, 1e-20 and 1e-300, whose square underflows) gives the SD -> 0 limit: the costs
    decrease with the SD (less noise, more information) to the same value, the reference
    8.2368e-4 of the limit."""
    problem, grid = g7
    sds = [1e-6, 1e-9, 1e-12, 1e-16, 1e-20, 1e-300, 0.0]
    res = {sd: _position_only(problem, grid, sd) for sd in sds}
    cost = np.array([res[sd].cost for sd in sds])
    assert np.all(np.isfinite(cost))
    floor = max(r.rounding_floor for r in res.values())
    assert 0 < floor < 1e-4
    # non-increasing as the noise vanishes, to the rounding floor of the passes
    assert np.all(np.diff(cost) <= 2 * floor * cost[1:])
    limit = res[0.0].cost
    for sd in (1e-20, 1e-300):  # below the rounding level: the noise-free answer
        assert res[sd].cost == pytest.approx(limit, rel=1e-12)
    assert res[1e-16].cost == pytest.approx(limit, rel=1e-6)
    assert res[1e-12].cost == pytest.approx(limit, rel=3e-6)
    assert limit == pytest.approx(8.2368e-4, rel=1e-4)
    for sd in sds:  # the gains stay those of the limit (no division of rounding errors)
        assert np.abs(res[sd].K).max() < 1e5
    assert res[0.0].converged or res[0.0].stalled


def _cutoff_check(g7, delay: float) -> None:
    problem = ronsse2010.build(gravity="g7", sensory_delay=delay)
    _, grid = g7
    res = E.solve_horizon(problem, grid, N, problem.observation, tol=1e-14)
    assert np.isfinite(res.cost)
    assert np.abs(res.K).max() < 1e3
    assert res.converged or res.stalled
    assert res.cost == pytest.approx(res.quadratic_form_cost, rel=1e-6)


@pytest.mark.slow
def test_cutoff_delayed_noise_free_channel(g7):
    """The formulation's default delayed channel (position and velocity seen 22 ms late without
    noise) at estimation_tol=1e-14: no breakdown (it raised EstimationBreakdown with the cutoff
    at 1e-30 of the largest eigenvalue), bounded gains (the pseudo-inverse cutoff at the
    rounding level of the innovation covariance)."""
    _cutoff_check(g7, 0.022)


def test_cutoff_short_delay(g7):
    """The same at a 10-ms delay (the fast version)."""
    _cutoff_check(g7, 0.010)


def test_memory_refusal_names_sensory_delay():
    """2 s of delay (1,000 steps) is refused before anything is allocated, naming the delay,
    the grid step and the GiB."""
    problem = ronsse2010.build(gravity="g7", sensory_delay=2.0)
    with pytest.raises(ProblemError) as e:
        ocbounce.solve(problem, "lqg")
    assert e.value.parameter == "sensory_delay"
    assert "GiB" in str(e.value) and "dt=0.002" in str(e.value)


def test_memory_limit_option(g7):
    problem = ronsse2010.build(gravity="g7", sensory_delay=0.022)
    with pytest.raises(ProblemError) as e:
        ocbounce.solve(problem, "lqg", memory_limit=1e-3)
    assert e.value.parameter == "sensory_delay"
    # the estimate: the arrays of the code, n = 6 + 11 * 3
    n, steps = 39, 400
    unit = 8 * (steps + 1) * n * n
    wide = 8 * (steps + 1) * (n + 1) ** 2
    assert E.estimation_memory(n, steps) == 3 * unit + 2 * wide + 2 * E.MOMENT_ARRAYS * unit
    assert E.estimation_memory(n, steps, starts=2) > E.estimation_memory(n, steps)


def test_max_time_gives_time_limit():
    problem = ronsse2010.build(gravity="g7", sensory_delay=0.022)
    sol = ocbounce.solve(problem, "lqg", max_time=1e-3)
    assert sol.status is Status.TIME_LIMIT
    assert "max_time" in sol.message


def test_estimation_breakdown_is_a_status(monkeypatch):
    """EstimationBreakdown, like RiccatiBreakdown, is a FAILED status with its message."""
    problem = ronsse2010.build(gravity="g7", sensory_delay=0.022)

    def broken(*args, **kwargs):
        raise E.EstimationBreakdown("the control-law curvature is not positive definite")

    monkeypatch.setattr(lqg_backend, "solve_cycle", broken)
    sol = ocbounce.solve(problem, "lqg")
    assert sol.status is Status.FAILED
    assert "curvature is not positive definite" in sol.message


def test_several_starts(g7):
    """Two starts (the fully observed law and the zero law) on a noisy channel reach the same
    fixed point; the best is returned with every start's cost."""
    problem, grid = g7
    obs = ObservationModel.racket(position_sd=1e-4, velocity_sd=1e-3)
    one = E.solve_horizon(problem, grid, N, obs)
    two = E.solve_horizon(problem, grid, N, obs, starts=2)
    assert len(two.start_costs) == 2 and two.cost <= one.cost
    assert two.start_costs[0] == one.cost
    assert two.fixed_points_agree
    with pytest.raises(ProblemError):
        E.solve_horizon(problem, grid, N, obs, starts=0)


def test_disagreeing_starts_are_not_optimal():
    fw = E.ForwardPass(K=np.zeros((1, 1, 1)), mean=np.zeros((2, 2)), cov=np.zeros((2, 2, 2)),
                       stage_costs=np.zeros(2))
    res = E.EstimationResult(L=np.zeros((1, 1, 1)), K=fw.K, cost=1.0, quadratic_form_cost=1.0,
                             iterations=3, converged=True, cost_history=(1.0,), forward=fw,
                             start_costs=(1.0, 1.05))
    assert not res.fixed_points_agree
    assert "different fixed points" in res.message
    assert _estimator_status(True, True, False) is Status.INACCURATE
    assert _estimator_status(True, True, True) is Status.OPTIMAL
    assert _estimator_status(False, True, True) is Status.INACCURATE
    assert _estimator_status(False, False, True) is Status.MAX_ITER


def test_forward_pass_reuses_its_buffers(g7):
    """A pass written into the arrays of another gives the same bits as a fresh one."""
    problem, grid = g7
    obs = ObservationModel.racket(position_sd=1e-4, velocity_sd=1e-3, delay=0.004)
    sys = E.cycle_system(grid, N, obs)
    X0 = sys.initial_state(augmented_initial_state(problem, N * grid.dt)[0])
    L = E.fully_observed_gains(sys)[0]
    fresh = E.forward_pass(sys, L, X0)
    other = E.forward_pass(sys, 0.5 * L, X0)
    again = E.forward_pass(sys, L, X0, out=other)
    assert again.cov is other.cov
    for a, b in ((fresh.K, again.K), (fresh.mean, again.mean), (fresh.cov, again.cov),
                 (fresh.stage_costs, again.stage_costs)):
        assert np.array_equal(a, b)


def test_starts_find_different_fixed_points():
    """An unstable random 4-state plant with control- and state-dependent noise: the iteration
    from the fully observed law and from the zero law converge to fixed points 1.7 % apart;
    two starts keep the lower one and say that they disagree."""
    rng = np.random.default_rng(7)
    n, steps = 4, 60
    A = np.eye(n) + 0.1 * rng.standard_normal((n, n)) + 0.05 * np.eye(n)
    B = 0.1 * rng.standard_normal((n, 1))
    W = np.zeros((n + 1, n + 1))
    W[:n, :n] = 0.01 * np.eye(n)
    W[n, n] = 0.01
    obs = ObservationModel(H=rng.standard_normal((2, n)), noise_sd=0.3, state_noise=0.3)
    sys = delay_augmented_system([A] * steps, [B] * steps, [W] * steps, np.eye(n), obs, 0.01,
                                 kappa=1.0, process_cov=0.01 * np.eye(n))
    X0 = rng.standard_normal(n)
    assert np.abs(np.linalg.eigvals(A)).max() > 1.0
    r = E.solve_estimation(sys, X0, starts=2, max_iter=500)
    c = r.start_costs
    assert len(c) == 2 and c[1] / c[0] - 1 > 0.01
    assert r.cost == min(c) and r.converged
    assert not r.fixed_points_agree


@pytest.mark.parametrize("sd", [0.0, 1e-300])
def test_position_alone_without_noise_is_one_rule(sd):
    """SD 0 and an SD whose variance underflows to 0 are the same model: both refused by the
    formulation, naming sensory_noise."""
    with pytest.raises(ProblemError) as e:
        ronsse2010.build(gravity="g7", sensory_delay=0.022, sensory_noise={"position": sd})
    assert e.value.parameter == "sensory_noise"


def test_nearly_collinear_noise_free_outputs(g7):
    """Two noise-free outputs, the position and the position plus e times the velocity: e = 0
    and e = 1e-14 (below the rounding of the innovation covariance) are the position alone;
    e = 1e-3 shows the velocity too (about the fully observed cost, 8.2028e-4). No breakdown at
    any e."""
    problem, grid = g7
    cost = {}
    for e in (1e-3, 1e-14, 0.0):
        obs = ObservationModel(H=[[1.0, 0.0, 0.0], [1.0, e, 0.0]], noise_sd=0.0)
        cost[e] = E.solve_horizon(problem, grid, N, obs).cost
    position_only = _position_only(problem, grid, 0.0).cost
    assert cost[0.0] == pytest.approx(position_only, rel=1e-6)
    assert cost[1e-14] == pytest.approx(position_only, rel=1e-6)
    assert cost[1e-3] == pytest.approx(8.2028e-4, rel=1e-4)
