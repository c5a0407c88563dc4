"""Benchmark: ``ocbounce.solve`` on its default paths, the share of the solution's self-check,
side by side with the numpy reference.

Rows, for each gravity condition, timed interleaved in rounds (every row once per call, then
the next call):

* ``lqg solve``: ``ocbounce.solve(problem, "lqg")`` from a built problem (the paper's plant);
  ``lqg check``: :meth:`CycleSolution.check` of its solution alone (what ``solve`` spends in the
  self-check); ``numpy``: the numpy reference of ``benchmarks/bench_lqg.py``
  (:func:`bench_lqg.numpy_decision`: ZOH by ``scipy.linalg.expm``, the backward sweep, the
  quadratic forms of every horizon, Brent refinement and polish), BLAS on one thread;
* ``muscle solve`` / ``cascade solve``: the lqg solve of :mod:`formulations.muscle2005` and of
  a synthetic 4-state cascade of the same size (the same equations written as a bare plant on
  symbols of its own, as ``tests/test_plant_size.py`` builds its 2-state plant), from a built
  problem; ``... fresh``: build the problem and solve it (every call a new problem);
* ``osqp clearance``: the free-time search under "5 cm clearance until 0.1 s before impact"
  (``no_early_contact(sym, margin=0.05, end=0.1)``, the deterministic problem) and, in
  ``dual_values``, the time its Lagrangian bounds take (``LagrangianBounds.dual_values``);
  ``osqp search`` against ``lqg scan``: the unconstrained free-time search of osqp and the lqg
  scan without refinement (``refine=False``).

``--before DIR`` also times the package rows of another checkout ``DIR`` (a plain copy of an
earlier commit) in a child process, one child per round, interleaved with the rounds here; the
table then shows before, after and their ratio. The machine's load average is printed: on a
shared machine compare only columns of one run.

Run:  python benchmarks/bench_solve_check.py [--conditions g7,g1] [--rounds 5] [--before DIR]
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import casadi as ca

HERE = Path(__file__).resolve().parent


def cascade_problem(cond: str):
    """The synthetic 4-state cascade: the muscle's equations as a bare plant of its own
    symbols (one set for every build), the paper's task, cost and noise."""
    from formulations import muscle2005 as M
    from ocbounce.statement.problem import CycleProblem, paper_cost_terms

    paper = M.build(cond)
    sym = _cascade_symbols(tuple(paper.symbols.names))
    terms = paper_cost_terms(sym, energy_weight=sym["w_energy"] / sym["energy_weight_step"],
                             rest_weight=sym["w_rest"] / sym["rest_weight_step"])
    return CycleProblem(symbols=sym, parameters=dict(paper.parameters), cost_terms=terms,
                        noise=paper.noise, plant=_cascade_plant(), name=f"cascade {cond}")


def _cascade_rhs(s, phase):
    gamma = s["damping"] * (s["impact_damping_factor"] if phase == "impact" else 1.0)
    return ca.vertcat(s["r_dot"], (s["f"] - gamma * s["r_dot"]) / s["inertia"],
                      (s["a"] - s["f"]) / s["force_time_constant"],
                      (s.u[0] - s["a"]) / s["activation_time_constant"])


@functools.cache
def _cascade_symbols(names: tuple[str, ...]):
    from ocbounce.statement.problem import Symbols

    return Symbols(list(names), states=("r", "r_dot", "f", "a"))


@functools.cache
def _cascade_plant():
    from formulations import muscle2005 as M
    from ocbounce.statement.problem import Plant

    m = M.MUSCLE
    return Plant(_cascade_rhs, states=m.states, initial=m.initial, parameters=m.parameters,
                 name="4-state cascade")


