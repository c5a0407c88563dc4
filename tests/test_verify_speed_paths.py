"""The fast paths of the residual check (`ocbounce.results.check`): the same numbers as the
stage-by-stage integration, caches keyed by the statement, and each solution checked against
its own problem's plant and parameters.

The reference below is the check as first written: every Runge-Kutta stage of every interval
one CasADi call of the plant on numpy arrays, the combination of the stages in numpy. The
fast path evaluates the same IEEE operations in the same order (an SX graph of the plant's own
operations), so its end states are asserted equal to the last bit, not to a tolerance. An
affine plant with a held input is integrated by the linear map of the same RK4 steps (another
order of the operations): its residual is asserted equal to the reference's to rounding, and the
stage-by-stage path on the same solution to the last bit.
"""

import dataclasses
import gc
import math

import casadi as ca
import numpy as np
import pytest

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.numerics.nlp import BufferedCall
from ocbounce.results import check as verify
from ocbounce.results.solution import LinearInterpolant
from ocbounce.statement.problem import RACKET, no_early_contact, racket_dynamics


def _reference_rk4(problem, sol, t0, t1, x0, m):
    """End states of ``m`` RK4 substeps over each interval, one plant call per stage."""
    s = problem.symbols
    F = {ph: ca.Function("plant", [s.x, s.u, s.p], [problem.dynamics(ph)])
         for ph in ("impact", "free")}
    n = t0.size
    h = (t1 - t0) / m
    impact = (0.5 * (t0 + t1)) < problem.impact_duration
    eps_t = 1e-12 * np.maximum(1.0, np.abs(t1))
    frac = np.arange(2 * m + 1) / (2 * m)
    tt = np.minimum(t0[None, :] + frac[:, None] * (t1 - t0)[None, :], (t1 - eps_t)[None, :])
    u_all = np.asarray(sol.sample_inputs(tt.ravel()), float).reshape(2 * m + 1, n)
    groups = [(np.flatnonzero(impact), F["impact"]), (np.flatnonzero(~impact), F["free"])]
    maps = [(idx, f.map(idx.size, [False, False, True], [False])) for idx, f in groups
            if idx.size]

    def f(x, k):
        out = np.empty_like(x)
        for idx, Fm in maps:
            out[:, idx] = np.asarray(Fm(x[:, idx], u_all[k][None, idx], problem.p), float)
        return out

    x = np.array(x0, dtype=float, copy=True)
    with np.errstate(over="ignore", invalid="ignore"):
        for j in range(m):
            k1 = f(x, 2 * j)
            k2 = f(x + 0.5 * h * k1, 2 * j + 1)
            k3 = f(x + 0.5 * h * k2, 2 * j + 1)
            k4 = f(x + h * k3, 2 * j + 2)
            x = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def _reference_residual(problem, sol, tol):
    """The dynamics residual with the substeps doubled from 4 to 256 until two successive
    integrations agree to ``tol / 1000`` of each state's peak."""
    t = np.asarray(sol.time, float)
    X = np.asarray(sol.states, float)
    scale = np.maximum(np.abs(X).max(axis=1), 1e-9)[:, None]
    m = 4
    prev = _reference_rk4(problem, sol, t[:-1], t[1:], X[:, :-1], m)
    while m < 256:
        m *= 2
        cur = _reference_rk4(problem, sol, t[:-1], t[1:], X[:, :-1], m)
        done = np.nanmax(np.abs(cur - prev) / scale) <= 1e-3 * tol
        prev = cur
        if done:
            break
    return float(np.nanmax(np.abs(prev - X[:, 1:]) / scale))


def _reference_constraints(problem, sol):
    """Each constraint's worst relative violation, evaluated with its inputs repeated."""
    out = {}
    T = float(sol.impact_time)
    s = problem.symbols
    nodes = np.union1d(np.asarray(sol.time, float), [0.0, T])
    if sol.nodes is not None:
        nodes = np.union1d(nodes, np.asarray(sol.nodes, float))
    nodes = nodes[(nodes >= -1e-12) & (nodes <= T + 1e-12)]
    target = problem.target_at(T)
    for c in problem.constraints:
        fn = ca.Function("c", [s.x, s.u, s.t, s.T, s.target, s.p], [ca.SX(c.expr)])
        slack = 1e-9 * max(1.0, T)
        ts = nodes[(nodes >= problem.constraint_start(c) - slack) & (nodes <= T - c.end + slack)]
        X, U = sol.sample(ts)
        n = ts.size
        v = np.asarray(fn.map(n)(X, np.asarray(U, float).reshape(1, n), ts.reshape(1, n),
                                 np.full((1, n), T), np.repeat(target.reshape(-1, 1), n, 1),
                                 np.repeat(problem.p[:, None], n, 1)), float).ravel()
        viol = np.maximum.reduce([np.zeros(n), c.lower - v, v - c.upper])
        scale = max(1.0, *(abs(b) for b in (c.lower, c.upper) if math.isfinite(b)))
        out[c.name] = float(np.max(viol) / scale)
    return out


