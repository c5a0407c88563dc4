"""Benchmark: the collocation backend against its previous implementation, side by side.

The baseline is the package as of commit ``BASELINE_COMMIT`` (the collocation backend whose
transcription loops over intervals and points in Python), or the commit given by
``--baseline``, extracted with ``git archive`` into a temporary directory; each tree runs one
unmeasured process first (numba's cache of a fresh tree, the interpreter's page cache), then
each measurement runs in a fresh process, baseline and current alternating (interleaved, the
order flipped every round), and the medians are printed with their ratios. For each condition
and implementation:

* **build + first solve, cold process**: a fresh process, a fresh ``CollocationBackend``, the
  first ``solve`` of the condition (the NLP build, the zero-order-hold scan that certifies T*,
  IPOPT; imports excluded and printed separately);
* **build + first solve, warm process**: a second fresh backend instance in the same process
  (libraries loaded, module-level caches warm, the NLP built again);
* **warm re-solve, _solve**: ``--cycles`` new cycles, each ``problem.with_parameters`` with
  the ball's velocity (+-1 %) and position (0-5 mm higher: it starts at the racket) perturbed
  (seeded), warm-started from the previous cycle's solution, timed on the backend's own work
  (``Backend._solve``: IPOPT, no self-check);
* **warm re-solve, solve() with its self-check**: the same cycles through
  ``Backend.solve(q, warm_start=prev)``, what a user calls (``ocbounce.solve``): the backend's
  work, then ``Backend.certify``, the self-check every success passes
  (``CycleSolution.check``: the plant integrated over every sample interval, each constraint
  at its nodes);
* **check**: that self-check alone (``Backend.certify`` of the first solution; each tree's own
  ``ocbounce/verify.py``), the first in the process (whatever it compiles and caches
  included) and the median of three more.

Every measured cycle's T* and cost are compared between the two implementations: the largest
``|dT*|`` and ``|dJ|/J`` are printed (a constrained statement is included), and in each tree
the ``solve()`` cycles' T*, cost and status against its ``_solve`` cycles'.

The machine's load average is printed before and after: on a shared machine the absolute times
move with the load, the ratios of interleaved runs much less.

Run:  python benchmarks/bench_collocation.py [--conditions g1,g4,g7] [--rounds 3] [--cycles 10]
      [--baseline COMMIT]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BASELINE_COMMIT = "fc6a0ef"
"""The package before the mapped transcription (``git log`` of ocbounce/backends/collocation.py)."""

ROOT = Path(__file__).resolve().parents[1]
CONSTRAINED = "g7+rdot"
"""A constrained statement: g7 with the racket velocity bounded by 0.867 m/s (binds at impact)."""


def _problem(cond: str):
    import numpy as np

    from formulations import ronsse2010 as R
    from ocbounce.statement.problem import bound

    if cond == CONSTRAINED:
        p = R.build("g7", signal_noise=0.0)
        return p.with_constraint(bound(p.symbols, "r_dot", -np.inf, 0.867))
    return R.build(cond, signal_noise=0.0)


def _cycles(p, n: int, seed: int = 0):
    import numpy as np

    rng = np.random.default_rng(seed)
    for _ in range(n):
        a, b = rng.uniform(-1, 1, 2)
        yield p.with_parameters(ball_velocity=p["ball_velocity"] * (1 + 0.01 * a),
                                ball_position=p["ball_position"] + 0.0025 * (1 + b))


def _resolves(solve, p, n_cycles: int, first) -> dict:
    """``solve(q, prev)`` over the cycles of ``p``, each warm-started from the previous one:
    wall and CPU times, IPOPT iterations and ``(T*, cost, status)``."""
    times, cpu, iters, res = [], [], [], []
    prev = first
    for q in _cycles(p, n_cycles):
        t, c = time.perf_counter(), time.process_time()
        s = solve(q, prev)
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
        iters.append(s.extras.get("iterations", -1))
        res.append((s.impact_time, s.cost, s.status.name))
        prev = s
    return {"times": times, "cpu": cpu, "iterations": iters, "results": res}


def worker(cond: str, n_cycles: int, check: bool) -> dict:
    """One process's measurements (printed as JSON by ``--worker``)."""
    t0 = time.perf_counter()
    from ocbounce.backends.base import make_options
    from ocbounce.backends.collocation import CollocationBackend, CollocationOptions

    p = _problem(cond)
    out: dict = {"import": time.perf_counter() - t0}
    o = make_options(CollocationOptions, None, {})
    be = CollocationBackend()
    t, c = time.perf_counter(), time.process_time()
    first = be._solve(p, o, None)
    out["first_cold"] = time.perf_counter() - t
    out["first_cold_cpu"] = time.process_time() - c
    if check:
        times = []
        for _ in range(4):
            t = time.perf_counter()
            chk = be.certify(p, first, o)
            times.append(time.perf_counter() - t)
        out["check_first"], out["check"] = times[0], statistics.median(times[1:])
        out["check_passed"] = chk.status.name
    t, c = time.perf_counter(), time.process_time()
    again = CollocationBackend()._solve(p, o, None)
    out["first_warm"] = time.perf_counter() - t
    out["first_warm_cpu"] = time.process_time() - c
    own = _resolves(lambda q, prev: be._solve(q, o, prev), p, n_cycles, first)
    user = _resolves(lambda q, prev: be.solve(q, o, warm_start=prev), p, n_cycles, first)
    out.update(resolve=own["times"], resolve_cpu=own["cpu"], iterations=own["iterations"],
               results=[(first.impact_time, first.cost, first.status.name), *own["results"]],
               user_resolve=user["times"], user_resolve_cpu=user["cpu"],
               user_results=user["results"], again=(again.impact_time, again.cost))
    return out