def package_rows(conds: list[str]) -> dict[str, Callable[[], object]]:
    """Every timed call of the package, by row name ``"<cond> <row>"``."""
    import ocbounce
    from formulations import muscle2005 as M
    from formulations import ronsse2010 as R
    from ocbounce.numerics.qp.bounds import LagrangianBounds
    from ocbounce.statement.problem import no_early_contact

    rows: dict[str, Callable[[], object]] = {}
    dual_time = [0.0]
    original = LagrangianBounds.dual_values

    def timed_dual(self, *args):
        t0 = time.perf_counter()
        try:
            return original(self, *args)
        finally:
            dual_time[0] += time.perf_counter() - t0

    LagrangianBounds.dual_values = timed_dual
    for c in conds:
        paper, muscle, cascade = R.build(c), M.build(c), cascade_problem(c)
        det = R.build(c, signal_noise=0.0)
        clear = det.with_constraint(no_early_contact(det.symbols, margin=0.05, end=0.1))
        sols = {k: ocbounce.solve(p, "lqg") for k, p in
                (("lqg", paper), ("muscle", muscle), ("cascade", cascade))}
        for k, p in (("lqg", paper), ("muscle", muscle), ("cascade", cascade)):
            rows[f"{c} {k} solve"] = functools.partial(ocbounce.solve, p, "lqg")
            rows[f"{c} {k} check"] = sols[k].check
        rows[f"{c} muscle fresh"] = lambda c=c: ocbounce.solve(M.build(c), "lqg")
        rows[f"{c} cascade fresh"] = lambda c=c: ocbounce.solve(cascade_problem(c), "lqg")

        def clearance(q=clear):
            dual_time[0] = 0.0
            s = ocbounce.solve(q, "osqp")
            return s, dual_time[0]

        rows[f"{c} osqp clearance"] = clearance
        rows[f"{c} osqp search"] = functools.partial(ocbounce.solve, det, "osqp")
        rows[f"{c} lqg scan"] = functools.partial(ocbounce.solve, det, "lqg", refine=False)
    return rows


def time_rows(rows: dict[str, Callable[[], object]], reps: int) -> dict[str, list[float]]:
    """Every row once untimed (its caches warm after the rows before it), then ``reps``
    timed calls; the clearance row also records its ``dual_values`` time (as
    ``"<cond> dual_values"``)."""
    out: dict[str, list[float]] = {k: [] for k in rows}
    for k, f in rows.items():
        f()
        for _ in range(reps):
            t0 = time.perf_counter()
            res = f()
            out[k].append(time.perf_counter() - t0)
            if k.endswith("osqp clearance"):
                out.setdefault(k.replace("osqp clearance", "dual_values"), []).append(res[1])
    return out


def answers(rows: dict[str, Callable[[], object]]) -> dict[str, list[float]]:
    """T*, cost and the dynamics residual of each solve row (to compare two checkouts)."""
    out = {}
    for k, f in rows.items():
        if k.endswith(("solve", "clearance", "search", "scan")):
            s = f()
            s = s[0] if isinstance(s, tuple) else s
            out[k] = [s.impact_time, s.cost, s.residuals.dynamics, s.status.name]
    return out


def child_main(conds: list[str], reps: int) -> None:
    rows = package_rows(conds)
    for f in rows.values():
        f()  # warm-up
    print(json.dumps({"times": time_rows(rows, reps), "answers": answers(rows)}))


def numpy_rows(conds: list[str]) -> dict[str, Callable[[], object]]:
    sys.path.insert(0, str(HERE))
    import bench_lqg as BL
    from threadpoolctl import threadpool_limits

    from formulations import ronsse2010 as R

    rows = {}
    for c in conds:
        d = BL.problem_numbers(R.build(c), 0.002)

        def run(d=d):
            with threadpool_limits(1, "blas"):
                return BL.numpy_decision(d)

        rows[f"{c} numpy"] = run
    return rows


