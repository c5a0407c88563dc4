"""The sensory channel and the estimator against independent mathematics.

Two systems: a small generic one (a damped point mass ``[p, v]`` with a constant state, 40
steps), and the racket cycle of ronsse2010 at g7 on the paper's 2-ms grid. Every reference
below is computed in this file by plain numpy recursions, not by ``ocbounce.numerics.estimation``.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from ocbounce.errors import ProblemError
from ocbounce.numerics.discretize import augmented_initial_state, cycle_grid
from ocbounce.numerics.estimation import (
    backward_pass,
    cycle_system,
    forward_pass,
    fully_observed_gains,
    solve_cycle,
    solve_estimation,
)
from ocbounce.numerics.estimation_kernels import closed_loop_batch, closed_loop_cycle
from ocbounce.statement.sensing import (
    APPARATUS_DELAY,
    ObservationModel,
    apparatus_delay,
    delay_augmented_system,
    delay_steps,
    sensory_channel,
)

ROOT = Path(__file__).resolve().parents[1]
DT = 0.01
N_GEN = 40


# --------------------------------------------------------------------------------------------
# The systems
# --------------------------------------------------------------------------------------------


def generic(kappa: float = 0.2, observation: ObservationModel | None = None,
            process_sd: float = 0.0):
    """z = [p, v, 1]: a damped point mass driven by u, target p = 0.3 at the end."""
    A = np.array([[1.0, DT, 0.0], [0.0, 1.0 - 0.5 * DT, 0.0], [0.0, 0.0, 1.0]])
    B = np.array([[0.5 * DT ** 2], [DT], [0.0]])
    W = np.zeros((4, 4))
    W[0, 0] = 0.1 * DT  # running position cost about 0
    W[3, 3] = 1e-3 * DT  # energy
    F = np.array([[1.0, 0.0, -0.3], [0.0, 0.3, 0.0]])  # (p - 0.3), 0.3 v
    Wf = F.T @ F
    obs = observation or ObservationModel(H=np.eye(2), noise_sd=(0.01, 0.05))
    Q = None if process_sd == 0 else process_sd ** 2 * np.diag([0.0, 1.0])
    sys = delay_augmented_system(np.repeat(A[None], N_GEN, 0), np.repeat(B[None], N_GEN, 0),
                                 np.repeat(W[None], N_GEN, 0), Wf, obs, DT, kappa=kappa,
                                 process_cov=Q)
    X0 = sys.initial_state(np.array([0.0, 0.0, 1.0]))
    return sys, X0


@pytest.fixture(scope="module")
def g7():
    from formulations import ronsse2010

    problem = ronsse2010.build(gravity="g7")
    return problem, cycle_grid(problem, 0.002)


@pytest.fixture(scope="module")
def g7_lqg(g7):
    from ocbounce.backends.lqg import LQGBackend

    problem, _ = g7
    return LQGBackend().solve(problem, dt=0.002, refine=False)


def lqr_gains(sys, control_noise: str = "current"):
    """The fully observed law written out (Eqs 10-11), or the noise-free limit of the one-step
    predictor: the control-noise term uses Q_{t+1} + A' S_{t+2} A (W_f at the end)."""
    n, N = sys.n, sys.N
    S = sys.Wf.copy()
    Phi_next = sys.Wf.copy()  # Q_{t+1} + A' S_{t+2} A for t = N - 1
    L = np.empty((N, sys.m, n))
    for t in range(N - 1, -1, -1):
        A, B, W = sys.A[t], sys.B[t], sys.W[t]
        C = sys.C[t, 0]
        noise_w = S if control_noise == "current" else Phi_next
        H = W[n:, n:] + B.T @ S @ B + C.T @ noise_w @ C
        G = B.T @ S @ A + W[n:, :n]
        L[t] = np.linalg.solve(H, G)
        Phi_next = W[:n, :n] + A.T @ S @ A
        S = W[:n, :n] + A.T @ S @ A - G.T @ L[t]
        S = 0.5 * (S + S.T)
    return L


