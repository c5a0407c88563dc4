"""Bad-input property test over the public API (strategies and the rule: tests/fuzz_inputs.py).

Every generated call — invalid and extreme values (NaN, +-inf, 0, negative, 1e300, 1e-300,
bools, NumPy bools, strings, None, lists, unknown keywords) given to build, CycleProblem and
its helpers, ocbounce.statement.ball, solve with every backend and its options, simulate, compare,
sweep specs and the command line — must raise a library error naming the input, return a
failed status that says why, or return a success whose numbers are all finite, within a
per-call deadline. The examples are derandomized, so every run tries the same inputs and the
counts printed are reproducible.

* ``test_bad_inputs_fast``: the physics, formulation and problem layers, 300 examples (~1-2 s),
  in the default run.
* ``test_bad_inputs_whole_api``: every family, 2,000 examples (about 2-5 min); marked
  ``slow`` and run only when asked for: ``python -m pytest tests/test_fuzz.py -m slow -s``.
  It fails while the cases of ``KNOWN_LEAKS`` (and their kind) are unfixed.
* ``test_known_leak``: one call per known leak in the solver, simulation, comparison and sweep
  layers, each ``xfail(strict=True)``: a fixed leak turns into XPASS, which fails the run —
  then delete its entry here.

``python benchmarks/fuzz_report.py`` prints the same table of counts.
"""

from __future__ import annotations

import math
import os

import fuzz_inputs as F
import pytest

import ocbounce

FAST_EXAMPLES = 300
SLOW_EXAMPLES = 2000


def _wanted_slow(config: pytest.Config) -> bool:
    return "slow" in (config.getoption("markexpr") or "") or \
        os.environ.get("OCBOUNCE_SLOW") == "1"


def _check(c: F.Collector, expected: int) -> None:
    print("\n" + c.report())
    assert len(c.outcomes) >= expected * 0.95, f"only {len(c.outcomes)} examples ran"
    assert not c.faults, f"{len(c.faults)} faulty outcomes:\n{c.report()}"


@pytest.mark.slow
def test_bad_inputs_fast():
    c = F.run_fuzz(FAST_EXAMPLES, F.FAST_FAMILIES)
    # the premise: the strategies reach every outcome the rule allows, so it can fail
    kinds = c.counts()
    assert kinds["clear_error"] > 0.3 * FAST_EXAMPLES and kinds["finite_success"] > 10
    _check(c, FAST_EXAMPLES)


@pytest.mark.slow
def test_bad_inputs_whole_api(request):
    if not _wanted_slow(request.config):
        pytest.skip("slow: run with -m slow (or OCBOUNCE_SLOW=1)")
    F.warm_up()
    c = F.run_fuzz(SLOW_EXAMPLES)
    assert {o.target.split()[0] for o in c.outcomes} >= {
        "build", "solve", "simulate", "compare", "cli", "SweepSpec", "ball.apex"}
    _check(c, SLOW_EXAMPLES)


@pytest.mark.slow
def test_the_rule_counts_what_it_must():
    """The classifier itself: each kind of outcome is recognised (the test can fail)."""
    def case(call, judge=F.judge_value, names=("x",), unknown=False):
        return F.run_case(F.Case("t", names, call, judge, "", unknown), 2.0).kind

    def raise_(e):
        raise e

    assert case(lambda: raise_(ocbounce.ProblemError("x", 1, "bad"))) == "clear_error"
    assert case(lambda: raise_(ocbounce.ProblemError("y", 1, "bad"))) == "wrong_name"
    assert case(lambda: raise_(ocbounce.ProblemError("y", 1, "x is bad"))) == "indirect_blame"
    assert case(lambda: raise_(ValueError("x"))) == "leak"
    assert case(lambda: raise_(TypeError("x"))) == "leak"
    assert case(lambda: raise_(TypeError("unknown x")), unknown=True) == "clear_error"
    assert case(lambda: (1.0, math.nan)) == "nan_success"
    assert case(lambda: {"a": [1.0, 2.0]}) == "finite_success"
    assert case(lambda: __import__("time").sleep(5)) == "hang"
    # a call that never lets Python handle the alarm (as compiled solver code may) is killed
    def stuck():
        import signal
        import time

        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGALRM})
        time.sleep(30)

    out = F.run_case_isolated(F.Case("t", ("x",), stuck, F.judge_value, ""), 0.5, grace=0.5)
    assert out.kind == "hang" and out.seconds < 10
    sol = ocbounce.solve(F.base_problem(), "lqg")
    assert case(lambda: sol, F.judge_solution) == "finite_success"
    bad = sol.__class__(**{**sol.__dict__, "cost": math.nan})
    assert case(lambda: bad, F.judge_solution) == "nan_success"


def _problem():
    return F.base_problem()


def _spec(**changes):
    from ocbounce.studies.sweep import SweepSpec

    return SweepSpec(**{**F.SPEC_ARGS, **changes})


