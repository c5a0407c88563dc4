"""The osqp backend: an independent cvxpy model, agreement with lqg, constraints, MPC.

Tolerances: unconstrained, c = 0, same grid and horizon, osqp and lqg solve the same LQ problem;
with eps = 1e-10 they agree to ~1e-11 (measured), tested at 1e-8 (the issue asks 1e-6).
"""

import cvxpy as cp
import numpy as np
import pytest

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.backends.lqg import LQGBackend
from ocbounce.backends.osqp import (
    CycleQPSolver,
    OSQPBackend,
    OSQPOptions,
    ShrinkingHorizonMPC,
    build_cycle_qp,
)
from ocbounce.errors import UnsupportedProblem
from ocbounce.numerics.discretize import cycle_grid
from ocbounce.numerics.reference import cvxpy_cycle_qp
from ocbounce.results.solution import Status
from ocbounce.statement.problem import Constraint, bound, no_early_contact


@pytest.mark.parametrize("cond", ["g4", "g7"])
def test_matrices_and_solution_agree_with_an_independent_cvxpy_model(cond):
    p = R.build(cond, signal_noise=0.0)
    grid = cycle_grid(p, 0.002, include_noise=False)
    N = int(round(0.95 * R.steady_state(p["gravity"])["period"] / 0.002))
    qp = build_cycle_qp(p, grid, N)
    prob, X, U = cvxpy_cycle_qp(p, grid, N)
    # the matrices: objective and constraint residuals at random points
    rng = np.random.default_rng(3)
    for _ in range(3):
        v = rng.standard_normal(qp.q.size)
        Xv, Uv = qp.split(v)
        X.value, U.value = Xv.T, Uv
        assert qp.objective(v) == pytest.approx(prob.objective.value, rel=1e-12)
        r = qp.A @ v
        eq = np.concatenate([np.ravel(k.expr.value, order="C") for k in prob.constraints[1:]])
        ours = (r - qp.l)[3:]  # dynamics rows
        np.testing.assert_allclose(np.sort(np.abs(ours)), np.sort(np.abs(eq)), rtol=1e-10,
                                   atol=1e-12)
    # the solution: cvxpy + Clarabel against our OSQP solve
    prob.solve(solver=cp.CLARABEL)
    sol = OSQPBackend().solve(p, impact_time=N * 0.002, ignore_noise=True)
    assert sol.cost == pytest.approx(prob.value, rel=1e-7)
    np.testing.assert_allclose(sol.states, X.value.T, atol=1e-6)
    np.testing.assert_allclose(sol.inputs[0], U.value, atol=1e-5 * np.abs(U.value).max())


@pytest.mark.parametrize("cond", ["g1", "g4", "g7"])
@pytest.mark.parametrize("cost", ["per_step", "exact"])
def test_unconstrained_equals_lqg_on_the_same_grid(cond, cost):
    p = R.build(cond, signal_noise=0.0)
    lq = ocbounce.solve(p, "lqg", refine=False, cost_discretization=cost)
    qp = ocbounce.solve(p, "osqp", cost_discretization=cost)
    assert qp.status is Status.OPTIMAL
    assert qp.impact_time == pytest.approx(lq.impact_time, abs=1e-12)  # same grid T*
    assert qp.cost == pytest.approx(lq.cost, rel=1e-8)
    scale = np.abs(lq.states).max(axis=1, keepdims=True)
    assert np.all(np.abs(qp.states - lq.states) <= 1e-8 * scale)
    np.testing.assert_allclose(qp.inputs, lq.inputs, atol=1e-8 * np.abs(lq.inputs).max())
    for k, v in lq.cost_terms.items():
        assert qp.cost_terms[k] == pytest.approx(v, rel=1e-6, abs=1e-14)


def test_coarse_to_fine_search_equals_the_exhaustive_search():
    p = R.build("g7", signal_noise=0.0)
    a = ocbounce.solve(p, "osqp")
    b = ocbounce.solve(p, "osqp", search="exhaustive")
    assert a.impact_time == b.impact_time and a.cost == pytest.approx(b.cost, rel=1e-9)
    assert a.extras["n_qp"] < b.extras["n_qp"] / 3
    # exhaustive evaluates every grid horizon of the admissible range: the lqg scan's curve
    lq = ocbounce.solve(p, "lqg", refine=False)
    np.testing.assert_allclose(b.extras["impact_times"], lq.extras["impact_times"])
    np.testing.assert_allclose(b.extras["cost_curve"], lq.extras["cost_curve"], rtol=1e-7)