def predictor_limit_cost(sys, L, X0):
    """Expected cost of the law L when y_t = x_t exactly and u_t = -L x_hat_{t|t-1}: the
    estimate is A x_{t-1} + B u_{t-1}; its error is the motor noise of the last step,
    independent of the estimate."""
    n, N = sys.n, sys.N
    m = X0.copy()
    P = np.zeros((n, n))  # covariance of the estimate
    E = np.zeros((n, n))  # covariance of its error
    J = 0.0
    for t in range(N):
        A, B, W, C = sys.A[t], sys.B[t], sys.W[t], sys.C[t, 0]
        Gam = np.vstack([np.eye(n), -L[t]])
        M = P + np.outer(m, m)
        J += np.trace(Gam.T @ W @ Gam @ M) + np.trace(W[:n, :n] @ E)
        Euu = L[t] @ M @ L[t].T
        Acl = A - B @ L[t]
        P = Acl @ P @ Acl.T + A @ E @ A.T
        m = Acl @ m
        E = C @ Euu @ C.T
    J += np.trace(sys.Wf @ (P + np.outer(m, m) + E))
    return J


# --------------------------------------------------------------------------------------------
# The observation model
# --------------------------------------------------------------------------------------------


def test_observation_model_validation():
    with pytest.raises(ProblemError, match="noise_sd"):
        ObservationModel(H=np.eye(3), noise_sd=-1.0)
    with pytest.raises(ProblemError, match="noise_sd"):
        ObservationModel(H=np.eye(3), noise_sd=(1.0, 2.0))
    with pytest.raises(ProblemError, match="delay"):
        ObservationModel(H=np.eye(3), delay=True)
    with pytest.raises(ProblemError, match="H"):
        ObservationModel(H=[[np.nan, 0, 0]])
    with pytest.raises(ProblemError, match="H"):
        ObservationModel(H=np.eye(3, dtype=bool))
    with pytest.raises(ProblemError, match="outputs"):
        ObservationModel(H=np.eye(2), outputs=("r",))
    with pytest.raises(ProblemError, match="estimation_noise"):
        ObservationModel(H=np.eye(3), estimation_noise=np.inf)
    with pytest.raises(ProblemError, match="delay") as e:
        delay_steps(0.021, 0.002)
    assert e.value.value == 0.021 and "0.02 s or 0.022 s" in str(e.value)
    assert delay_steps(0.022, 0.002) == 11
    assert apparatus_delay() == APPARATUS_DELAY == 0.022
    assert apparatus_delay(0.1) == pytest.approx(0.122)
    assert sensory_channel() is None
    ch = sensory_channel("apparatus", 1e-3)
    assert ch == ObservationModel.racket(position_sd=1e-3, delay=0.022)
    with pytest.raises(ProblemError, match="sensory_delay"):
        sensory_channel("display")
    with pytest.raises(ProblemError, match="sensory_delay"):
        sensory_channel(-0.01)


def test_observation_model_is_a_value():
    """Equal models compare and hash equal (usable in a frozen problem statement), pickle
    round-trips (worker processes), and the noise is stored as stated."""
    import pickle

    a = ObservationModel.racket(position_sd=1e-3, velocity_sd=1e-2, delay=apparatus_delay())
    b = ObservationModel(H=[[1, 0, 0], [0, 1, 0]], outputs=("r", "r_dot"),
                         noise_sd=(1e-3, 1e-2), delay=0.022)
    assert a == b and hash(a) == hash(b)
    assert a != ObservationModel.racket(position_sd=1e-3)
    assert pickle.loads(pickle.dumps(a)) == a
    assert np.array_equal(a.observation_cov, np.diag([1e-6, 1e-4]))
    assert not a.H.flags.writeable


