"""The collocation backend: agreement with lqg, mesh convergence, initialization, statuses.

Agreement (c = 0, the same continuous cost): lqg with the exactly integrated cost solves the
ZOH-input version of the continuous problem, which at dt = 2 ms is within ~1.2 us (T*) and
2e-5 (relative cost) of the continuous optimum (see test_lqg's convergence test); the
collocation solution at its default mesh is within ~1e-7 s and 1e-6 of it.
"""

import numpy as np
import pytest

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.backends.collocation import (
    IPOPT_STATUS,
    CollocationBackend,
    collocation_coefficients,
    quadrature_weights,
)
from ocbounce.errors import ProblemError, UnsupportedProblem
from ocbounce.results.solution import Status
from ocbounce.statement.problem import CostTerm, bound, no_early_contact

CONDITIONS = ["g1", "g4", "g7"]


@pytest.fixture(scope="module")
def backend():
    return CollocationBackend()  # one instance: the NLPs are built once per mesh


@pytest.mark.parametrize("cond", CONDITIONS)
def test_agrees_with_the_lqg_scan(cond, backend):
    p = R.build(cond, signal_noise=0.0)
    grid = ocbounce.solve(p, "lqg", cost_discretization="exact", refine=False)
    ref = ocbounce.solve(p, "lqg", cost_discretization="exact")
    col = backend.solve(p)
    assert col.status is Status.OPTIMAL, col.message
    assert abs(col.impact_time - grid.impact_time) <= 0.002  # one grid step
    assert abs(col.impact_time - ref.impact_time) <= 1e-4  # the refined T*: 0.1 ms
    assert col.cost == pytest.approx(ref.cost, rel=5e-3)
    # measured: |dT| ~1.2-1.4 us and |dJ/J| < 2e-5 -- the ZOH error of lqg at 2 ms
    assert abs(col.impact_time - ref.impact_time) < 5e-6
    assert col.cost == pytest.approx(ref.cost, rel=5e-5)
    for k in col.cost_terms:
        assert col.cost_terms[k] == pytest.approx(ref.cost_terms[k], rel=2e-3, abs=1e-9)
    # trajectories at the collocation nodes, against lqg on a 0.5 ms grid (ZOH error ~1e-6)
    fine = ocbounce.solve(p, "lqg", cost_discretization="exact", dt=0.0005)
    xl = np.vstack([np.interp(col.time, fine.time, fine.states[i]) for i in range(3)])
    dev = np.abs(col.states - xl).max(axis=1)
    assert np.all(dev < [2e-6, 1e-5, 1e-5]), dev  # m, m/s, N


@pytest.mark.parametrize("degree, steps", [(2, (0.01, 0.005, 0.0025)), (3, (0.01, 0.005))])
def test_mesh_refinement_converges_at_order_2d_minus_1(degree, steps, backend):
    # Radau collocation of degree d converges at order 2d - 1; halving the step divides the
    # errors in T* and the cost by ~2**(2d-1) (measured: d=2 7.7-7.9, d=3 31).
    p = R.build("g7", signal_noise=0.0)
    ref = backend.solve(p, degree=4, step=0.0025)
    errs = []
    for h in steps:
        s = backend.solve(p, degree=degree, step=h)
        errs.append((abs(s.impact_time - ref.impact_time), abs(s.cost / ref.cost - 1)))
    expected = 2 ** (2 * degree - 1)
    for a, b in zip(errs[:-1], errs[1:], strict=True):
        for i in range(2):
            assert 0.65 * expected < a[i] / b[i] < 1.35 * expected, (a, b)


@pytest.mark.parametrize("factor", [0.6, 0.8, 1.0, 1.2, 1.5])
@pytest.mark.parametrize("cond", ["g1", "g7"])
def test_default_bounds_reach_the_physical_minimum_from_any_guess(cond, factor, backend):
    p = R.build(cond, signal_noise=0.0)
    T_ss = R.steady_state(p["gravity"])["period"]
    ref = backend.solve(p)
    s = backend.solve(p, impact_time_guess=factor * T_ss)
    assert s.success and s.impact_time == pytest.approx(ref.impact_time, abs=1e-7)
    assert s.extras["iterations"] <= 30


