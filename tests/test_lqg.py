"""The lqg backend against independent computations.

Tolerances: the scan and a separate recursion do the same floating-point work in a different
order (relative 1e-10); brute-force least squares and the Riccati recursion agree to the
conditioning of the stacked problem (~1e-9 in cost); Monte Carlo to 4 standard errors.
"""

import casadi as ca
import control
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as hst

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.backends.lqg import (
    LQGBackend,
    LQGOptions,
    evaluate_policy,
    monte_carlo_cost,
    riccati_step,
)
from ocbounce.errors import BackendNotFound, ProblemError, UnsupportedProblem
from ocbounce.numerics.discretize import integrated_cost, linear_quadratic, split_horizon, zoh
from ocbounce.results.solution import Status
from ocbounce.statement.problem import CostTerm, bound

CONDITIONS = ["g1", "g4", "g7"]


def separate_recursion(grid, N, delta=0.0):
    """S_0 of one horizon by its own backward recursion (how the paper's outer loop works)."""
    steps = grid.steps(N, delta)
    S = grid.model.terminal_total
    gains = []
    for st in reversed(steps):
        S, L, _ = riccati_step(S, st)
        gains.append(L)
    return S, np.array(gains[::-1]), steps


@pytest.mark.parametrize("cond", CONDITIONS)
@pytest.mark.parametrize("cost", ["per_step", "exact"])
def test_single_sweep_equals_separate_recursions(cond, cost):
    p = R.build(cond)
    be = LQGBackend()
    sol = be.solve(p, cost_discretization=cost, refine=False)
    grid = be.grid(p, LQGOptions(cost_discretization=cost))
    Ts, q = sol.extras["impact_times"], sol.extras["cost_curve"]
    idx = np.unique(np.r_[0, np.arange(0, len(Ts), max(1, len(Ts) // 12)), len(Ts) - 1])
    for i in idx:
        N = int(round(Ts[i] / grid.dt))
        S, _, _ = separate_recursion(grid, N)
        z = be.initial_state(p, Ts[i])[0]
        assert z @ S @ z == pytest.approx(q[i], rel=1e-10)


def test_free_time_takes_the_global_minimum_on_the_descending_branch(problem_g7):
    sol = ocbounce.solve(problem_g7, "lqg", refine=False)
    Ts, q = sol.extras["impact_times"], sol.extras["cost_curve"]
    lo, hi = problem_g7.admissible_impact_times()
    assert Ts[0] >= lo - 1e-12 and Ts[-1] <= hi + 1e-12
    assert sol.impact_time == Ts[np.argmin(q)]
    assert not sol.extras["on_bound"]
    # near the steady-state period of Eq 5 (0.70 s at g7 for a 0.6 m drop)
    assert 0.6 < sol.impact_time < 0.8
    # refinement lowers the cost and stays within one grid step
    ref = ocbounce.solve(problem_g7, "lqg", refine=True)
    assert abs(ref.impact_time - sol.impact_time) <= 0.002
    assert ref.extras["quadratic_form_cost"] <= sol.extras["quadratic_form_cost"]


def test_the_rising_branch_holds_a_spurious_short_T_minimum(problem_g7):
    # Q(T) on the rising branch (hitting the rising ball) has its own minimum; the admissible
    # range of the free-time search excludes it.
    be = LQGBackend()
    apex = problem_g7["ball_velocity"] / problem_g7["gravity"]
    Ts = np.arange(0.032, apex, 0.006)
    q = np.array([be.solve(problem_g7, impact_time=T, refine=False).extras[
        "quadratic_form_cost"] for T in Ts])
    local_min = np.flatnonzero((q[1:-1] < q[:-2]) & (q[1:-1] < q[2:])) + 1
    assert local_min.size >= 1, "expected a local minimum on the rising branch"
    assert Ts[local_min[0]] < apex
    sol = ocbounce.solve(problem_g7, "lqg")
    assert sol.impact_time > apex


def test_refined_cost_is_continuous_across_grid_points(problem_g4):
    be = LQGBackend()
    T = 1.8
    q = [be.solve(problem_g4, impact_time=t).extras["quadratic_form_cost"]
         for t in (T - 1e-9, T, T + 1e-9)]
    assert q[0] == pytest.approx(q[1], rel=1e-7) and q[2] == pytest.approx(q[1], rel=1e-7)


@pytest.fixture(scope="module")
def problem_g4():
    return R.build("g4")


@pytest.mark.slow
@pytest.mark.parametrize("cond", ["g4", "g7"])
def test_c_zero_is_the_finite_horizon_lqr_of_brute_force_least_squares(cond):
    p = R.build(cond, signal_noise=0.0)
    be = LQGBackend()
    sol = be.solve(p, refine=False)
    grid = be.grid(p)
    N = len(sol.inputs[0])
    steps = grid.steps(N)
    z0 = be.initial_state(p, sol.impact_time)[0]
    # stack Z = Phi z0 + Gamma U and minimise the quadratic cost in U directly
    nz = 6
    Phi = np.zeros(((N + 1) * nz, nz))
    Gam = np.zeros(((N + 1) * nz, N))
    Phi[:nz] = np.eye(nz)
    for t, st in enumerate(steps):
        Phi[(t + 1) * nz:(t + 2) * nz] = st.A @ Phi[t * nz:(t + 1) * nz]
        Gam[(t + 1) * nz:(t + 2) * nz] = st.A @ Gam[t * nz:(t + 1) * nz]
        Gam[(t + 1) * nz:(t + 2) * nz, t] += st.B[:, 0]
    Hs = np.zeros((N, N))
    gs = np.zeros(N)
    c0 = 0.0
    for t, st in enumerate(steps):
        Zt, Gt = Phi[t * nz:(t + 1) * nz] @ z0, Gam[t * nz:(t + 1) * nz]
        E = np.zeros((nz + 1, N))
        E[:nz] = Gt
        E[nz, t] = 1.0
        e0 = np.r_[Zt, 0.0]
        Hs += E.T @ st.W @ E
        gs += E.T @ st.W @ e0
        c0 += e0 @ st.W @ e0
    Wf = grid.model.terminal_total
    ZN, GN = Phi[N * nz:] @ z0, Gam[N * nz:]
    Hs += GN.T @ Wf @ GN
    gs += GN.T @ Wf @ ZN
    c0 += ZN @ Wf @ ZN
    U = np.linalg.solve(Hs, -gs)
    J = U @ Hs @ U + 2 * gs @ U + c0
    assert sol.cost == pytest.approx(J, rel=1e-9)
    np.testing.assert_allclose(sol.inputs[0], U, rtol=0, atol=1e-7 * np.abs(U).max())
    assert sol.extras["nominal_cost"] == pytest.approx(sol.cost, rel=1e-12)  # no noise


@pytest.mark.parametrize("cost", ["per_step", "exact"])
def test_long_horizon_gains_tend_to_dlqr(cost):
    # Far from the impact only the rest and energy terms act; on the racket states the gain
    # tends to the infinite-horizon dlqr gain of the free-phase plant, the target gains to 0,
    # and the constant-state gain to the offset -K r0 (Eq 7's r0 handled exactly).
    p = R.build("g1", signal_noise=0.0, ball=(0.1, 6.0))
    be = LQGBackend()
    grid = be.grid(p, LQGOptions(cost_discretization=cost, signal_noise=False))
    S = grid.model.terminal_total
    for _ in range(6000):
        S, L, _ = riccati_step(S, grid.free)
    st = grid.free
    Q, N, Rr = st.W[:3, :3], st.W[:3, 6:], st.W[6:, 6:]
    K, _, _ = control.dlqr(st.A[:3, :3], st.B[:3], Q, Rr, N)
    np.testing.assert_allclose(L[0, :3], K[0], rtol=1e-8)
    assert np.abs(L[0, 3:5]).max() < 1e-8 * np.abs(K).max()
    assert L[0, 5] == pytest.approx(-K[0, 0] * p["rest_position"], rel=1e-7)


def test_zoh_matrices_match_control_c2d(problem_g7):
    model = linear_quadratic(problem_g7)
    for phase in ("impact", "free"):
        A, B = model.A[phase][:3, :3], model.B[phase][:3]
        sysd = control.c2d(control.ss(A, B, np.eye(3), np.zeros((3, 1))), 0.002, "zoh")
        Ad, Bd = zoh(A, B, 0.002)
        np.testing.assert_allclose(Ad, sysd.A, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(Bd, sysd.B, rtol=1e-12, atol=1e-16)


def test_van_loan_cost_equals_fine_quadrature(problem_g7):
    model = linear_quadratic(problem_g7)
    A, B = model.A["free"], model.B["free"]
    W = model.running_total
    h = 0.002
    Wd = integrated_cost(A, B, W, h)
    rng = np.random.default_rng(0)
    z, u = rng.standard_normal(6), rng.standard_normal()
    z[5] = 1.0
    # composite Simpson over 2000 sub-intervals of the exact ZOH trajectory
    s = np.linspace(0, h, 2001)
    vals = []
    for si in s:
        As, Bs = zoh(A, B, si) if si > 0 else (np.eye(6), np.zeros((6, 1)))
        zs = As @ z + Bs[:, 0] * u
        zu = np.r_[zs, u]
        vals.append(zu @ W @ zu)
    vals = np.array(vals)
    simpson = h / 6000 * (vals[0] + vals[-1] + 4 * vals[1:-1:2].sum() + 2 * vals[2:-1:2].sum())
    zu0 = np.r_[z, u]
    assert zu0 @ Wd @ zu0 == pytest.approx(simpson, rel=1e-10)


@pytest.mark.parametrize("cond", CONDITIONS)
def test_expected_cost_quadratic_form_equals_policy_evaluation(cond):
    sol = ocbounce.solve(R.build(cond))
    # both are exact; they differ by round-off: the quadratic form cancels ~3 digits
    assert sol.extras["quadratic_form_cost"] == pytest.approx(sol.cost, rel=1e-11)
    assert sum(sol.cost_terms.values()) == pytest.approx(sol.cost, rel=1e-14)
    assert sol.cost > sol.extras["nominal_cost"]  # the noise costs something


@pytest.fixture(scope="module")
def policy_g7():
    """The optimal grid policy of the g7 cycle: solution, steps, gains, z0, grid."""
    p = R.build("g7")
    be = LQGBackend()
    sol = be.solve(p, refine=False)
    grid = be.grid(p)
    steps = grid.steps(len(sol.inputs[0]))
    return sol, steps, sol.extras["gains"][:, None, :], be.initial_state(p, sol.impact_time)[0], \
        grid


@pytest.mark.slow
def test_expected_cost_matches_monte_carlo(policy_g7):
    sol, steps, gains, z0, grid = policy_g7
    J = monte_carlo_cost(steps, gains, z0, grid.model.terminal_total, 20000, rng=42)
    se = J.std(ddof=1) / np.sqrt(J.size)
    assert abs(J.mean() - sol.cost) < 4 * se
    # the noise part is resolved, not just the deterministic part
    assert (sol.cost - sol.extras["nominal_cost"]) > 10 * se


@pytest.mark.slow
def test_policy_evaluation_with_estimate_noise_matches_monte_carlo(policy_g7):
    sol, steps, gains, z0, grid = policy_g7
    Se = np.zeros((6, 6))
    Se[3, 3], Se[4, 4] = 0.03**2, 0.08**2  # Eq 12, n_pos and n_vel as SDs
    ev = evaluate_policy(steps, gains, z0, grid.model.terminal, estimate_cov=Se)
    J = monte_carlo_cost(steps, gains, z0, grid.model.terminal_total, 20000, rng=7,
                         estimate_cov=Se)
    se = J.std(ddof=1) / np.sqrt(J.size)
    assert abs(J.mean() - ev.expected_cost) < 4 * se
    assert ev.expected_cost > sol.cost


@pytest.mark.parametrize("scale", [1e-3, 1e-2, 1e-1])
def test_perturbing_the_gains_raises_the_expected_cost(policy_g7, scale):
    sol, steps, gains, z0, grid = policy_g7
    base = evaluate_policy(steps, gains, z0, grid.model.terminal).expected_cost
    assert base == pytest.approx(sol.cost, rel=1e-12)
    rng = np.random.default_rng(1)
    for _ in range(5):
        d = rng.standard_normal(gains.shape) * scale * np.abs(gains).mean(axis=0)
        pert = evaluate_policy(steps, gains + d, z0, grid.model.terminal).expected_cost
        assert pert > base


def test_lqg_solution_fields(problem_g7):
    sol = ocbounce.solve(problem_g7)
    n_t = len(sol.time)
    assert sol.states.shape == (3, n_t) and sol.inputs.shape == (1, n_t - 1)
    assert sol.time[0] == 0 and sol.time[-1] == pytest.approx(sol.impact_time, abs=1e-12)
    assert sol.extras["gains"].shape == (n_t - 1, 6)
    assert sol.success and sol.status is Status.OPTIMAL
    np.testing.assert_allclose(sol.states[:, 0], problem_g7.initial_state)
    # the racket arrives near the target (the terminal terms trade off against effort)
    tgt = sol.extras["target"]
    assert abs(sol.impact_state[0] - tgt[0]) < 5e-3 and abs(sol.impact_state[1] - tgt[1]) < 5e-3
    assert set(sol.summary()) >= {"backend", "status", "impact_time", "cost", "cost_terms"}
    df = sol.to_dataframe()
    assert list(df.columns) == ["time", "r", "r_dot", "f", "u"] and len(df) == n_t


# ------------------------------------------------------------------ refusals and bad input


def test_lqg_refuses_constraints(problem_g7):
    p = problem_g7.with_constraint(bound(problem_g7.symbols, "f", -1, 1))
    with pytest.raises(UnsupportedProblem, match="constraints.*f_bounds"):
        ocbounce.solve(p, "lqg")


def test_lqg_refuses_a_non_quadratic_term_naming_it(problem_g7):
    s = problem_g7.symbols
    p = problem_g7.with_cost_term(CostTerm("effort4", "running", s.u[0] ** 4, 1.0))
    with pytest.raises(UnsupportedProblem, match="'effort4' is not quadratic"):
        ocbounce.solve(p, "lqg")
    assert "effort4" in LQGBackend().unsupported_reason(p)


def test_lqg_refuses_a_time_varying_term(problem_g7):
    s = problem_g7.symbols
    p = problem_g7.with_cost_term(CostTerm("late", "running", s.t * s.u[0] ** 2, 1.0))
    with pytest.raises(UnsupportedProblem, match="'late' depends on the time"):
        ocbounce.solve(p, "lqg")


def test_lqg_refuses_a_nonlinear_plant(problem_g7):
    from ocbounce.statement.problem import racket_dynamics

    def stiff(sym, phase):
        return racket_dynamics(sym, phase) + ca.vertcat(0, -sym.r ** 3, 0)

    p = problem_g7.replace(plant=stiff)
    with pytest.raises(UnsupportedProblem, match="non-linear"):
        ocbounce.solve(p, "lqg")


def test_lqg_accepts_a_quadratic_extension_with_a_cross_term(problem_g7):
    s = problem_g7.symbols
    rate = (s.u[0] - s.f) / s["time_constant"]
    p = problem_g7.with_cost_term(CostTerm("force_rate", "running", rate**2, "w_fr"),
                                  w_fr=1e-6)
    sol = ocbounce.solve(p, "lqg")
    base = ocbounce.solve(problem_g7, "lqg")
    assert sol.success and sol.cost_terms["force_rate"] > 0
    assert sol.cost > base.cost


def test_unknown_option_and_backend():
    p = R.build()
    with pytest.raises(TypeError, match="unknown option.*'dtt'.*valid options"):
        ocbounce.solve(p, "lqg", dtt=0.001)
    with pytest.raises(BackendNotFound, match="no backend named 'nope'.*lqg"):
        ocbounce.solve(p, "nope")
    assert "lqg" in ocbounce.available_backends()


@pytest.mark.parametrize("dt", [0.004, 0.007, -0.002, float("nan")])
def test_dt_that_does_not_divide_the_impact_phase_is_refused(dt):
    with pytest.raises(ProblemError, match="dt"):
        ocbounce.solve(R.build(), "lqg", dt=dt)


def test_a_singular_problem_returns_a_failed_status():
    p = R.build(w_energy=0.0, w_rest=0.0, w_position=0.0, w_velocity=0.0)
    sol = ocbounce.solve(p, "lqg")
    assert sol.status is Status.FAILED and not sol.success
    assert np.isnan(sol.cost) and "curvature" in sol.message


def test_fixed_impact_time_shorter_than_the_impact_phase_is_refused():
    with pytest.raises(ProblemError, match="impact phase"):
        ocbounce.solve(R.build(), "lqg", impact_time=0.02)


@pytest.mark.parametrize("cost, order", [("exact", 2), ("per_step", 1)])
def test_grid_refinement_converges_at_the_order_of_the_cost_rule(cost, order):
    # Against a dt = 0.25 ms reference: the exactly integrated cost converges at second order
    # in dt (ZOH input), the per-step (rectangle) rule at first order; halving dt divides the
    # errors in T* and in the cost by ~2**order. Measured: exact 4.26 (T*) and 4.20 (cost),
    # per-step 1.93 and 2.05.
    p = R.build("g7", signal_noise=0.0)
    ref = ocbounce.solve(p, "lqg", dt=0.00025, cost_discretization="exact")
    err = {}
    for dt in (0.002, 0.001):
        s = ocbounce.solve(p, "lqg", dt=dt, cost_discretization=cost)
        err[dt] = (abs(s.impact_time - ref.impact_time), abs(s.cost / ref.cost - 1))
    for i in range(2):
        ratio = err[0.002][i] / err[0.001][i]
        assert 2**order * 0.85 < ratio < 2**order * 1.2, (i, ratio)
    if cost == "exact":  # at the paper's 2 ms the exact rule is already within 2 us
        assert err[0.002][0] < 2e-6 and err[0.002][1] < 3e-5


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(g=hst.floats(0.5, 15.0), b=hst.floats(0.0, 0.5), v=hst.floats(-1.0, 5.0),
       c=hst.floats(0.0, 2.0), rv=hst.floats(-1.0, 1.0))
def test_no_nan_or_inf_leaks_from_a_valid_problem(g, b, v, c, rv):
    try:
        p = R.build(gravity=g, ball=(b, v), racket=(b, rv, 0.0), signal_noise=c)
    except ProblemError as e:
        assert "admissible" in str(e)
        return
    lo, hi = p.admissible_impact_times()
    # the grid rule: at least one step longer than the 30-ms (15-step) impact phase
    n_lo = max(int(np.ceil(lo / 0.002 - 1e-9)), 16)
    n_hi = int(np.floor(hi / 0.002 + 1e-9))
    if n_hi < n_lo:  # no grid horizon in the admissible range: a clear error, never a number
        with pytest.raises(ProblemError, match="no grid horizon"):
            ocbounce.solve(p, "lqg")
        return
    sol = ocbounce.solve(p, "lqg")
    if sol.success:
        assert np.isfinite(sol.cost) and np.all(np.isfinite(sol.states))
        assert lo - 1e-9 <= sol.impact_time <= hi + 1e-9
        assert all(np.isfinite(v) and v >= 0 for v in sol.cost_terms.values())
    else:
        assert np.isnan(sol.cost)


# ------------------------------------------------------------------ a cost the forms cannot resolve


def _factor(W):
    """W = F'F from the eigendecomposition, dropping the eigenvalues that are rounding noise
    (below 1e-12 of the largest): an implementation of its own, for the check."""
    lam, V = np.linalg.eigh(0.5 * (W + W.T))
    keep = lam > 1e-12 * lam.max()
    return np.sqrt(lam[keep])[:, None] * V[:, keep].T


def _independent_expected_cost(grid, N, delta, z0):
    """Expected cost of the optimal policy of one horizon: its own backward recursion (numpy),
    then the mean and a square root of the covariance propagated forward (numpy QR), every
    weight applied through its factor (sums of non-negative terms)."""
    steps = grid.steps(N, delta)
    S = grid.model.terminal_total
    gains = []
    for st in reversed(steps):
        S, L, _ = riccati_step(S, st)
        gains.append(L)
    m, U, J = np.array(z0, float), np.zeros((6, 6)), 0.0
    for st, L in zip(steps, gains[::-1], strict=True):
        FK = _factor(st.W) @ np.vstack([np.eye(6), -L])
        J += float(np.sum((FK @ m) ** 2) + np.sum((FK @ U) ** 2))
        Acl = st.A - st.B @ L
        Eu2 = float(np.sum((L @ U) ** 2) + (L @ m).item() ** 2)
        M = np.hstack([Acl @ U, np.sqrt(st.kappa * Eu2) * st.B])
        U = np.linalg.qr(M.T, mode="r").T[:, :6]
        m = Acl @ m
    Ft = _factor(grid.model.terminal_total)
    return J + float(np.sum((Ft @ m) ** 2) + np.sum((Ft @ U) ** 2))


@pytest.mark.parametrize("cond", ["g7", pytest.param("g4", marks=pytest.mark.slow)])
def test_huge_terminal_weights_choose_the_horizon_of_least_expected_cost(cond):
    # With w_position = w_velocity = 1e15 the quadratic forms z'S z are rounding noise (terms
    # of ~1e14 summing to ~1e-3), so the decision must come from the stable cost. Checked
    # against an independent evaluation (own recursion, own forward pass) of 16 grid horizons
    # across the range and the neighbours of the choice: the chosen horizon costs least.
    # Tolerances: the recursion itself subtracts matrices of 1e15 to form gains of ~1e2, so
    # two implementations of it give policies whose costs differ by a smooth offset (measured
    # 9e-6 of the cost at g7, 4e-5 at g4: hence 1e-4 for the agreement of the two costs);
    # that offset moves by < 3e-7 of the cost from one horizon to the next while the costs of
    # the neighbours of the minimum differ by > 8e-5, so the ordering needs no tolerance, and
    # the refinement (2.5e-6 below the best grid cost at g7) is checked to 1e-6.
    from ocbounce.numerics.grid import grid_horizons
    from ocbounce.numerics.riccati import backward_sweep, horizon_costs

    p = R.build(cond, w_position=1e15, w_velocity=1e15)
    be = LQGBackend()
    sol = be.solve(p, refine=False)
    assert sol.success, sol.message
    grid = be.grid(p)
    lo, hi = p.admissible_impact_times()
    Ns = grid_horizons(p, grid.dt, grid.n_impact, lo, hi)
    # the premise: the rounding bounds of the forms leave the minimum undecided
    S_free, L_free = backward_sweep(grid.free, grid.model.terminal_total,
                                    Ns[-1] - grid.n_impact + 1)
    scan = horizon_costs(grid.impact, grid.free, grid.n_impact, S_free, L_free, Ns,
                         be.initial_state(p, Ns * grid.dt), grid.model.terminal_total)
    assert scan.evaluated.sum() > 1
    k = int(np.flatnonzero(Ns * grid.dt == sol.impact_time)[0])
    assert np.argmin(scan.form) != k  # the forms alone would choose another horizon
    sample = sorted(set(range(0, len(Ns), len(Ns) // 16)) | {j for j in range(k - 2, k + 3)
                                                   if 0 <= j < len(Ns)})
    J = {j: _independent_expected_cost(grid, int(Ns[j]), 0.0,
                                       be.initial_state(p, Ns[j] * grid.dt)[0])
         for j in sample}
    assert J[k] == pytest.approx(sol.cost, rel=1e-4)
    assert J[k] <= min(J[j] for j in sample if j != k)
    # the refined impact time does not lose against the best grid horizon on that cost
    ref = be.solve(p)
    assert ref.cost <= sol.cost
    N, delta = split_horizon(ref.impact_time, grid.dt, grid.n_impact)
    J_ref = _independent_expected_cost(grid, N, delta, be.initial_state(p, ref.impact_time)[0])
    assert J_ref == pytest.approx(ref.cost, rel=1e-4)
    assert J_ref <= J[k] * (1 + 1e-6)


# ------------------------------------------------------------------ the compiled kernels


@pytest.fixture(scope="module")
def grid_g7():
    p = R.build("g7")
    return p, LQGBackend().grid(p)


def test_compiled_sweep_and_impact_phase_equal_the_numpy_recursion(grid_g7):
    # The same arithmetic in another order: relative 1e-13 on S and L (the recursion is
    # contractive; measured 1e-15), checked on every step.
    from ocbounce.numerics.riccati import backward_sweep, impact_phase

    p, grid = grid_g7
    S, L = backward_sweep(grid.free, grid.model.terminal_total, 300)
    S_np = grid.model.terminal_total
    for j in range(300):
        S_np, L_np, _ = riccati_step(S_np, grid.free)
        np.testing.assert_allclose(S[j + 1], S_np, rtol=1e-13, atol=1e-13 * np.abs(S_np).max())
        np.testing.assert_allclose(L[j], L_np, rtol=1e-13, atol=1e-13 * np.abs(L_np).max())
    S0, L_imp = impact_phase(S[[10, 200, 300]], grid.impact, grid.n_impact)
    batch = S[[10, 200, 300]]
    for i in range(grid.n_impact - 1, -1, -1):
        batch, Lb, _ = riccati_step(batch, grid.impact)
        np.testing.assert_allclose(L_imp[i], Lb[:, 0], rtol=1e-13,
                                   atol=1e-13 * np.abs(Lb).max())
    np.testing.assert_allclose(S0, batch, rtol=1e-13, atol=1e-13 * np.abs(batch).max())


@pytest.mark.parametrize("cost", ["per_step", "exact"])
def test_partial_step_kernel_equals_the_discretization(cost):
    # The refinement discretizes its partial step from the continuous-time model (zoh and the
    # Van Loan integral of the total weight); the grid discretizes each term. Both are
    # accurate to a few ulps of these well-scaled matrices (1e-14).
    from ocbounce.numerics.horizons import PartialStepModel, _partial_step

    p = R.build("g4")
    grid = LQGBackend().grid(p, LQGOptions(cost_discretization=cost))
    m = grid.model
    partial = PartialStepModel(A=m.A["free"], B=m.B["free"][:, 0], W=m.running_total,
                               exact=cost == "exact", c2=0.0, dt=grid.dt, brownian=False)
    for h in (1e-7, 3.3e-4, 0.0019999):
        st = grid.partial(h)
        Ad, Bd, Wd, _ = _partial_step(partial, h)
        np.testing.assert_allclose(Ad, st.A, rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(Bd, st.B[:, 0], rtol=1e-14, atol=1e-14 * np.abs(st.B).max())
        np.testing.assert_allclose(Wd, st.W, rtol=1e-13, atol=1e-14 * np.abs(st.W).max())


@pytest.mark.parametrize("cost", ["per_step", "exact"])
def test_subgrid_forms_equal_a_separate_recursion_with_the_partial_step(cost):
    # The forms cancel digits, so they agree to their rounding bound (256 eps |z|'|S||z|,
    # see riccati.FORM_ERROR_FACTOR) rather than to a fixed relative tolerance.
    from ocbounce.numerics.riccati import (
        FORM_ERROR_FACTOR,
        PartialStepModel,
        backward_sweep,
        horizon_forms,
    )

    p = R.build("g4")
    be = LQGBackend()
    grid = be.grid(p, LQGOptions(cost_discretization=cost))
    m = grid.model
    S_free, _ = backward_sweep(grid.free, m.terminal_total, 1000)
    partial = PartialStepModel(A=m.A["free"], B=m.B["free"][:, 0], W=m.running_total,
                               exact=cost == "exact", c2=m.signal_noise_gain ** 2,
                               dt=grid.dt, brownian=False)
    Ts = np.array([1.7, 1.7000004, 1.80123, 1.8199999, 1.9])
    js, ds = zip(*(split_horizon(T, grid.dt, grid.n_impact) for T in Ts), strict=True)
    js = np.array(js) - grid.n_impact
    Z = be.initial_state(p, Ts)
    forms = horizon_forms(js, np.array(ds), Z, S_free, partial, grid.impact, grid.n_impact)
    for T, z, f in zip(Ts, Z, forms, strict=True):
        S, _, _ = separate_recursion(grid, *split_horizon(T, grid.dt, grid.n_impact))
        bound = FORM_ERROR_FACTOR * np.finfo(float).eps * np.abs(z) @ np.abs(S) @ np.abs(z)
        assert abs(f - z @ S @ z) <= 2 * bound


def test_plain_python_kernels_equal_the_compiled_ones(grid_g7):
    # Without numba the kernels run as Python; that code path must give the same numbers.
    from ocbounce.numerics import lq_kernels as rc
    from ocbounce.numerics.policy import evaluate_policy

    p, grid = grid_g7
    st = grid.free
    args = (np.ascontiguousarray(st.A), np.ascontiguousarray(st.B[:, 0]), st.W, st.kappa,
            grid.model.terminal_total, 20)
    S1, L1, S2, L2 = (np.empty((21, 6, 6)), np.empty((20, 6)), np.empty((21, 6, 6)),
                      np.empty((20, 6)))
    assert rc._k_sweep(*args, S1, L1) == -1
    assert rc._k_sweep.py_func(*args, S2, L2) == -1
    np.testing.assert_array_equal(S1, S2)
    np.testing.assert_array_equal(L1, L2)
    steps = grid.steps(30)
    gains = np.tile(L1[-1], (30, 1, 1))
    z0 = LQGBackend.initial_state(p, 0.06)[0]
    ev = evaluate_policy(steps, gains, z0, grid.model.terminal)
    kinds, idx = rc._pack_steps(steps)
    Ak, Bk, _, kap = rc._step_arrays(kinds)
    names = list(steps[0].W_terms)
    Fs, rs = rc._factors([[s.W_terms[k] for s in kinds] for k in names], 7)
    w66 = np.array([[s.W_terms[k][6, 6] for s in kinds] for k in names])
    Ft, rt = rc._factors([[grid.model.terminal[k]] for k in grid.model.terminal], 6)
    m, P = np.empty((31, 6)), np.empty((31, 6, 6))
    exp, nom = np.empty(len(names) + 2), np.empty(len(names) + 2)
    rc._k_moments.py_func(Ak, Bk, kap, idx, gains[:, 0], z0, np.zeros(30), Fs, rs, w66,
                          Ft[:, 0], rt[:, 0], True, rc._noise_states(Ak, Bk), True, m, P,
                          exp, nom)
    np.testing.assert_array_equal(m, ev.mean)
    np.testing.assert_array_equal(P, ev.cov)
    assert list(exp) == list(ev.expected_terms.values())


def _independent_refinement(p, cost):
    """T* refined by plain numpy and scipy: the grid minimum of the forms (numpy recursion),
    scipy's bounded Brent on the form of the sub-grid horizon (partial step from scipy's expm),
    then the least-squares cubic on 9 points over +- 30 us (numpy.polyfit)."""
    from scipy.optimize import minimize_scalar

    from ocbounce.numerics.grid import grid_horizons

    be = LQGBackend()
    grid = be.grid(p, LQGOptions(cost_discretization=cost))
    dt, n_imp = grid.dt, grid.n_impact
    lo, hi = p.admissible_impact_times()
    Ns = grid_horizons(p, dt, n_imp, lo, hi)
    S_free = [grid.model.terminal_total]
    for _ in range(Ns[-1] - n_imp):
        S_free.append(riccati_step(S_free[-1], grid.free)[0])
    S = np.array(S_free)[Ns - n_imp]
    for _ in range(n_imp):
        S = riccati_step(S, grid.impact)[0]
    Z = be.initial_state(p, Ns * dt)
    k = int(np.argmin(np.einsum("ni,nij,nj->n", Z, S, Z)))

    def q(T):
        N, delta = split_horizon(T, dt, n_imp)
        S = S_free[N - n_imp]
        if delta > 0:
            S = riccati_step(S, grid.partial(delta))[0]
        for _ in range(n_imp):
            S = riccati_step(S, grid.impact)[0]
        z = be.initial_state(p, T)[0]
        return float(z @ S @ z)

    Tk = Ns[k] * dt
    x = minimize_scalar(q, bounds=(Tk - dt, Tk + dt), method="bounded",
                        options={"xatol": 1e-7}).x
    lo_p, hi_p = (Tk - dt, Tk) if x < Tk else (Tk, Tk + dt)
    s = np.linspace(-1, 1, 9)
    for _ in range(2):
        c = min(max(x, lo_p + 3e-5), hi_p - 3e-5)
        f = np.array([q(t) for t in c + 3e-5 * s])
        coef = np.polyfit(s, f - f[4], 3)
        r = np.roots(np.polyder(coef))
        r = r[np.isreal(r)].real
        r = r[np.polyval(np.polyder(coef, 2), r) > 0]
        x = c + 3e-5 * r[np.argmin(abs(r))]
    return Tk, x


@pytest.mark.parametrize("cond, cost", [("g7", "per_step"), ("g3", "exact")])
def test_refined_impact_time_is_reproduced_by_an_independent_refinement(cond, cost):
    # The cost is flat to its rounding noise (4e-14 relative) over ~1e-8 s about its minimum,
    # so a bare Brent search answers differently in another implementation; the cubic fit of
    # the refinement makes T* a property of the mathematics: 1e-9 s, measured 2e-13 s.
    p = R.build(cond)
    sol = ocbounce.solve(p, "lqg", cost_discretization=cost)
    Tk, x = _independent_refinement(p, cost)
    assert sol.grid_impact_time == Tk
    assert sol.refined and abs(sol.impact_time - x) <= 1e-9


def test_the_cubic_polish_finds_the_minimum_on_one_side_of_a_kink():
    from ocbounce.backends.lqg.refine import POLISH_HALF_WIDTH, _cubic_minimum, _polish

    s = np.linspace(-1, 1, 9)
    # an exact cubic with its local minimum at s = 0.3: recovered to rounding
    g = 3 * (s - 0.3) ** 2 + 0.7 * (s - 0.3) ** 3
    assert _cubic_minimum(s, g) == pytest.approx(0.3, abs=1e-12)
    assert _cubic_minimum(s, -(s ** 2)) is None  # a maximum has no local minimum

    # a kinked cost: smooth with its minimum at 1.0004 on [1.0, 1.002], another branch left of
    # the kink at 1.0; the polish must fit on the right branch only
    def cost(T):
        T = np.asarray(T, float)
        return np.where(T >= 1.0, (T - 1.0004) ** 2 + (T - 1.0004) ** 3,
                        5.0 * (T - 1.0) ** 2 + 1.6e-7)

    x = _polish(cost, 1.0004 + 3e-8, 0.998, 1.002, 1.0)
    assert x == pytest.approx(1.0004, abs=1e-12)
    # a point just left of the kink stays on the left branch, whose minimum is the kink
    x = _polish(cost, 1.0 - 2e-6, 0.998, 1.002, 1.0)
    assert x <= 1.0 and 1.0 - x <= 1e-9
    # a start far from the fitted minimum (Brent stops within 1e-7 s of it) is returned as is
    assert _polish(cost, 0.9995, 0.998, 1.002, 1.0) == 0.9995
    assert 4 * POLISH_HALF_WIDTH < 1.0 - 0.9995
