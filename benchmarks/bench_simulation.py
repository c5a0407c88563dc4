"""Benchmark: simulation speed (2-ms steps per second and impacts per second), and the
full reproduction (7 gravities x 846 impacts, full model and ablation) as one timed job.

Printed side by side: the compiled inner loop alone (one long cycle, no planning), whole trials
per gravity with and without the recorded time series (one process), and the reproduction's
wall time with its per-process rates.

Run:  python benchmarks/bench_simulation.py [--impacts 846] [--no-reproduce]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.discretize import cycle_grid
from ocbounce.simulation import _run_cycle


def kernel_rate(repeat: int = 20) -> float:
    p = R.build("g1")
    grid = cycle_grid(p, 0.002)
    sol = ocbounce.solve(p, "lqg", refine=False)
    L = np.ascontiguousarray(sol.extras["gains"])
    N = L.shape[0]
    args = [np.ascontiguousarray(m) for m in (grid.impact.A[:3], grid.impact.B[:3],
                                              grid.free.A[:3], grid.free.B[:3])]
    out_x, out_u = np.empty((N + 1, 3)), np.empty(N)
    rng = np.random.default_rng(0)
    eta, eps = rng.standard_normal((N, 2)) * 0.01, rng.standard_normal(N)
    # the ball far above: the whole plan runs without contact
    call = (*args, 15, L, sol.extras["target"], eta, eps, 1.3, p.initial_state, 100.0, 0.0,
            1e-9, 0.002, out_x, out_u)
    _run_cycle(*call)
    t0 = time.perf_counter()
    for _ in range(repeat):
        _run_cycle(*call)
    return repeat * N / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--impacts", type=int, default=846)
    ap.add_argument("--no-reproduce", action="store_true")
    args = ap.parse_args()
    ocbounce.simulate(gravity="g7", impacts=10, seed=0)  # load the compiled loop
    print(f"compiled inner loop alone: {kernel_rate():,.0f} steps/s")
    print(f"\n{'cond':5s} {'steps':>9s} {'steps/s':>11s} {'impacts/s':>10s} "
          f"{'steps/s (no series)':>20s} {'impacts/s (no series)':>22s}")
    for cond in R.GRAVITY_CONDITIONS:
        a = ocbounce.simulate(gravity=cond, impacts=args.impacts, seed=1)
        b = ocbounce.simulate(gravity=cond, impacts=args.impacts, seed=1, record_series=False)
        print(f"{cond:5s} {a.steps:9,d} {a.steps_per_second:11,.0f} {a.impacts_per_second:10,.0f}"
              f" {b.steps_per_second:20,.0f} {b.impacts_per_second:22,.0f}")
    if not args.no_reproduce:
        from ocbounce.reproduce import reproduce

        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            rep = reproduce(d, impacts=args.impacts, progress=False)
            wall = time.perf_counter() - t0
        steps = sum(r["steps"] for r in rep.runs)
        cpu = sum(r["wall_time"] for r in rep.runs)
        n = sum(r["impacts"] for r in rep.runs)
        print(f"\nreproduction (7 gravities x {args.impacts} impacts, full + ablation): "
              f"{wall:.1f} s wall, {steps:,} steps; per process {steps / cpu:,.0f} steps/s, "
              f"{n / cpu:,.0f} impacts/s")


if __name__ == "__main__":
    main()