def test_wide_bounds_can_end_in_the_spurious_short_T_minimum(backend):
    # with the rising branch admitted, an early guess converges to hitting the rising ball
    # when the local solve is trusted alone (global_search="none") ...
    p = R.build("g7", signal_noise=0.0)
    hi = p.admissible_impact_times()[1]
    apex_time = p["ball_velocity"] / p["gravity"]
    s = backend.solve(p, impact_time_guess=0.04, impact_time_bounds=(0.035, hi),
                      global_search="none")
    good = backend.solve(p)
    assert s.impact_time < apex_time  # before the apex
    assert s.cost > 10 * good.cost
    # ... while the default global search sees a ZOH input of the grid beat it (a ZOH input
    # is admissible, so the local minimum is proven local) and re-solves from there
    g = backend.solve(p, impact_time_guess=0.04, impact_time_bounds=(0.035, hi))
    assert g.status is Status.OPTIMAL and g.impact_time > apex_time, g.message
    assert g.cost == pytest.approx(good.cost, rel=1e-6)


def test_a_local_minimum_is_never_reported_optimal(backend, monkeypatch):
    # when the scan shows an impact time cheaper than anything the NLP reaches, even after
    # re-solving from it, the answer is LOCAL_OPTIMUM (not a success) and names that time
    import ocbounce.backends.collocation.backend as C

    p = R.build("g7", signal_noise=0.0)
    good = backend.solve(p)
    T_b = 0.5 * sum(p.admissible_impact_times())
    monkeypatch.setattr(C, "_zoh_scan", lambda prob, lo, hi: (T_b, 0.5 * good.cost, T_b))
    s = backend.solve(p)
    assert s.status is Status.LOCAL_OPTIMUM and not s.success
    assert f"{T_b:.6g}" in s.message


def test_warm_start_from_lqg_and_from_a_previous_cycle(backend):
    p = R.build("g4", signal_noise=0.0)
    cold = backend.solve(p)
    lq = ocbounce.solve(p, "lqg", cost_discretization="exact")
    w = backend.solve(p, warm_start=lq)
    assert w.impact_time == pytest.approx(cold.impact_time, abs=1e-8)
    p2 = p.with_parameters(ball_velocity=p["ball_velocity"] * 1.01)
    w2 = backend.solve(p2, warm_start=cold)  # same mesh: primal and dual warm start
    c2 = backend.solve(p2)
    assert w2.impact_time == pytest.approx(c2.impact_time, abs=1e-8)
    assert not c2.extras["built"]  # re-solved with new numbers, no rebuild


def test_any_smooth_term_is_accepted(backend):
    p = R.build("g7", signal_noise=0.0)
    s = p.symbols
    q = p.with_cost_term(CostTerm("effort4", "running", s.u[0] ** 4, "w4"), w4=1e-2)
    with pytest.raises(UnsupportedProblem, match="effort4"):
        ocbounce.solve(q, "lqg")
    sol = backend.solve(q)
    base = backend.solve(p)
    assert sol.success and sol.cost_terms["effort4"] > 0
    assert sol.cost > base.cost
    # a local optimum in T: re-solving at fixed T* +- 5 ms costs more
    for dT in (-0.005, 0.005):
        T = sol.impact_time + dT
        f = backend.solve(q, impact_time_bounds=(T - 1e-9, T + 1e-9), impact_time_guess=T)
        assert f.cost > sol.cost


def test_path_constraints_are_honoured(backend):
    p = R.build("g7", signal_noise=0.0)
    base = backend.solve(p)
    fmax = 0.8 * np.abs(base.states[2]).max()
    q = p.with_constraint(bound(p.symbols, "f", -fmax, fmax))
    sol = backend.solve(q)
    assert sol.success
    assert np.abs(sol.extras["collocation_states"][2]).max() <= fmax * (1 + 1e-6)
    assert sol.cost > base.cost
    nc = p.with_constraint(no_early_contact(p.symbols, margin=0.0))
    s2 = backend.solve(nc)
    assert s2.success
    t = s2.extras["collocation_time"]
    b, _ = nc.ball_at(t)
    mask = (t >= nc.impact_duration) & (t < s2.impact_time - 1e-9)
    assert np.all(s2.extras["collocation_states"][0][mask] <= b[mask] + 1e-7)


@pytest.mark.slow
def test_statuses_are_mapped_and_failures_are_not_silent(backend):
    p = R.build("g7", signal_noise=0.0)
    s = backend.solve(p, max_iter=1)
    assert s.status is Status.MAX_ITER and not s.success
    assert "Maximum_Iterations_Exceeded" in s.message
    # infeasible by construction: the cycle starts with f(0) = 0, outside the bound 5 <= f <= 6
    # that holds from t = 0 (the start is a node where collocation enforces path constraints)
    assert p.initial_state[2] == 0.0
    q = p.with_constraint(bound(p.symbols, "f", 5.0, 6.0))
    s = backend.solve(q)
    assert not s.success and s.status in (Status.INFEASIBLE, Status.FAILED, Status.MAX_ITER)
    assert "IPOPT" in s.message
    assert IPOPT_STATUS["Solve_Succeeded"] is Status.OPTIMAL


