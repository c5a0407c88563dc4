"""`ocbounce.compare`: the verdict, tolerances from each solution's discretization, wrong
backends, bad input, random cycles, the report and the CLI."""

import importlib.util
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.backends.lqg import LQGBackend
from ocbounce.cli import main
from ocbounce.errors import BackendNotFound, ProblemError
from ocbounce.results.solution import CycleSolution, Status
from ocbounce.studies.comparison import (
    Tolerance,
    Verdict,
    compare,
    cost_claims,
    discretization,
    write_report,
)

_RANDOM_CYCLES = Path(__file__).resolve().parents[1] / "benchmarks" / "random_cycles.py"


def _random_cycles_module():
    name = "ocbounce_benchmarks_random_cycles"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, _RANDOM_CYCLES)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


class PerturbedLQG(LQGBackend):
    """A wrong backend: the lqg answer with the impact time, cost and trajectory perturbed.

    With ``self_check=False`` it skips the residual check every backend's solutions pass
    through (as a backend that lies about its answer would), so that compare must catch it."""

    name = "perturbed"

    def __init__(self, dT=0.0, cost=0.0, dr=0.0, self_check=False):
        self.dT, self.dcost, self.dr, self.self_check = dT, cost, dr, self_check

    def certify(self, problem, sol, options):
        if self.self_check:
            return super().certify(problem, sol, options)
        return replace(sol, problem=problem)

    def _solve(self, problem, o, warm_start):
        s = super()._solve(problem, o, warm_start)
        states = s.states.copy()
        states[0] += self.dr * np.sin(np.pi * s.time / s.time[-1])
        return replace(s, impact_time=s.impact_time + self.dT, cost=s.cost * (1 + self.dcost),
                       states=states, backend=self.name)


class Counting(LQGBackend):
    """lqg, counting its solves (to show that bad input is refused before any solve)."""

    name = "counting"
    solves = 0

    def _solve(self, problem, o, warm_start):
        type(self).solves += 1
        return super()._solve(problem, o, warm_start)


class Failing(LQGBackend):
    """A backend that runs and reports the iteration limit."""

    name = "failing"

    def _solve(self, problem, o, warm_start):
        return CycleSolution.failure(self.name, problem, Status.MAX_ITER, "iteration limit")


class Neighbour(LQGBackend):
    """A wrong grid-only backend: the exact solution at the grid horizon next to the best one,
    on the side of the refined T* (so that T* is still within one grid step of lqg's)."""

    name = "neighbour"

    def _solve(self, problem, o, warm_start):
        best = super()._solve(problem, o, warm_start)
        Tg = best.grid_impact_time
        Tn = Tg + o.dt * (1 if best.impact_time > Tg else -1)
        s = super()._solve(problem, replace(o, impact_time=Tn, refine=False), None)
        return replace(s, backend=self.name, grid_only=True, landscape=None)


EXACT = {"cost_discretization": "exact"}


@pytest.fixture(scope="module")
def g4():
    return R.build("g4")


@pytest.fixture(scope="module")
def g4_comparison(g4):
    return ocbounce.compare(g4)


def test_all_backends_agree_and_the_report_is_complete(g4_comparison, tmp_path):
    comp = g4_comparison
    assert comp.verdict == "agree" and comp.verdict is Verdict.AGREE and comp.ok, comp.pairs
    # every registered backend that accepts the statement ran (however many there are)
    assert set(comp.solutions) | set(comp.refusals) == set(ocbounce.registered_backends())
    assert set(comp.solutions) >= {"lqg", "collocation", "osqp"}
    assert comp.problem["signal_noise"] == 0.0  # deterministic by default
    pairs = comp.pairs.set_index("pair")
    assert pairs.loc["lqg vs osqp", "same_horizon_rel"] < 1e-6
    assert pairs.loc["lqg vs osqp", "cost_check"] == "bounds"
    assert abs(pairs.loc["lqg vs collocation", "dT_s"]) < 1e-4
    md = comp.to_markdown()
    n = len(comp.solutions)
    assert "Verdict: **agree**" in md and f"all {n * (n - 1) // 2} pairs agree" in md
    assert "lqg vs collocation" in md
    assert "<table" in comp.to_html() and "Verdict: <b>agree</b>" in comp.to_html()
    paths = write_report(comp, tmp_path)
    assert all(p.is_file() for p in paths)
    js = json.loads(paths[2].read_text())
    assert js["ok"] is True and js["verdict"] == "agree" and "agree" in js["reason"]


