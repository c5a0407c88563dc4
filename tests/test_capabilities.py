"""Declared capabilities: each backend's declaration matches its behaviour, the documentation
tables match the declarations, and a backend registered here with its own capabilities is
handled by solve, compare and simulate without edits elsewhere."""

import dataclasses
import re
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from click.testing import CliRunner
from scipy.integrate import solve_ivp

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.backends import base
from ocbounce.backends.base import (
    DEFAULT_BACKEND,
    Backend,
    Capabilities,
    NoiseHandling,
    capability_table,
    option_table,
)
from ocbounce.backends.lqg import LQGBackend
from ocbounce.backends.osqp import OSQPBackend
from ocbounce.cli import main
from ocbounce.errors import UnsupportedProblem
from ocbounce.results.solution import CycleSolution
from ocbounce.statement.problem import Constraint, CostTerm
from ocbounce.studies.comparison import compare, default_tolerance

ROOT = Path(__file__).resolve().parents[1]
BACKENDS = ocbounce.registered_backends()


@pytest.fixture(scope="module")
def g7():
    return R.build("g7", signal_noise=0.0)


@pytest.fixture(scope="module")
def solutions(g7):
    return {n: ocbounce.solve(g7, n) for n in BACKENDS}


@pytest.fixture
def registry():
    """Restores the registry after a test that registers a backend."""
    before = dict(base._REGISTRY)
    yield
    base._REGISTRY.clear()
    base._REGISTRY.update(before)


def caps(name: str) -> Capabilities:
    return ocbounce.get_backend(name).capabilities


# ---------------------------------------------------------------- declarations vs behaviour

@pytest.mark.parametrize("name", BACKENDS)
def test_noise_is_handled_as_declared(name):
    be, c = ocbounce.get_backend(name), caps(name)
    noisy = R.build("g7")
    assert noisy["signal_noise"] > 0  # premise
    reason = be.refusal(noisy)
    if c.noise is NoiseHandling.MODELLED:
        assert reason is None
        return
    assert "signal-dependent noise" in reason and f"noise={c.noise.value!r}" in reason
    with pytest.raises(UnsupportedProblem, match="capability noise="):
        be.solve(noisy)
    if c.noise is NoiseHandling.IGNORABLE:
        assert f"{c.ignore_noise_option}=True" in reason
        assert be.refusal(noisy, {c.ignore_noise_option: True}) is None


@pytest.mark.parametrize("name", BACKENDS)
def test_constraints_are_handled_as_declared(name, g7):
    be, c = ocbounce.get_backend(name), caps(name)
    s = g7.symbols
    affine = {"path": Constraint("f_max", s.f, upper=50.0),
              "terminal": Constraint("v_max", s.r_dot, upper=5.0, kind="terminal")}
    for kind, con in affine.items():
        reason = be.refusal(g7.with_constraint(con))
        if kind in c.constraints:
            assert reason is None, reason
        else:
            assert "capability constraints=" in reason and con.name in reason
    if "path" in c.constraints:
        round_ = g7.with_constraint(Constraint("round", s.r ** 2 + s.r_dot ** 2, upper=4.0))
        reason = be.refusal(round_)
        if c.nonlinear_constraints:
            assert reason is None, reason
        else:
            assert "'round' is not affine" in reason and "nonlinear_constraints" in reason


@pytest.mark.parametrize("name", BACKENDS)
def test_non_quadratic_terms_are_handled_as_declared(name, g7):
    be = ocbounce.get_backend(name)
    q = g7.with_cost_term(CostTerm("effort4", "running", g7.symbols.u[0] ** 4, 1e-2))
    reason = be.refusal(q)
    if caps(name).nonquadratic_costs:
        assert reason is None, reason
    else:
        assert "effort4" in reason and "nonquadratic_costs=False" in reason


@pytest.mark.parametrize("name", BACKENDS)
def test_a_controller_exists_as_declared(name, g7):
    be = ocbounce.get_backend(name)
    if caps(name).controller:
        opt = caps(name).ignore_noise_option
        ctrl = be.controller(g7, **({opt: True} if opt else {}))
        assert isinstance(ctrl, base.Controller) and ctrl.dt > 0
    else:
        with pytest.raises(UnsupportedProblem, match="closed-loop.*controller=False"):
            be.controller(g7)