def test_delay_augmentation_is_a_shift():
    """y_t sees x_{t-d}: on a deterministic run of the augmented system, H X_t equals the plant
    state d steps earlier (exact arithmetic on copies: equal bits)."""
    obs = ObservationModel(H=[[1.0, 0.0]], noise_sd=0.01, delay=3 * DT)
    sys, X0 = generic(observation=obs)
    assert sys.d == 3 and sys.n == 3 + 3 * 2
    X = [X0]
    for t in range(10):
        X.append(sys.A[t] @ X[-1] + sys.B[t] @ [1.0])
    for t in range(3, 11):
        assert (sys.H @ X[t])[0] == X[t - 3][0]


# --------------------------------------------------------------------------------------------
# (a) channel off: today's lqg bit for bit
# --------------------------------------------------------------------------------------------


def test_channel_off_is_lqg_bit_for_bit(g7, g7_lqg):
    problem, grid = g7
    res = solve_cycle(problem, grid, None)
    sol = g7_lqg
    assert res.impact_time == sol.impact_time
    assert res.cost == sol.cost
    assert np.array_equal(res.gains[:, 0], sol.extras["gains"])
    assert np.array_equal(res.costs, sol.extras["cost_curve"])
    assert res.estimate is None and res.converged


# --------------------------------------------------------------------------------------------
# (b) current-state estimator, observation noise -> 0: the fully observed law
# --------------------------------------------------------------------------------------------


def test_current_estimator_limit_generic():
    """Noise SD s: the filter gain is I - O(s^2 / var(motor noise)), so with s = 1e-9 against
    a motor-noise SD of ~1e-4 the law and cost differ from the fully observed ones by ~1e-10
    relative at most; 1e-8 is asserted. With s = 1e-2 the difference must be visible (the
    premise: the limit is approached, not met by construction)."""
    sys0, X0 = generic()
    L_ref = lqr_gains(sys0, "current")
    assert np.allclose(fully_observed_gains(sys0)[0], L_ref, rtol=1e-12, atol=0)
    for sd, close in ((1e-9, True), (1e-2, False)):
        obs = ObservationModel(H=np.eye(2), noise_sd=sd)
        sys, X0 = generic(observation=obs)
        res = solve_estimation(sys, X0, pattern="current")
        assert res.converged
        ref = forward_pass(sys, L_ref, X0, "current")  # same law, estimator exact in the limit
        gain_err = np.abs(res.L - L_ref).max() / np.abs(L_ref).max()
        J_fo = _fully_observed_cost(sys, L_ref, X0)
        cost_err = abs(res.cost - J_fo) / J_fo
        if close:
            assert gain_err < 1e-8 and cost_err < 1e-8, (gain_err, cost_err)
            assert abs(ref.cost - J_fo) / J_fo < 1e-8
        else:
            assert gain_err > 1e-6 and cost_err > 1e-6


def _fully_observed_cost(sys, L, X0):
    """Expected cost of u = -L x, x observed exactly (moment recursion with the motor noise)."""
    n = sys.n
    m, P, J = X0.copy(), np.zeros((n, n)), 0.0
    for t in range(sys.N):
        A, B, W, C = sys.A[t], sys.B[t], sys.W[t], sys.C[t, 0]
        Gam = np.vstack([np.eye(n), -L[t]])
        M = P + np.outer(m, m)
        J += np.trace(Gam.T @ W @ Gam @ M)
        Acl = A - B @ L[t]
        P = Acl @ P @ Acl.T + C @ (L[t] @ M @ L[t].T) @ C.T + sys.process_cov[t]
        m = Acl @ m
    return J + np.trace(sys.Wf @ (P + np.outer(m, m)))