def test_the_verdict_is_one_of_three_plain_strings():
    assert {v.value for v in Verdict} == {"agree", "disagree", "inconclusive"}
    assert all(isinstance(v, str) and str(v) == v.value for v in Verdict)


def test_an_empty_list_of_backends_is_refused_by_name(g4):
    with pytest.raises(ProblemError) as e:
        compare(g4, [])
    assert e.value.parameter == "backends"


@pytest.mark.parametrize("backends, head", [
    (["lqg"], "only lqg succeeded"),
    ([LQGBackend], "only lqg succeeded"),
])
def test_nothing_to_compare_is_inconclusive(g4, backends, head):
    comp = compare(g4, backends)
    assert comp.verdict == "inconclusive" and not comp.ok
    assert comp.reason.startswith(head)
    d = comp.to_dict()
    assert d["verdict"] == "inconclusive" and d["ok"] is False and d["reason"] == comp.reason
    assert "inconclusive" in comp.to_markdown() and "inconclusive" in comp.to_html()


def test_a_backend_named_twice_is_refused_before_any_solve(g4):
    Counting.solves = 0
    for backends in (["lqg", "lqg"], [Counting(), "lqg", Counting]):
        with pytest.raises(ProblemError) as e:
            compare(g4, backends)
        assert e.value.parameter == "backends" and "more than once" in str(e.value)
    assert Counting.solves == 0


def test_an_unknown_backend_is_named_before_any_solve(g4):
    Counting.solves = 0
    with pytest.raises(BackendNotFound, match="'nope'"):
        compare(g4, [Counting(), "lqg", "nope"])
    assert Counting.solves == 0


@pytest.mark.parametrize("kw, parameter", [
    (dict(backends="lqg"), "backends"),
    (dict(backends=["lqg", 3]), "backends"),
    (dict(backends={"lqg": 1}), "backends"),
    (dict(tolerance=1e-3), "tolerance"),
    (dict(tolerance={("counting", "nope"): Tolerance(1, 1, (1, 1, 1), 1)}), "tolerance"),
    (dict(tolerance={("counting", "lqg"): 1e-3}), "tolerance[('counting', 'lqg')]"),
    (dict(options=["lqg"]), "options"),
    (dict(options={"lqq": {}}), "options"),
    (dict(options={"lqg": 3}), "options['lqg']"),
    (dict(options={"lqg": {"nope": 1}}), "options['lqg']"),
    (dict(options={"lqg": {"dt": -1.0}}), "options['lqg']['dt']"),
    (dict(deterministic="yes"), "deterministic"),
    (dict(problem="g4"), "problem"),
])
def test_bad_input_names_the_parameter_before_any_solve(g4, kw, parameter):
    Counting.solves = 0
    args = {"problem": g4, "backends": [Counting(), "lqg"], **kw}
    with pytest.raises(ProblemError) as e:
        compare(args.pop("problem"), args.pop("backends"), **args)
    assert e.value.parameter == parameter, str(e.value)
    assert Counting.solves == 0


@pytest.mark.parametrize("kw, parameter", [
    (dict(cost=-1.0), "tolerance.cost"), (dict(cost=True), "tolerance.cost"),
    (dict(impact_time=float("nan")), "tolerance.impact_time"),
    (dict(states=(1e-3, 1e-3)), "tolerance.states"), (dict(states="abc"), "tolerance.states"),
    (dict(inputs="0.1"), "tolerance.inputs"), (dict(same_horizon=-1e-6),
                                               "tolerance.same_horizon"),
])
def test_a_bad_tolerance_names_its_field(kw, parameter):
    args = {"impact_time": 1e-4, "cost": 1e-3, "states": (1e-3,) * 3, "inputs": 1e-2, **kw}
    with pytest.raises(ProblemError) as e:
        Tolerance(**args)
    assert e.value.parameter == parameter