def test_path_constraints_hold_at_the_start_and_the_impact_instant(backend):
    # at g7 the racket's velocity peaks at the impact (0.876 m/s, from 0.858 m/s at the start):
    # a bound between the two, from t = 0, binds at the impact instant, which must be a node
    p = R.build("g7", signal_noise=0.0)
    free = backend.solve(p)
    v0, vT = float(p.initial_state[1]), float(free.impact_state[1])
    assert vT > v0 and vT >= float(free.states[1].max()) - 1e-9  # the premise
    vmax = 0.5 * (v0 + vT)
    q = p.with_constraint(bound(p.symbols, "r_dot", -np.inf, vmax))
    s = backend.solve(q)
    assert s.status is Status.OPTIMAL, s.message
    assert s.impact_state[1] <= vmax * (1 + 1e-6)  # IPOPT's feasibility, relative
    chk = s.check()
    assert chk.passed and chk.constraints["r_dot_bounds"] <= 1e-6
    # osqp on its grid holds it at x_N too (the same check, recomputed from its trajectory)
    o = ocbounce.solve(q, "osqp")
    assert o.success and o.impact_state[1] <= vmax * (1 + 1e-6), o.message


def test_noise_is_refused_unless_ignored(backend):
    p = R.build("g7")
    with pytest.raises(UnsupportedProblem, match="ignore_noise=True"):
        backend.solve(p)
    assert backend.solve(p, ignore_noise=True).success


def test_bad_bounds_and_options_give_clear_errors(backend):
    p = R.build("g7", signal_noise=0.0)
    with pytest.raises(ProblemError, match="impact_time_bounds"):
        backend.solve(p, impact_time_bounds=(0.0, 0.02))
    with pytest.raises(ProblemError, match="degree"):
        backend.solve(p, degree=0)
    with pytest.raises(TypeError, match="unknown option"):
        backend.solve(p, degre=3)


def test_collocation_coefficients_integrate_and_differentiate_polynomials():
    for scheme in ("radau", "legendre"):
        for d in (1, 2, 3, 4):
            tau, C, D, B = collocation_coefficients(d, scheme)
            for k in range(d + 1):  # degree <= d: exact derivative and end value
                vals = tau**k
                assert vals @ D == pytest.approx(1.0)
                np.testing.assert_allclose(vals @ C, k * tau ** max(k - 1, 0) * (k > 0),
                                           atol=1e-10)
            w = quadrature_weights(tau[1:])
            exact_deg = 2 * d - 2 if scheme == "radau" else 2 * d - 1
            for k in range(exact_deg + 1):
                assert w @ tau[1:] ** k == pytest.approx(1 / (k + 1), rel=1e-12)


# ------------------------------------------------------------------ the mapped transcription
def _small_transcription(p, **kw):
    from ocbounce.backends.collocation import CollocationOptions
    from ocbounce.backends.collocation.transcription import _Transcription

    return _Transcription(p, CollocationOptions(impact_intervals=2, **kw), 4)


