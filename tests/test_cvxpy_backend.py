"""The cvxpy backend: the osqp cycle QP modeled independently in cvxpy.

Tolerances. Both backends solve the same QP on the same grid (the same ZOH matrices and exact
cost discretization, the same constraint rows), so T* must be the same grid time exactly, and
the costs must agree to the solvers' precision: Clarabel and OSQP stop at a gap of 1e-10 of
an objective scaled to ~1 (|W| <= 1), measured agreement 1e-10 to 3e-9 relative; the tests use
1e-6, the precision ``ocbounce.compare`` asks of two grid backends on one horizon
(``SOLVER_PRECISION``). A first-order solver (SCS) is held to the same 1e-6.
"""

import math

import numpy as np
import pytest

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.backends.cvxpy_qp import CvxpyBackend, CvxpyOptions, clear_cache, cvxpy_status
from ocbounce.errors import BackendUnavailable, ProblemError, UnknownOption, UnsupportedProblem
from ocbounce.results.solution import Status
from ocbounce.statement.problem import bound, no_early_contact
from ocbounce.studies.comparison import SOLVER_PRECISION

cp = pytest.importorskip("cvxpy")

RTOL = SOLVER_PRECISION  # 1e-6, see the module docstring
EXACT = {"cost_discretization": "exact"}


@pytest.fixture(scope="module")
def g7():
    return R.build("g7", signal_noise=0.0)


def _agree(a, b, rtol=RTOL):
    assert a.success and b.success, (a.message, b.message)
    assert a.impact_time == b.impact_time  # the same grid time, not merely close
    assert a.cost == pytest.approx(b.cost, rel=rtol)
    for k in a.cost_terms:
        assert a.cost_terms[k] == pytest.approx(b.cost_terms[k], rel=rtol, abs=rtol * a.cost)


def test_free_time_agrees_with_osqp_and_is_certified(g7):
    o = ocbounce.solve(g7, "osqp", **EXACT)
    c = ocbounce.solve(g7, "cvxpy", **EXACT)
    _agree(o, c)
    assert c.status is Status.OPTIMAL and c.extras["certified"]
    assert "global over the" in c.message
    assert c.residuals is not None and c.residuals.passed  # Backend.certify ran
    # the states to the solvers' precision, relative to each state's peak
    d = np.abs(o.states - c.states).max(axis=1) / np.abs(o.states).max(axis=1)
    assert d.max() < 1e-6


def test_compare_verdict_agree(g7):
    cmp = ocbounce.compare(g7, ["osqp", "cvxpy"], options={"cvxpy": EXACT})
    assert str(cmp.verdict) == "agree"


@pytest.mark.parametrize("solver", ["CLARABEL", "OSQP", "SCS"])
def test_every_installed_solver_gives_the_same_fixed_time_answer(g7, solver):
    if solver not in cp.installed_solvers():
        pytest.skip(f"{solver} not installed")
    o = ocbounce.solve(g7, "osqp", impact_time=0.7, **EXACT)
    c = ocbounce.solve(g7, "cvxpy", impact_time=0.7, solver=solver.lower(), **EXACT)
    _agree(o, c)
    assert c.message.startswith(f"cvxpy/{solver}: optimal")


@pytest.mark.slow
def test_input_bound_agrees_with_osqp_over_the_free_search(g7):
    q = g7.with_constraint(bound(g7.symbols, "u", -0.3, 0.3))  # unconstrained |u| reaches 0.43
    o = ocbounce.solve(q, "osqp", **EXACT)
    c = ocbounce.solve(q, "cvxpy", **EXACT)
    _agree(o, c)
    assert c.status is Status.OPTIMAL
    assert np.abs(c.inputs).max() <= 0.3 * (1 + 1e-7)
    free = ocbounce.solve(g7, "cvxpy", **EXACT)
    assert c.cost > free.cost * (1 + 1e-3)  # the bound is active: the premise of the test
    y = c.extras["constraint_duals"]["u_bounds"]
    assert np.abs(y).max() > 0


def test_clearance_constraint_agrees_with_osqp(g7):
    q = g7.with_constraint(no_early_contact(g7.symbols, margin=0.05, end=0.01))
    o = ocbounce.solve(q, "osqp", **EXACT)
    c = ocbounce.solve(q, "cvxpy", **EXACT)
    _agree(o, c)