@pytest.mark.parametrize("kw, failed", [(dict(dT=0.003), "T"), (dict(cost=0.02), "cost"),
                                        (dict(dr=0.002), "states|same_horizon")])
def test_a_wrong_backend_is_flagged(g4, kw, failed):
    comp = compare(g4, ["lqg", PerturbedLQG(**kw), "collocation"],
                   options={"perturbed": EXACT})
    assert comp.verdict == "disagree" and not comp.ok
    bad = comp.pairs[comp.pairs.pair.str.contains("perturbed")]
    assert (~bad.ok).all() and bad.failed.str.contains(failed).all()
    good = comp.pairs[~comp.pairs.pair.str.contains("perturbed")]
    assert good.ok.all()
    assert "perturbed" in comp.reason and "disagree on" in comp.reason


@pytest.mark.parametrize("kw, what", [(dict(dT=0.003), "target error"),
                                      (dict(dr=0.002), "dynamics residual")])
def test_a_wrong_answer_fails_its_own_check(g4, kw, what):
    # a T* moved off its target, or states off the plant, fail the solution's own residuals:
    # the backend cannot report them as a success
    s = PerturbedLQG(**kw, self_check=True).solve(g4, **EXACT)
    assert s.status.name == "CHECK_FAILED" and not s.success and what in s.message


def test_a_failure_is_never_agreement(g4):
    comp = compare(g4, ["lqg", "osqp", Failing()])
    assert comp.pairs.ok.all() and len(comp.pairs) == 1  # lqg and osqp agree ...
    assert comp.verdict == "inconclusive"  # ... but failing ran, failed, and was not compared
    assert not comp.ok
    assert comp.reason.startswith("lqg and osqp succeeded and the pair agrees, but failing "
                                  "failed and could not be compared")
    assert "failing failed: max_iter" in comp.reason
    comp = compare(g4, ["lqg", Failing()])
    assert comp.verdict == "inconclusive"
    assert comp.reason == "only lqg succeeded, nothing to compare it with; failing failed: " \
                          "max_iter: iteration limit"


def test_all_but_one_refusing_is_inconclusive(g4):
    from ocbounce.statement.problem import CostTerm

    s = g4.symbols
    q = g4.with_cost_term(CostTerm("effort4", "running", s.u[0] ** 4, 1e-2))
    comp = compare(q, ["lqg", "osqp", "collocation"])
    assert set(comp.refusals) == {"lqg", "osqp"}
    assert "effort4" in comp.refusals["lqg"]
    assert list(comp.solutions) == ["collocation"]
    assert comp.verdict == "inconclusive" and not comp.ok
    assert comp.reason.startswith("only collocation succeeded") and "lqg refused: " in comp.reason
    assert "lqg refused" in comp.to_markdown() and "lqg refused" in comp.to_dict()["reason"]


def test_an_optimal_answer_at_a_non_global_impact_time_is_a_disagreement(g4):
    # collocation held to the first third of the admissible range: an OPTIMAL solve of that
    # NLP, whose T* is far below the global one (the situation of a local minimum in T)
    lo, hi = g4.admissible_impact_times()
    comp = compare(g4, ["lqg", "collocation"],
                   options={"collocation": {"impact_time_bounds": (lo, lo + (hi - lo) / 3)}})
    assert comp.solutions["collocation"].status is Status.OPTIMAL
    assert comp.verdict == "disagree"
    assert set(comp.pairs.failed[0].split(",")) >= {"T", "cost"}


# Sub-grid refinement. At g = 15 m/s^2, apex 0.4 m, restitution 0.59, lqg's refined T* lies
# half-way between two grid horizons, where Q(T) at the grid horizons exceeds the refined cost
# by ~Q'' dt^2 / 8: 5.6e-4 of the cost (measured), beyond a plain relative tolerance of 5e-4.
MID_GRID = dict(gravity=15.0, target_apex=0.4, restitution=0.59, default_drop=0.3)