@pytest.mark.parametrize("kw", [dict(scheme="legendre"), dict(control="constant", degree=2)])
def test_assembled_derivatives_equal_automatic_differentiation(kw):
    # grad_f, jac_g and the Lagrangian Hessian handed to IPOPT are assembled from the mapped
    # derivatives of the interval functions; CasADi's AD of the assembled f and g is the
    # reference. Both differentiate the same expressions exactly, so they differ by the
    # summation order only (the T entries sum one contribution per interval): ~1e-16
    # relative, checked at 1e-11 of each matrix's largest entry.
    import casadi as ca

    p = R.build("g7", signal_noise=0.0)
    p = p.with_constraint(no_early_contact(p.symbols, margin=0.01, end=0.05))
    p = p.with_constraint(bound(p.symbols, "f", -3.0, 3.0))
    tr = _small_transcription(p, **kw)
    st = tr.staged
    assert tr.end_row_table[0].size > 0 and tr.path_row_table[0].size > 0  # the premise
    rng = np.random.default_rng(3)
    w = rng.normal(size=st.nw)
    w[0] = 0.7
    pv = np.r_[p.p, 0.37]
    lam = rng.normal(size=st.ng)
    sigma = 1.3
    lam_f = ca.MX.sym("lam_f")
    lam_g = ca.MX.sym("lam_g", st.ng)
    ref = ca.Function("ref", [st.w, st.p, lam_f, lam_g], [
        ca.gradient(st.f, st.w), ca.jacobian(st.g, st.w),
        ca.triu(ca.hessian(lam_f * st.f + ca.dot(lam_g, st.g), st.w)[0])])
    g_ref, J_ref, H_ref = (np.array(ca.densify(v)) for v in ref(w, pv, sigma, lam))
    f_val, g_val = (np.array(v) for v in st.grad_f(w, pv))
    _, J_val = st.jac_g(w, pv)
    H_val = st.hess_lag(w, pv, sigma, lam)
    for got, want in ((g_val, g_ref), (np.array(ca.densify(J_val)), J_ref),
                      (np.array(ca.densify(H_val)), H_ref)):
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-11 * np.abs(want).max())


def test_path_rows_hold_the_constraint_at_their_tabled_times():
    # each path-constraint row of g, at the solution, equals the constraint evaluated on the
    # solution's own polynomials at the time the row table gives it (start + fraction * h):
    # the same expression at the same point, so equal to rounding (1e-12 of the bound)
    from ocbounce.numerics.nlp import sample_collocation

    backend = CollocationBackend()  # its own cache: the transcription below is this one's
    p = R.build("g7", signal_noise=0.0)
    q = p.with_constraint(no_early_contact(p.symbols, margin=0.02, end=0.05))
    s = backend.solve(q)
    assert s.success, s.message
    tr = next(tr for meshes in backend._cache.values() for tr, _ in meshes.values()
              if tr.nw == s.extras["nlp_x"].size and tr.path)
    g_fn = tr.solver.get_function("nlp_g")
    g = np.array(g_fn(s.extras["nlp_x"], np.r_[q.p, 1.0])).ravel()
    starts, _ = tr.times(s.impact_time)
    rows, k, frac, _ = tr.path_row_table
    t = starts[k] + frac * np.diff(starts)[k]
    d = tr.d
    X, U = sample_collocation(tr.tau, starts, s.states, s.extras["collocation_states"]
                              .reshape(3, -1, d), s.extras["collocation_inputs"].reshape(-1, d),
                              t)
    b, _ = q.ball_at(t)
    np.testing.assert_allclose(g[rows], X[0] - b, rtol=0, atol=1e-12)
    # the rows at T - end: the constraint at that instant of the interval holding it
    rows_e, k_e, _ = tr.end_row_table
    te = s.impact_time - 0.05
    held = (starts[k_e] <= te) & (te < starts[k_e + 1])
    assert held.sum() == 1
    Xe, _ = sample_collocation(tr.tau, starts, s.states, s.extras["collocation_states"]
                               .reshape(3, -1, d), s.extras["collocation_inputs"]
                               .reshape(-1, d), np.array([te]))
    be, _ = q.ball_at(te)
    assert g[rows_e[held]][0] == pytest.approx(Xe[0, 0] - be, abs=1e-12)
    assert g[rows_e[held]][0] <= -0.02 + 1e-7  # enforced there


@pytest.mark.parametrize("control", ["collocated", "constant"])
def test_vectorized_sampler_equals_the_solution_sampler(control, backend):
    # the same Lagrange polynomials evaluated in another order: equal to ~1e-15 relative
    from ocbounce.numerics.nlp import sample_collocation

    p = R.build("g7", signal_noise=0.0)
    s = backend.solve(p, control=control, global_search="none")
    d = s.extras["collocation_tau"].size - 1
    t = np.r_[s.time, np.random.default_rng(0).uniform(0, s.impact_time, 500)]
    X0, U0 = s.sample(t)
    X1, U1 = sample_collocation(s.extras["collocation_tau"], s.time, s.states,
                                s.extras["collocation_states"].reshape(3, -1, d),
                                s.extras["collocation_inputs"].reshape(-1, d), t)
    np.testing.assert_allclose(X1, X0, rtol=0, atol=1e-13 * np.abs(X0).max())
    np.testing.assert_allclose(U1, U0, rtol=0, atol=1e-13 * np.abs(U0).max())


