"""The simulation's delay-compensated estimator against independent mathematics.

The plant is the racket of ronsse2010 at g7 on the 2-ms grid (the simulation's true plant,
``ocbounce.simulation.driver._Plant``), driven by the ``lqg`` plan's gains (certainty equivalence).
The references are written out here in numpy: a Kalman filter on the delay-augmented state
(the state and its ``d`` delayed copies), the fully observed cycle of the simulation, and the
chi-square law of the normalized estimation error.
"""

from __future__ import annotations

import numpy as np
import pytest

from ocbounce.errors import ProblemError
from ocbounce.simulation import cycle as cyc
from ocbounce.simulation import driver as sim
from ocbounce.simulation import sensory_loop as sl
from ocbounce.statement.sensing import ObservationModel

N_X = 3  # the racket's plant state [r, r_dot, f]


@pytest.fixture(scope="module")
def g7():
    """The problem, the simulation's plant, an after-impact state and its lqg plan."""
    from formulations import ronsse2010
    from ocbounce.backends import get_backend
    from ocbounce.numerics.discretize import plant_steps

    problem = ronsse2010.build(gravity="g7")
    ctrl = get_backend("lqg").controller(problem)
    plant = sim._Plant.of(problem, plant_steps(problem, ctrl.dt))
    tr = sim.simulate(problem, impacts=3, seed=1, record_series=False)
    row = tr.impacts.iloc[1]
    b0, v0 = float(row.ball_position), float(row.ball_velocity_after)
    x0 = np.array([b0, float(row.racket_velocity), float(row.racket_force)])
    plan = ctrl.plan(b0, v0, x0, after_impact=True)
    return dict(problem=problem, plant=plant, b0=b0, v0=v0, x0=x0, plan=plan,
                g=float(problem["gravity"]))


def _cycle(g7, loop, rng, eps, eta, b0=None):
    """The estimator's cycle (``cyc.run_cycle_on_estimates``) after the update of the first
    sample."""
    p, plan, x0 = g7["plant"], g7["plan"], g7["x0"]
    N = plan.n_steps
    ox, oxh, ou = np.empty((N + 1, N_X)), np.empty((N + 1, N_X)), np.empty(N)
    sl.observe_update(rng, loop.est, loop.chan, x0)
    k, s, w = cyc.run_cycle_on_estimates(rng, loop.est, loop.chan, p.Ai, p.Bi, p.Af, p.Bf,
                                         p.n_imp, plan.gains, plan.target, eta, eps,
                                         p.sqrt_kappa, x0, 0, 1,
                                         g7["b0"] if b0 is None else b0, g7["v0"], g7["g"],
                                         p.dt, ox, oxh, ou)
    return int(k), s, ox, oxh, ou


@pytest.mark.parametrize("H", [np.eye(3), np.eye(3)[:2]], ids=["r,r_dot,f", "r,r_dot"])
def test_noise_free_channel_without_delay_is_the_fully_observed_cycle(g7, H):
    """No observation noise, no delay, every direction the motor noise moves observed: the
    estimate is the state (the filter's prior variance lies along ``B`` alone, which the
    observation pins), so the cycle is the simulation's ``cyc.run_cycle`` on the state.

    Tolerance 1e-12 (relative to the state's size): the two differ by the rounding of the
    filter's gain (a few ulps a step, carried through one cycle of ~360 stable steps)."""
    p, plan, x0 = g7["plant"], g7["plan"], g7["x0"]
    N = plan.n_steps
    rng = np.random.default_rng(3)
    eps, eta = rng.standard_normal(N), 1e-3 * rng.standard_normal((N, 2))
    rx, ru = np.empty((N + 1, N_X)), np.empty(N)
    k_ref, s_ref, _ = cyc.run_cycle(p.Ai, p.Bi, p.Af, p.Bf, p.n_imp, plan.gains,
                                     plan.target, eta, eps, p.sqrt_kappa, x0, p.ip, p.iv,
                                     g7["b0"], g7["v0"], g7["g"], p.dt, rx, ru)
    loop = sl.sensory_loop(ObservationModel(H=H), p.Af, p.dt, x0)
    k, s, ox, oxh, ou = _cycle(g7, loop, np.random.default_rng(0), eps, eta)
    assert k == k_ref
    n = k + 1 if k >= 0 else N + 1
    scale = np.abs(rx[:n]).max(axis=0)
    assert np.all(np.abs(ox[:n] - rx[:n]).max(axis=0) <= 1e-12 * scale)
    assert np.all(np.abs(oxh[:n] - ox[:n]).max(axis=0) <= 1e-12 * scale)
    assert np.abs(ou[:n - 1] - ru[:n - 1]).max() <= 1e-12 * np.abs(ru).max()
    assert abs(s - s_ref) <= 1e-12