def test_force_bound_is_honoured_and_costs_something():
    p = R.build("g7", signal_noise=0.0)
    free = ocbounce.solve(p, "osqp")
    fmax = 0.8 * np.abs(free.states[2]).max()
    q = p.with_constraint(bound(p.symbols, "f", -fmax, fmax))
    with pytest.raises(UnsupportedProblem, match="constraints"):
        ocbounce.solve(q, "lqg")
    sol = ocbounce.solve(q, "osqp")
    assert sol.success
    assert np.abs(sol.states[2]).max() <= fmax * (1 + 1e-7)
    assert sol.cost > free.cost
    assert np.abs(sol.extras["constraint_duals"]["f_bounds"]).max() > 0
    # and it agrees with collocation's constrained optimum in T* to within a grid step
    col = ocbounce.solve(q, "collocation")
    assert abs(col.impact_time - sol.impact_time) < 0.004


def test_no_early_contact_is_inactive_at_the_paper_optimum_and_enforced_when_tight():
    p = R.build("g7", signal_noise=0.0)
    free = ocbounce.solve(p, "osqp")
    t = free.time
    b, _ = p.ball_at(t)
    before = (t >= p.impact_duration) & (t < free.impact_time - 1e-12)
    # the unconstrained optimum stays below the ball (measured: by >= 8.9 mm at g7)
    assert np.all(free.states[0][before] < b[before])
    nc = p.with_constraint(no_early_contact(p.symbols, margin=0.0))
    s0 = ocbounce.solve(nc, "osqp")
    assert s0.cost == pytest.approx(free.cost, rel=1e-7)
    # a 5 cm clearance until 10 ms before the impact is active: honoured, costs more, and
    # the continuous-time statement gives the same T* as collocation (within a grid step)
    nc2 = p.with_constraint(no_early_contact(p.symbols, margin=0.05, end=0.01))
    free_exact = ocbounce.solve(p, "osqp", cost_discretization="exact")
    s2 = ocbounce.solve(nc2, "osqp", cost_discretization="exact")
    assert s2.success and s2.cost > free_exact.cost * (1 + 1e-3)
    t2 = s2.time
    b2, _ = nc2.ball_at(t2)
    m2 = (t2 >= nc2.impact_duration) & (t2 <= s2.impact_time - 0.01 + 1e-12)
    assert np.all(s2.states[0][m2] <= b2[m2] - 0.05 + 1e-7)
    col = ocbounce.solve(nc2, "collocation")
    assert abs(col.impact_time - s2.impact_time) <= 0.002 + 1e-4
    assert col.cost == pytest.approx(s2.cost, rel=2e-2)
    with pytest.raises(ocbounce.ProblemError, match="end"):
        no_early_contact(p.symbols, margin=0.02)


def test_infeasible_constraints_give_an_infeasible_status_not_an_exception():
    p = R.build("g7", signal_noise=0.0)
    q = p.with_constraint(bound(p.symbols, "f", 5.0, 6.0))  # f(0) = 0 is outside
    sol = ocbounce.solve(q, "osqp", impact_time=0.7)
    assert sol.status is Status.INFEASIBLE and not sol.success
    assert "infeasible" in sol.message and np.isnan(sol.cost)


COLD = {"warm_starting": False}  # OSQP from zero: the unconstrained QP needs ~55 iterations


def test_iteration_limit_is_reported():
    p = R.build("g7", signal_noise=0.0)
    sol = ocbounce.solve(p, "osqp", impact_time=0.7, max_iter=3, settings=COLD)
    assert sol.status is Status.MAX_ITER and not sol.success
    q = p.with_constraint(no_early_contact(p.symbols, margin=0.05, end=0.01))
    sol = ocbounce.solve(q, "osqp", impact_time=0.71, max_iter=3, qp_solver="osqp")
    assert sol.status is Status.MAX_ITER and not sol.success  # it needs ~2,600


