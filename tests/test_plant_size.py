"""A plant and target of any size: the paper's path unchanged, a 2-state plant solved by every
backend, the true plant of the simulation from the dynamics alone."""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from scipy.linalg import expm

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.errors import ProblemError, UnsupportedProblem
from ocbounce.numerics.discretize import augmented_layout, linear_quadratic, plant_steps
from ocbounce.simulation import driver as S
from ocbounce.statement.problem import (
    RACKET,
    TASK_PARAMETERS,
    CostTerm,
    CycleProblem,
    Plant,
    Symbols,
    paper_cost_terms,
)

REF = np.load(Path(__file__).parent / "data" / "generality_reference.npz")
"""Written by ``tests/data/make_generality_reference.py`` from the code as it was when the
statement had the racket's three states built in."""


# --------------------------------------------------------------------------------------------
# The paper's path is unchanged
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("cond", ["g7", "g1"])
def test_lqg_is_bit_for_bit_the_reference(cond):
    sol = ocbounce.solve(R.build(cond), "lqg")
    assert sol.impact_time == REF[f"{cond}/lqg/impact_time"]
    assert sol.cost == REF[f"{cond}/lqg/cost"]
    np.testing.assert_array_equal(sol.extras["gains"], REF[f"{cond}/lqg/gains"])
    np.testing.assert_array_equal(sol.landscape[1], REF[f"{cond}/lqg/landscape"])
    np.testing.assert_array_equal(sol.states, REF[f"{cond}/lqg/states"])


@pytest.mark.parametrize("cond", ["g7", "g1"])
def test_osqp_is_bit_for_bit_the_reference(cond):
    # the reference was written by OSQP from a cold start; the default start from the Riccati
    # optimum (tests/test_osqp.py holds it to the cold start) stops at another iterate
    cold = {"warm_starting": False}
    sol = ocbounce.solve(R.build(cond), "osqp", ignore_noise=True, settings=cold)
    assert sol.impact_time == REF[f"{cond}/osqp/impact_time"]
    assert sol.cost == REF[f"{cond}/osqp/cost"]
    np.testing.assert_array_equal(sol.states, REF[f"{cond}/osqp/states"])
    warm = ocbounce.solve(R.build(cond), "osqp", ignore_noise=True)
    assert warm.impact_time == sol.impact_time
    # both within OSQP's eps (1e-10) of the same QP optimum
    assert warm.cost == pytest.approx(sol.cost, rel=1e-9)


@pytest.mark.parametrize("cond", ["g7", "g1"])
def test_collocation_is_the_reference_to_solver_tolerance(cond):
    # IPOPT's tol is 1e-8 on the scaled problem: T* and J agree far below it (the same
    # NLP, the same initial point; equal bits on the machine that wrote the reference)
    sol = ocbounce.solve(R.build(cond), "collocation", ignore_noise=True)
    assert sol.impact_time == pytest.approx(float(REF[f"{cond}/collocation/impact_time"]),
                                            abs=1e-8)
    assert sol.cost == pytest.approx(float(REF[f"{cond}/collocation/cost"]), rel=1e-8)


def test_a_simulated_trial_is_bit_for_bit_the_reference():
    tr = S.simulate(gravity="g7", impacts=40, seed=11, progress=False)
    keys = [k.split("/")[-1] for k in REF.files if k.startswith("simulate/impacts/")]
    assert list(tr.impacts.columns) == keys
    for c in keys:
        np.testing.assert_array_equal(tr.impacts[c].to_numpy(), REF[f"simulate/impacts/{c}"],
                                      err_msg=c)


# --------------------------------------------------------------------------------------------
# A 2-state plant: the double integrator with damping
# --------------------------------------------------------------------------------------------


def _double_integrator(sym: Symbols, phase: str) -> ca.SX:
    """``I r_ddot + gamma r_dot = u`` (the input is the force itself)."""
    gamma = sym["damping"] * (sym["impact_damping_factor"] if phase == "impact" else 1.0)
    return ca.vertcat(sym["r_dot"], (sym.u[0] - gamma * sym["r_dot"]) / sym["inertia"])


DOUBLE_INTEGRATOR = Plant(
    _double_integrator, states=("r", "r_dot"), initial=("racket_position", "racket_velocity"),
    parameters={"inertia": "inertia I", "damping": "damping gamma",
                "impact_damping_factor": "damping multiplier during the impact phase"},
    positive=("inertia",), name="double integrator")

_SYM2: Symbols | None = None


