"""python-control interoperability, checked against python-control's own mathematics.

Tolerances:

* ``c2d`` against :func:`ocbounce.numerics.discretize.zoh`: both take ``expm`` of the same block
matrix
  ``[[A, B], [0, 0]] dt``; they may differ only by rounding (measured: bit-identical), held to
  1e-12 of each matrix's largest entry.
* ``dare``/``dlqr`` against the lqg backend's Riccati recursion
  (:func:`ocbounce.numerics.riccati.backward_sweep`) on the free phase with only the running weights
  acting far from the impact: the recursion is a contraction whose error shrinks by about
  ``rho^2`` per step (``rho`` the spectral radius of the closed loop, 0.990 at the paper's
  parameters and dt = 2 ms), so after 4000 steps it is ~``0.98^4000 = 1e-35`` of the start;
  what remains is rounding of a recursion and of a Schur-based DARE solver, ~cond * eps
  (measured 7e-14 relative); held to 1e-10 relative.
* the solution replayed through the two discrete phases by ``control.forced_response``: the
  cvxpy backend satisfies its dynamics equalities to Clarabel's feasibility tolerance (1e-10
  on the scaled problem); held to 1e-8 of each state's peak.
"""

import re
from pathlib import Path

import numpy as np
import pytest

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.errors import ProblemError, UnsupportedProblem
from ocbounce.numerics.discretize import cycle_grid
from ocbounce.numerics.riccati import backward_sweep
from ocbounce.results.control_interop import as_statespace, stage_weights, to_time_response

control = pytest.importorskip("control")

DT = 0.002
DOC = Path(__file__).resolve().parents[1] / "docs" / "python_control.md"


@pytest.fixture(scope="module")
def g7():
    return R.build("g7", signal_noise=0.0)


@pytest.mark.parametrize("phase", ["free", "impact"])
def test_continuous_plant_is_eqs_8_9(g7, phase):
    sys = as_statespace(g7, phase)
    I, tau = g7["inertia"], g7["time_constant"]
    gamma = g7["damping"] * (g7["impact_damping_factor"] if phase == "impact" else 1.0)
    A = np.array([[0, 1, 0], [0, -gamma / I, 1 / I], [0, 0, -1 / tau]])
    B = np.array([[0], [0], [1 / tau]])
    np.testing.assert_allclose(sys.A, A, rtol=1e-15)
    np.testing.assert_allclose(sys.B, B, rtol=1e-15)
    assert sys.dt == 0 and sys.state_labels == ["r", "r_dot", "f"]
    assert sys.input_labels == ["u"] and sys.output_labels == ["r", "r_dot", "f"]


@pytest.mark.parametrize("phase", ["free", "impact"])
def test_zoh_equals_python_control_c2d_and_the_grid(g7, phase):
    sd = as_statespace(g7, phase, dt=DT)
    ref = control.c2d(as_statespace(g7, phase), DT, method="zoh")
    for a, b in ((sd.A, ref.A), (sd.B, ref.B)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.abs(b).max())
    grid = cycle_grid(g7, DT, include_noise=False)
    st = grid.free if phase == "free" else grid.impact
    np.testing.assert_array_equal(sd.A, st.A[:3, :3])  # the grid backends' very matrices
    np.testing.assert_array_equal(sd.B, st.B[:3])
    assert sd.dt == DT


@pytest.mark.parametrize("cost", ["per_step", "exact"])
def test_dlqr_equals_the_converged_riccati_recursion(g7, cost):
    grid = cycle_grid(g7, DT, cost=cost, include_noise=False)
    S, L = backward_sweep(grid.free, grid.model.terminal_total, 4000)
    sd = as_statespace(g7, "free", dt=DT)
    Q, Rw, N = stage_weights(g7, DT, cost=cost)
    K, S_dare, E = control.dlqr(sd, Q, Rw, N)
    assert np.abs(E).max() < 1  # a stabilizing solution: the premise of the limit
    np.testing.assert_allclose(S[-1][:3, :3], S_dare, rtol=0, atol=1e-10 * np.abs(S_dare).max())
    np.testing.assert_allclose(L[-1][0, :3], K[0], rtol=0, atol=1e-10 * np.abs(K).max())
    X = control.dare(sd.A, sd.B, Q, Rw, N)[0]
    np.testing.assert_allclose(X, S_dare, rtol=1e-12, atol=1e-14)
    # far from the impact the recursion has stopped moving: the premise of "converged"
    assert np.abs(S[-1] - S[-2])[:3, :3].max() <= 1e-14 * np.abs(S_dare).max()