def test_refusals():
    p = R.build("g7")
    with pytest.raises(UnsupportedProblem, match="ignore_noise=True"):
        ocbounce.solve(p, "osqp")
    q = R.build("g7", signal_noise=0.0)
    s = q.symbols
    bad = q.with_constraint(Constraint("round", s.r**2 + s.r_dot**2, upper=4.0))
    with pytest.raises(UnsupportedProblem, match="'round' is not affine"):
        ocbounce.solve(bad, "osqp")


def test_mpc_without_disturbance_reproduces_the_plan():
    p = R.build("g7", signal_noise=0.0)
    sol = ocbounce.solve(p, "osqp")
    mpc = ShrinkingHorizonMPC(p, sol.impact_time, resolve_every=25)
    grid = cycle_grid(p, 0.002, include_noise=False)
    steps = grid.steps(mpc.n_steps)
    z = np.r_[p.initial_state, sol.extras["target"], 1.0]
    us = []
    for k, st in enumerate(steps):
        u = mpc.control(k, z[:3])
        us.append(u)
        z = st.A @ z + st.B[:, 0] * u
    np.testing.assert_allclose(us, sol.inputs[0], atol=1e-8 * np.abs(sol.inputs).max())
    assert len(mpc.iterations) == 1 + (mpc.n_steps - 1) // 25


@pytest.mark.slow
def test_mpc_after_a_disturbance_equals_the_riccati_feedback():
    # From a disturbed state at step k, the shrinking-horizon QP is the tail LQ problem whose
    # solution is the time-varying LQR feedback u_k = -L_k z_k (c = 0).
    p = R.build("g4", signal_noise=0.0)
    lq = LQGBackend().solve(p, refine=False)
    mpc = ShrinkingHorizonMPC(p, lq.impact_time, resolve_every=1)
    steps = cycle_grid(p, 0.002, include_noise=False).steps(mpc.n_steps)
    L = lq.extras["gains"]
    c = np.r_[lq.extras["target"], 1.0]
    z = np.r_[p.initial_state, c[:2], 1.0]
    rng = np.random.default_rng(5)
    for k, st in enumerate(steps[:200]):
        if k in (20, 80, 150):
            z[:3] += rng.standard_normal(3) * [0.01, 0.05, 0.05]
        u = mpc.control(k, z[:3])
        assert u == pytest.approx(-(L[k] @ z), abs=1e-7 * max(1.0, abs(u)))
        z = st.A @ z + st.B[:, 0] * u


def test_warm_started_mpc_needs_no_more_iterations_than_cold():
    p = R.build("g7", signal_noise=0.0)
    T = ocbounce.solve(p, "osqp").impact_time
    runs = {}
    for warm in (True, False):
        mpc = ShrinkingHorizonMPC(p, T, OSQPOptions(ignore_noise=True), resolve_every=10,
                                  warm=warm)
        steps = cycle_grid(p, 0.002, include_noise=False).steps(mpc.n_steps)
        z = np.r_[p.initial_state, p.target_at(T), 1.0]
        rng = np.random.default_rng(0)
        for k, st in enumerate(steps):
            u = mpc.control(k, z[:3])
            z = st.A @ z + st.B[:, 0] * u * (1 + 0.3 * rng.standard_normal())
        runs[warm] = np.mean(mpc.iterations[1:])
    assert runs[True] <= runs[False]


# --------------------------------------------------------------------------------------------
# Parametric re-solve (CycleQPSolver)
# --------------------------------------------------------------------------------------------
# Tolerances: the re-solve and a fresh backend solve are two OSQP runs to eps = 1e-10 on the same
# QP (objective scaled to max|P| = 1); measured agreement 1.5e-10 in the states relative to each
# state's peak and 1e-10 in the cost, tested at 1e-8 (the tolerance the unconstrained agreement
# with lqg above uses). The lqg solution of the same horizon is the exact (Riccati) optimum.


def _new_ball(p, k):
    """A ball state of the same flight family, slightly off the steady state (k-th draw)."""
    rng = np.random.default_rng(k)
    return (p["ball_position"] + 0.004 * abs(rng.standard_normal()),
            p["ball_velocity"] * (1 + 0.01 * abs(rng.standard_normal())))