def test_a_refined_and_a_grid_only_backend_are_judged_by_their_cost_bounds():
    p = R.build(**MID_GRID)
    comp = compare(p, ["lqg", "osqp"])
    row = comp.pairs.iloc[0]
    assert abs(row.dcost_rel) > 5e-4  # premise: the costs differ by more than 5e-4 ...
    assert comp.verdict == "agree", row  # ... and both are right:
    lqg, osqp = comp.solutions["lqg"], comp.solutions["osqp"]
    lq = cost_claims(lqg)
    assert discretization(lqg).refined and not discretization(osqp).refined
    # the grid-only cost lies between lqg's refined cost and lqg's best cost on the grid,
    # each to solver precision 1e-6
    assert lqg.cost * (1 - 1e-6) <= osqp.cost <= lq.grid[1] * (1 + 1e-6)
    assert row.cost_check == "bounds" and row.cost_gap_rel <= 1e-6
    assert abs(row.dT_s) <= 0.002 and row.same_horizon_rel <= 1e-6


def test_a_grid_only_answer_off_the_best_grid_horizon_is_flagged():
    # at a low gravity Q(T) is flat: the neighbouring grid horizon costs only ~2e-5 more,
    # which a relative tolerance of 5e-4 would accept; the bounds do not.
    p = R.build(0.7, target_apex=1.2, restitution=0.3, default_drop=0.9)
    comp = compare(p, ["lqg", Neighbour()], options={"neighbour": EXACT})
    row = comp.pairs.iloc[0]
    assert abs(row.dT_s) < 0.002 and abs(row.dcost_rel) < 5e-4  # premise
    assert row.same_horizon_rel <= 1e-6  # the neighbour's horizon is solved exactly ...
    assert comp.verdict == "disagree" and row.failed == "cost"  # ... but it is not the best
    assert row.cost_gap_rel > 1e-6


def test_user_tolerance_is_applied(g4):
    strict = Tolerance(impact_time=1e-9, cost=1e-9, states=(1e-9,) * 3, inputs=1e-9)
    comp = compare(g4, ["lqg", "collocation"], tolerance=strict)
    assert comp.verdict == "disagree"


def test_the_figure_keeps_every_curve_visible_and_has_units(g4_comparison, tmp_path):
    fig = g4_comparison.plot(tmp_path / "f.png")
    ax = fig.axes
    assert [a.get_ylabel() for a in ax[:4]] == ["r (m)", "r_dot (m/s)", "f (N)",
                                               "u, neural command of Eq 9 (N)"]
    assert all(a.get_xlabel() == "time since impact (s)" for a in ax[:4])
    assert "dimensionless" in ax[4].get_ylabel() and ax[4].get_xlabel() == "impact time T (s)"
    assert "dimensionless" in ax[5].get_xlabel()
    assert {t.get_text() for t in ax[5].get_yticklabels()} == set(
        g4_comparison.solutions["lqg"].cost_terms)
    q = {ln.get_label(): ln for ln in ax[4].get_lines()}
    # lqg's scan as a line; osqp's branch and bound evaluated one horizon: no one-point
    # "curve" (an empty legend entry), its T* marker shows it
    assert "Q(T), osqp" not in q and len(g4_comparison.solutions["osqp"].landscape[0]) == 1
    assert any(k.startswith("osqp: T* = ") for k in q)
    assert q["Q(T), lqg"].get_linestyle() == "-" and q["Q(T), lqg"].get_marker() == "None"
    styles = {(ln.get_linestyle(), ln.get_marker()) for ln in ax[0].get_lines()}
    assert len(styles) == len(g4_comparison.succeeded)
    assert (tmp_path / "f.png").stat().st_size > 0
    cols = g4_comparison.table.columns
    assert "cost" in cols and "impact_time_s" in cols