def _run(tree: Path, cond: str, n_cycles: int, check: bool) -> dict:
    env = {**os.environ, "PYTHONPATH": f"{tree}{os.pathsep}{ROOT}"}
    # the tree first: its ocbounce; ROOT second: this script's module for --worker
    cmd = [sys.executable, "-c",
           "import sys, json; sys.path.insert(1, sys.argv[1]); import bench_collocation as b; "
           "print(json.dumps(b.worker(sys.argv[2], int(sys.argv[3]), sys.argv[4] == '1')))",
           str(ROOT / "benchmarks"), cond, str(n_cycles), "1" if check else "0"]
    r = subprocess.run(cmd, env=env, cwd=tree, capture_output=True, text=True, check=False)
    if r.returncode != 0:
        raise RuntimeError(f"worker failed in {tree} ({cond}):\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def _baseline_tree(tmp: Path, commit: str) -> Path:
    tree = tmp / "baseline"
    tree.mkdir()
    arch = subprocess.run(["git", "-C", str(ROOT), "archive", commit],
                          capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tree)], input=arch, check=True)
    return tree


def _fmt(x: float) -> str:
    return f"{x * 1e3:8.1f} ms" if x < 1 else f"{x:8.2f} s "


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conditions", default=f"g1,g4,g7,{CONSTRAINED}")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved processes per side")
    ap.add_argument("--cycles", type=int, default=10, help="warm re-solves per process")
    ap.add_argument("--no-check", action="store_true", help="skip timing the self-check")
    ap.add_argument("--baseline", default=BASELINE_COMMIT,
                    help=f"the commit to compare against (default {BASELINE_COMMIT})")
    args = ap.parse_args()
    med = statistics.median
    print(f"load average before: {os.getloadavg()[0]:.2f} ({os.cpu_count()} cores); "
          f"baseline: commit {args.baseline}; {args.rounds} interleaved rounds; medians")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        trees = {"baseline": _baseline_tree(Path(tmp), args.baseline), "current": ROOT}
        conds = args.conditions.split(",")
        for tree in trees.values():  # unmeasured: numba's cache of a fresh tree
            _run(tree, conds[0], 1, check=False)
        for cond in conds:
            runs: dict[str, list[dict]] = {"baseline": [], "current": []}
            for k in range(args.rounds):
                order = ["baseline", "current"] if k % 2 == 0 else ["current", "baseline"]
                for side in order:
                    runs[side].append(_run(trees[side], cond, args.cycles,
                                           check=not args.no_check))
            rows.append((cond, runs))
            _report(cond, runs, med)
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    _summary(rows, med)