def test_extra_cvxpy_constraint_equals_the_same_statement_constraint(g7):
    """A bound written as a cvxpy constraint on x gives the osqp answer with the bound in the
    statement."""
    rmin = 0.1  # the unconstrained racket dips to 0.072 m
    o = ocbounce.solve(g7.with_constraint(bound(g7.symbols, "r", lower=rmin)), "osqp",
                       **EXACT)
    seen = []

    def lower_r(x, u, info):
        seen.append(info.n_steps)
        assert x.shape == (3, info.n_steps + 1) and u.shape == (1, info.n_steps)
        return [x[0, :] >= rmin]

    c = ocbounce.solve(g7, "cvxpy", extra_constraints=lower_r, **EXACT)
    _agree(o, c)
    assert seen and c.extras["extra_constraint_violation"]["extra_constraints[0]"] <= 1e-6
    free = ocbounce.solve(g7, "cvxpy", **EXACT)
    assert free.states[0].min() < rmin  # the premise: the constraint is active


def test_l1_input_budget_is_honoured_and_costs_more(g7):
    free = ocbounce.solve(g7, "cvxpy", impact_time=0.7)
    used = float(np.sum(np.abs(free.inputs)) * free.dt)
    budget = 0.8 * used
    c = ocbounce.solve(g7, "cvxpy", impact_time=0.7, input_l1_bound=budget)
    assert c.success
    assert float(np.sum(np.abs(c.inputs)) * c.dt) <= budget * (1 + 1e-6)
    assert c.cost > free.cost
    loose = ocbounce.solve(g7, "cvxpy", impact_time=0.7, input_l1_bound=10 * used)
    assert loose.cost == pytest.approx(free.cost, rel=RTOL)  # an inactive budget costs nothing
    m = ocbounce.solve(g7, "cvxpy", impact_time=0.7, input_max_bound=0.3)
    assert np.abs(m.inputs).max() <= 0.3 * (1 + 1e-6)


def test_reuses_the_compiled_problem_and_matches_a_cold_solve(g7):
    clear_cache()
    a = ocbounce.solve(g7, "cvxpy", impact_time=0.7)
    assert not a.extras["compiled_cached"]
    q = g7.with_parameters(ball_position=0.203, racket_position=0.195, racket_velocity=-0.1)
    warm = ocbounce.solve(q, "cvxpy", impact_time=0.7)
    assert warm.extras["compiled_cached"]
    clear_cache()
    cold = ocbounce.solve(q, "cvxpy", impact_time=0.7)
    assert not cold.extras["compiled_cached"]
    assert warm.cost == pytest.approx(cold.cost, rel=RTOL)
    np.testing.assert_allclose(warm.states, cold.states, rtol=0,
                               atol=1e-6 * np.abs(cold.states).max())
    o = ocbounce.solve(q, "osqp", impact_time=0.7)
    _agree(o, warm)


def test_infeasible_is_a_status_with_the_solvers_words(g7):
    q = g7.with_constraint(bound(g7.symbols, "f", 5.0, 6.0))  # f(0) = 0 is outside
    s = ocbounce.solve(q, "cvxpy", impact_time=0.7)
    assert s.status is Status.INFEASIBLE and not s.success
    assert "infeasible" in s.message and math.isnan(s.cost)


def test_an_iteration_limit_is_never_a_success(g7):
    s = ocbounce.solve(g7, "cvxpy", impact_time=0.7, solver="OSQP", max_iter=3)
    assert s.status is Status.MAX_ITER and not s.success
    assert "user_limit" in s.message


def test_status_mapping():
    assert cvxpy_status("optimal") is Status.OPTIMAL
    assert cvxpy_status("optimal_inaccurate") is Status.INACCURATE
    assert cvxpy_status("infeasible_inaccurate") is Status.INFEASIBLE
    assert cvxpy_status("unbounded") is Status.FAILED
    assert cvxpy_status(None) is Status.FAILED


@pytest.mark.parametrize("kw, name", [
    ({"dt": True}, "dt"),
    ({"solver": "NOPE"}, "solver"),
    ({"solver": 3}, "solver"),
    ({"eps": 0.0}, "eps"),
    ({"max_iter": 2.5}, "max_iter"),
    ({"input_l1_bound": -1.0}, "input_l1_bound"),
    ({"extra_constraints": 3}, "extra_constraints"),
    ({"solver_options": {"eps_abs": 1e-3}}, "solver_options"),
    ({"ignore_noise": 1}, "ignore_noise"),
    ({"search": "coarse"}, "search"),
])
def test_bad_options_are_refused_by_name(kw, name):
    with pytest.raises(ProblemError) as e:
        CvxpyOptions(**kw)
    assert e.value.parameter == name