@pytest.mark.slow
def test_cli_compare(tmp_path):
    r = CliRunner().invoke(main, ["compare", "--gravity", "g7", "--backends", "lqg,osqp",
                                  "--out", str(tmp_path), "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["g7"]["ok"] and out["g7"]["verdict"] == "agree"
    assert out["g7"]["pairs"][0]["pair"] == "lqg vs osqp"
    for f in ("report.md", "report.html", "report.png"):
        assert (tmp_path / f).is_file()
    r = CliRunner().invoke(main, ["compare", "--help"])
    assert r.exit_code == 0 and "--backends" in r.output


def test_cli_compare_of_one_backend_is_not_success():
    r = CliRunner().invoke(main, ["compare", "-g", "g7", "-b", "lqg", "--json"])
    # the exit code's value belongs to ocbounce.exitcodes; that it is not 0 belongs here
    assert r.exit_code != 0
    assert json.loads(r.stdout)["g7"]["verdict"] == "inconclusive"


def test_cli_compare_exits_nonzero_on_disagreement():
    from ocbounce.backends import base

    class Shifted(PerturbedLQG):
        name = "shifted"

        def __init__(self):
            super().__init__(dT=0.003)

    base.register_backend(Shifted)
    try:
        r = CliRunner().invoke(main, ["compare", "-g", "g7", "-b", "lqg,shifted"])
        assert r.exit_code != 0 and "DISAGREE" in r.output.upper()
    finally:
        base._REGISTRY.pop("shifted")


@pytest.mark.parametrize("backend", ["lqg", "collocation", "osqp"])
def test_a_common_scaling_of_the_weights_scales_the_cost_and_keeps_the_impact_time(backend):
    # Eq 7 is linear in its four weights (and the signal-dependent noise term of the
    # recursion scales with them), so multiplying all four by lam multiplies Q(T) by lam and
    # leaves T* and the trajectory unchanged: an exact property, checked to each backend's own
    # solver tolerance (lqg: refine_tol 1e-7 s; collocation: IPOPT tol 1e-10 on a
    # well-scaled NLP; osqp: eps 1e-10 and the same horizon search).
    lam = 3.7
    # the deterministic backends solve the noiseless statement; lqg keeps c = 1.3
    noise = {} if backend == "lqg" else {"signal_noise": 0.0}
    base = R.build("g7", **noise)
    scaled = R.build("g7", w_rest_coefficient=0.012 * lam, w_energy=2e-5 * lam,
                     w_position=lam, w_velocity=lam, **noise)
    a = ocbounce.solve(base, backend)
    b = ocbounce.solve(scaled, backend)
    assert a.success and b.success
    assert b.impact_time == pytest.approx(a.impact_time, abs=1e-6)
    assert b.cost == pytest.approx(lam * a.cost, rel=1e-5)
    t = np.linspace(0.0, a.impact_time, 50)
    (xa, _), (xb, _) = a.sample(t), b.sample(t)
    assert np.max(np.abs(xa - xb)) < 1e-5  # m, m/s, N


# Random valid cycles (benchmarks/random_cycles.py: gravity 0.7-15 m/s^2, restitution
# 0.3-0.9, apex 0.4-1.2 m, Table 2 +-30 %, seed 2010). What the mathematics guarantees, for
# every cycle: two OPTIMAL backends agree within the tolerances of ocbounce.studies.comparison, so a
# disagreement must come with a non-OPTIMAL status; and an OPTIMAL answer more than one grid
# step or 0.1 % in cost from the best of all backends is never called agreement.

def _check_outcome(o) -> None:
    assert o.verdict in ("agree", "disagree", "inconclusive")
    assert not o.unexplained(), f"{o.cycle.label()}: {o.reason}"
    if o.not_global or o.failures:
        assert o.verdict != "agree", f"{o.cycle.label()}: {o.not_global} {o.failures}"


@pytest.mark.parametrize("index", range(6))
def test_random_cycles_agree(index):
    rc = _random_cycles_module()
    o = rc.run_cycle(rc.random_cycles(6)[index])
    _check_outcome(o)
    assert o.verdict != "inconclusive", o.reason  # every backend accepts a valid cycle


@pytest.mark.slow
@pytest.mark.parametrize("part", range(4))
def test_random_cycles_agree_120(part):
    # the 120 cycles in four parts of 30 (parts run on separate workers under pytest -n)
    rc = _random_cycles_module()
    outcomes = [rc.run_cycle(c) for c in rc.random_cycles(120)[30 * part:30 * (part + 1)]]
    report = "\n".join(rc.summary(outcomes))
    print(report)
    for o in outcomes:
        _check_outcome(o)
    assert not any(o.verdict == "inconclusive" for o in outcomes), report