def _close(a, b, rel=1e-8):
    scale = np.abs(b.states).max(axis=1, keepdims=True)
    assert np.all(np.abs(a.states - b.states) <= rel * scale)
    assert a.cost == pytest.approx(b.cost, rel=rel)


def test_parametric_resolve_equals_a_fresh_solve_and_the_riccati_optimum():
    p = R.build("g7", signal_noise=0.0)
    T = ocbounce.solve(p, "osqp").impact_time
    qs = CycleQPSolver(p, T)
    first = qs.solve()
    m = qs._m
    assert first.success and first.impact_time == pytest.approx(T, abs=1e-12)
    for k in range(3):
        bp, bv = _new_ball(p, k)
        x0 = p.initial_state + [-0.002 * k, -0.01 * k, 0.05 * k]
        qs.update(ball_position=bp, ball_velocity=bv, initial_state=x0)
        r = qs.solve()
        assert qs._m is m  # the same OSQP problem, updated
        q = p.with_parameters(ball_position=bp, ball_velocity=bv, racket_position=x0[0],
                              racket_velocity=x0[1], racket_force=x0[2])
        fresh = OSQPBackend().solve(q, impact_time=T)
        lq = LQGBackend().solve(q, impact_time=T, refine=False)
        np.testing.assert_allclose(r.target, fresh.target, rtol=1e-13)
        for ref in (fresh, lq):
            _close(r, ref)
        # unchanged active set: the prediction is the optimum and OSQP confirms it at once
        assert r.predicted and r.iterations <= 5 and r.primal_residual < 1e-12
    sol = qs.solution()
    assert sol.status is Status.OPTIMAL and sol.residuals.passed
    assert sol.cost == pytest.approx(r.cost, rel=1e-12)


def test_parametric_resolve_with_active_constraints_equals_a_fresh_solve():
    p = R.build("g7", signal_noise=0.0)
    free = ocbounce.solve(p, "osqp")
    fmax = 0.8 * np.abs(free.states[2]).max()
    for con in (bound(p.symbols, "f", -fmax, fmax),
                no_early_contact(p.symbols, margin=0.05, end=0.01)):
        q = p.with_constraint(con)
        qs = CycleQPSolver(q, 0.7)
        assert qs.solve().success
        for k in range(2):
            bp, bv = _new_ball(p, 10 + k)
            qs.update(ball_position=bp, ball_velocity=bv)
            r = qs.solve()
            # against Clarabel to a gap of 1e-13: the re-solve confirms the KKT solution of
            # the active set, measured within 1e-12 of it (a fresh OSQP solve to 1e-10 is only
            # within 2e-7 here, and Clarabel to 1e-10 within 7e-9)
            fresh = OSQPBackend().solve(q.with_parameters(ball_position=bp, ball_velocity=bv),
                                        impact_time=0.7, qp_solver="clarabel", eps_abs=1e-13,
                                        eps_rel=1e-13)
            duals = fresh.extras["constraint_duals"][con.name]
            assert np.abs(duals).max() > 0, "the constraint is active (the test's premise)"
            _close(r, fresh, rel=1e-8)
            assert r.primal_residual < 1e-9 and r.iterations <= 5


def test_an_imposed_target_is_the_same_qp_as_the_ball_state_that_gives_it():
    p = R.build("g4", signal_noise=0.0)
    T = 1.7
    bp, bv = _new_ball(p, 3)
    a = CycleQPSolver(p, T)
    a.update(ball_position=bp, ball_velocity=bv)
    ra = a.solve()
    b = CycleQPSolver(p, T)
    b.update(target=ra.target)
    rb = b.solve()
    _close(rb, ra, rel=1e-8)
    sol = b.solution()  # an imposed target: no Eq 6 target to check
    assert sol.success and sol.target is None