@pytest.mark.parametrize("name", BACKENDS)
def test_the_impact_time_is_imposed_by_the_declared_option(name, g7, solutions):
    be, c = ocbounce.get_backend(name), caps(name)
    lo, hi = g7.admissible_impact_times()
    T = 0.7  # a grid time of the 2-ms grid, inside the admissible range
    assert lo < T < hi
    if c.fixed_impact_time is None and c.impact_time_bounds is None:
        with pytest.raises(UnsupportedProblem, match="impact time"):
            be.options_at_impact_time(g7, None, T)
        return
    s = be.solve(g7, be.options_at_impact_time(g7, None, T))
    assert s.success, s.message
    # a fixed option imposes T exactly; a bounds option holds it within its window, T +- 1e-9
    # s, which an interior-point solver may relax by its bound_relax_factor (IPOPT: 1e-8
    # relative to max(1, |bound|))
    tol = 1e-12 if c.fixed_impact_time else 1e-9 + 1e-8 * max(1.0, T) + 1e-15
    assert abs(s.impact_time - T) <= tol


@pytest.mark.parametrize("name", BACKENDS)
def test_solutions_carry_the_declared_interpolant_and_grid_step(name, solutions):
    s, c = solutions[name], caps(name)
    assert s.success
    kind = s.interpolant.kind if s.interpolant is not None else "linear"
    assert kind == c.interpolant
    if c.grid_exact:
        step = getattr(ocbounce.get_backend(name).Options(), c.grid_step_option)
        assert s.dt == step
    # sample() reproduces the nodes (states exactly; the input held at the step start)
    X, U = s.sample(s.time[:-1])
    assert np.array_equal(X, np.asarray(s.states)[:, :-1])
    if kind != "lagrange":
        assert np.array_equal(U, np.asarray(s.inputs)[0])
    t = np.linspace(0.0, s.impact_time, 101)
    assert np.array_equal(s.sample_inputs(t), s.sample(t)[1])  # the inputs-only path agrees