def test_current_estimator_limit_g7(g7, g7_lqg):
    """On the racket cycle (window of +-4 grid horizons about the lqg T*): T* equal, the law of
    T* and every horizon's cost within 1e-8 relative of the fully observed lqg (noise SD 1e-9
    against motor-noise SDs of ~1e-3: the gap is O(1e-12))."""
    problem, grid = g7
    sol = g7_lqg
    N_star = int(round(sol.impact_time / grid.dt))
    Ns = np.arange(N_star - 4, N_star + 5)
    res = solve_cycle(problem, grid, ObservationModel(H=np.eye(3), noise_sd=1e-9),
                      horizons=Ns, pattern="current", search="scan")
    assert res.impact_time == sol.impact_time
    L = res.gains[:, 0, :6]
    assert np.abs(L - sol.extras["gains"]).max() / np.abs(L).max() < 1e-8
    assert abs(res.cost - sol.cost) / sol.cost < 1e-8
    curve = dict(zip(np.round(sol.extras["impact_times"] / grid.dt).astype(int),
                     sol.extras["cost_curve"], strict=True))
    ref = np.array([curve[int(N)] for N in Ns])
    assert np.abs(res.costs - ref).max() / sol.cost < 1e-8


@pytest.mark.slow
def test_current_estimator_limit_g7_full_scan(g7, g7_lqg):
    """The same over every admissible grid horizon (202 at g7): T* equal and every cost of the
    landscape within 1e-8 relative of the lqg's (noise SD 1e-9)."""
    problem, grid = g7
    sol = g7_lqg
    res = solve_cycle(problem, grid, ObservationModel(H=np.eye(3), noise_sd=1e-9),
                      search="scan")
    assert res.impact_time == sol.impact_time
    assert np.array_equal(res.horizons * grid.dt, sol.extras["impact_times"])
    assert np.abs(res.costs - sol.extras["cost_curve"]).max() / sol.cost < 1e-8


# --------------------------------------------------------------------------------------------
# (c) one-step predictor, observation noise -> 0: its own law
# --------------------------------------------------------------------------------------------


def test_predictor_limit_generic():
    """The predictor's noise-free limit is the recursion with C'(Q + A'SA)_{t+1}C in place of
    C'S_{t+1}C (written in this file), with the cost of that information pattern (its own
    moment recursion here). Noise SD 1e-9 against motor noise ~1e-4: 1e-8 asserted; and the
    limit law must differ from the fully observed one (premise)."""
    sys, X0 = generic(observation=ObservationModel(H=np.eye(2), noise_sd=1e-9))
    L_pred = lqr_gains(sys, "predictor")
    L_fo = lqr_gains(sys, "current")
    assert np.abs(L_pred - L_fo).max() / np.abs(L_fo).max() > 1e-4
    res = solve_estimation(sys, X0, pattern="predictor")
    assert res.converged
    assert np.abs(res.L - L_pred).max() / np.abs(L_pred).max() < 1e-8
    J_ref = predictor_limit_cost(sys, L_pred, X0)
    assert abs(res.cost - J_ref) / J_ref < 1e-8
    assert res.cost > _fully_observed_cost(sys, L_fo, X0)  # it knows less


def test_predictor_limit_g7(g7, g7_lqg):
    """The same on the racket cycle at the lqg T* (noise SD 1e-9; 1e-8 asserted)."""
    problem, grid = g7
    N = int(round(g7_lqg.impact_time / grid.dt))
    sys = cycle_system(grid, N, ObservationModel(H=np.eye(3), noise_sd=1e-9))
    X0 = sys.initial_state(augmented_initial_state(problem, N * grid.dt)[0])
    res = solve_estimation(sys, X0, pattern="predictor")
    L_pred = lqr_gains(sys, "predictor")
    assert np.abs(res.L - L_pred).max() / np.abs(L_pred).max() < 1e-8
    J_ref = predictor_limit_cost(sys, L_pred, X0)
    assert abs(res.cost - J_ref) / J_ref < 1e-8
    assert (res.cost - g7_lqg.cost) / g7_lqg.cost > 1e-5


# --------------------------------------------------------------------------------------------
# (d) additive noise only: Kalman filter and certainty-equivalent LQR (separation)
# --------------------------------------------------------------------------------------------


