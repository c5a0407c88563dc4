"""Benchmark: the lqg single-sweep free-time scan against one Riccati recursion per candidate T.

The paper's outer loop evaluates the cost of each candidate cycle duration with its own
backward recursion; the single sweep obtains every horizon's cost-to-go from one recursion
(the plant is time-invariant after the impact phase and the target enters as states). Both are
timed here, side by side, on the same grid and the same candidate impact times, and their
minima are checked to coincide.

Run:  python benchmarks/bench_lqg.py [--conditions g7,g4,g1] [--repeat 5]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from formulations import ronsse2010 as R
from ocbounce.backends.lqg import LQGBackend, LQGOptions, riccati_step


def separate_scan(problem, backend, grid, Ts):
    """Cost of every candidate horizon, each by its own backward recursion."""
    Wf = grid.model.terminal_total
    q = np.empty(len(Ts))
    for i, T in enumerate(Ts):
        S = Wf
        for st in reversed(grid.steps(int(round(T / grid.dt)))):
            S, _, _ = riccati_step(S, st)
        z = backend.initial_state(problem, T)[0]
        q[i] = z @ S @ z
    return q


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conditions", default="g7,g4,g1")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    be = LQGBackend()
    print(f"{'cond':5s} {'n_T':>5s} {'sweep scan':>11s} {'separate':>10s} {'speed-up':>9s} "
          f"{'decision':>9s} {'max rel diff':>12s}")
    for cond in args.conditions.split(","):
        p = R.build(cond)
        grid = be.grid(p, LQGOptions())
        # single sweep (no refinement: exactly the grid scan)
        times = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            sol = be.solve(p, refine=False)
            times.append(time.perf_counter() - t0)
        t_sweep = statistics.median(times)
        Ts = sol.extras["impact_times"]
        t0 = time.perf_counter()
        q_sep = separate_scan(p, be, grid, Ts)
        t_sep = time.perf_counter() - t0
        diff = np.max(np.abs(q_sep - sol.extras["cost_curve"]) / np.abs(q_sep))
        assert np.argmin(q_sep) == np.argmin(sol.extras["cost_curve"])
        # one impact decision = the default solve (scan + sub-grid refinement + evaluation)
        times = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            be.solve(p)
            times.append(time.perf_counter() - t0)
        t_dec = statistics.median(times)
        print(f"{cond:5s} {len(Ts):5d} {t_sweep * 1e3:9.1f}ms {t_sep:9.2f}s "
              f"{t_sep / t_sweep:8.0f}x {t_dec * 1e3:7.1f}ms {diff:12.2e}")


if __name__ == "__main__":
    main()