def _report(cond: str, runs: dict, med) -> None:
    b, c = runs["baseline"], runs["current"]
    W = 42  # the label column
    print(f"\n== {cond}")
    print(f"{'wall time (CPU time)':{W}s} {'baseline':>11s} {'current':>11s} {'ratio':>7s}"
          f"   {'CPU baseline':>12s} {'CPU current':>12s}")
    print(f"{'import ocbounce + backend':{W}s} {_fmt(med(r['import'] for r in b))} "
          f"{_fmt(med(r['import'] for r in c))}")
    for label, key in (("build + first solve, cold process", "first_cold"),
                       ("build + first solve, warm process", "first_warm")):
        vb, vc = med(r[key] for r in b), med(r[key] for r in c)
        cb, cc = med(r[key + "_cpu"] for r in b), med(r[key + "_cpu"] for r in c)
        print(f"{label:{W}s} {_fmt(vb)} {_fmt(vc)} {vb / vc:6.1f}x   {_fmt(cb):>12s} "
              f"{_fmt(cc):>12s}")
    ib = med(i for r in b for i in r["iterations"])
    ic = med(i for r in c for i in r["iterations"])
    for label, key in (("warm re-solve, _solve", "resolve"),
                       ("warm re-solve, solve() with its self-check", "user_resolve")):
        vb, vc, cb, cc = _resolve_medians(runs, key, med)
        print(f"{label:{W}s} {_fmt(vb)} {_fmt(vc)} {vb / vc:6.1f}x   {_fmt(cb):>12s} "
              f"{_fmt(cc):>12s}" + (f"   (IPOPT iterations {ib:.0f} / {ic:.0f})"
                                    if key == "resolve" else ""))
    if "check" in b[0] and "check" in c[0]:
        for label, key in (("self-check, first in the process", "check_first"),
                           ("self-check, again", "check")):
            vb, vc = med(r[key] for r in b), med(r[key] for r in c)
            print(f"{label:{W}s} {_fmt(vb)} {_fmt(vc)} {vb / vc:6.1f}x")
        print(f"{'':{W}s} statuses {b[0]['check_passed']} / {c[0]['check_passed']}")
    for side, rs in (("baseline", b), ("current", c)):
        same = all(x == y for r in rs for x, y in zip(r["results"][1:], r["user_results"],
                                                      strict=True))
        print(f"{side}: solve() cycles give the _solve cycles' T*, cost and status: {same}")
    dT = max(abs(x[0] - y[0]) for rb, rc in zip(b, c, strict=True)
             for x, y in zip(rb["results"], rc["results"], strict=True))
    dJ = max(abs(x[1] - y[1]) / abs(y[1]) for rb, rc in zip(b, c, strict=True)
             for x, y in zip(rb["results"], rc["results"], strict=True))
    same = all(x[2] == y[2] for rb, rc in zip(b, c, strict=True)
               for x, y in zip(rb["results"], rc["results"], strict=True))
    n = sum(len(r["results"]) for r in c)
    print(f"T* and cost over {n} solves: max |dT*| = {dT:.1e} s, max |dJ|/J = {dJ:.1e}, "
          f"same statuses: {same}")


def _summary(rows, med) -> None:
    print("\nsummary (medians; ratio = baseline / current)")
    print(f"{'condition':10s} {'path':28s} {'baseline':>11s} {'current':>11s} {'ratio':>7s}")
    for cond, runs in rows:
        b, c = runs["baseline"], runs["current"]
        for label, key in (("build+first solve (cold)", "first_cold"),
                           ("build+first solve (warm)", "first_warm")):
            vb, vc = med(r[key] for r in b), med(r[key] for r in c)
            print(f"{cond:10s} {label:28s} {_fmt(vb)} {_fmt(vc)} {vb / vc:6.1f}x")
        for label, key in (("warm re-solve, _solve", "resolve"),
                           ("warm re-solve, solve()+check", "user_resolve")):
            vb, vc, _, _ = _resolve_medians(runs, key, med)
            print(f"{cond:10s} {label:28s} {_fmt(vb)} {_fmt(vc)} {vb / vc:6.1f}x")


def _resolve_medians(runs: dict, key: str, med) -> tuple[float, float, float, float]:
    """Median wall and CPU times of the re-solves ``key`` over every round: baseline and
    current wall, then baseline and current CPU."""
    b, c = runs["baseline"], runs["current"]
    return (med(t for r in b for t in r[key]), med(t for r in c for t in r[key]),
            med(t for r in b for t in r[key + "_cpu"]), med(t for r in c for t in r[key + "_cpu"]))


if __name__ == "__main__":
    main()