def _problem2(cond: str = "g7", **values: float) -> CycleProblem:
    """The paper's cycle with the 2-state plant (same ball, target, cost and weights)."""
    global _SYM2
    paper = R.build(cond)
    names = [*TASK_PARAMETERS, *DOUBLE_INTEGRATOR.required, "w_position", "w_velocity",
             "w_rest", "w_energy", "energy_weight_step", "rest_weight_step"]
    if _SYM2 is None:
        _SYM2 = Symbols(names, states=("r", "r_dot"))
    sym = _SYM2
    params = {k: paper.parameters[k] for k in names}
    params.update(values)
    terms = paper_cost_terms(sym, energy_weight=sym["w_energy"] / sym["energy_weight_step"],
                             rest_weight=sym["w_rest"] / sym["rest_weight_step"])
    return CycleProblem(symbols=sym, parameters=params, cost_terms=terms,
                        plant=DOUBLE_INTEGRATOR, name=f"double integrator {cond}")


def test_the_statement_carries_its_sizes():
    p2, p3 = _problem2(), R.build()
    assert (p2.n_x, p2.n_target, p3.n_x, p3.n_target) == (2, 2, 3, 2)
    assert augmented_layout(p2).names == ("r", "r_dot", "r_des", "r_dot_des", "1")
    assert augmented_layout(p3).n_z == 6
    m = linear_quadratic(p2)
    assert m.A["free"].shape == (5, 5) and m.running_total.shape == (6, 6)
    # the plant's Jacobian, written independently: r_ddot = (u - gamma r_dot) / I
    I_, g = p2["inertia"], p2["damping"]
    np.testing.assert_array_equal(m.A["free"][:2, :2], [[0, 1], [0, -g / I_]])
    np.testing.assert_array_equal(m.B["free"][:2, 0], [0, 1 / I_])


def test_a_two_state_plant_solves_with_every_backend():
    # lqg (deterministic, on the grid) and osqp solve the same LQ problem on the same grid:
    # the same T* on the grid and the same cost at it to the QP's precision (1e-6 relative)
    p = _problem2("g7")
    lq = ocbounce.solve(p, "lqg", signal_noise=False, refine=False)
    qp = ocbounce.solve(p, "osqp", ignore_noise=True)
    assert lq.success and qp.success
    assert lq.impact_time == pytest.approx(qp.impact_time, abs=1e-12)
    assert qp.cost == pytest.approx(lq.cost, rel=1e-6)
    assert lq.states.shape[0] == 2 and qp.states.shape[0] == 2
    # collocation solves the continuous problem: T* within one grid step of the grid's
    col = ocbounce.solve(p, "collocation", ignore_noise=True)
    assert col.success, col.message
    assert abs(col.impact_time - qp.impact_time) <= 0.002


def test_a_two_state_plant_is_simulated():
    tr = S.simulate(_problem2("g7"), impacts=20, seed=3, progress=False)
    assert tr.status == "completed", tr.message
    assert "racket_force" not in tr.impacts.columns
    assert {"racket_position", "racket_velocity"} <= set(tr.impacts.columns)
    assert list(tr.series.columns) == ["time", "r", "r_dot", "u", "ball"]
    # the racket meets the ball at every impact (the contact located to 1e-9 m)
    np.testing.assert_allclose(tr.impacts["racket_position"], tr.impacts["ball_position"],
                               atol=1e-6)


# --------------------------------------------------------------------------------------------
# The true plant of the simulation: the ZOH of the dynamics, whatever the cost
# --------------------------------------------------------------------------------------------


