"""Benchmark: the cycle with the estimator (``ocbounce.numerics.estimation``) at g7 on the 2-ms
grid.

Printed:

* the compiled closed loop (``ocbounce.numerics.estimation_kernels.closed_loop_batch``): simulated
  2-ms steps per second with every noise on (control-dependent, additive and state-dependent
  observation noise, internal estimation noise), without delay (n = 6) and with the 22-ms
  display delay (n = 39), best of ``--repeat`` batches;
* one horizon's law/filter iteration (the lqg T*): time, iterations, cost;
* the free-time scan over every admissible grid horizon, warm-started and cold (each horizon
  re-solved from the fully observed law): the time of each, the largest relative difference
  of their costs and whether they choose the same T* (without delay; ``--delay`` adds the
  22-ms delay on the +-``--window`` grid horizons about the lqg T*, ~1.5 s per horizon);
* the branch and bound over every horizon (``search="bound"``, the default of ``solve_cycle``
  and of the lqg backend): horizons solved, time, T*, and against solving every horizon.

Run:  python benchmarks/bench_estimation.py [--trials 20000] [--repeat 3] [--delay] [--window 10]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from formulations import ronsse2010  # noqa: E402
from ocbounce.numerics.discretize import augmented_initial_state, cycle_grid  # noqa: E402
from ocbounce.numerics.estimation import cycle_system, solve_cycle, solve_estimation  # noqa: E402
from ocbounce.numerics.estimation_kernels import closed_loop_batch, cycle_noise  # noqa: E402
from ocbounce.statement.sensing import ObservationModel, apparatus_delay  # noqa: E402


def channel(delay: float) -> ObservationModel:
    return ObservationModel(H=np.eye(3)[:2], outputs=("r", "r_dot"), noise_sd=(1e-3, 1e-2),
                            state_noise=0.05, estimation_noise=(1e-5, 1e-4, 1e-4), delay=delay)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=20_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--delay", action="store_true", help="also scan with the 22-ms delay")
    ap.add_argument("--window", type=int, default=10,
                    help="half-width (grid steps) of the delayed scan about the lqg T*")
    args = ap.parse_args()
    problem = ronsse2010.build(gravity="g7")
    grid = cycle_grid(problem, 0.002)
    fo = solve_cycle(problem, grid, None)
    N = fo.n_steps
    print(f"g7, dt = 2 ms, lqg T* = {fo.impact_time:.3f} s ({N} steps), "
          f"fully observed cost {fo.cost:.10g}")
    z0 = augmented_initial_state(problem, N * grid.dt)[0]
    for delay in (0.0, apparatus_delay()):
        obs = channel(delay)
        sys_ = cycle_system(grid, N, obs)
        X0 = sys_.initial_state(z0)
        t0 = time.perf_counter()
        res = solve_estimation(sys_, X0, pattern="current")
        t_solve = time.perf_counter() - t0
        print(f"\ndelay {delay * 1e3:.0f} ms (n = {sys_.n}): one horizon solved in "
              f"{t_solve:.3f} s, {res.iterations} iterations, converged {res.converged}, "
              f"cost {res.cost:.10g} (+{100 * (res.cost / fo.cost - 1):.2f} % over lqg)")
        data = cycle_noise(sys_)
        closed_loop_batch(sys_, res.L, res.K, X0, 10, noise=data, seed=0)  # load the kernel
        best = np.inf
        for r in range(args.repeat):
            t0 = time.perf_counter()
            costs, _, _ = closed_loop_batch(sys_, res.L, res.K, X0, args.trials, noise=data,
                                            seed=r)
            best = min(best, time.perf_counter() - t0)
        se = costs.std(ddof=1) / np.sqrt(costs.size)
        print(f"  closed loop: {args.trials * N / best / 1e6:.2f} M steps/s "
              f"({args.trials} trials x {N} steps in {best:.3f} s); Monte Carlo cost "
              f"{costs.mean():.6g} +- {se:.2g} vs predicted {res.cost:.6g} "
              f"(z = {(costs.mean() - res.cost) / se:+.2f})")
    for delay in (0.0, apparatus_delay()) if args.delay else (0.0,):
        obs = channel(delay)
        Ns = None if delay == 0 else np.arange(N - args.window, N + args.window + 1)
        t0 = time.perf_counter()
        warm = solve_cycle(problem, grid, obs, warm_start=True, horizons=Ns, search="scan")
        t_warm = time.perf_counter() - t0
        t0 = time.perf_counter()
        cold = solve_cycle(problem, grid, obs, warm_start=False, horizons=Ns, search="scan")
        t_cold = time.perf_counter() - t0
        diff = np.abs(warm.costs - cold.costs).max() / cold.costs.min()
        edge = " (on the edge of the scanned horizons)" if warm.scan.best in (
            0, warm.horizons.size - 1) else ""
        print(f"\nscan with delay {delay * 1e3:.0f} ms over {warm.horizons.size} horizons: "
              f"warm {t_warm:.2f} s ({warm.scan.iterations.sum()} iterations), cold "
              f"{t_cold:.2f} s ({cold.scan.iterations.sum()} iterations); largest relative "
              f"cost difference {diff:.2e}; T* warm {warm.impact_time:.3f} s, cold "
              f"{cold.impact_time:.3f} s{edge}, lqg {fo.impact_time:.3f} s; all converged "
              f"{warm.converged and cold.converged}")
    for delay in (0.0, apparatus_delay()) if args.delay else (0.0,):
        obs = channel(delay)
        t0 = time.perf_counter()
        bnd = solve_cycle(problem, grid, obs, search="bound")
        t_bnd = time.perf_counter() - t0
        line = (f"\nbranch and bound, delay {delay * 1e3:.0f} ms, all {bnd.horizons.size} "
                f"horizons: {np.isfinite(bnd.costs).sum()} solved in {t_bnd:.2f} s, T* "
                f"{bnd.impact_time:.3f} s, cost {bnd.cost:.10g}")
        if delay == 0:
            t0 = time.perf_counter()
            full = solve_cycle(problem, grid, obs, search="scan")
            t_full = time.perf_counter() - t0
            line += (f"; every horizon solved: {t_full:.2f} s, T* {full.impact_time:.3f} s, "
                     f"relative cost difference {abs(bnd.cost - full.cost) / full.cost:.1e} "
                     f"(ratio {t_full / t_bnd:.1f}x)")
        print(line)


if __name__ == "__main__":
    main()