def _scaled_plant(c):
    """The racket of Eqs 8-9 with its right-hand side scaled by ``c`` (another statement)."""
    def rhs(sym, phase):
        return c * racket_dynamics(sym, phase)
    return dataclasses.replace(RACKET, rhs=rhs, name=f"racket x {c}")


def _curved(sym, phase):
    """A non-linear plant: the racket with a position-dependent damping."""
    return racket_dynamics(sym, phase) + ca.vertcat(0, -2.0 * ca.sin(sym.x[0]) * sym.x[1] ** 2,
                                                    0)


@pytest.fixture(scope="module")
def g7():
    return R.build("g7", signal_noise=0.0)


@pytest.fixture(scope="module")
def solutions(g7):
    return {"collocation": ocbounce.solve(g7, "collocation"),
            "osqp": ocbounce.solve(g7, "osqp")}


def _cases(g7, solutions):
    """(problem, solution) pairs: each interpolant on its own problem, a non-linear plant, and
    a solution whose states are off the plant."""
    col = solutions["collocation"]
    X = np.array(col.states, float)
    X[0, 30] += 1e-3
    return [(g7, col), (g7, solutions["osqp"]), (g7.replace(plant=_curved), col),
            (g7, dataclasses.replace(col, states=X))]


@pytest.mark.parametrize("m", [4, 32, 256])
def test_the_mapped_substeps_are_the_stage_by_stage_ones_to_the_last_bit(g7, solutions, m):
    for problem, sol in _cases(g7, solutions):
        t, X = np.asarray(sol.time, float), np.asarray(sol.states, float)
        tt = verify._stage_times(t[:-1], t[1:], m)
        fast = verify._rk4(problem, t[:-1], t[1:], X[:, :-1], m, verify._stage_inputs(sol, tt))
        ref = _reference_rk4(problem, sol, t[:-1], t[1:], X[:, :-1], m)
        assert np.array_equal(fast, ref)


@dataclasses.dataclass(frozen=True)
class _Unheld(LinearInterpolant):
    """The held input without its declaration: the check samples it at every stage."""

    held_input = False


def test_the_residuals_are_the_reference_ones_and_a_wrong_solution_fails(g7, solutions):
    for problem, sol in _cases(g7, solutions):
        tol = sol.residuals.tolerances
        chk = verify.check_solution(problem, sol, tol)
        ref = _reference_residual(problem, sol, tol.dynamics)
        if getattr(sol.interpolant, "held_input", False):
            # an affine plant with a held input: the same RK4 evaluated as its linear map
            # (another order of the same operations), to the rounding of the end states
            assert abs(chk.dynamics - ref) <= 1e-14
            sol = dataclasses.replace(sol, interpolant=_Unheld())
            chk = verify.check_solution(problem, sol, tol)
        assert chk.dynamics == ref
    # the premise: the perturbed states fail (a 1 mm jump of r is a defect of ~1e-3 of its
    # peak, far above the 1e-5 tolerance) and the others pass
    passed = [verify.check_solution(p, s, s.residuals.tolerances).passed
              for p, s in _cases(g7, solutions)]
    assert passed[:2] == [True, True] and passed[3] is False


def test_a_copy_with_new_parameters_shares_the_functions_but_not_the_parameters(g7, solutions):
    sol = solutions["collocation"]
    tol = sol.residuals.tolerances
    heavier = g7.with_parameters(inertia=1.05 * g7["inertia"])
    assert sol.check(g7).passed
    for phase in ("impact", "free"):  # one statement: one compiled integration
        assert verify._substeps_function(heavier, phase, 8) is verify._substeps_function(
            g7, phase, 8)
    # checked against the heavier racket, the same trajectory is off its plant: the residual
    # is the one of the heavier racket's parameters, and certify says CHECK_FAILED
    chk = sol.check(heavier)
    assert not chk.passed
    assert chk.dynamics == _reference_residual(heavier, sol, tol.dynamics)
    be = ocbounce.get_backend("collocation")
    out = be.certify(heavier, dataclasses.replace(sol, residuals=None), be.Options())
    assert out.status.name == "CHECK_FAILED" and "dynamics residual" in out.message
    assert sol.check(g7).dynamics == sol.residuals.dynamics  # its own problem: unchanged