def kalman_gains(sys, pattern):
    """The standard finite-horizon Kalman filter of the augmented system from a known x_0."""
    n, N = sys.n, sys.N
    H, R = sys.H, sys.obs_cov
    Sig = np.zeros((n, n))  # prior covariance of x_0
    K = np.empty((N, n, H.shape[0]))
    for t in range(N):
        S = H @ Sig @ H.T + R
        if pattern == "current":
            K[t] = Sig @ H.T @ np.linalg.inv(S)
            post = (np.eye(n) - K[t] @ H) @ Sig
            Sig = sys.A[t] @ post @ sys.A[t].T + sys.process_cov[t]
        else:
            K[t] = sys.A[t] @ Sig @ H.T @ np.linalg.inv(S)
            Sig = (sys.A[t] - K[t] @ H) @ Sig @ sys.A[t].T + sys.process_cov[t]
    return K


@pytest.mark.parametrize("pattern", ["current", "predictor"])
def test_separation_additive_noise(pattern):
    """kappa = 0, no state-dependent or internal noise: K is the Kalman filter and L the LQR
    (each written in this file), after one iteration. The two compute the same algebra in a
    different order: 1e-10 relative (conditioning of the 9x9 systems ~1e4)."""
    obs = ObservationModel(H=[[1.0, 0.0]], noise_sd=0.02, delay=2 * DT)
    sys, X0 = generic(kappa=0.0, observation=obs, process_sd=0.3)
    res = solve_estimation(sys, X0, pattern=pattern)
    assert res.converged and res.iterations <= 2
    L_lqr = lqr_gains(sys, "current")
    K_kf = kalman_gains(sys, pattern)
    assert np.abs(res.L - L_lqr).max() / np.abs(L_lqr).max() < 1e-10
    assert np.abs(res.K - K_kf).max() / np.abs(K_kf).max() < 1e-10
    assert np.abs(K_kf).max() > 0.1  # the filter does something


# --------------------------------------------------------------------------------------------
# (e) Monte Carlo closed loop (the compiled kernel) against the predicted moments
# --------------------------------------------------------------------------------------------


def _mc_check(sys, res, X0, n_trials, seed):
    """Mean cost within 4.5 standard errors (a false alarm 7e-6) and every entry of the
    terminal plant-state covariance within 5 standard errors of a sample covariance,
    sqrt((C_ii C_jj + C_ij^2) / n) (Gaussian formula; the states are close to Gaussian)."""
    costs, x_end, _ = closed_loop_batch(sys, res.L, res.K, X0, n_trials, pattern=res.pattern,
                                        seed=seed)
    se = costs.std(ddof=1) / np.sqrt(n_trials)
    z = (costs.mean() - res.cost) / se
    assert abs(z) < 4.5, z
    nx = sys.n_x
    C = res.forward.state_cov()[-1][:nx, :nx]
    Ch = np.cov(x_end[:, :nx].T)
    se_c = np.sqrt((np.outer(np.diag(C), np.diag(C)) + C ** 2) / n_trials)
    assert np.all(np.abs(Ch - C) < 5 * se_c), (Ch - C) / se_c
    mean = res.forward.state_mean()[-1][:nx]
    assert np.all(np.abs(x_end[:, :nx].mean(0) - mean) < 5 * np.sqrt(np.diag(C) / n_trials))
    return z


@pytest.mark.parametrize("pattern", ["current", "predictor"])
def test_monte_carlo_generic(pattern):
    """20,000 trials, every noise on: control-dependent, additive motor, additive and
    state-dependent observation noise, internal estimation noise, a delay of 2 steps."""
    obs = ObservationModel(H=np.eye(2), noise_sd=(0.01, 0.05), state_noise=(0.2, 0.1),
                           estimation_noise=(1e-3, 1e-2), delay=2 * DT)
    sys, X0 = generic(kappa=0.3, observation=obs, process_sd=0.2)
    res = solve_estimation(sys, X0, pattern=pattern)
    assert res.converged
    assert abs(res.quadratic_form_cost - res.cost) / res.cost < 1e-9
    _mc_check(sys, res, X0, 20_000, seed=7)