def test_zoh_scan_reuses_its_tables_and_decides_as_horizon_costs():
    # the scan's cached tables give what one fresh sweep + horizon_costs gives, bit for bit
    # (the same operations on the same matrices), for a new ball state without a new sweep;
    # a new plant builds new tables
    import ocbounce.backends.collocation.scan as C
    from ocbounce.numerics.discretize import augmented_initial_state, cycle_grid
    from ocbounce.numerics.grid import grid_horizons
    from ocbounce.numerics.riccati import backward_sweep, horizon_costs

    p = R.build("g4", signal_noise=0.0)
    C._zoh_scan(p, *p.admissible_impact_times())
    n_tables = len(C._SCANS)
    for q in (p.with_parameters(ball_velocity=p["ball_velocity"] * 1.01),
              p.with_parameters(ball_position=p["ball_position"] + 0.01)):
        lo, hi = q.admissible_impact_times()
        T, J, T_fit = C._zoh_scan(q, lo, hi)
        assert len(C._SCANS) == n_tables  # no new sweep
        dt = 0.002
        grid = cycle_grid(q, dt, cost="exact", include_noise=False)
        Ns = grid_horizons(q, dt, grid.n_impact, lo, hi)
        S, L = backward_sweep(grid.free, grid.model.terminal_total,
                              int(Ns[-1]) - grid.n_impact + 1)
        hc = horizon_costs(grid.impact, grid.free, grid.n_impact, S, L, Ns,
                           augmented_initial_state(q, Ns * dt), grid.model.terminal_total)
        assert T == Ns[hc.best] * dt
        assert J == pytest.approx(hc.landscape[hc.best], rel=1e-14)
        # the parabola's vertex estimates the ZOH optimum between grid points: against lqg's
        # refined T* (measured 0.4-3.5 us at g1-g7, while the grid point is 0.3-1 ms off)
        ref = ocbounce.solve(q, "lqg", cost_discretization="exact")
        assert abs(T_fit - ref.impact_time) < 1e-5
    r = p.with_parameters(inertia=p["inertia"] * 1.1)
    C._zoh_scan(r, *r.admissible_impact_times())
    assert len(C._SCANS) == n_tables + 1 or len(C._SCANS) == 1  # a new entry (or a reset)


def test_a_new_ball_state_reuses_the_nlp_and_its_warm_solver(backend):
    # the re-solve of a new cycle neither rebuilds the NLP nor differentiates it again (the
    # warm solver shares the assembled derivative functions), and starts from this cycle's
    # sub-grid ZOH estimate of T*: 3 iterations measured (7 from the previous cycle's T*)
    from ocbounce.backends.base import make_options
    from ocbounce.backends.collocation import CollocationOptions

    opts = make_options(CollocationOptions, None, {})
    p = R.build("g7", signal_noise=0.0)
    first = backend._solve(p, opts, None)  # uncertified: only the warm start's source
    q = p.with_parameters(ball_velocity=p["ball_velocity"] * 1.005,
                          ball_position=p["ball_position"] + 0.002)
    w = backend.solve(q, warm_start=first)
    assert w.status is Status.OPTIMAL and not w.extras["built"]
    assert w.extras["iterations"] <= 4
    c = backend._solve(q, opts, None)  # the reference: a cold solve of the same cycle
    assert w.impact_time == pytest.approx(c.impact_time, abs=1e-9)
    assert w.cost == pytest.approx(c.cost, rel=1e-9)


def test_a_time_limit_is_part_of_the_cached_solver(backend):
    # IPOPT's wall-time limit is fixed when its solver is created, so a solver cached for one
    # limit must not serve another: after a solve with the default 60 s on this mesh, a limit
    # of 1 ms (below one iteration at 70 intervals) ends the solve TIME_LIMIT
    p = R.build("g7", signal_noise=0.0)
    kw = dict(n_intervals=70, global_search="none")
    assert backend.solve(p, **kw).success
    s = backend.solve(p, max_time=1e-3, **kw)
    assert s.status is Status.TIME_LIMIT and not s.success, s.message


def test_a_stage_group_refuses_variables_out_of_order():
    # the Hessian is assembled from each stage's upper triangle, which is the decision
    # vector's upper triangle only if a stage lists its variables in increasing order
    import casadi as ca

    from ocbounce.numerics.nlp import StageGroup

    v, c, p = ca.SX.sym("v", 2), ca.SX.sym("c", 0), ca.SX.sym("p", 1)
    fn = ca.Function("stage", [v, c, p], [v[0] - v[1], v[0] * v[1]])
    StageGroup(fn, np.array([[0, 1], [1, 2]]))
    with pytest.raises(ProblemError, match="var_index"):
        StageGroup(fn, np.array([[1, 0]]))
    with pytest.raises(ProblemError, match="var_index"):
        StageGroup(fn, np.array([[0, 1, 2]]))