OPTIONS: dict[str, dict] = {
    "--conditions": {"default": "g7,g1", "help": "gravity conditions, comma-separated"},
    "--rounds": {"type": int, "default": 5, "help": "interleaved rounds"},
    "--reps": {"type": int, "default": 3, "help": "timed calls of each row per round"},
    "--before": {"default": None, "help": "another checkout to time as 'before'"},
    "--child": {"action": "store_true", "help": argparse.SUPPRESS},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for flag, kw in OPTIONS.items():
        ap.add_argument(flag, **kw)
    args = ap.parse_args()
    conds = args.conditions.split(",")
    if args.child:  # the rows of the checkout on PYTHONPATH, as JSON
        child_main(conds, args.reps)
        return
    rows = {**package_rows(conds), **numpy_rows(conds)}
    for f in rows.values():
        f()  # warm-up (numba's cache, first imports)
    times: dict[str, list[float]] = {}
    before: dict[str, list[float]] = {}
    before_answers: dict = {}
    for _ in range(args.rounds):
        for k, v in time_rows(rows, args.reps).items():
            times.setdefault(k, []).extend(v)
        if args.before:
            root = str(Path(args.before).resolve())
            env = dict(os.environ, PYTHONPATH=root)
            out = subprocess.run([sys.executable, __file__, "--child", "--conditions",
                                  args.conditions, "--reps", str(args.reps)], cwd=root,
                                 env=env, capture_output=True, text=True, check=True)
            data = json.loads(out.stdout.strip().splitlines()[-1])
            before_answers = data["answers"]
            for k, v in data["times"].items():
                before.setdefault(k, []).extend(v)
    report(conds, times, before, answers(rows), before_answers, args)


def report(conds, times, before, after_answers, before_answers, args) -> None:
    med = statistics.median
    load = os.getloadavg()
    print(f"solve on its default paths: medians of {args.rounds} interleaved rounds x "
          f"{args.reps} calls (ms); load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} "
          f"on {os.cpu_count()} cores")
    has_before = bool(before)
    print(f"{'row':22s}" + (f" {'before':>9s}" if has_before else "") + f" {'after':>9s}"
          + (f" {'before/after':>12s}" if has_before else ""))
    for k in times:
        if k.endswith("numpy"):
            continue
        a = med(times[k]) * 1e3
        line = f"{k:22s}"
        if has_before:
            b = med(before[k]) * 1e3 if k in before else float("nan")
            line += f" {b:9.2f}"
        line += f" {a:9.2f}"
        if has_before:
            line += f" {b / a:11.2f}x" if a > 0 else f" {'-':>12s}"
        print(line)
    print("\nthe lqg solve against the numpy reference (bench_lqg.numpy_decision), and the "
          "check's share of the solve")
    print(f"{'cond':5s} {'numpy':>9s}" + (f" {'before':>9s}" if has_before else "")
          + f" {'after':>9s}" + (f" {'bef./numpy':>10s}" if has_before else "")
          + f" {'aft./numpy':>10s}" + (f" {'check bef.':>10s}" if has_before else "")
          + f" {'check aft.':>10s}")
    for c in conds:
        n = med(times[f"{c} numpy"])
        a = med(times[f"{c} lqg solve"])
        share = med(times[f"{c} lqg check"]) / a
        line = f"{c:5s} {n * 1e3:7.2f}ms"
        if has_before:
            b = med(before[f"{c} lqg solve"])
            line += f" {b * 1e3:7.2f}ms"
        line += f" {a * 1e3:7.2f}ms"
        if has_before:
            line += f" {b / n:10.3f}"
        line += f" {a / n:10.3f}"
        if has_before:
            line += f" {med(before[f'{c} lqg check']) / b:9.1%}"
        line += f" {share:9.1%}"
        print(line)
    for c in conds:
        d, s = med(times[f"{c} dual_values"]), med(times[f"{c} osqp clearance"])
        line = f"{c}: dual_values {d * 1e3:.2f} ms = {d / s:.0%} of the clearance search"
        o, lq = med(times[f"{c} osqp search"]), med(times[f"{c} lqg scan"])
        line += f"; osqp search / lqg scan {o / lq:.2f}"
        if has_before:
            db, sb = med(before[f"{c} dual_values"]), med(before[f"{c} osqp clearance"])
            ob, lb = med(before[f"{c} osqp search"]), med(before[f"{c} lqg scan"])
            line += f" (before {db * 1e3:.2f} ms = {db / sb:.0%}; {ob / lb:.2f})"
        print(line)
    if before_answers:
        same = {k: before_answers[k][:2] == after_answers[k][:2] for k in after_answers}
        print("\nT* and cost bit-identical before/after: "
              + ("all rows" if all(same.values()) else
                 "DIFFERENT in " + ", ".join(k for k, v in same.items() if not v)))
        for k, v in after_answers.items():
            print(f"  {k:22s} T* {v[0]:.12f} cost {v[1]:.12e} {v[3]:>8s}  dynamics residual "
                  f"before {before_answers[k][2]:.3e} after {v[2]:.3e}")


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        main()
