"""The second formulation: the racket driven through a second-order muscle (4 states)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

import ocbounce
from formulations import muscle2005 as M
from formulations import ronsse2010 as R
from ocbounce.errors import ProblemError
from ocbounce.numerics.discretize import linear_quadratic, plant_steps
from ocbounce.simulation import driver as S


@pytest.fixture(scope="module")
def g7():
    return M.build("g7")


def test_it_has_the_names_of_the_paper_formulation():
    # every public name of ronsse2010 but the paper's own reproduction data (fidelity targets,
    # figure annotations, report text: optional in the Formulation protocol) is there
    optional = {"FIDELITY_TARGETS", "FIGURE_ANNOTATIONS", "REFERENCE_COMPARISON", "REPORT",
                "TRIAL"}
    missing = [n for n in R.__all__ if not hasattr(M, n) and n not in optional]
    assert not missing
    from ocbounce.statement.formulation import get_formulation

    assert get_formulation("muscle2005").conditions == R.GRAVITY_CONDITIONS
    assert M.GRAVITY_CONDITIONS == R.GRAVITY_CONDITIONS
    assert set(M.OPTIONS) == set(R.OPTIONS)


def test_the_statement_has_four_states_and_the_paper_task(g7):
    paper = R.build("g7")
    assert g7.symbols.state_names == ("r", "r_dot", "f", "a")
    assert g7.n_x == 4 and g7.n_target == 2
    np.testing.assert_array_equal(g7.initial_state, [*paper.initial_state, 0.0])
    # the same ball, the same Eq 6 target, the same cost terms and weights
    for k in ("ball_position", "ball_velocity", "gravity", "target_apex", "w_rest", "w_energy",
              "signal_noise", "n_pos", "n_vel"):
        assert g7[k] == paper[k], k
    np.testing.assert_array_equal(g7.target_at(0.7), paper.target_at(0.7))
    assert [t.name for t in g7.cost_terms] == [t.name for t in paper.cost_terms]
    assert g7.options["formulation"] == "muscle2005"


def test_the_plant_is_the_two_filter_cascade(g7):
    # the Jacobians against the model written out by hand (Eq 8 + two first-order filters)
    m = linear_quadratic(g7)
    I_, gam, k = g7["inertia"], g7["damping"], g7["impact_damping_factor"]
    tf, ta = g7["force_time_constant"], g7["activation_time_constant"]
    for phase, gamma in (("impact", gam * k), ("free", gam)):
        A = [[0, 1, 0, 0], [0, -gamma / I_, 1 / I_, 0], [0, 0, -1 / tf, 1 / tf],
             [0, 0, 0, -1 / ta]]
        np.testing.assert_allclose(m.A[phase][:4, :4], A, rtol=1e-15)
        np.testing.assert_allclose(m.B[phase][:4, 0], [0, 0, 0, 1 / ta], rtol=1e-15)
        np.testing.assert_array_equal(m.A[phase][:4, 4:], 0.0)


def test_the_true_plant_is_the_zoh_of_the_cascade(g7):
    dt = 0.002
    plant = S._Plant.of(g7, plant_steps(g7, dt))
    I_, gam = g7["inertia"], g7["damping"]
    tf, ta = g7["force_time_constant"], g7["activation_time_constant"]
    F = np.zeros((5, 5))
    F[:4, :4] = [[0, 1, 0, 0], [0, -gam / I_, 1 / I_, 0], [0, 0, -1 / tf, 1 / tf],
                 [0, 0, 0, -1 / ta]]
    F[3, 4] = 1 / ta
    E = expm(F * dt)  # scipy, on the 5x5 (the package's expm runs on the augmented 8x8)
    np.testing.assert_allclose(plant.Af[:, :4], E[:4, :4], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(plant.Bf, E[:4, 4], rtol=1e-12, atol=1e-15)
    assert (plant.ip, plant.iv) == (0, 1)


def test_lqg_and_osqp_solve_the_same_lq_problem(g7):
    # the same LQ problem on the same grid: the deterministic lqg (on the grid) and osqp pick
    # the same grid horizon, and their costs there agree to the QP's precision (1e-6)
    lq = ocbounce.solve(g7, "lqg", signal_noise=False, refine=False)
    qp = ocbounce.solve(g7, "osqp", ignore_noise=True)
    assert lq.success and qp.success, (lq.message, qp.message)
    assert lq.impact_time == pytest.approx(qp.impact_time, abs=1e-12)
    assert qp.cost == pytest.approx(lq.cost, rel=1e-6)
    # the same trajectory: states to 1e-5 of each state's peak
    peak = np.maximum(np.abs(lq.states).max(axis=1), 1e-12)
    assert np.all(np.abs(lq.states - qp.states).max(axis=1) / peak < 1e-5)


def test_collocation_is_within_one_grid_step_of_the_grid(g7):
    qp = ocbounce.solve(g7, "osqp", ignore_noise=True)
    col = ocbounce.solve(g7, "collocation", ignore_noise=True)
    assert col.success, col.message
    assert abs(col.impact_time - qp.impact_time) <= 0.002
    # a ZOH input is admissible for the continuous problem: the grid cost bounds the
    # continuous optimum from above up to the O(dt) difference of the per-step running cost
    assert col.cost == pytest.approx(qp.cost, rel=5e-3)
    assert col.states.shape[0] == 4


@pytest.mark.slow
def test_compare_finds_every_backend_in_agreement(g7):
    comp = ocbounce.compare(g7)
    assert comp.verdict.value == "agree", comp.reason
    assert set(comp.solutions) == set(ocbounce.available_backends())


def test_simulate_bounces_the_ball():
    tr = S.simulate(M, gravity="g7", impacts=30, seed=2, progress=False)
    assert tr.status == "completed", tr.message
    assert "racket_a" in tr.impacts.columns and "racket_force" in tr.impacts.columns
    assert list(tr.series.columns) == ["time", "r", "r_dot", "f", "a", "u", "ball"]
    m = tr.metrics()
    # a period-1 pattern near the steady state of Table 1 (0.70 s at g7), and the ball sent
    # near the target apex (HE SD of a few cm, as for the paper's model: 43 mm for humans)
    assert m["mean_period_ms"] == pytest.approx(700, rel=0.03)
    assert abs(m["mean_he_mm"]) < 20 and m["sd_he_mm"] < 60


def test_bad_build_arguments_are_named():
    with pytest.raises(ProblemError, match="racket"):
        M.build("g7", racket=(0.2, 1.0, 0.0))
    with pytest.raises(ProblemError, match="time_constant"):
        M.build("g7", time_constant=0.05)  # the paper's single time constant is not here
    with pytest.raises(ProblemError, match="activation_time_constant"):
        M.build("g7", activation_time_constant=-0.01)
    with pytest.raises(ProblemError, match="gravity"):
        M.build("g9")