def _g7_noisy(g7, N):
    problem, grid = g7
    obs = ObservationModel(H=np.eye(3)[:2], noise_sd=(2e-3, 2e-2), state_noise=0.1,
                           estimation_noise=(1e-4, 1e-3, 1e-3), delay=apparatus_delay())
    sys = cycle_system(grid, N, obs)
    X0 = sys.initial_state(augmented_initial_state(problem, N * grid.dt)[0])
    return sys, X0


def test_monte_carlo_g7_fast(g7):
    """The racket cycle with the 22-ms display delay (n = 39), 2,000 trials of a 100-step
    horizon (the fast version of the slow test below)."""
    sys, X0 = _g7_noisy(g7, 100)
    res = solve_estimation(sys, X0, pattern="current", tol=1e-10)
    _mc_check(sys, res, X0, 2_000, seed=3)


@pytest.mark.slow
@pytest.mark.parametrize("pattern", ["current", "predictor"])
def test_monte_carlo_g7(g7, g7_lqg, pattern):
    """20,000 trials of the racket cycle at its lqg T* with the 22-ms delay and every noise."""
    N = int(round(g7_lqg.impact_time / g7[1].dt))
    sys, X0 = _g7_noisy(g7, N)
    res = solve_estimation(sys, X0, pattern=pattern, tol=1e-10)
    _mc_check(sys, res, X0, 20_000, seed=11)


def test_kernel_trajectory_matches_numpy():
    """With every noise off the compiled loop is the deterministic recursion x+ = A x + B u on
    the estimate x_hat = x (written here); the two sum the same products in a different order
    (the kernel skips zeros), so 1e-13 relative."""
    obs = ObservationModel(H=np.eye(2), noise_sd=0.0, delay=DT)
    sys, X0 = generic(kappa=0.0, observation=obs)
    L = fully_observed_gains(sys)[0]
    K = np.zeros((sys.N, sys.n, 2))
    X, XH, U, cost = closed_loop_cycle(sys, L, K, X0, pattern="current", seed=0)
    x = X0.copy()
    for t in range(sys.N):
        u = -L[t] @ x
        assert np.allclose(U[t], u, rtol=1e-13, atol=1e-15)
        x = sys.A[t] @ x + sys.B[t] @ u
    assert np.allclose(X[-1], x, rtol=1e-13, atol=1e-15)
    assert np.array_equal(X, XH)


# --------------------------------------------------------------------------------------------
# (f) the cost rises with the delay and the noise
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("pattern", ["current", "predictor"])
def test_cost_rises_with_delay_and_noise_generic(pattern):
    costs_d = []
    for d in range(5):
        obs = ObservationModel(H=np.eye(2), noise_sd=(0.01, 0.05), delay=d * DT)
        sys, X0 = generic(observation=obs)
        costs_d.append(solve_estimation(sys, X0, pattern=pattern).cost)
    assert np.all(np.diff(costs_d) > 0), costs_d
    costs_s = []
    for s in (0.0, 0.5, 1.0, 2.0):
        obs = ObservationModel(H=np.eye(2), noise_sd=(0.01, 0.05), state_noise=s * 0.2,
                               delay=DT)
        sys, X0 = generic(observation=obs)
        costs_s.append(solve_estimation(sys, X0, pattern=pattern).cost)
    assert np.all(np.diff(costs_s) > 0), costs_s
    costs_w = []
    for s in (0.25, 0.5, 1.0, 2.0):
        obs = ObservationModel(H=np.eye(2), noise_sd=(0.01 * s, 0.05 * s))
        sys, X0 = generic(observation=obs)
        costs_w.append(solve_estimation(sys, X0, pattern=pattern).cost)
    assert np.all(np.diff(costs_w) > 0), costs_w