def test_parametric_update_refuses_bad_values_by_name():
    p = R.build("g7", signal_noise=0.0)
    qs = CycleQPSolver(p, 0.7)
    for kw, name in ((dict(ball_position=float("nan")), "ball_position"),
                     (dict(ball_velocity=True), "ball_velocity"),
                     (dict(initial_state=[0.0, 1.0]), "initial_state"),
                     (dict(target=[0.1, "x"]), "target"),
                     (dict(initial_state=[5.0, 0.0, 0.0]), "racket_position"),
                     (dict(ball_velocity=-3.0), "ball state")):
        with pytest.raises(ocbounce.ProblemError) as e:
            qs.update(**kw)
        assert e.value.parameter == name
    with pytest.raises(ocbounce.ProblemError, match="solve"):
        qs.solution()
    # nothing was changed by the refused updates
    assert qs.solve().cost == pytest.approx(ocbounce.solve(p, "osqp", impact_time=0.7).cost,
                                            rel=1e-8)
    with pytest.raises(UnsupportedProblem, match="ignore_noise"):
        CycleQPSolver(R.build("g7"), 0.7)
    with pytest.raises(ocbounce.ProblemError, match="impact_time"):
        CycleQPSolver(p, 5.0)


# --------------------------------------------------------------------------------------------
# Free-time search under constraints: dual bounds, Clarabel
# --------------------------------------------------------------------------------------------


def _constraint(p, which):
    s = p.symbols
    if which == "clearance":  # a state constraint, active at both ends of its window
        return no_early_contact(s, margin=0.05, end=0.01)
    if which == "input":  # on u: linear terms on the input
        return bound(s, "u", -0.3, 0.3)  # the unconstrained optimum reaches |u| = 0.43
    return Constraint("late", s.r_dot - s.r_dot_des, upper=-0.05, kind="terminal")


@pytest.mark.parametrize("which", ["clearance", "input", "terminal"])
def test_dual_bounds_are_lower_bounds_and_tight_at_their_own_horizon(which):
    # weak duality: g_N(y) <= QP(N) for any multipliers; strong duality: g_M(y_M) = QP(M)
    # up to the QP's own accuracy (Clarabel, gap 1e-10 on the scaled objective: measured
    # 3e-11 to 2e-8 relative, tested at 1e-7); the comparison with QP(N) allows the same 1e-7
    from ocbounce.backends.osqp import LagrangianBounds
    from ocbounce.numerics.qp.bounds import unconstrained_costs
    from ocbounce.numerics.qp.constraints import affine_functions

    p = R.build("g7", signal_noise=0.0)
    q = p.with_constraint(_constraint(p, which))
    grid = cycle_grid(q, 0.002, include_noise=False)
    Ns = np.arange(340, 361, 4)
    unc, sweep = unconstrained_costs(q, grid, Ns)
    cf = affine_functions(q)
    lb = LagrangianBounds(q, grid, sweep, cf)
    be, o = OSQPBackend(), OSQPOptions()
    sols = {int(N): be._solve_qp_clarabel(build_cycle_qp(q, grid, int(N), constraint_functions=cf),
                                          o) for N in Ns}
    costs = np.array([sols[int(N)].objective for N in Ns])
    assert np.all(costs > unc * (1 + 1e-3))  # premise: the clearance is active everywhere
    for M in (344, 356):
        g = lb.bounds(sols[M].qp, sols[M].y, Ns)
        assert np.all(g <= costs * (1 + 1e-7))
        assert g[list(Ns).index(M)] == pytest.approx(sols[M].objective, rel=1e-7)
        i = list(Ns).index(M)
        assert g[i] > unc[i]  # at its own horizon it beats the unconstrained bound
    if which != "clearance":
        return
    # zero multipliers: the dual function is the unconstrained optimum of every horizon, here
    # against lqg's cost of the same horizon (a forward sum of the same Riccati policy: 1e-12)
    ev = np.zeros(0, dtype=int)
    g0 = lb.dual_values(Ns[[0, -1]], ev, ev, np.zeros((0, 4)), np.zeros(0))
    for g, N in zip(g0, Ns[[0, -1]], strict=True):
        lq = LQGBackend().solve(p, impact_time=N * 0.002, refine=False)
        assert g == pytest.approx(lq.cost, rel=1e-10)


