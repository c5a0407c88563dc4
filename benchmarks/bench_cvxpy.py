"""Benchmark of the cvxpy backend against the osqp backend, side by side in one run.

1. ``search`` -- the free-time decision ``ocbounce.solve(p, "cvxpy")`` (Clarabel, compiled
   models cached after the first call) against ``ocbounce.solve(p, "osqp")``, interleaved;
   whole calls (grid, search, the solution's self-check). T* and the relative cost difference
   are printed.
2. ``resolve`` -- parametric re-solve of one horizon (the backends' T*) for new ball and
   racket states (new Eq 6 targets), interleaved on the same data sets:
   ``ocbounce.solve(q, "cvxpy", impact_time=T)`` (the cached model, its Parameters assigned),
   the cached cvxpy model alone (``ocbounce.backends.cvxpy_qp.cycle_model``: Parameters
   assigned and ``Problem.solve``, no grid and no self-check: the warm cvxpy Parameter
   problem, with Clarabel and with OSQP),
   ``ocbounce.solve(q, "osqp", impact_time=T)`` and the osqp backend's ``CycleQPSolver``
   (``update`` + ``solve`` of the same OSQP object). Medians; ratios to ``CycleQPSolver``.
3. ``constrained`` -- the free-time search under "5 cm clearance until 0.1 s before impact"
   (``no_early_contact(sym, margin=0.05, end=0.1)``), exactly integrated cost: cvxpy (dual
   bounds, the default) against osqp (its default); with ``--slow`` also cvxpy with the
   unconstrained bounds only (``dual_bounds=False``, cut at ``max_time=--slow-time``). One
   call each (a search, not a re-solve); T*, cost agreement and QPs solved.
4. ``sizes`` -- what cvxpy costs an installation: the on-disk size of each installed
   distribution in the dependency closure of the checkout's core dependencies (pyproject.toml,
   cvxpy counted in whether core or the ``cvxpy`` extra), with and without cvxpy; the same
   for python-control; and the wall time of ``import cvxpy`` and ``import control`` in a
   fresh interpreter.

The machine may be shared: run nothing else heavy meanwhile.

Run:  python benchmarks/bench_cvxpy.py [--conditions g7,g1] [--sections search,resolve,
      constrained,sizes] [--slow]
"""

from __future__ import annotations

import argparse
import importlib.metadata as md
import os
import re
import statistics
import subprocess
import sys
import time

import numpy as np

import ocbounce
from formulations import ronsse2010 as R

med = statistics.median


def search(conditions: list[str], repeat: int) -> None:
    print("1. free-time search (unconstrained), whole calls, interleaved medians")
    print(f"{'cond':5s} {'cvxpy':>9s} {'osqp':>9s} {'cvxpy/osqp':>10s} {'QPs':>4s} "
          f"{'T* cvxpy':>9s} {'T* osqp':>8s} {'|dJ|/J':>8s}  status")
    for cond in conditions:
        p = R.build(cond, signal_noise=0.0)
        ocbounce.solve(p, "cvxpy")  # compile (and numba) outside the timing
        ocbounce.solve(p, "osqp")
        a, b = [], []
        for _ in range(repeat):
            t0 = time.perf_counter()
            c = ocbounce.solve(p, "cvxpy")
            a.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            o = ocbounce.solve(p, "osqp")
            b.append(time.perf_counter() - t0)
        d = abs(c.cost - o.cost) / o.cost
        print(f"{cond:5s} {med(a) * 1e3:7.1f}ms {med(b) * 1e3:7.1f}ms {med(a) / med(b):9.2f}x "
              f"{c.extras['n_qp']:4d} {c.impact_time:9.4f} {o.impact_time:8.4f} {d:8.1e}  "
              f"{c.status.name}/{o.status.name}")