def test_a_warm_start_that_fails_is_solved_again_cold(backend):
    # NaN multipliers make the warm solver stop at its first Hessian (Invalid_Number_Detected);
    # the cold solver from the same primal point then decides, and its answer is the cycle's
    # optimum: a cold solve of the same NLP from the Hermite guess reaches the same T* and cost
    # to IPOPT's tolerance (tol 1e-10 on the scaled KKT error; measured agreement 2e-15 s)
    import dataclasses

    from ocbounce.backends.base import make_options
    from ocbounce.backends.collocation import CollocationOptions

    opts = make_options(CollocationOptions, None, {})
    p = R.build("g7", signal_noise=0.0)
    first = backend._solve(p, opts, None)
    bad = dataclasses.replace(first, extras={
        **first.extras, "nlp_lam_g": np.full_like(first.extras["nlp_lam_g"], np.nan)})
    q = p.with_parameters(ball_velocity=p["ball_velocity"] * 1.005,
                          ball_position=p["ball_position"] + 0.002)
    w = backend.solve(q, warm_start=bad)
    assert w.status is Status.OPTIMAL, w.message
    assert "re-solved without the warm start, which ended FAILED" in w.message
    c = backend._solve(q, opts, None)
    assert w.impact_time == pytest.approx(c.impact_time, abs=1e-9)
    assert w.cost == pytest.approx(c.cost, rel=1e-9)


def test_a_buffered_call_is_the_ordinary_call():
    # the buffer evaluates the same function on the same numbers: bitwise-equal outputs; inputs
    # that do not fit the buffer (a scalar for a vector) and a buffer in use by another thread
    # take the ordinary call, with the same result
    import casadi as ca

    from ocbounce.numerics.nlp import BufferedCall

    x, p = ca.SX.sym("x", 5), ca.SX.sym("p", 2)
    fn = ca.Function("f", [x, p], [ca.sin(x) * p[0] + p[1], ca.sum1(x ** 2)])
    xv, pv = np.linspace(-1.0, 2.0, 5), np.array([0.3, -1.5])
    ref = [np.array(o, float).ravel() for o in fn(xv, pv)]
    call = BufferedCall(fn)
    for _ in range(2):  # the buffer is made on the first call and reused
        out, stats = call(xv, pv)
        assert all(np.array_equal(a, b) for a, b in zip(out, ref, strict=True))
        assert isinstance(stats, dict)
    out, _ = call(xv, 0.3)  # p broadcast by the ordinary call
    ref2 = [np.array(o, float).ravel() for o in fn(xv, 0.3)]
    assert all(np.array_equal(a, b) for a, b in zip(out, ref2, strict=True))
    with call._lock:  # as if another thread held the buffer
        out, _ = call(xv, pv)
    assert all(np.array_equal(a, b) for a, b in zip(out, ref, strict=True))
    a, _ = call(xv, pv)
    b, _ = call(xv + 1.0, pv)
    assert not np.shares_memory(a[0], b[0])  # each call's outputs are its own arrays


def test_the_warm_solver_takes_the_lighter_linear_algebra_unless_the_user_says_otherwise():
    # WARM_LINEAR_ALGEBRA applies to warm re-solves only (the cold solver keeps IPOPT's
    # defaults), and an IPOPT option the user gives overrides it
    from ocbounce.backends.collocation import WARM_LINEAR_ALGEBRA

    be = CollocationBackend()
    p = R.build("g7", signal_noise=0.0)
    kw = dict(n_intervals=20, global_search="none")
    assert be.solve(p, **kw).success
    assert be.solve(p, ipopt_options={"mu_oracle": "probing"}, **kw).success
    trs = [tr for meshes in be._cache.values() for tr, _ in meshes.values()]
    assert len(trs) == 2
    plain, user = sorted(trs, key=lambda tr: bool(tr._ipopt_user))
    assert all(plain.warm_options()[k] == v for k, v in WARM_LINEAR_ALGEBRA.items())
    assert not set(WARM_LINEAR_ALGEBRA) & set(plain._ipopt)
    assert user.warm_options()["mu_oracle"] == "probing"
    assert user.warm_options()["mumps_scaling"] == WARM_LINEAR_ALGEBRA["mumps_scaling"]