def test_constrained_search_is_certified_with_few_qps_and_equals_the_exhaustive_search():
    p = R.build("g7", signal_noise=0.0)
    q = p.with_constraint(no_early_contact(p.symbols, margin=0.05, end=0.01))
    q = q.with_impact_time_bounds(0.66, 0.73)  # 36 of the 202 horizons, the optimum inside
    a = ocbounce.solve(q, "osqp")
    b = ocbounce.solve(q, "osqp", search="exhaustive", qp_solver="clarabel")
    assert a.status is Status.OPTIMAL and a.extras["certified"]
    assert a.impact_time == pytest.approx(b.impact_time, abs=1e-12)
    # Clarabel (gap 1e-10) against itself or OSQP (eps 1e-10) at the same horizon: 1e-8
    assert a.cost == pytest.approx(b.cost, rel=1e-8)
    assert a.extras["n_qp"] <= 5 < b.extras["n_qp"] and a.extras["bound_updates"] >= 1
    # the unconstrained bounds alone leave more horizons to solve
    c = ocbounce.solve(q, "osqp", dual_bounds=False, qp_solver="clarabel")
    assert c.impact_time == a.impact_time and c.extras["n_qp"] > a.extras["n_qp"]


def test_osqp_and_clarabel_agree_on_a_constrained_horizon_and_auto_switches():
    p = R.build("g7", signal_noise=0.0)
    q = p.with_constraint(no_early_contact(p.symbols, margin=0.05, end=0.01))
    o = ocbounce.solve(q, "osqp", impact_time=0.71, qp_solver="osqp")
    c = ocbounce.solve(q, "osqp", impact_time=0.71, qp_solver="clarabel")
    assert o.extras["qp_solver"] == "osqp" and c.extras["qp_solver"] == "clarabel"
    # two solvers to 1e-10: measured 1e-9 (cost) and 5e-7 of the peak (states)
    assert o.cost == pytest.approx(c.cost, rel=1e-7)
    _close(o, c, rel=1e-5)
    # auto: Clarabel for a QP with inequality rows, OSQP for one without, and a hand-over to
    # Clarabel when OSQP has not converged after switch_iter iterations
    s = ocbounce.solve(q, "osqp", impact_time=0.71)
    assert s.extras["qp_solver"] == "clarabel" and s.cost == pytest.approx(c.cost, rel=1e-12)
    s = ocbounce.solve(p, "osqp", impact_time=0.71)
    assert s.extras["qp_solver"] == "osqp"
    h = ocbounce.solve(p, "osqp", impact_time=0.71, switch_iter=5, settings=COLD)
    assert h.extras["qp_solver"] == "clarabel" and "not converged after 5" in h.message
    assert h.cost == pytest.approx(s.cost, rel=1e-8)


def test_statuses_stay_honest_with_clarabel():
    p = R.build("g7", signal_noise=0.0)
    q = p.with_constraint(bound(p.symbols, "f", 5.0, 6.0))  # f(0) = 0 is outside
    s = ocbounce.solve(q, "osqp", impact_time=0.7, qp_solver="clarabel")
    assert s.status is Status.INFEASIBLE and np.isnan(s.cost)
    nc = p.with_constraint(no_early_contact(p.symbols, margin=0.05, end=0.01))
    s = ocbounce.solve(nc, "osqp", impact_time=0.71, qp_solver="clarabel", max_iter=3)
    assert s.status is Status.MAX_ITER and not s.success  # it needs 10-14
    # max_iter below switch_iter: OSQP's own limit, no hand-over
    s = ocbounce.solve(p, "osqp", impact_time=0.7, max_iter=3, switch_iter=10, settings=COLD)
    assert s.status is Status.MAX_ITER
    with pytest.raises(ocbounce.ProblemError, match="qp_solver"):
        OSQPOptions(qp_solver="gurobi")
    with pytest.raises(ocbounce.ProblemError, match="dual_bounds"):
        OSQPOptions(dual_bounds=1)


# --------------------------------------------------------------------------------------------
# The Riccati start: the unconstrained QP's exact optimum, primal and dual
# --------------------------------------------------------------------------------------------


def _start(p, N):
    from ocbounce.backends.osqp import riccati_start
    from ocbounce.numerics.qp.bounds import Sweep
    from ocbounce.numerics.riccati import backward_sweep

    grid = cycle_grid(p, 0.002, include_noise=False)
    qp = build_cycle_qp(p, grid, N)
    sweep = Sweep(*backward_sweep(grid.free, grid.model.terminal_total, N - grid.n_impact))
    return qp, *riccati_start(grid, sweep, qp)