def test_the_true_plant_is_the_zoh_of_the_dynamics():
    # the racket of Eqs 8-9 written out by hand, discretized by scipy's expm
    p = R.build("g4")
    dt = 0.002
    plant = S._Plant.of(p, plant_steps(p, dt))
    I_, g, k, tau = p["inertia"], p["damping"], p["impact_damping_factor"], p["time_constant"]
    for gamma, Ad, Bd in ((g * k, plant.Ai, plant.Bi), (g, plant.Af, plant.Bf)):
        A = np.array([[0, 1, 0], [0, -gamma / I_, 1 / I_], [0, 0, -1 / tau]])
        B = np.array([0, 0, 1 / tau])
        M = np.zeros((4, 4))
        M[:3, :3], M[:3, 3] = A, B
        E = expm(M * dt)
        # expm of the 4x4 and of the augmented 7x7 agree to rounding (~1e-15 of their 1-norm)
        np.testing.assert_allclose(Ad[:, :3], E[:3, :3], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(Bd, E[:3, 3], rtol=1e-12, atol=1e-14)
        np.testing.assert_array_equal(Ad[:, 3:], 0.0)  # no target, no affine part
    assert plant.sqrt_kappa == p["signal_noise"]  # per-step reading of Eq 10: kappa = c^2


def test_the_true_plant_needs_no_quadratic_cost():
    # a non-quadratic running term: the LQ backends refuse it, the plant is still derived
    p = R.build("g7")
    s = p.symbols
    quartic = p.with_cost_term(CostTerm("quartic", "running", (s.r - s["rest_position"]) ** 4,
                                        1.0))
    with pytest.raises(UnsupportedProblem, match="quartic"):
        linear_quadratic(quartic)
    a, b = plant_steps(quartic, 0.002), plant_steps(p, 0.002)
    np.testing.assert_array_equal(a.A["free"], b.A["free"])
    np.testing.assert_array_equal(a.B["impact"], b.B["impact"])


# --------------------------------------------------------------------------------------------
# Validation of the new fields
# --------------------------------------------------------------------------------------------


def test_a_plant_that_does_not_match_the_symbols_is_refused():
    p = R.build("g7")
    with pytest.raises(ProblemError, match="plant states"):
        p.replace(plant=DOUBLE_INTEGRATOR)
    with pytest.raises(ProblemError, match="plant position"):
        Plant(_double_integrator, states=("r", "r_dot"), initial=("a", "b"), position="x")
    with pytest.raises(ProblemError, match="plant initial"):
        Plant(_double_integrator, states=("r", "r_dot"), initial=("a",))
    with pytest.raises(ProblemError, match="states"):
        Symbols(["g"], states=("r", "r"))
    # the initial state's position is checked under its parameter's name
    with pytest.raises(ProblemError, match="racket_position"):
        _problem2(racket_position=5.0)
    assert RACKET.required["racket_force"]


def test_a_plant_with_two_inputs_is_refused_by_the_lq_backends_by_name():
    names = [*TASK_PARAMETERS, *DOUBLE_INTEGRATOR.required, "w_position", "w_velocity",
             "w_rest", "w_energy"]
    sym = Symbols(names, states=("r", "r_dot"), inputs=("u", "v"))

    def two_inputs(s: Symbols, phase: str) -> ca.SX:
        return ca.vertcat(s["r_dot"], (s["u"] + s["v"] - s["damping"] * s["r_dot"])
                          / s["inertia"])

    paper = R.build("g7")
    plant = Plant(two_inputs, states=("r", "r_dot"),
                  initial=("racket_position", "racket_velocity"),
                  parameters=DOUBLE_INTEGRATOR.parameters)
    p = CycleProblem(symbols=sym, parameters={k: paper.parameters[k] for k in names},
                     cost_terms=paper_cost_terms(sym), plant=plant)
    with pytest.raises(UnsupportedProblem, match="2 inputs"):
        linear_quadratic(p)


def test_a_target_law_of_the_statement_is_used_by_every_backend():
    # Eq 6 stated as a target law of its own (not the built-in one): the backends take the
    # generic path (a compiled CasADi target) and must find what the built-in path finds, to
    # the rounding of the two evaluations of the same formula (1e-12 relative on the cost)
    from ocbounce.statement.problem import impact_target

    def eq6(sym: Symbols) -> ca.SX:  # Eqs 1 and 6, the height clamped at the apex
        b = sym["ball_position"] + sym["ball_velocity"] * sym.T - 0.5 * sym["gravity"] * sym.T**2
        a, apex = sym["restitution"], sym["target_apex"]
        v = (a * (sym["ball_velocity"] - sym["gravity"] * sym.T)
             + ca.sqrt(2 * sym["gravity"] * (apex - ca.fmin(b, apex)))) / (1 + a)
        return ca.vertcat(b, v)

    p = R.build("g7")
    q = p.replace(target_law=eq6)
    assert p.target_is_eq6 and not q.target_is_eq6
    # the same formula without the clamp is NaN at the apex time by rounding: named
    with pytest.raises(ProblemError, match="target_law"):
        p.replace(target_law=lambda sym: impact_target(sym))
    np.testing.assert_allclose(q.target_at(np.array([0.6, 0.7])),
                               p.target_at(np.array([0.6, 0.7])), rtol=1e-14)
    for backend, kw in (("lqg", dict(refine=False)), ("osqp", dict(ignore_noise=True)),
                        ("collocation", dict(ignore_noise=True))):
        a, b = ocbounce.solve(p, backend, **kw), ocbounce.solve(q, backend, **kw)
        assert b.success, (backend, b.message)
        assert b.impact_time == pytest.approx(a.impact_time, abs=1e-9), backend
        assert b.cost == pytest.approx(a.cost, rel=1e-9), backend
    with pytest.raises(UnsupportedProblem, match="Eq 6"):
        ocbounce.get_backend("lqg").controller(q)
