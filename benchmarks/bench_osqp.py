"""Benchmark: the hand-assembled OSQP cycle QP against cvxpy + OSQP, and warm against cold MPC.

1. Build + solve of the same cycle QP (fixed horizon near the steady period): our direct CSC
   assembly and OSQP call, against the cvxpy model of ocbounce.reference (canonicalization +
   OSQP with the same tolerances); the ratio is printed.
2. Shrinking-horizon MPC over one cycle with input noise, re-solving every k steps: warm-started
   re-solves (previous primal and dual) against cold ones (same OSQP object, no warm start) and
   against a fresh setup per re-solve; iterations and times per re-solve.

Run:  python benchmarks/bench_osqp.py [--conditions g7,g4,g1] [--every 10]
"""

from __future__ import annotations

import argparse
import statistics
import time

import cvxpy as cp
import numpy as np
import osqp

from formulations import ronsse2010 as R
from ocbounce.backends.osqp import OSQPBackend, OSQPOptions, ShrinkingHorizonMPC, build_cycle_qp
from ocbounce.discretize import cycle_grid
from ocbounce.reference import cvxpy_cycle_qp


def direct(p, N, o):
    t0 = time.perf_counter()
    grid = cycle_grid(p, o.dt, include_noise=False)
    qp = build_cycle_qp(p, grid, N)
    scale, st = OSQPBackend.settings(o, qp)
    m = osqp.OSQP()
    m.setup(qp.P * scale, qp.q * scale, qp.A, qp.l, qp.u, **st)
    res = m.solve(raise_error=False)
    return time.perf_counter() - t0, qp.objective(res.x), res.info.iter


def via_cvxpy(p, N, o):
    t0 = time.perf_counter()
    grid = cycle_grid(p, o.dt, include_noise=False)
    prob, _, _ = cvxpy_cycle_qp(p, grid, N)
    prob.solve(solver=cp.OSQP, eps_abs=o.eps_abs, eps_rel=o.eps_rel, max_iter=o.max_iter,
               polishing=False)
    return time.perf_counter() - t0, prob.value, prob.solver_stats.num_iters


def mpc_run(p, T, every, warm, rng):
    mpc = ShrinkingHorizonMPC(p, T, OSQPOptions(ignore_noise=True), resolve_every=every,
                              warm=warm)
    steps = mpc.qp.steps
    z = np.r_[p.initial_state, mpc.qp.c]
    for k, st in enumerate(steps):
        u = mpc.control(k, z[:3])
        z = st.A @ z + st.B[:, 0] * u * (1 + 0.3 * rng.standard_normal())
    return mpc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conditions", default="g7,g4,g1")
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    o = OSQPOptions(ignore_noise=True)
    print("1. one cycle QP, build + solve")
    print(f"{'cond':5s} {'N':>5s} {'direct':>9s} {'cvxpy+OSQP':>11s} {'ratio':>7s} "
          f"{'rel obj diff':>12s}")
    for cond in args.conditions.split(","):
        p = R.build(cond, signal_noise=0.0)
        N = int(round(R.steady_state(p["gravity"])["period"] / o.dt))
        d = [direct(p, N, o) for _ in range(args.repeat)]
        c = [via_cvxpy(p, N, o) for _ in range(args.repeat)]
        td, tc = statistics.median(x[0] for x in d), statistics.median(x[0] for x in c)
        print(f"{cond:5s} {N:5d} {td * 1e3:7.1f}ms {tc * 1e3:9.1f}ms {tc / td:6.1f}x "
              f"{abs(d[0][1] / c[0][1] - 1):12.2e}")
    print(f"\n2. shrinking-horizon MPC, re-solve every {args.every} steps, 30 % input noise")
    print(f"{'cond':5s} {'re-solves':>9s} {'warm it':>8s} {'cold it':>8s} {'warm':>9s} "
          f"{'cold':>9s} {'fresh setup+solve':>18s}")
    for cond in args.conditions.split(","):
        p = R.build(cond, signal_noise=0.0)
        T = OSQPBackend().solve(p, ignore_noise=True).impact_time
        w = mpc_run(p, T, args.every, True, np.random.default_rng(0))
        c = mpc_run(p, T, args.every, False, np.random.default_rng(0))
        # a fresh OSQP setup for each re-solve of the same QPs
        t0 = time.perf_counter()
        for _ in range(3):
            m = osqp.OSQP()
            scale, st = OSQPBackend.settings(o, w.qp)
            m.setup(w.qp.P * scale, w.qp.q * scale, w.qp.A, w._l, w._u, **st)
            m.solve(raise_error=False)
        fresh = (time.perf_counter() - t0) / 3
        med = statistics.median
        print(f"{cond:5s} {len(w.iterations) - 1:9d} {med(w.iterations[1:]):8.0f} "
              f"{med(c.iterations[1:]):8.0f} {med(w.solve_times[1:]) * 1e3:7.2f}ms "
              f"{med(c.solve_times[1:]) * 1e3:7.2f}ms {fresh * 1e3:16.2f}ms")


if __name__ == "__main__":
    main()