@pytest.mark.slow
def test_cost_rises_with_delay_g7(g7, g7_lqg):
    """The racket cycle at the lqg T*: the fully observed cost, then 0, 4, 11 (22 ms) steps of
    delay with position and velocity seen through noise."""
    problem, grid = g7
    N = int(round(g7_lqg.impact_time / grid.dt))
    z0 = augmented_initial_state(problem, N * grid.dt)[0]
    costs = [g7_lqg.cost]
    for delay in (0.0, 0.008, apparatus_delay()):
        obs = ObservationModel(H=np.eye(3)[:2], noise_sd=(1e-3, 1e-2), delay=delay)
        sys = cycle_system(grid, N, obs)
        costs.append(solve_estimation(sys, sys.initial_state(z0), tol=1e-9).cost)
    assert np.all(np.diff(costs) > 0), costs


# --------------------------------------------------------------------------------------------
# The passes and the scan
# --------------------------------------------------------------------------------------------


def test_quadratic_form_equals_forward_cost():
    """For fixed gains the backward cost-to-go and the forward moments are two evaluations of
    the same expectation: equal to rounding (1e-11 relative) for both patterns."""
    obs = ObservationModel(H=np.eye(2), noise_sd=(0.01, 0.05), state_noise=0.2,
                           estimation_noise=1e-3, delay=DT)
    sys, X0 = generic(kappa=0.3, observation=obs, process_sd=0.2)
    L = fully_observed_gains(sys)[0]
    for pattern in ("current", "predictor"):
        fw = forward_pass(sys, L, X0, pattern)
        bw = backward_pass(sys, fw.K, pattern)
        fw2 = forward_pass(sys, bw.L, X0, pattern)
        # evaluate bw.L with the filter fw.K by the backward form, and forward with fw.K fixed
        w = np.concatenate([X0, np.zeros(sys.n)])
        form = float(w @ bw.P0 @ w) + bw.s0
        assert fw2.cost <= form * (1 + 1e-12)  # the new filter can only help
        assert abs(form - _forward_fixed(sys, bw.L, fw.K, X0, pattern)) / form < 1e-11


def _forward_fixed(sys, L, K, X0, pattern):
    """Monte-Carlo-free evaluation of fixed (L, K) by the moments of [x; x_hat] (a different
    coordinate system from the library's [x_hat; e])."""
    n = sys.n
    H, R, E = sys.H, sys.obs_cov, sys.est_cov
    mu = np.concatenate([X0, X0])
    Sig = np.zeros((2 * n, 2 * n))
    I = np.eye(n)
    Z = np.zeros((n, n))

    def update(mu, Sig, Kt):
        M = Sig + np.outer(mu, mu)
        Phi = np.block([[I, Z], [Kt @ H, I - Kt @ H]])
        V = Kt @ (R + sum(Dj @ M[:n, :n] @ Dj.T for Dj in sys.D)) @ Kt.T + E
        return Phi @ mu, Phi @ Sig @ Phi.T + np.block([[Z, Z], [Z, V]])

    J = 0.0
    if pattern == "current":
        mu, Sig = update(mu, Sig, K[0])
    for t in range(sys.N):
        A, B, W, C = sys.A[t], sys.B[t], sys.W[t], sys.C[t, 0]
        Gam = np.block([[I, Z], [np.zeros((sys.m, n)), -L[t]]])
        M = Sig + np.outer(mu, mu)
        J += np.trace(Gam.T @ W @ Gam @ M)
        uu = L[t] @ M[n:, n:] @ L[t].T
        motor = np.block([[C @ uu @ C.T + sys.process_cov[t], Z], [Z, Z]])
        if pattern == "current":
            Phi = np.block([[A, -B @ L[t]], [Z, A - B @ L[t]]])
            mu, Sig = Phi @ mu, Phi @ Sig @ Phi.T + motor
            if t + 1 < sys.N:
                mu, Sig = update(mu, Sig, K[t + 1])
        else:
            Kt = K[t]
            Phi = np.block([[A, -B @ L[t]], [Kt @ H, A - B @ L[t] - Kt @ H]])
            V = Kt @ (R + sum(Dj @ M[:n, :n] @ Dj.T for Dj in sys.D)) @ Kt.T + E
            mu, Sig = Phi @ mu, Phi @ Sig @ Phi.T + motor + np.block([[Z, Z], [Z, V]])
    M = Sig + np.outer(mu, mu)
    return J + np.trace(sys.Wf @ M[:n, :n])