@pytest.mark.parametrize("name", [n for n in BACKENDS if caps(n).interpolant == "zoh"])
def test_the_zoh_interpolant_is_the_exact_state_between_the_nodes(name, g7, solutions):
    # Between nodes the plant of the statement (Eqs 8-9) runs with the held input. Integrated
    # independently (its CasADi right-hand side, an RK45 at rtol 1e-12, atol 1e-14) from a
    # node to points inside the step, it must match sample() to ~1e-10 of each state's peak
    # (the integrator's tolerance plus the solution's own ~1e-11 defect per step).
    s = solutions[name]
    sym = g7.symbols
    F = {ph: ca.Function("f", [sym.x, sym.u, sym.p], [g7.dynamics(ph)])
         for ph in ("impact", "free")}
    scale = np.abs(s.states).max(axis=1)
    for k in (1, len(s.time) // 2, len(s.time) - 3):
        t0, t1 = s.time[k], s.time[k + 1]
        u = float(s.inputs[0, k])
        ph = "impact" if t0 < g7.impact_duration - 1e-12 else "free"
        ts = t0 + np.array([0.13, 0.5, 0.91]) * (t1 - t0)
        def rhs(_, x, f=F[ph], u=u):
            return np.asarray(f(x, u, g7.p), float).ravel()

        ref = solve_ivp(rhs, (t0, ts[-1]), s.states[:, k], t_eval=ts, rtol=1e-12, atol=1e-14,
                        method="RK45").y
        X, U = s.sample(ts)
        assert np.all(U == u)
        assert np.max(np.abs(X - ref) / scale[:, None]) < 1e-9


def test_a_saved_solution_keeps_its_interpolant(solutions, tmp_path):
    for name, s in solutions.items():
        back = CycleSolution.load(s.save(tmp_path / name))
        t = np.linspace(0.0, s.impact_time, 41)
        assert (back.interpolant is None) == (s.interpolant is None)
        assert np.array_equal(back.sample(t)[0], s.sample(t)[0])
        assert dict(back.extras).keys() == dict(s.extras).keys()


def test_register_backend_checks_the_declaration(registry):
    class NoCaps(LQGBackend):
        name = "nocaps"
        capabilities = None

    with pytest.raises(TypeError, match="Capabilities"):
        base.register_backend(NoCaps)

    class WrongOption(LQGBackend):
        name = "wrongopt"
        capabilities = Capabilities(noise=NoiseHandling.IGNORABLE,
                                    ignore_noise_option="ignore_noise")

    with pytest.raises(TypeError, match="ignore_noise"):  # LQGOptions has no such field
        base.register_backend(WrongOption)
    with pytest.raises(TypeError, match="constraints"):
        Capabilities(constraints=frozenset({"sometimes"}))
    with pytest.raises(TypeError, match="ignore_noise_option"):
        Capabilities(noise=NoiseHandling.IGNORABLE)


def test_the_default_backend_is_registered_and_controls(g7):
    assert DEFAULT_BACKEND in BACKENDS and caps(DEFAULT_BACKEND).controller
    assert ocbounce.solve(g7).backend == DEFAULT_BACKEND


# ---------------------------------------------------------------- the tables and the CLI

MARK = re.compile(r"(<!-- capabilities:.*?-->\n)(.*?)(\n<!-- end of capabilities -->)", re.S)
TABLE_DOCS = ("README.md", "docs/backends.md")


def builtin_table() -> str:
    """The capability table of the built-in backends, in their order of preference (each
    loaded on first use)."""
    return capability_table(list(base.BUILTIN_BACKENDS))


def write_tables() -> None:
    """Regenerate the capability tables of :data:`TABLE_DOCS` from the declarations
    (``python tests/test_capabilities.py``)."""
    for doc in TABLE_DOCS:
        path = ROOT / doc
        text, n = MARK.subn(lambda m: m.group(1) + builtin_table() + m.group(3),
                            path.read_text())
        assert n == 1, doc
        path.write_text(text)


@pytest.mark.parametrize("doc", TABLE_DOCS)
def test_the_capability_tables_match_the_declarations(doc):
    found = MARK.findall((ROOT / doc).read_text())
    assert len(found) == 1, f"{doc}: one generated capability table expected"
    want = builtin_table()
    assert found[0][1] == want, (f"{doc}: the capability table disagrees with the "
                                 "declarations; regenerate it with "
                                 f"`python tests/test_capabilities.py`, or replace it with:\n"
                                 f"{want}")


def test_a_table_row_that_disagrees_with_a_declaration_is_caught():
    # the premise of the test above: a changed declaration changes its row
    table = builtin_table()
    row = next(r for r in table.splitlines() if r.startswith(f"| `{DEFAULT_BACKEND}` |"))
    cls = type(ocbounce.get_backend(DEFAULT_BACKEND))
    saved = cls.capabilities
    try:
        cls.capabilities = dataclasses.replace(saved, controller=not saved.controller)
        assert row not in builtin_table()
    finally:
        cls.capabilities = saved


def test_cli_backends_prints_capabilities_and_options():
    r = CliRunner().invoke(main, ["backends"])
    assert r.exit_code == 0, r.output
    for name in BACKENDS:
        assert re.search(rf"^{name}\s", r.output, re.M)
        be = ocbounce.get_backend(name)
        summary = be.capabilities.summary()
        assert "; ".join(f"{k}: {v}" for k, v in summary.items()) in r.output
        for opt, typ, default, doc in option_table(be):
            assert f"    {opt} ({typ}, default {default})" in r.output
            assert doc, f"{name}: option {opt} has no documentation"


def test_no_module_outside_the_backends_names_a_backend():
    # remaining occurrences in lines this change does not own, each to be removed there:
    # (file, line text) -> why it is still here
    allowed = {
        ("outputs.py", '_DEPENDENCIES = ("numpy", "scipy", "pandas", "casadi", "osqp", "numba", '
                       '"joblib",'): "the osqp package, a dependency, not the backend",
        ("cli.py", '@click.option("--backend", "-b", default="lqg", show_default=True,'):
            "solve command's default (should read DEFAULT_BACKEND)",
        ("cli.py", '@click.option("--controller", default="lqg", show_default=True,'):
            "simulate command's default (should read DEFAULT_BACKEND)",
        ("reproduce.py", '# as solve(steady, "lqg", refine=False) gives them), time-normalized'):
            "a comment",
    }
    names = "|".join(map(re.escape, BACKENDS))
    pat = re.compile(rf"""["']({names})["']""")
    found = []
    for path in sorted((ROOT / "ocbounce").rglob("*.py")):
        if "backends" in path.relative_to(ROOT / "ocbounce").parts:
            continue
        for line in path.read_text().splitlines():
            if pat.search(line) and (path.name, line.strip()) not in allowed:
                found.append(f"{path.name}: {line.strip()}")
    assert not found, "\n".join(found)


# ---------------------------------------------------------------- a backend of its own

class ApproximateQP(OSQPBackend):
    """osqp, declared not grid-exact: compare must judge it at the grid-vs-continuous
    tolerances (no same-horizon check at solver precision)."""

    name = "approx_qp"
    capabilities = dataclasses.replace(OSQPBackend.capabilities, grid_exact=False)


class UnfixableLQG(LQGBackend):
    """lqg, declared unable to impose an impact time."""

    name = "unfixable"
    capabilities = dataclasses.replace(LQGBackend.capabilities, fixed_impact_time=None)


class DeterministicLQG(LQGBackend):
    """lqg, declared to refuse noise (no option to ignore it): simulate must plan with it on
    the deterministic statement; the plant keeps the noise."""

    name = "det_lqg"
    capabilities = dataclasses.replace(LQGBackend.capabilities, noise=NoiseHandling.REFUSED)


def test_compare_holds_a_backend_to_its_declared_accuracy(registry, g7):
    base.register_backend(ApproximateQP)
    comp = compare(g7, ["lqg", "osqp", "approx_qp"])
    rows = comp.pairs.set_index("pair")
    assert rows.loc["lqg vs osqp", "same_horizon_rel"] <= 1e-6  # grid-exact pair
    for pair in ("lqg vs approx_qp", "osqp vs approx_qp"):
        assert np.isnan(rows.loc[pair, "same_horizon_rel"])  # not held to solver precision
        assert "same horizon" not in rows.loc[pair, "tolerance"]
    assert comp.ok, comp.reason
    sa, sb = comp.solutions["lqg"], comp.solutions["approx_qp"]
    assert default_tolerance(sa, sb).same_horizon is None
    assert default_tolerance(sa, sb, (caps("lqg"), caps("osqp"))).same_horizon == 1e-6


def test_compare_re_solves_only_through_a_declared_option(g7):
    # unfixable (refined T*) against osqp (grid-only T*): the refined one would be re-solved
    # at osqp's T*, but it declares no option for that, so the same-horizon check cannot pass
    comp = compare(g7, [UnfixableLQG(), "osqp"])
    row = comp.pairs.iloc[0]
    assert "no re-solve" in row.compared_at and "cannot impose an impact time" in \
        row.compared_at
    assert comp.verdict == "disagree" and "same_horizon" in row.failed


def test_a_refusing_backend_is_listed_by_compare_and_plans_deterministically(registry):
    base.register_backend(DeterministicLQG)
    noisy = R.build("g7")
    comp = compare(noisy, ["lqg", "det_lqg"], deterministic=False)
    assert "capability noise='refused'" in comp.refusals["det_lqg"]
    assert "backends that model it: lqg" in comp.refusals["det_lqg"]
    # simulate: the controller plans the deterministic cycle, exactly as lqg without noise
    a = ocbounce.simulate(gravity="g7", impacts=4, seed=3, controller="det_lqg",
                          record_series=False)
    b = ocbounce.simulate(gravity="g7", impacts=4, seed=3, controller="lqg",
                          controller_options={"signal_noise": False}, record_series=False)
    c = ocbounce.simulate(gravity="g7", impacts=4, seed=3, controller="lqg",
                          record_series=False)
    assert a.status == "completed"
    assert a.impacts.equals(b.impacts)  # the same plans, the same noisy plant
    assert not a.impacts.equals(c.impacts)  # premise: modelling the noise changes the plans


def test_backend_and_result_reprs_are_short(solutions, g7):
    for name, s in solutions.items():
        assert 1 <= len(repr(s).splitlines()) <= 3 and name in repr(s)
        be = ocbounce.get_backend(name)
        assert len(repr(be).splitlines()) == 1 and name in repr(be)
    comp = compare(g7, ["lqg", "osqp"])
    assert len(repr(comp).splitlines()) <= 3 and "agree" in repr(comp)
    assert isinstance(ocbounce.get_backend(DEFAULT_BACKEND), Backend)


if __name__ == "__main__":
    write_tables()