def test_unknown_option_and_uninstalled_solver(g7):
    with pytest.raises(UnknownOption, match="valid options"):
        ocbounce.solve(g7, "cvxpy", nope=1)
    missing = next((s for s in ("GUROBI", "MOSEK", "CPLEX", "XPRESS")
                    if s not in cp.installed_solvers()), None)
    if missing is None:
        pytest.skip("every commercial solver is installed")
    with pytest.raises(UnsupportedProblem, match="not installed; installed QP solvers"):
        ocbounce.solve(g7, "cvxpy", solver=missing)


def test_noise_and_non_convex_extras_are_refused(g7):
    with pytest.raises(UnsupportedProblem, match="signal-dependent noise"):
        ocbounce.solve(R.build("g7"), "cvxpy")
    with pytest.raises(UnsupportedProblem, match="DPP"):
        ocbounce.solve(g7, "cvxpy", impact_time=0.7,
                       extra_constraints=lambda x, u, info: [cp.abs(x[0, :]) >= 0.01])
    with pytest.raises(ProblemError, match="cvxpy constraints"):
        ocbounce.solve(g7, "cvxpy", impact_time=0.7,
                       extra_constraints=lambda x, u, info: [1.0])


def test_missing_cvxpy_names_the_install_command(g7, monkeypatch):
    monkeypatch.setattr(CvxpyBackend, "requires", ("cvxpy_not_installed_here",))
    with pytest.raises(BackendUnavailable, match="pip install"):
        ocbounce.solve(g7, "cvxpy")
    assert "cvxpy" not in ocbounce.backends.available_backends()


def test_a_horizon_left_unsolved_makes_the_answer_uncertified(g7, monkeypatch):
    """The status is OPTIMAL only when the grid minimum is proven: a horizon that neither
    solved nor was ruled out by its bound turns it into INACCURATE, with the reason."""
    from ocbounce.backends import cvxpy_qp

    q = g7.with_impact_time_bounds(0.70, 0.72)
    real = cvxpy_qp.CvxpyBackend._solve_horizon
    best = ocbounce.solve(q, "cvxpy", search="exhaustive")
    assert best.status is Status.OPTIMAL and best.extras["certified"]
    N_other = int(round(0.716 / 0.002))
    assert best.extras["n_steps"] != N_other

    def flaky(self, problem, grid, N, *args):
        r = real(self, problem, grid, N, *args)
        if N == N_other:
            r.status, r.message = Status.MAX_ITER, "cvxpy/CLARABEL: user_limit (injected)"
        return r

    monkeypatch.setattr(cvxpy_qp.CvxpyBackend, "_solve_horizon", flaky)
    s = ocbounce.solve(q, "cvxpy", search="exhaustive")
    assert s.status is Status.INACCURATE and not s.extras["certified"]
    assert "not proven global" in s.message
    assert s.impact_time == best.impact_time
    # the bound search never needs that horizon: its lower bound rules it out, still proven
    b = ocbounce.solve(q, "cvxpy")
    assert b.status is Status.OPTIMAL and b.extras["certified"] and b.extras["n_qp"] < 11


def test_user_code_and_solver_settings_errors_are_library_errors(g7):
    with pytest.raises(ProblemError, match="raised ZeroDivisionError") as e:
        ocbounce.solve(g7, "cvxpy", impact_time=0.7, extra_constraints=lambda x, u, i: 1 / 0)
    assert e.value.parameter == "extra_constraints"
    for solver in ("CLARABEL", "OSQP", "SCS"):
        with pytest.raises(ProblemError, match=f"refused by {solver}") as e:
            ocbounce.solve(g7, "cvxpy", impact_time=0.7, solver=solver,
                           solver_options={"no_such_setting": 1})
        assert e.value.parameter == "solver_options"


@pytest.fixture(scope="module")
def g4_clearance():
    p = R.build("g4", signal_noise=0.0)
    return p.with_constraint(no_early_contact(p.symbols, margin=0.05, end=0.1))