@pytest.mark.parametrize("cond", ["g1", "g4", "g7"])
def test_the_riccati_start_is_the_kkt_point_and_osqp_confirms_it_in_one_iteration(cond):
    p = R.build(cond, signal_noise=0.0)
    warm = ocbounce.solve(p, "osqp")
    cold = ocbounce.solve(p, "osqp", settings=COLD)
    # the start satisfies the QP's KKT conditions to rounding: measured 1e-17 (stationarity,
    # against entries of q ~0.5-2) and 6e-16 (dynamics rows); tested at 1e-12 of the scale
    qp, v, y = _start(p, warm.extras["n_steps"])
    Pv = qp.P @ v + qp.P.T @ v - qp.P.diagonal() * v
    assert np.abs(Pv + qp.q + qp.A.T @ y).max() <= 1e-12 * np.abs(qp.q).max()
    assert np.abs(qp.A @ v - qp.l).max() <= 1e-12 * max(1.0, np.abs(qp.l).max())
    # OSQP accepts it after its first iteration (measured: 1 at g1..g7); cold it needs ~55
    assert warm.extras["iterations"] <= 5 < 20 <= cold.extras["iterations"]
    # the same answer: T*, status, certificate; cold OSQP stops at eps = 1e-10 (measured
    # 6e-11 to 8.5e-11 relative cost, 3e-11 to 1.3e-10 m in the states), tested at 1e-9 / 1e-8
    assert warm.impact_time == cold.impact_time and warm.status is cold.status
    assert warm.extras["certified"] and cold.extras["certified"]
    assert warm.extras["n_qp"] == cold.extras["n_qp"]
    assert warm.cost == pytest.approx(cold.cost, rel=1e-9)
    np.testing.assert_allclose(warm.states, cold.states, rtol=0, atol=1e-8)
    np.testing.assert_allclose(warm.inputs, cold.inputs, rtol=0,
                               atol=1e-8 * np.abs(cold.inputs).max())


def test_a_fixed_impact_time_starts_from_the_riccati_optimum_too():
    p = R.build("g7", signal_noise=0.0)
    warm = ocbounce.solve(p, "osqp", impact_time=0.7)
    cold = ocbounce.solve(p, "osqp", impact_time=0.7, settings=COLD)
    assert warm.extras["iterations"] <= 5 and warm.status is cold.status is Status.OPTIMAL
    assert warm.cost == pytest.approx(cold.cost, rel=1e-9)  # as above


def test_with_a_constraint_the_riccati_start_is_only_a_start_and_gives_the_same_optimum():
    p = R.build("g7", signal_noise=0.0)
    free = ocbounce.solve(p, "osqp")
    fmax = 0.8 * np.abs(free.states[2]).max()
    q = p.with_constraint(bound(p.symbols, "f", -fmax, fmax))
    qp, v, y = _start(q, free.extras["n_steps"])
    assert np.abs(v[2: qp.n_x: 3]).max() > fmax  # the premise: the start violates the bound
    b, o = OSQPBackend(), OSQPOptions(ignore_noise=True)
    warm = b._solve_qp(qp, o, v, warm_y=y)
    cold = b._solve_qp(qp, o)
    assert warm.status is cold.status is Status.OPTIMAL
    assert warm.iterations > 5  # not confirmed at once: OSQP iterates (measured 8,820)
    # two OSQP runs to eps = 1e-10 from different starts: measured 2e-11 relative cost and
    # 6e-7 (r), 1.3e-6 (r_dot), 3.5e-6 (f) of the states' peaks; tested at 1e-8 and 1e-5
    # (as OSQP against Clarabel above)
    assert warm.objective == pytest.approx(cold.objective, rel=1e-8)
    Xw, Uw = qp.split(warm.x)
    Xc, Uc = qp.split(cold.x)
    for xw, xc in zip(Xw, Xc, strict=True):
        np.testing.assert_allclose(xw, xc, rtol=0, atol=1e-5 * np.abs(xc).max())
    # the search does not start a constrained QP from it (see _Search.solve_qp): the same
    # T* and cost as Clarabel
    s = ocbounce.solve(q, "osqp", qp_solver="osqp")
    c = ocbounce.solve(q, "osqp", qp_solver="clarabel")
    assert s.impact_time == c.impact_time and s.cost == pytest.approx(c.cost, rel=1e-7)


