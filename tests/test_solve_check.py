"""The self-check of a grid solution (:mod:`ocbounce.results.check`): an affine plant with a held
input is integrated by the linear map of its Runge-Kutta steps, the same integrator as the
stage-by-stage one, independent of the backend's discretization, and it still catches a wrong
answer."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest
from scipy.linalg import expm

import ocbounce
from formulations import muscle2005 as M
from formulations import ronsse2010 as R
from ocbounce.numerics.discretize import linear_plant
from ocbounce.results import check as C
from ocbounce.results.solution import LinearInterpolant
from ocbounce.statement.plant import RACKET, racket_dynamics


@dataclasses.dataclass(frozen=True)
class _Unheld(LinearInterpolant):
    """The default interpolant without the ``held_input`` declaration (an interpolant of a
    third party): the check samples its input at every stage."""

    held_input = False


def _residuals(sol):
    """The dynamics residual by the affine maps and by the stage-by-stage integration."""
    tol = sol.residuals.tolerances.dynamics
    fast = C.dynamics_residual(sol.problem, sol, tol)
    slow = C.dynamics_residual(sol.problem, dataclasses.replace(sol, interpolant=_Unheld()),
                               tol)
    return fast, slow


@pytest.fixture(scope="module")
def g7():
    return ocbounce.solve(R.build("g7"), "lqg")


@pytest.mark.parametrize("build", [R.build, M.build])
def test_the_affine_maps_are_the_stagewise_rk4(build):
    sol = ocbounce.solve(build("g7"), "lqg")
    fast, slow = _residuals(sol)
    assert fast < 1e-9 and slow < 1e-9
    assert fast == pytest.approx(slow, rel=1e-3, abs=1e-13)
    t = np.asarray(sol.time)
    X = np.asarray(sol.states)
    ends = [C._affine_rk4(sol.problem, sol, t[:-1], t[1:], X[:, :-1])(8),
            C._stagewise_rk4(sol.problem, sol, t[:-1], t[1:], X[:, :-1])(8)]
    scale = np.abs(X).max(axis=1)[:, None]
    assert np.max(np.abs(ends[0] - ends[1]) / scale) < 1e-13


def test_an_rk4_map_is_the_taylor_polynomial_and_converges_to_the_exponential(g7):
    Mg = C._generator(g7.problem, "free")
    h = np.array([0.002])
    Z = Mg * h[0]
    taylor = sum(np.linalg.matrix_power(Z, k) / np.prod(range(1, k + 1)) for k in range(5))
    np.testing.assert_allclose(C._rk4_maps(Mg[None], h, 1)[0], taylor, rtol=0, atol=1e-15)
    np.testing.assert_allclose(C._rk4_maps(Mg[None], h, 64)[0], expm(Z), rtol=0, atol=1e-13)


def test_the_generator_is_the_plant_of_the_statement(g7):
    # the check's own Jacobian of the plant's expression against the discretization's
    lp = linear_plant(g7.problem)
    for phase in ("impact", "free"):
        Mg = C._generator(g7.problem, phase)
        np.testing.assert_array_equal(Mg[:3, :3], lp.A[phase][:3, :3])
        np.testing.assert_array_equal(Mg[:3, 3], lp.B[phase][:3, 0])
        np.testing.assert_array_equal(Mg[3:], 0.0)


@pytest.mark.parametrize("dr", [0.002, 2e-4])
def test_states_off_the_plant_are_a_defect(g7, dr):
    states = np.asarray(g7.states).copy()
    states[0] += dr * np.sin(np.pi * g7.time / g7.time[-1])
    bad = dataclasses.replace(g7, states=states)
    fast, slow = _residuals(bad)
    # a defect of ~dr * pi / T * dt per step, relative to the position's peak (~0.2 m)
    assert fast > 5 * g7.residuals.tolerances.dynamics * dr / 2e-4
    assert fast == pytest.approx(slow, rel=1e-9)
    assert not bad.check().passed


def _propagated(sol, step):
    """The solution's states propagated from its start by ``step(phase, h) -> (A, B)`` on
    ``[x; 1]`` and ``u`` (a grid backend's forward pass)."""
    t, U = np.asarray(sol.time), np.atleast_2d(sol.inputs)
    X = np.asarray(sol.states).copy()
    for k in range(t.size - 1):
        phase = "impact" if 0.5 * (t[k] + t[k + 1]) < sol.problem.impact_duration else "free"
        A, B = step(phase, t[k + 1] - t[k])
        X[:, k + 1] = (A @ np.append(X[:, k], 1.0) + B @ U[:, k])[:3]
    return dataclasses.replace(sol, states=X)


@pytest.mark.parametrize("bug", ["none", "step", "phase", "jacobian"])
def test_a_discretization_error_of_the_backend_is_a_defect(g7, bug):
    lp = linear_plant(g7.problem)
    lay = lp.layout

    def step(phase, h):
        if bug == "step":
            h = h * 1.001
        if bug == "phase":
            phase = "free"
        A = lp.A[phase].copy()
        if bug == "jacobian":
            A[1, 1] *= 1.001
        n_z = A.shape[0]
        keep = [*range(lay.n_x), lay.one]  # [x; 1] of the augmented state
        F = np.zeros((len(keep) + 1, len(keep) + 1))
        F[:len(keep), :len(keep)] = A[np.ix_(keep, keep)]
        F[:len(keep), -1] = lp.B[phase][keep, 0]
        E = expm(F * h)
        assert n_z > len(keep)
        return E[:-1, :-1], E[:-1, -1:]

    sol = _propagated(g7, step)
    res = sol.check()
    if bug == "none":  # the exact propagation of the true plant passes
        assert res.passed and res.dynamics < 1e-9
    else:
        assert not res.passed and res.dynamics > 1e-6, res.dynamics


def _nonlinear_racket(sym, phase):
    """Eqs 8-9 with a quadratic drag on the racket: not affine."""
    rhs = racket_dynamics(sym, phase)
    return ca.vertcat(rhs[0], rhs[1] - 0.1 * sym["r_dot"] ** 2, rhs[2])


def test_a_plant_that_is_not_affine_is_integrated_stage_by_stage(g7):
    plant = dataclasses.replace(RACKET, rhs=_nonlinear_racket, name="drag")
    p = g7.problem.replace(plant=plant)
    assert C._affine_plant_function(p, "free") is None
    sol = dataclasses.replace(g7, problem=p)
    t, X = np.asarray(sol.time), np.asarray(sol.states)
    assert C._affine_rk4(p, sol, t[:-1], t[1:], X[:, :-1]) is None
    assert sol.check().dynamics > 1e-6  # the drag the lq solution ignores


def test_a_collocation_polynomial_is_integrated_stage_by_stage():
    sol = ocbounce.solve(R.build("g7"), "collocation", ignore_noise=True)
    t, X = np.asarray(sol.time), np.asarray(sol.states)
    assert not sol.interpolant.held_input
    assert C._affine_rk4(sol.problem, sol, t[:-1], t[1:], X[:, :-1]) is None
    assert sol.residuals.passed