def test_dual_bound_at_the_solved_horizon_is_its_optimum(g4_clearance):
    """Strong duality: the Lagrangian dual bound of a QP's own multipliers at its own horizon
    equals its optimum, so the multipliers' sign and scale are right (a wrong sign or scale
    would give a bound that is either useless or invalid). Tolerance: the multipliers are
    Clarabel's at a gap of 1e-10 of the scaled objective; 1e-6 relative."""
    from ocbounce.numerics.discretize import cycle_grid
    from ocbounce.numerics.qp.bounds import LagrangianBounds, unconstrained_costs
    from ocbounce.numerics.qp.constraints import affine_functions

    q = g4_clearance
    s = ocbounce.solve(q, "cvxpy", impact_time=1.818, **EXACT)
    assert s.success
    y = s.extras["constraint_duals"]["no_early_contact"]
    assert np.abs(y).max() > 0  # the premise: the clearance is active
    grid = cycle_grid(q, 0.002, cost="exact", include_noise=False)
    N = s.extras["n_steps"]
    Ns = np.arange(N - 5, N + 6)
    lb, sweep = unconstrained_costs(q, grid, Ns)
    assert lb[5] < s.cost * (1 - 1e-2)  # the unconstrained bound alone is far below

    class Shim:
        n_steps = N
        rows = {"no_early_contact": (0, y.size)}
        nodes = {"no_early_contact": s.extras["constraint_nodes"]["no_early_contact"]}

    g = LagrangianBounds(q, grid, sweep, affine_functions(q)).bounds(Shim(), y, Ns)
    assert g[5] == pytest.approx(s.cost, rel=1e-6)
    # and every other horizon's bound is below its own optimum (weak duality)
    for k in (0, 10):
        other = ocbounce.solve(q, "cvxpy", impact_time=float(Ns[k]) * 0.002, **EXACT)
        assert g[k] <= other.cost * (1 + 1e-9)


@pytest.mark.slow
def test_bound_search_with_an_active_constraint_equals_the_exhaustive_scan(g4_clearance):
    q = g4_clearance.with_impact_time_bounds(1.806, 1.826)
    ex = ocbounce.solve(q, "cvxpy", search="exhaustive", **EXACT)
    b = ocbounce.solve(q, "cvxpy", **EXACT)
    assert ex.extras["n_qp"] == 11 and b.extras["n_qp"] <= 3  # the premise: bounds prune
    assert b.status is Status.OPTIMAL and b.extras["certified"]
    assert b.impact_time == ex.impact_time
    assert b.cost == pytest.approx(ex.cost, rel=1e-12)
    o = ocbounce.solve(q, "osqp", **EXACT)
    _agree(o, b)


def test_cycle_model_is_the_backends_model_for_direct_cvxpy_use(g7):
    from ocbounce.backends.cvxpy_qp import cycle_model

    m = cycle_model(g7, 0.7)
    assert m.x.shape == (3, m.n_steps + 1) and m.u.shape == (1, m.n_steps)
    m.problem.solve(**m.solve_options)
    s = ocbounce.solve(g7, "cvxpy", impact_time=0.7)
    assert s.extras["compiled_cached"]  # the same compiled object
    assert m.problem.value / m.scale == pytest.approx(s.cost, rel=RTOL)
    x0 = g7.initial_state + [-0.003, 0.05, 0.1]
    m.initial_state.value = x0
    m.problem.solve(**m.solve_options)
    q = g7.with_parameters(racket_position=x0[0], racket_velocity=x0[1], racket_force=x0[2])
    o = ocbounce.solve(q, "osqp", impact_time=0.7)
    assert m.problem.value / m.scale == pytest.approx(o.cost, rel=RTOL)
    np.testing.assert_allclose(m.x.value, o.states, rtol=0, atol=1e-6 * np.abs(o.states).max())
    with pytest.raises(ProblemError, match="impact_time"):
        cycle_model(g7, 5.0)


def test_a_constraint_without_state_or_input_restricts_the_impact_time(g7):
    """A terminal constraint on the ball alone (b(T) >= 0.5 m) holds or fails by T only: the
    horizons where it fails are infeasible, the search picks the best of the others, as the
    osqp backend does."""
    from ocbounce.statement.problem import Constraint

    b, _ = g7.symbols.ball()
    q = g7.with_constraint(Constraint("ball_high", b, lower=0.5, kind="terminal"))
    c = ocbounce.solve(q, "cvxpy", **EXACT)
    o = ocbounce.solve(q, "osqp", **EXACT)
    _agree(o, c)
    assert q.ball_at(c.impact_time)[0] >= 0.5 - 1e-12
    free = ocbounce.solve(g7, "cvxpy", **EXACT)
    assert g7.ball_at(free.impact_time)[0] < 0.5  # the premise: the constraint binds
    late = ocbounce.solve(q, "cvxpy", impact_time=free.impact_time)
    assert late.status is Status.INFEASIBLE and "ball_high" in late.message