def _augmented_kf(p, d, H, R):
    """The Kalman filter on X = [x_t; x_{t-1}; ...; x_{t-d}] (plain numpy): returns its
    ``update(X, P, y)`` and ``predict(X, P, A, c, g)``."""
    n = N_X * (d + 1)
    Ha = np.zeros((H.shape[0], n))
    Ha[:, d * N_X:] = H
    shift = np.zeros((n, n))
    for j in range(d):
        shift[(j + 1) * N_X:(j + 2) * N_X, j * N_X:(j + 1) * N_X] = np.eye(N_X)

    def update(X, P, y):
        S = Ha @ P @ Ha.T + R
        K = np.linalg.solve(S, Ha @ P).T
        X = X + K @ (y - Ha @ X)
        P = P - K @ S @ K.T
        return X, 0.5 * (P + P.T)

    def predict(X, P, A, c, gv):
        Aa = shift.copy()
        Aa[:N_X, :N_X] = A
        ca = np.zeros(n)
        ca[:N_X] = c
        ga = np.zeros(n)
        ga[:N_X] = gv
        return Aa @ X + ca, Aa @ P @ Aa.T + np.outer(ga, ga)

    return update, predict


@pytest.mark.parametrize("internal", [False, True], ids=["", "internal noise"])
@pytest.mark.parametrize("d", [0, 5, 11])
def test_delay_compensated_estimate_is_the_augmented_kalman_filter(g7, d, internal):
    """Additive observation noise (and the control-dependent motor noise, a known covariance
    once the command is known): the delayed filter and its prediction through the stored
    steps give the same conditional mean as the Kalman filter on the delay-augmented state
    (its first block), step for step, through the impact phase and into the free phase.

    With internal estimation noise (Todorov 2005; ``ocbounce.numerics.estimation``: on the estimate
    of
    the current state only), the reference adds the same draw ``eta_t`` to the current block
    of its estimate after each update and ``Omega^eta`` to that block's covariance; the
    simulation's filter receives it in the delayed estimate ``d`` samples later, when the
    window's step into ``x_t`` leaves the window. The draws are the kernel's (a twin generator:
    the observation noise's ``k`` normals, then the ``n`` of ``eta``).

    Tolerance 1e-10 relative: two different sequences of floating-point operations on the
    same conditional mean (condition numbers of the innovation covariances ~1e3)."""
    p, plan, x0 = g7["plant"], g7["plan"], g7["x0"]
    H, sd = np.eye(3)[:2], np.array([1e-3, 1e-2])
    esd = np.array([1e-5, 1e-4, 1e-3]) if internal else np.zeros(3)
    obs = ObservationModel(H=H, noise_sd=tuple(sd), delay=d * p.dt,
                           estimation_noise=tuple(esd))
    loop = sl.sensory_loop(obs, p.Af, p.dt, x0)
    update, predict = _augmented_kf(p, d, H, np.diag(sd ** 2))
    X = np.tile(x0, d + 1)
    P = np.zeros((X.size, X.size))
    rng = np.random.default_rng(11)
    twin = np.random.default_rng(11)
    eps = np.random.default_rng(12).standard_normal(plan.n_steps)
    x = x0.copy()
    n = N_X
    scale = np.array([0.5, 3.0, 30.0])  # m, m/s, N: the size of the racket's state
    worst = 0.0
    for k in range(plan.n_steps):
        sl.observe_update(rng, loop.est, loop.chan, x)
        X, P = update(X, P, loop.chan[7].copy())
        twin.standard_normal(H.shape[0])  # the observation noise of y
        if internal:
            X[:n] += esd * twin.standard_normal(n)
            P[:n, :n] += np.diag(esd ** 2)
        worst = max(worst, np.max(np.abs(loop.x_hat - X[:n]) / scale),
                    np.max(np.abs(loop.m - X[d * n:]) / scale))
        if d:
            assert np.allclose(loop.P, P[d * n:, d * n:], rtol=1e-8, atol=1e-14)
            assert np.allclose(sl.current_error_cov(loop), P[:n, :n], rtol=1e-8, atol=1e-14)
        phase = "i" if k < p.n_imp else "f"
        A, Bv = (p.Ai, p.Bi) if phase == "i" else (p.Af, p.Bf)
        L = plan.gains[k]
        u = -(L[:n] @ loop.x_hat + L[n:n + 2] @ plan.target + L[n + 2])
        w = u * (1 + p.sqrt_kappa * eps[k])
        c = A[:, -1] + Bv * u
        gv = p.sqrt_kappa * abs(u) * Bv
        sl.push_step(loop.est, loop.chan, np.ascontiguousarray(A), c, gv, phase == "f", x)
        X, P = predict(X, P, A[:, :n], c, gv)
        x = A[:, :n] @ x + A[:, -1] + Bv * w
    assert worst <= 1e-10


@pytest.mark.parametrize("k_out, delay", [(1, 0.022), (2, 0.0), (2, 0.01), (3, 0.01)],
                         ids=["r; 22 ms", "r, r_dot; 0", "r, r_dot; 10 ms", "r, r_dot, f; 10 ms"])