def test_time_response_replays_through_the_discrete_phases(g7):
    sol = ocbounce.solve(g7, "cvxpy")
    r = to_time_response(sol)
    assert isinstance(r, control.TimeResponseData)
    np.testing.assert_array_equal(r.time, sol.time)
    np.testing.assert_array_equal(r.states, sol.states)
    np.testing.assert_array_equal(r.outputs, sol.states)
    np.testing.assert_array_equal(r.inputs[0, :-1], sol.inputs[0])
    assert r.inputs[0, -1] == sol.inputs[0, -1]  # held over the last step
    assert r.output_labels == ["r", "r_dot", "f"] and r.input_labels == ["u"]
    assert r.units == {"time": "s", "r": "m", "r_dot": "m/s", "f": "N", "u": "N"}
    assert "r_dot [m/s]" in r.title
    n_imp = round(g7.impact_duration / DT)
    imp, free = as_statespace(g7, "impact", dt=DT), as_statespace(g7, "free", dt=DT)
    k = np.arange(n_imp + 1)
    a = control.forced_response(imp, k * DT, r.inputs[:, k], X0=g7.initial_state)
    rest = np.arange(n_imp, r.time.size)
    b = control.forced_response(free, rest * DT, r.inputs[:, rest], X0=a.states[:, -1])
    X = np.hstack([a.states, b.states[:, 1:]])
    peak = np.abs(sol.states).max(axis=1, keepdims=True)
    assert np.max(np.abs(X - sol.states) / peak) < 1e-8


def test_bad_inputs_are_refused_by_name(g7):
    with pytest.raises(ProblemError, match="phase"):
        as_statespace(g7, "flight")
    with pytest.raises(ProblemError, match="dt"):
        as_statespace(g7, dt=True)
    with pytest.raises(ProblemError, match="dt"):
        as_statespace(g7, dt=-0.1)
    with pytest.raises(ProblemError, match="problem"):
        as_statespace("g7")
    with pytest.raises(ProblemError, match="solution"):
        to_time_response(g7)
    bad = g7.with_constraint(ocbounce.statement.problem.bound(g7.symbols, "f", 5.0, 6.0))
    fail = ocbounce.solve(bad, "cvxpy", impact_time=0.7)
    with pytest.raises(ProblemError, match="no trajectory"):
        to_time_response(fail)


def test_an_affine_plant_is_refused(g7):
    import casadi as ca

    def pushed(sym, phase):
        return ca.vertcat(sym.r_dot, (sym.f + 1.0) / sym["inertia"], (sym.u[0] - sym.f)
                          / sym["time_constant"])

    with pytest.raises(UnsupportedProblem, match="constant"):
        as_statespace(g7.replace(plant=pushed))


def test_docs_page_code_runs(tmp_path, monkeypatch):
    """Every python block of docs/python_control.md, run in order in one namespace."""
    monkeypatch.chdir(tmp_path)
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    assert len(blocks) >= 3
    ns: dict = {}
    for code in blocks:
        exec(compile(code, str(DOC), "exec"), ns)


@pytest.mark.parametrize("problem", [
    R.build(9.5), R.build(1.234567, signal_noise=0.5), R.build("g3", inertia=0.0625),
    R.build(9.81).replace(name="a.b..c 0.5"), R.build(9.81).replace(name="")],
    ids=["g=9.5", "g=1.23457", "g3", "dots", "empty"])
@pytest.mark.parametrize("dt", [None, DT])
def test_any_problem_name_makes_a_system(problem, dt):
    # python-control refuses a '.' in a system name (it reserves it for subsystems' signals)
    for phase in ("free", "impact"):
        sys = as_statespace(problem, phase, dt=dt)
        assert "." not in sys.name
        assert sys.name == (f"{problem.name} {phase}".replace(".", "_") or "plant")
        assert sys.state_labels == ["r", "r_dot", "f"]
        # the name does not change the system: the same matrices as under a plain name
        plain = as_statespace(problem.replace(name="plain"), phase, dt=dt)
        np.testing.assert_array_equal(sys.A, plain.A)
        np.testing.assert_array_equal(sys.B, plain.B)