def test_another_plant_is_never_served_the_functions_of_a_previous_one(g7, solutions):
    # fresh plants, each dropped after its check: were the cache keyed by ids without keeping
    # the objects alive, a new plant at a freed address would be checked with an old plant's
    # dynamics; each residual is the reference's of its own plant
    sol = solutions["collocation"]
    tol = sol.residuals.tolerances
    seen = set()
    for k in range(8):
        q = g7.replace(plant=_scaled_plant(1.0 + 0.01 * (k + 1)))
        fn = verify._substeps_function(q, "free", 4)
        assert id(fn) not in seen
        seen.add(id(fn))
        assert verify.check_solution(q, sol, tol).dynamics == _reference_residual(
            q, sol, tol.dynamics)
        del q, fn
        gc.collect()


def test_the_caches_are_bounded_and_keep_their_keys_objects(g7, solutions, monkeypatch):
    caches = (verify._PLANTS, verify._SUBSTEPS, verify._MAPPED, verify._AFFINE)
    for cache in caches:
        monkeypatch.setattr(cache, "maxsize", 3)
    for k in range(5):
        q = g7.replace(plant=_scaled_plant(1.0 + 0.001 * k))
        for sol in solutions.values():  # the affine maps (osqp), stage by stage (collocation)
            verify.check_solution(q, sol, sol.residuals.tolerances)
    for cache in caches:
        assert 0 < len(cache) <= 3
        for key, (_, owners) in cache._entries.items():
            ids = key[1:3] if key[0] == "constraint" else key[:2]
            assert ids == tuple(id(o) for o in owners)  # the ids stay those of live objects


def test_constraints_are_the_reference_ones_with_each_problems_parameters(g7):
    q = g7.with_constraint(no_early_contact(g7.symbols, margin=0.02, end=0.05))
    sol = ocbounce.solve(q, "collocation", n_intervals=40, global_search="none")
    assert sol.success, sol.message
    # the ball thrown 20 % slower: the same expression, other parameters, and the trajectory
    # that kept 2 cm below the ball now meets it
    lower = q.with_parameters(ball_velocity=0.8 * q["ball_velocity"])
    for problem in (q, lower, q):
        assert verify.constraint_violations(problem, sol) == _reference_constraints(problem,
                                                                                   sol)
    assert verify.constraint_violations(q, sol)["no_early_contact"] <= 1e-6
    assert verify.constraint_violations(lower, sol)["no_early_contact"] > 1e-3


def test_reused_stage_inputs_are_the_sampled_ones(g7, solutions):
    lin = dataclasses.replace(solutions["osqp"], interpolant=None)  # the linear interpolant
    for sol in (*solutions.values(), lin):
        t = np.asarray(sol.time, float)
        coarse = verify._stage_times(t[:-1], t[1:], 8)
        fine = verify._stage_times(t[:-1], t[1:], 16)
        direct = verify._stage_inputs(sol, fine)
        reused = verify._stage_inputs(sol, fine, (coarse, verify._stage_inputs(sol, coarse)))
        assert np.array_equal(reused, direct)
        # known inputs at other times are not taken
        other = (coarse + 1e-6, np.zeros_like(coarse))
        assert np.array_equal(verify._stage_inputs(sol, fine, other), direct)


def test_a_buffered_call_of_matrices_is_column_major_both_ways():
    x, p = ca.SX.sym("x", 2), ca.SX.sym("p")
    fn = ca.Function("f", [x, p], [ca.vertcat(x[0] * p, x[1] - p, x[0] * x[1])])
    mapped = fn.map(5, [False, True], [False])
    X = np.arange(10.0).reshape(2, 5)
    ref = np.asarray(mapped(X, 0.5), float)  # (3, 5)
    call = BufferedCall(mapped)
    (out,), _ = call(X.T, 0.5)
    assert np.array_equal(out.reshape(5, 3).T, ref)
    with call._lock:  # the ordinary call, as when another thread holds the buffer
        (out2,), _ = call(X.T, 0.5)
    assert np.array_equal(out2, out)
