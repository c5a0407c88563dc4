"""The memory and time budget of the lqg backend with a sensory delay.

For each delay (ms) at g7 on the 2-ms grid, in a fresh process: the memory the estimator's
arrays need (``ocbounce.numerics.estimation.estimation_memory``, the figure the ``memory_limit``
refusal uses), the peak of the traced allocations (``tracemalloc``: numpy's arrays; the compiled
kernels' ``n x n`` work matrices are not traced) and the peak resident size of the process
(``resource``), and the time of ``ocbounce.solve(problem, "lqg", max_time=...)``. Delays whose
estimate is past the budget are refused before anything is allocated, and printed so.

    python benchmarks/bench_estimation_budget.py [--delays 0 22 50 100 150 300]
        [--max-time 300] [--impact-time 0.704]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

CHILD = r"""
import json, resource, sys, time, tracemalloc
import ocbounce
from formulations import ronsse2010
from ocbounce.backends.lqg.backend import LQGBackend
from ocbounce.errors import ProblemError
from ocbounce.numerics import estimation as E
from ocbounce.numerics.grid import grid_horizons
delay, max_time, impact = float(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
p = ronsse2010.build(gravity="g7", sensory_delay=delay)
out = {"delay_ms": delay * 1e3}
kw = {"max_time": max_time}
if impact != "free":
    kw["impact_time"] = float(impact)
grid = LQGBackend().grid(p)
lo, hi = p.admissible_impact_times()
Ns = grid_horizons(p, grid.dt, grid.n_impact, lo, hi) if impact == "free" else [
    round(float(impact) / grid.dt)]
if p.observation is None:
    out["estimate_gib"] = 0.0
else:
    try:
        out["estimate_gib"] = E.check_memory(p.observation, grid, Ns, limit=float("inf")) / 2**30
        E.check_memory(p.observation, grid, Ns)
    except ProblemError as e:
        out["refused"] = str(e)
        print(json.dumps(out)); sys.exit(0)
ocbounce.solve(ronsse2010.build(gravity="g7", sensory_delay=0.002), "lqg", impact_time=0.704)
tracemalloc.start()
t = time.perf_counter()
sol = ocbounce.solve(p, "lqg", **kw)
out["time_s"] = time.perf_counter() - t
out["traced_peak_gib"] = tracemalloc.get_traced_memory()[1] / 2**30
out["max_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
out["status"] = sol.status.name
out["cost"] = sol.cost
out["n"] = 6 if p.observation is None else 6 + 3 * round(delay / grid.dt)
print(json.dumps(out))
"""


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--delays", type=float, nargs="+", default=[0, 22, 50, 100, 150, 300])
    ap.add_argument("--max-time", type=float, default=300.0)
    ap.add_argument("--impact-time", default="0.704",
                    help="fixed impact time (s), or 'free' for the search over the horizons")
    a = ap.parse_args(argv)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    print(f"{'delay':>7} {'n':>5} {'estimate':>10} {'traced':>10} {'max RSS':>10} "
          f"{'time':>9}  status")
    for d in a.delays:
        r = subprocess.run([sys.executable, "-c", CHILD, str(d / 1e3), str(a.max_time),
                            a.impact_time], capture_output=True, text=True, env=env, cwd=root)
        if r.returncode != 0:
            print(f"{d:5.0f}ms  failed: {r.stderr.strip().splitlines()[-1:]}")
            continue
        o = json.loads(r.stdout.strip().splitlines()[-1])
        if "refused" in o:
            print(f"{d:5.0f}ms {'':>5} {o['estimate_gib']:8.3g}Gi {'-':>10} {'-':>10} {'-':>9}  "
                  f"refused: {o['refused']}")
            continue
        print(f"{d:5.0f}ms {o['n']:5d} {o['estimate_gib']:8.3g}Gi {o['traced_peak_gib']:8.3g}Gi "
              f"{o['max_rss_gib']:8.3g}Gi {o['time_s']:8.1f}s  {o['status']} "
              f"(cost {o['cost']:.6g})")


if __name__ == "__main__":
    main()