def test_run_cycle_is_the_step_by_step_estimator(g7, k_out, delay):
    """``run_cycle`` (observation, command, step, estimator, written out in one compiled loop,
    for the racket's literal sizes with one or two outputs, on the arrays' sizes otherwise)
    equals the kernels called one by one (the previous test's loop), with every noise of the
    channel on, to rounding (1e-13 relative to the terms; the two evaluate ``L z`` in another
    order)."""
    p, plan, x0 = g7["plant"], g7["plan"], g7["x0"]
    obs = ObservationModel(H=np.eye(3)[:k_out], noise_sd=(2e-3, 2e-2, 0.1)[:k_out],
                           state_noise=0.1, estimation_noise=(1e-4, 1e-3, 1e-2), delay=delay)
    N = plan.n_steps
    eps = np.random.default_rng(5).standard_normal(N)
    eta = np.zeros((N, 2))
    loop = sl.sensory_loop(obs, p.Af, p.dt, x0)
    k, s, ox, oxh, ou = _cycle(g7, loop, np.random.default_rng(7), eps, eta, b0=100.0)
    assert k == -1
    ref = sl.sensory_loop(obs, p.Af, p.dt, x0)
    rng = np.random.default_rng(7)
    x = x0.copy()
    n = N_X
    for k in range(N):
        sl.observe_update(rng, ref.est, ref.chan, x)
        assert np.allclose(ref.x_hat, oxh[k], rtol=1e-13, atol=1e-15)
        A, Bv = (p.Ai, p.Bi) if k < p.n_imp else (p.Af, p.Bf)
        L = plan.gains[k]
        u = -(L[:n] @ ref.x_hat + L[n:n + 2] @ plan.target + L[n + 2])
        size = np.abs(L[:n] * ref.x_hat).sum() + np.abs(L[n:n + 2] * plan.target).sum()
        assert abs(u - ou[k]) <= 1e-13 * size  # u = -L z cancels terms of size `size`
        w = u * (1 + p.sqrt_kappa * eps[k])
        sl.push_step(ref.est, ref.chan, np.ascontiguousarray(A), A[:, -1] + Bv * u,
                     p.sqrt_kappa * abs(u) * Bv, k >= p.n_imp, x)
        x = A[:, :n] @ x + A[:, -1] + Bv * w
    assert np.allclose(x, ox[N], rtol=1e-12)


def test_error_covariance_matches_the_filter_monte_carlo(g7):
    """Monte Carlo (fixed seed): the normalized squared error of the delayed estimate,
    ``e' P^{-1} e``, and of the current one with the covariance carried through the window
    (``current_error_cov``), are chi-square with 3 degrees of freedom given the observations
    (a conditionally Gaussian system: the motor noise's variance is known once the command is),
    so their means over M trials are 3 with SD sqrt(6 / M); the bound is 4 SD (a false alarm
    probability ~6e-5). M = 1500 cycles of 359 steps, 22-ms delay, no contact (the ball far
    above)."""
    p, plan, x0 = g7["plant"], g7["plan"], g7["x0"]
    obs = ObservationModel(H=np.eye(3)[:2], noise_sd=(1e-3, 1e-2), delay=0.022)
    N, M = plan.n_steps, 1500
    d = 11
    rng = np.random.default_rng(2026)
    loop = sl.sensory_loop(obs, p.Af, p.dt, x0)
    nees_d, nees_c = np.empty(M), np.empty(M)
    for i in range(M):
        loop.reset(x0)
        eps = rng.standard_normal(N)
        k, s, ox, oxh, ou = _cycle(g7, loop, rng, eps, np.zeros((N, 2)), b0=100.0)
        e = ox[N - d] - loop.m
        nees_d[i] = e @ np.linalg.solve(loop.P, e)
        ec = ox[N] - oxh[N]
        nees_c[i] = ec @ np.linalg.solve(sl.current_error_cov(loop), ec)
    bound = 4 * np.sqrt(6 / M)
    assert abs(nees_d.mean() - 3) <= bound, nees_d.mean()
    assert abs(nees_c.mean() - 3) <= bound, nees_c.mean()


def test_bad_inputs_are_refused(g7):
    p = g7["plant"]
    with pytest.raises(ProblemError, match="observation.H"):
        sl.sensory_loop(ObservationModel(H=np.eye(2)), p.Af, p.dt)
    with pytest.raises(ProblemError, match="delay"):
        sl.sensory_loop(ObservationModel(H=np.eye(3), delay=0.021), p.Af, p.dt)
    with pytest.raises(ProblemError, match="observation"):
        sl.sensory_loop("r", p.Af, p.dt)
    loop = sl.sensory_loop(ObservationModel(H=np.eye(3)), p.Af, p.dt)
    with pytest.raises(ProblemError, match="x0"):
        loop.reset(np.zeros(2))
    with pytest.raises(ProblemError, match="x0"):
        loop.reset(np.array([0.0, np.nan, 0.0]))