def test_an_unconfirmed_riccati_start_falls_back_to_the_usual_start():
    """With a user's objective scale of 5e16 (no equilibration on the exact start) OSQP cannot
    confirm the Riccati start at eps 1e-10; the QP is then solved from the usual start, to the
    same optimum as the default settings (measured: 65 iterations after the 25 spent)."""
    p = R.build("g7", signal_noise=0.0)
    ref = ocbounce.solve(p, "osqp")
    sol = ocbounce.solve(p, "osqp", objective_scale=5.2e16)
    assert sol.status is Status.OPTIMAL, sol.message
    assert sol.impact_time == ref.impact_time
    assert sol.cost == pytest.approx(ref.cost, rel=1e-8)
    assert "not confirmed" in sol.message


def test_the_mpc_steers_to_the_perceived_target_as_the_lqg_controller_does():
    """The internal target noise of Eq 12 enters the osqp controller as it enters lqg's: the
    simulation hands every policy the planned target plus the same draw, and the MPC solves for
    it. Re-solved at every step from the measured state, the MPC's first input is the optimum
    of the remaining LQ problem for the perceived target, which is the Riccati feedback
    ``-L_k [x_k; target_k; 1]`` (dynamic programming): the two trials agree to the QP's
    accuracy (measured 3e-10 over 8 impacts), with the same seed and only target noise."""
    from ocbounce.simulation.driver import simulate

    kw = dict(gravity="g7", impacts=3, seed=1, signal_noise=0.0)
    a = simulate(**kw)
    b = simulate(controller="osqp", controller_options={"mpc_resolve_every": 1}, **kw)
    cols = ["time", "height_error", "racket_velocity", "racket_force"]
    assert a.impacts.height_error.abs().max() > 1e-3  # the premise: the noise shows
    np.testing.assert_allclose(a.impacts[cols], b.impacts[cols], atol=1e-8)


def test_the_osqp_controllers_apex_error_spread_is_of_the_order_of_lqgs():
    """Same statement and seed, target noise only (redrawn every step). lqg's input responds
    to every step's draw; the MPC (re-solved every m = 10 steps) holds the draw of its last
    re-solve for m steps. A cycle's apex error is then ~ sum_k w_k eta_k for lqg and
    ~ sum_blocks (sum_{k in block} w_k) eta_block for the MPC: with weights of one sign, its
    variance is between 1 and m times lqg's (Cauchy-Schwarz), an SD ratio in [1, sqrt(10)]
    (measured 2.8 at seed 1). Over 24 impacts each SD is known to ~15 % (1 / sqrt(2 (n - 1))),
    so [0.5, 2 sqrt(10)] leaves more than three standard errors on either side; a controller
    blind to the target noise gives a ratio of ~1e-5."""
    from ocbounce.simulation.driver import simulate

    kw = dict(gravity="g7", impacts=30, seed=1, signal_noise=0.0)
    sd = {c: simulate(controller=c, **kw).impacts.height_error.iloc[6:].std()
          for c in ("lqg", "osqp")}
    assert 0.5 <= sd["osqp"] / sd["lqg"] <= 2 * np.sqrt(10), sd


def test_a_perceived_target_moves_the_mpc_plan_and_the_planned_one_does_not():
    p = R.build("g7", signal_noise=0.0)
    sol = ocbounce.solve(p, "osqp")
    mpc = ShrinkingHorizonMPC(p, sol.impact_time, resolve_every=10)
    planned = mpc.qp.c[:-1].copy()
    u0 = mpc.control(0, p.initial_state, planned)
    assert len(mpc.iterations) == 1  # the planned target: no re-solve
    u1 = mpc.control(0, p.initial_state, planned + [0.01, 0.0])
    assert len(mpc.iterations) == 2 and u1 != u0
    # the same as a fresh plan for that target (an imposed target, the same horizon)
    qs = CycleQPSolver(p, sol.impact_time)
    qs.update(target=planned + [0.01, 0.0])
    assert u1 == pytest.approx(float(qs.solve().inputs[0]), rel=1e-6, abs=1e-9)