@pytest.mark.slow
def test_scan_warm_start_matches_cold(g7, g7_lqg):
    """Warm-started and independent solves of 5 horizons converge to the same costs: the tol of
    1e-12 on the relative change bounds the distance to the fixed point by ~1e-11 (the
    contraction factor of the iteration is ~0.5); 1e-9 asserted."""
    problem, grid = g7
    N_star = int(round(g7_lqg.impact_time / grid.dt))
    Ns = np.arange(N_star - 2, N_star + 3)
    obs = ObservationModel.racket(position_sd=1e-3, velocity_sd=1e-2)
    warm = solve_cycle(problem, grid, obs, horizons=Ns, warm_start=True, search="scan")
    cold = solve_cycle(problem, grid, obs, horizons=Ns, warm_start=False, search="scan")
    assert np.abs(warm.costs - cold.costs).max() / cold.costs.min() < 1e-9
    assert warm.impact_time == cold.impact_time
    assert warm.converged and cold.converged


def test_cost_terms_sum_to_the_cost(g7, g7_lqg):
    """The expected cost by term sums to the total (the same moments through factors of the
    terms instead of their sum: 1e-12 relative), each term is non-negative, and with the
    channel nearly off each term equals the lqg's expected term (1e-8, as in the limit test)."""
    from ocbounce.numerics.estimation import expected_cost_terms

    problem, grid = g7
    N = int(round(g7_lqg.impact_time / grid.dt))
    res = solve_cycle(problem, grid, ObservationModel(H=np.eye(3), noise_sd=1e-9), horizons=[N])
    terms = expected_cost_terms(grid, res)
    assert set(terms) == set(g7_lqg.cost_terms)
    assert abs(sum(terms.values()) - res.cost) / res.cost < 1e-12
    for k, v in g7_lqg.cost_terms.items():
        assert terms[k] >= 0
        assert abs(terms[k] - v) <= 1e-8 * g7_lqg.cost, k
    with pytest.raises(ProblemError, match="estimate"):
        expected_cost_terms(grid, solve_cycle(problem, grid, None, horizons=[N]))


def test_bad_inputs():
    sys, X0 = generic()
    with pytest.raises(ProblemError, match="pattern"):
        solve_estimation(sys, X0, pattern="smoother")
    with pytest.raises(ProblemError, match="tol"):
        solve_estimation(sys, X0, tol=True)
    with pytest.raises(ProblemError, match="max_iter"):
        solve_estimation(sys, X0, max_iter=0)
    with pytest.raises(ProblemError, match="X0"):
        solve_estimation(sys, X0[:2])
    bad = sys.A.copy()
    bad[3, 0, 0] = np.nan
    with pytest.raises(ProblemError, match="A"):
        delay_augmented_system(bad, sys.B, sys.W, sys.Wf, ObservationModel(H=np.eye(2)), DT)
    with pytest.raises(ProblemError, match="delay"):
        delay_augmented_system(sys.A, sys.B, sys.W, sys.Wf,
                               ObservationModel(H=np.eye(2), delay=0.015), DT)
    L = fully_observed_gains(sys)[0]
    with pytest.raises(ProblemError, match="seed"):
        closed_loop_cycle(sys, L, np.zeros((sys.N, sys.n, 2)), X0, seed=-1)
    with pytest.raises(ProblemError, match="n_trials"):
        closed_loop_batch(sys, L, np.zeros((sys.N, sys.n, 2)), X0, True)


@pytest.mark.slow
def test_docs_examples_run():
    """Every python block of docs/estimation.md runs."""
    text = (ROOT / "docs" / "estimation.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks
    for code in blocks:
        exec(compile(code, "docs/estimation.md", "exec"), {})