def _trial_with_an_infinite_impact() -> object:
    import tempfile

    import pandas as pd

    tr = ocbounce.simulate("ronsse2010", gravity="g7", impacts=4, seed=0, progress=False)
    with tempfile.TemporaryDirectory() as t:
        d = tr.save(f"{t}/trial")
        df = pd.read_csv(d / "impacts.csv")
        df.loc[1, "apex"] = float("inf")
        df.to_csv(d / "impacts.csv", index=False)
        return ocbounce.Trial.load(d, verify=False)


#: (label, call, names the error must mention) of leaks once found in the solver, comparison
#: and sweep layers: the fixed ones must stay fixed; those of the simulation loop are open.
KNOWN_LEAKS = [
    ("SweepSpec(parameters='n_vel') AttributeError",
     lambda: F.spec_runs(lambda: _spec(parameters="n_vel")), ("parameters",)),
    ("simulate(controller=0.05) TypeError not naming controller",
     lambda: ocbounce.simulate("ronsse2010", gravity="g7", impacts=3, controller=0.05),
     ("controller",)),
    ("simulate(perturbations=-1.0) TypeError",
     lambda: ocbounce.simulate("ronsse2010", gravity="g7", impacts=3, perturbations=-1.0),
     ("perturbations",)),
    ("solve osqp settings={'no_such_key': 1} ValueError",
     lambda: ocbounce.solve(_problem(), "osqp", settings={"no_such_key": 1}),
     ("no_such_key", "settings")),
    ("solve osqp settings=5 TypeError",
     lambda: ocbounce.solve(_problem(), "osqp", settings=5), ("settings",)),
    ("solve collocation tol='grid' casadi RuntimeError",
     lambda: ocbounce.solve(_problem(), "collocation", tol="grid"), ("tol",)),
    ("solve collocation impact_time_bounds=100 TypeError",
     lambda: ocbounce.solve(_problem(), "collocation", impact_time_bounds=100),
     ("impact_time_bounds",)),
    ("solve collocation ipopt_options='radau' ValueError",
     lambda: ocbounce.solve(_problem(), "collocation", ipopt_options="radau"),
     ("ipopt_options",)),
    ("compare(backends=nan) TypeError",
     lambda: ocbounce.compare(_problem(), float("nan")), ("backends",)),
    ("SweepSpec(seed=nan) TypeError",
     lambda: F.spec_runs(lambda: _spec(seed=float("nan"))), ("seed",)),
    ("SweepSpec(gravities=0.3) TypeError",
     lambda: F.spec_runs(lambda: _spec(gravities=0.3)), ("gravities",)),
    ("compare(options=5) AttributeError",
     lambda: ocbounce.compare(_problem(), options=5), ("options",)),
    ("solve osqp dt=1e-300 ValueError (no horizon cap)",
     lambda: ocbounce.solve(_problem(), "osqp", dt=1e-300), ("dt",)),
    ("solve collocation max_iter='exact' casadi RuntimeError",
     lambda: ocbounce.solve(_problem(), "collocation", max_iter="exact"), ("max_iter",)),
    ("solve osqp dt=5e-324 OverflowError (no finite step count)",
     lambda: ocbounce.solve(_problem(), "osqp", dt=5e-324), ("dt",)),
    ("CycleSolution.load(path=1.5) TypeError",
     lambda: ocbounce.CycleSolution.load(1.5), ("path",)),
    ("Trial.load(verify=None) not naming verify",
     lambda: ocbounce.Trial.load(".", verify=None), ("verify",)),
    ("build(n_vell=0.1) blamed on overrides",
     lambda: F.R.build(n_vell=0.1), ("n_vell",)),
    ("build(w_energy=-5) blamed on the energy term's weight",
     lambda: F.R.build(w_energy=-5.0), ("w_energy",)),
    ("build(racket_position=352) blamed on target_apex",
     lambda: F.R.build(racket_position=352.0), ("racket_position",)),
    ("with_parameters(impact_duration=50) blamed on the ball state",
     lambda: _problem().with_parameters(impact_duration=50.0), ("impact_duration",)),
    ("Trial.load(verify=False) of an impact table holding inf loaded as completed",
     _trial_with_an_infinite_impact, ("impacts.csv", "apex")),
    ("simulate with every weight zero: lqg._Singular (ArithmeticError)",
     lambda: ocbounce.simulate("ronsse2010", gravity="g7", impacts=3, w_energy=0.0,
                               w_rest=0.0, w_position=0.0, w_velocity=0.0), ("w_energy",)),
]


_STILL_OPEN: tuple[str, ...] = ()  # leaks still open (none)


@pytest.mark.parametrize("label,call,names", [
    pytest.param(*k, id=k[0], marks=pytest.mark.xfail(strict=True, reason="open leak"))
    if k[0].startswith(_STILL_OPEN) else pytest.param(*k, id=k[0])
    for k in KNOWN_LEAKS])
def test_known_leak(label, call, names):
    judge = F.judge_solution if label.startswith("solve") else (
        F.judge_trial if label.startswith("simulate") else F.judge_value)
    if label.startswith("compare"):
        judge = F.judge_comparison
    out = F.run_case(F.Case("known", names, call, judge, label), 60.0)
    assert out.kind in F.GOOD, f"{out.kind}: {out.detail}"
