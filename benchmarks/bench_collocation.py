"""Benchmark: collocation setup and solve time per cycle, cold and warm-started.

The symbolic NLP is built once per statement and mesh; every later cycle re-solves it with new
numbers. Printed side by side for each condition: the one-off build, a cold re-solve (Hermite
initial guess), a warm re-solve from the previous cycle's solution (same mesh: primal and dual
start), and a warm start from the lqg solution; each cycle perturbs the ball velocity by up to
``--perturbation`` (relative, default 2 %).

Run:  python benchmarks/bench_collocation.py [--conditions g7,g4,g1] [--cycles 10]
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.backends.collocation import CollocationBackend


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conditions", default="g7,g4,g1")
    ap.add_argument("--cycles", type=int, default=10)
    ap.add_argument("--perturbation", type=float, default=0.02,
                    help="relative change of the ball velocity from one cycle to the next")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    print(f"{'cond':5s} {'build':>8s} {'cold solve':>11s} {'cold it':>8s} {'warm solve':>11s} "
          f"{'warm it':>8s} {'from lqg':>9s} {'lqg it':>7s} {'lqg solve':>10s} "
          f"{'setup/cycle':>11s}")
    for cond in args.conditions.split(","):
        be = CollocationBackend()
        p = R.build(cond, signal_noise=0.0)
        first = be.solve(p)
        build = first.setup_time
        cold_t, cold_i, warm_t, warm_i, lq_t, lq_i, lq_solve, setups = ([] for _ in range(8))
        prev = first
        for _ in range(args.cycles):
            factor = 1 + args.perturbation * rng.uniform(-1, 1)
            q = p.with_parameters(ball_velocity=p["ball_velocity"] * factor)
            c = be.solve(q)
            w = be.solve(q, warm_start=prev)
            lq = ocbounce.solve(q, "lqg", cost_discretization="exact")
            wl = be.solve(q, warm_start=lq)
            assert abs(c.impact_time - w.impact_time) < 1e-7 and c.extras["built"] is False
            cold_t.append(c.solve_time)
            cold_i.append(c.extras["iterations"])
            warm_t.append(w.solve_time)
            warm_i.append(w.extras["iterations"])
            lq_t.append(wl.solve_time)
            lq_i.append(wl.extras["iterations"])
            lq_solve.append(lq.setup_time + lq.solve_time)
            setups.append(c.setup_time)
            prev = w
        med = statistics.median
        print(f"{cond:5s} {build:7.2f}s {med(cold_t) * 1e3:9.1f}ms {med(cold_i):8.0f} "
              f"{med(warm_t) * 1e3:9.1f}ms {med(warm_i):8.0f} {med(lq_t) * 1e3:7.1f}ms "
              f"{med(lq_i):7.0f} {med(lq_solve) * 1e3:8.1f}ms {med(setups) * 1e3:9.2f}ms")


if __name__ == "__main__":
    main()