def _data_sets(p, n: int, seed: int = 0) -> list[tuple[float, float, np.ndarray]]:
    """Ball states near the steady state and racket states below the ball (as
    bench_osqp.py)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        bp = p["ball_position"] + 0.004 * abs(rng.standard_normal())
        bv = p["ball_velocity"] * (1 + 0.01 * abs(rng.standard_normal()))
        x0 = p.initial_state + [-0.002 * abs(rng.standard_normal()),
                                0.02 * rng.standard_normal(), 0.05 * rng.standard_normal()]
        out.append((bp, bv, x0))
    return out


def resolve(conditions: list[str], n: int) -> None:
    from ocbounce.backends.cvxpy_qp import cycle_model
    from ocbounce.backends.osqp import CycleQPSolver, OSQPOptions

    print("\n2. parametric re-solve of one horizon (new ball and racket states), medians")
    print(f"{'cond':5s} {'N':>5s} {'CycleQPSolver':>13s} {'cvxpy model':>11s} "
          f"{'(OSQP)':>8s} {'solve cvxpy':>11s} {'solve osqp':>10s}   ratios to "
          "CycleQPSolver; max |dJ|/J cvxpy vs osqp")
    for cond in conditions:
        p = R.build(cond, signal_noise=0.0)
        T = ocbounce.solve(p, "osqp").impact_time
        qs = CycleQPSolver(p, T, OSQPOptions(ignore_noise=True))
        qs.solve()
        N = qs.n_steps
        ocbounce.solve(p, "cvxpy", impact_time=T)
        models = {s: cycle_model(p, T, solver=s) for s in ("CLARABEL", "OSQP")}
        for m in models.values():  # the first solve compiles (DPP), not timed
            m.problem.solve(**m.solve_options)
        t = {k: [] for k in ("qps", "CLARABEL", "OSQP", "be_cvxpy", "be_osqp")}
        dj = 0.0
        for bp, bv, x0 in _data_sets(p, n):
            q = p.with_parameters(ball_position=bp, ball_velocity=bv, racket_position=x0[0],
                                  racket_velocity=x0[1], racket_force=x0[2])
            t0 = time.perf_counter()
            qs.update(ball_position=bp, ball_velocity=bv, initial_state=x0)
            r = qs.solve()
            t["qps"].append(time.perf_counter() - t0)
            tg = qs.target
            for s, m in models.items():
                t0 = time.perf_counter()
                m.target.value = np.r_[tg, 1.0]
                m.initial_state.value = x0
                m.problem.solve(**m.solve_options)
                t[s].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            c = ocbounce.solve(q, "cvxpy", impact_time=T)
            t["be_cvxpy"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            ocbounce.solve(q, "osqp", impact_time=T)
            t["be_osqp"].append(time.perf_counter() - t0)
            dj = max(dj, abs(c.cost - r.cost) / r.cost)
        m = {k: med(v) for k, v in t.items()}
        b = m["qps"]
        print(f"{cond:5s} {N:5d} {b * 1e3:11.2f}ms {m['CLARABEL'] * 1e3:9.2f}ms "
              f"{m['OSQP'] * 1e3:6.2f}ms {m['be_cvxpy'] * 1e3:9.2f}ms "
              f"{m['be_osqp'] * 1e3:8.2f}ms   {m['CLARABEL'] / b:.1f}x {m['OSQP'] / b:.1f}x "
              f"{m['be_cvxpy'] / b:.1f}x {m['be_osqp'] / b:.1f}x; {dj:.1e}")
    print("   (cvxpy model = the backend's cached Parameter problem, Clarabel, warm; (OSQP) the "
          "same with OSQP; solve = whole ocbounce.solve calls with impact_time=T)")


def constrained(conditions: list[str], slow: bool, slow_time: float) -> None:
    from ocbounce.statement.problem import no_early_contact

    print("\n3. free-time search with a 5 cm clearance until 0.1 s before impact (one call each)")
    print(f"{'cond':5s} {'variant':22s} {'time':>8s} {'QPs':>4s} {'T*':>7s} {'|dJ|/J vs osqp':>14s}"
          "  status")
    for cond in conditions:
        p = R.build(cond, signal_noise=0.0)
        q = p.with_constraint(no_early_contact(p.symbols, margin=0.05, end=0.1))
        ocbounce.solve(p, "osqp")  # compiled kernels warm
        runs = [("osqp", "osqp", {}), ("cvxpy", "cvxpy (dual bounds)", {})]
        if slow:
            runs.append(("cvxpy", "cvxpy (unconstr. bounds)",
                         {"dual_bounds": False, "max_time": slow_time}))
        ref = None
        for be, label, kw in runs:
            t0 = time.perf_counter()
            s = ocbounce.solve(q, be, cost_discretization="exact", **kw)
            el = time.perf_counter() - t0
            ref = ref or s
            d = abs(s.cost - ref.cost) / ref.cost if s.success else float("nan")
            print(f"{cond:5s} {label:22s} {el:7.2f}s {s.extras.get('n_qp', 0):4d} "
                  f"{s.impact_time:7.3f} {d:14.1e}  {s.status.name}")


def _name(req: str) -> str:
    return re.split(r"[ ;<>=!\[~(]", req, maxsplit=1)[0].lower().replace("_", "-")


def _closure(roots: list[str]) -> set[str]:
    seen: set[str] = set()
    todo = [_name(r) for r in roots]
    while todo:
        n = todo.pop()
        if n in seen:
            continue
        try:
            reqs = md.requires(n) or []
        except md.PackageNotFoundError:
            continue
        seen.add(n)
        todo += [_name(r) for r in reqs if "extra ==" not in r]
    return seen


def _size(dist: str) -> int:
    d = md.distribution(dist)
    total = 0
    for f in d.files or []:
        try:
            total += os.path.getsize(d.locate_file(f))
        except OSError:
            pass
    return total


def sizes() -> None:
    print("\n4. install size of the core dependency closure (installed distributions, MB)")
    import tomllib

    with open(os.path.join(os.path.dirname(__file__), "..", "pyproject.toml"), "rb") as f:
        project = tomllib.load(f)["project"]
    core = [r for r in project["dependencies"] if "python_version" not in r]
    core += [r for r in project.get("optional-dependencies", {}).get("cvxpy", [])]
    names = [_name(r) for r in core]
    with_cv = _closure(names + ["cvxpy"])
    without = _closure([n for n in names if n != "cvxpy"])
    only = sorted(with_cv - without)
    sz = {n: _size(n) for n in with_cv}
    tot_with, tot_without = sum(sz.values()), sum(sz[n] for n in without)
    print(f"   core closure with cvxpy:    {tot_with / 1e6:7.1f} MB ({len(with_cv)} distributions)")
    print(f"   core closure without cvxpy: {tot_without / 1e6:7.1f} MB")
    print(f"   only for cvxpy: {(tot_with - tot_without) / 1e6:.1f} MB "
          f"({100 * (tot_with - tot_without) / tot_with:.0f} % of the core closure): "
          + ", ".join(f"{n} {sz[n] / 1e6:.1f}" for n in only))
    ctl = _closure(["control"]) - _closure([n for n in names if n != "control"])
    print(f"   only for python-control: {sum(_size(n) for n in ctl | {'control'}) / 1e6:.1f} MB "
          f"({', '.join(sorted(ctl | {'control'}))})")
    for mod in ("cvxpy", "control"):
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", f"import {mod}"], check=True)
            ts.append(time.perf_counter() - t0)
        base = []
        for _ in range(3):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", "pass"], check=True)
            base.append(time.perf_counter() - t0)
        print(f"   import {mod}: {(med(ts) - med(base)) * 1e3:.0f} ms (fresh interpreter, "
              "median of 3, interpreter start subtracted)")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conditions", default="g7,g1")
    ap.add_argument("--sections", default="search,resolve,constrained,sizes")
    ap.add_argument("--slow", action="store_true",
                    help="constrained: also the search with the unconstrained bounds only")
    ap.add_argument("--slow-time", type=float, default=120.0)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--n", type=int, default=20, help="data sets of the re-solve section")
    a = ap.parse_args(argv)
    conds = a.conditions.split(",")
    secs = a.sections.split(",")
    if "search" in secs:
        search(conds, a.repeat)
    if "resolve" in secs:
        resolve(conds, a.n)
    if "constrained" in secs:
        constrained(conds if a.conditions != "g7,g1" else ["g7", "g4", "g1"], a.slow,
                    a.slow_time)
    if "sizes" in secs:
        sizes()


if __name__ == "__main__":
    main()
