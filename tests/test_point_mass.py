"""The 2-state point-mass formulation, and every output for a plant of any size.

Independent checks: the point mass's free phase is a double integrator, whose zero-order hold
over a step h is known in closed form (A_d = [[1, h], [0, 1]], B_d = [h^2/2m, h/m]); its
impact phase a damped mass, also in closed form. lqg (the Riccati recursion) and osqp (a QP)
solve the same deterministic LQ problem on the same grid: the same T* on the grid and the same
cost to the QP's precision. Every output (dataframe, xarray, plot, save/load, python-control)
is written in the statement's state names and units, for the 2-state point mass and the
4-state muscle2005 alike.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import ocbounce
from formulations import muscle2005 as M
from formulations import point_mass as PM
from formulations import ronsse2010 as R
from ocbounce.results.control_interop import as_statespace, to_time_response
from ocbounce.results.solution import CycleSolution, trajectory_table
from ocbounce.results.trial import Trial
from ocbounce.simulation.driver import simulate
from ocbounce.statement.formulation import get_formulation

DT = 0.002


@pytest.fixture(scope="module")
def point_mass():
    return PM.build("g7", signal_noise=0.0)


@pytest.fixture(scope="module")
def solutions(point_mass):
    p = point_mass
    return {"lqg": ocbounce.solve(p, "lqg", refine=False), "osqp": ocbounce.solve(p, "osqp"),
            "collocation": ocbounce.solve(p, "collocation"), "cvxpy": ocbounce.solve(p, "cvxpy")}


@pytest.fixture(scope="module")
def muscle():
    p = M.build("g7", signal_noise=0.0)
    return p, ocbounce.solve(p, "lqg")


# --------------------------------------------------------------------------------------------
# The formulation
# --------------------------------------------------------------------------------------------


def test_it_registers_like_the_others():
    form = get_formulation("point_mass")
    p = form.build(gravity="g4")
    assert p.symbols.state_names == ("r", "r_dot") and p.n_x == 2
    assert p.name == "point_mass g4" and p.options["formulation"] == "point_mass"
    assert p.signal_units == {"r": "m", "r_dot": "m/s", "u": "N"}
    # the task is the paper's: the same ball, target and cost terms as ronsse2010
    q = R.build("g4")
    assert [t.name for t in p.cost_terms] == [t.name for t in q.cost_terms]
    for k in ("ball_position", "ball_velocity", "gravity", "target_apex", "w_rest"):
        assert p[k] == q[k]
    np.testing.assert_array_equal(p.target_at(0.5), q.target_at(0.5))
    # it starts at the ball with the steady-state velocity of Eq 6, like the racket
    np.testing.assert_array_equal(p.initial_state, q.initial_state[:2])


def test_it_has_the_names_of_the_paper_formulation():
    optional = {"FIDELITY_TARGETS", "FIGURE_ANNOTATIONS", "REFERENCE_COMPARISON", "REPORT",
                "TRIAL"}
    assert not [n for n in R.__all__ if not hasattr(PM, n) and n not in optional]


def test_the_free_phase_is_a_double_integrator(point_mass):
    m = point_mass["mass"]
    sys = as_statespace(point_mass, "free", dt=DT)
    np.testing.assert_allclose(sys.A, [[1.0, DT], [0.0, 1.0]], rtol=1e-14, atol=1e-17)
    np.testing.assert_allclose(sys.B[:, 0], [DT ** 2 / (2 * m), DT / m], rtol=1e-12)
    ct = as_statespace(point_mass, "free")
    np.testing.assert_array_equal(ct.A, [[0.0, 1.0], [0.0, 0.0]])
    np.testing.assert_array_equal(ct.B[:, 0], [0.0, 1.0 / m])


def test_the_impact_phase_is_a_damped_mass(point_mass):
    # m r_ddot = u - c r_dot: with k = c/m, e = exp(-k h),
    # A_d = [[1, (1 - e)/k], [0, e]], B_d = [(h - (1 - e)/k)/c, (1 - e)/c]
    m, c = point_mass["mass"], point_mass["contact_damping"]
    k, h = c / m, DT
    e = math.exp(-k * h)
    sys = as_statespace(point_mass, "impact", dt=DT)
    np.testing.assert_allclose(sys.A, [[1.0, (1 - e) / k], [0.0, e]], rtol=1e-12)
    np.testing.assert_allclose(sys.B[:, 0], [(h - (1 - e) / k) / c, (1 - e) / c], rtol=1e-10)


# --------------------------------------------------------------------------------------------
# Every backend
# --------------------------------------------------------------------------------------------


def test_every_backend_solves_it(solutions):
    for name, sol in solutions.items():
        assert sol.success, (name, sol.message)
        assert sol.states.shape[0] == 2 and sol.state_names == ("r", "r_dot"), name
        assert sol.check().passed, (name, sol.check().failures)


def test_lqg_and_osqp_solve_the_same_lq_problem(solutions):
    lq, qp = solutions["lqg"], solutions["osqp"]
    assert qp.impact_time == pytest.approx(lq.impact_time, abs=1e-12)  # same grid T*
    assert qp.cost == pytest.approx(lq.cost, rel=1e-8)
    scale = np.abs(lq.states).max(axis=1, keepdims=True)
    assert np.all(np.abs(qp.states - lq.states) <= 1e-7 * scale)
    # cvxpy's model of the same QP, and collocation's continuous problem (T* within a step)
    assert solutions["cvxpy"].cost == pytest.approx(qp.cost, rel=1e-6)
    assert abs(solutions["collocation"].impact_time - qp.impact_time) <= DT


def test_the_backends_agree_in_compare(point_mass):
    c = ocbounce.compare(point_mass, ["lqg", "osqp", "collocation", "cvxpy"])
    assert c.verdict == "agree", c


# --------------------------------------------------------------------------------------------
# Every output, in the statement's names and units
# --------------------------------------------------------------------------------------------


def _cases(solutions, muscle):
    p_m, s_m = muscle
    return [(solutions["lqg"].problem, solutions["lqg"]),
            (solutions["collocation"].problem, solutions["collocation"]), (p_m, s_m)]


def _signals(problem):
    s = problem.symbols
    return [*s.state_names, *s.input_names]


def test_the_dataframe_has_the_statements_columns(solutions, muscle):
    for p, sol in _cases(solutions, muscle):
        df = sol.to_dataframe()
        assert list(df.columns) == ["time", *_signals(p)]
        assert df.attrs["units"] == {"time": "s", **p.signal_units}
        for i, n in enumerate(p.symbols.state_names):
            np.testing.assert_array_equal(df[n], sol.states[i])
        np.testing.assert_array_equal(df["u"].to_numpy()[:-1], sol.inputs[0])
        assert np.isnan(df["u"].iloc[-1])
        assert list(trajectory_table(sol).columns) == list(df.columns)
    assert "a" in muscle[1].to_dataframe().columns  # the muscle's activation is kept


def test_the_xarray_has_the_statements_variables_and_units(solutions, muscle):
    for p, sol in _cases(solutions, muscle):
        ds = sol.to_xarray()
        for n in _signals(p):
            assert ds[n].attrs["units"] == p.signal_units[n], n
        for i, n in enumerate(p.symbols.state_names):
            np.testing.assert_array_equal(ds[n].values, sol.states[i])
    assert muscle[1].to_xarray()["a"].attrs["units"] == "N"


def test_the_plot_has_one_panel_per_signal(solutions, muscle):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for p, sol in _cases(solutions, muscle):
        fig = sol.plot()
        n = len(_signals(p)) + (sol.landscape is not None)
        assert len(fig.axes) == n
        labels = [ax.get_ylabel() for ax in fig.axes[:len(_signals(p))]]
        for label, name in zip(labels, _signals(p), strict=True):
            assert f"({p.signal_units[name]}" in label, (label, name)
        plt.close(fig)


def test_save_and_load_keep_the_names_and_units(solutions, muscle, tmp_path):
    for i, (p, sol) in enumerate(_cases(solutions, muscle)):
        back = CycleSolution.load(sol.save(tmp_path / f"s{i}"))
        assert back.problem is None
        assert back.state_names == p.symbols.state_names
        assert back.input_names == p.symbols.input_names
        assert dict(back.signal_units) == p.signal_units
        np.testing.assert_array_equal(back.states, sol.states)
        assert list(back.to_dataframe().columns) == ["time", *_signals(p)]
        np.testing.assert_array_equal(back.sample(np.linspace(0, sol.impact_time, 7))[0],
                                      sol.sample(np.linspace(0, sol.impact_time, 7))[0])


def test_python_control_has_the_statements_names(solutions, muscle):
    for p, sol in _cases(solutions, muscle):
        for phase in ("free", "impact"):
            sys = as_statespace(p, phase, dt=DT)
            assert sys.state_labels == list(p.symbols.state_names)
            assert sys.input_labels == list(p.symbols.input_names)
            assert sys.nstates == p.n_x
        resp = to_time_response(sol)
        assert resp.state_labels == list(p.symbols.state_names)
        assert resp.units == {"time": "s", **p.signal_units}


# --------------------------------------------------------------------------------------------
# The simulated trial
# --------------------------------------------------------------------------------------------


def test_a_point_mass_trial_is_simulated_and_written(tmp_path):
    p = PM.build("g7")
    tr = simulate(p, impacts=20, seed=0, progress=False)
    assert tr.status == "completed", tr.message
    assert list(tr.series.columns) == ["time", "r", "r_dot", "u", "ball"]
    assert "racket_force" not in tr.impacts.columns
    np.testing.assert_allclose(tr.impacts["racket_position"], tr.impacts["ball_position"],
                               atol=1e-6)
    ds = tr.to_xarray()
    assert ds["r"].attrs["units"] == "m" and ds["r_dot"].attrs["units"] == "m/s"
    fig = tr.plot()
    assert len(fig.axes) == 3
    back = Trial.load(tr.save(tmp_path / "trial"))
    assert list(back.series.columns) == list(tr.series.columns)


def test_a_trial_carries_the_statements_units():
    p = M.build("g7")
    tr = simulate(p, impacts=8, seed=0, progress=False)
    assert dict(tr.signal_units) == p.signal_units
    ds = tr.to_xarray()
    assert ds["a"].attrs["units"] == "N"
    assert ds["racket_a"].attrs["units"] == "N"
