"""Benchmark: the simulation's delay-compensated estimator (``ocbounce.simulation.sensory_loop``)
at g7.

Printed:

* the certainty-equivalent approximation: on the fully observed steady horizon (the lqg T*
  from the formulation's cycle), the exact expected cost
  (``ocbounce.numerics.estimation.forward_pass``,
  current-state estimator) of the certainty-equivalent law (the fully observed gains on the
  estimate, what the simulation runs) against the Todorov (2005) joint optimum of law and
  filter (``solve_estimation``), for the delays 0, 22 and 50 ms and two channels: additive
  noise only (position 1 mm, velocity 1 cm/s) and every noise on (the channel of
  ``bench_estimation.py``: plus state-dependent observation noise 0.05 and internal estimation
  noise);
* whole trials (``simulate``, ``--impacts`` impacts at g1 and g7, the channel observing r and
  r_dot with 2 mm and 2 cm/s noise, no delay and the 22-ms delay): steps/s and impacts/s of
  the fully observed compiled loop, of the trial on estimates in the Python loop
  (``ocbounce.simulation.reference``, the loop of the other controllers) and in the compiled loop
  (``ocbounce.simulation.loop``), side by side;
* the speed of the cycle on estimates (``ocbounce.simulation.cycle.cycle`` with an estimator:
  true plant with its motor noise, delayed noisy observations, filter update, prediction
  through the window, u on the estimate), in simulated 2-ms steps per second, without delay
  and with 22 and 100 ms, against the same kernel fully observed on the same plan; best
  of ``--repeat`` batches of ``--trials`` cycles of the lqg plan (the ball out of reach, so
  every cycle runs the plan's whole horizon).

Run:  python benchmarks/bench_sensory_loop.py [--impacts 846] [--trials 3000] [--repeat 3]
      [--no-gap]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from numba import njit

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from formulations import ronsse2010  # noqa: E402
from ocbounce.backends import get_backend  # noqa: E402
from ocbounce.numerics.discretize import augmented_initial_state, cycle_grid, plant_steps  # noqa: E402
from ocbounce.numerics.estimation import (  # noqa: E402
    cycle_system,
    forward_pass,
    fully_observed_gains,
    solve_cycle,
    solve_estimation,
)
from ocbounce.simulation import cycle as cyc  # noqa: E402
from ocbounce.simulation import driver as sim  # noqa: E402
from ocbounce.simulation import sensory_loop as sl  # noqa: E402
from ocbounce.statement.sensing import ObservationModel  # noqa: E402

CHANNELS = {
    "additive": dict(noise_sd=(1e-3, 1e-2)),
    "all noises": dict(noise_sd=(1e-3, 1e-2), state_noise=0.05,
                       estimation_noise=(1e-5, 1e-4, 1e-4)),
}


def channel(kind: str, delay: float) -> ObservationModel:
    return ObservationModel(H=np.eye(3)[:2], outputs=("r", "r_dot"), delay=delay,
                            **CHANNELS[kind])


def ce_gap() -> None:
    problem = ronsse2010.build(gravity="g7")
    grid = cycle_grid(problem, 0.002)
    fo = solve_cycle(problem, grid, None)
    N = fo.n_steps
    z0 = augmented_initial_state(problem, N * grid.dt)[0]
    print(f"certainty equivalence at g7, dt = 2 ms, on the lqg T* = {fo.impact_time:.3f} s "
          f"({N} steps); fully observed cost {fo.cost:.6g}")
    print(f"{'channel':>11} {'delay':>6} {'n':>4} {'CE cost':>12} {'optimal':>12} "
          f"{'CE gap':>9} {'iters':>5} {'conv':>5} {'time':>7}")
    for kind in CHANNELS:
        for delay in (0.0, 0.022, 0.050):
            sys_ = cycle_system(grid, N, channel(kind, delay))
            X0 = sys_.initial_state(z0)
            t0 = time.perf_counter()
            ce = forward_pass(sys_, fully_observed_gains(sys_)[0], X0).cost
            res = solve_estimation(sys_, X0, pattern="current", tol=1e-10, max_iter=200)
            dt_ = time.perf_counter() - t0
            print(f"{kind:>11} {delay * 1e3:4.0f}ms {sys_.n:4d} {ce:12.6g} {res.cost:12.6g} "
                  f"{100 * (ce / res.cost - 1):8.3f}% {res.iterations:5d} "
                  f"{str(res.converged):>5} {dt_:6.1f}s")


@njit(cache=False)
def _batch_est(rng, est, chan, AB, BB, n_imp, gains, target, sqrt_kappa, x0, b0, v0, g, dt,
               trials, ox, oxh, ou):
    N = gains.shape[0]
    eta = np.zeros((N, 2))
    m, P, xh, WA, Wc, Wg, Wfree, iw, Weta = est
    n = x0.shape[0]
    d = WA.shape[0]
    for _ in range(trials):
        for r in range(n):  # reset: at rest at x0
            m[r] = x0[r]
            xh[r] = x0[r]
            for c in range(n):
                P[r, c] = 0.0
        for j in range(d):
            for r in range(n):
                for c in range(n):
                    WA[j, r, c] = 1.0 if r == c else 0.0
                Wc[j, r] = 0.0
                Wg[j, r] = 0.0
                chan[5][j, r] = x0[r]
            Wfree[j] = 0
            Weta[j] = 0
        iw[0], iw[1], iw[2] = 0, d, 0
        eps = np.empty(N)
        for k in range(N):
            eps[k] = rng.standard_normal()
        sl.observe_update(rng, est, chan, x0)
        cyc.cycle(rng, est, chan, AB, BB, n_imp, gains, target, eta, eps, sqrt_kappa,
                  x0.copy(), 0, 1, b0, v0, g, dt, ox, oxh, ou, -1, 0.0)


@njit(cache=False)
def _batch_plain(rng, AB, BB, n_imp, gains, target, sqrt_kappa, x0, b0, v0, g, dt, trials, ox,
                 oxh, ou):
    N = gains.shape[0]
    eta = np.zeros((N, 2))
    for _ in range(trials):
        eps = np.empty(N)
        for k in range(N):
            eps[k] = rng.standard_normal()
        cyc.cycle(None, None, None, AB, BB, n_imp, gains, target, eta, eps, sqrt_kappa,
                  x0.copy(), 0, 1, b0, v0, g, dt, ox, oxh, ou, -1, 0.0)


def speed(trials: int, repeat: int) -> None:
    problem = ronsse2010.build(gravity="g7")
    ctrl = get_backend("lqg").controller(problem)
    p = sim._Plant.of(problem, plant_steps(problem, ctrl.dt))
    x0 = np.array([0.17, 0.9, 0.2])
    plan = ctrl.plan(0.17, 2.6, x0, after_impact=True)
    N = plan.n_steps
    g = float(problem["gravity"])
    ox, oxh, ou = np.empty((N + 1, 3)), np.empty((N + 1, 3)), np.empty(N)
    AB, BB = np.stack([p.Ai, p.Af]), np.stack([p.Bi, p.Bf])
    print(f"\nspeed: {trials} cycles of the lqg plan ({N} steps), best of {repeat}")

    def best(fn) -> float:
        fn(2)
        return min(_timed(fn, trials) for _ in range(repeat))

    t = best(lambda n: _batch_plain(np.random.default_rng(0), AB, BB, p.n_imp,
                                    plan.gains, plan.target, p.sqrt_kappa, x0, 100.0, 0.0, g,
                                    p.dt, n, ox, oxh, ou))
    print(f"  fully observed cycle (cycle):           {trials * N / t / 1e6:6.2f} M steps/s")
    for delay in (0.0, 0.022, 0.100):
        loop = sl.sensory_loop(channel("additive", delay), p.Af, p.dt, x0)

        def run(n, loop=loop):
            _batch_est(np.random.default_rng(0), loop.est, loop.chan, AB, BB, p.n_imp,
                       plan.gains, plan.target, p.sqrt_kappa, x0, 100.0, 0.0, g, p.dt, n, ox,
                       oxh, ou)

        t = best(run)
        print(f"  estimator cycle, delay {delay * 1e3:3.0f} ms (d = {loop.d:2d}): "
              f"{trials * N / t / 1e6:6.2f} M steps/s")


def trial_speed(impacts: int, repeat: int, seed: int) -> None:
    """Whole trials: the fully observed compiled loop, the trial on estimates in the Python loop
    (``ocbounce.simulation.reference``: per-cycle planning and bookkeeping in Python, the cycle
    compiled) and in the compiled loop (``ocbounce.simulation.loop``), side by side."""
    import ocbounce

    noise = {"position": 0.002, "velocity": 0.02}
    print(f"\ntrials: simulate, {impacts} impacts, seed {seed}, series recorded, BLAS on one "
          f"thread; best of {repeat} warm calls")
    print("  'loop': Trial.wall_time (the estimator's set-up and the trial loop); 'call': the "
          "whole simulate() call (statement, controller and gain tables, the trial, the tables)")
    print(f"{'cond':>4} {'channel':>22} {'trial loop':>10} {'status':>9} {'steps':>9} "
          f"{'M steps/s loop':>14} {'M steps/s call':>14} {'impacts/s call':>14}")
    for cond in ("g1", "g7"):
        for delay in (None, 0.0, 0.022):
            kw = {} if delay is None else dict(sensory_noise=noise, sensory_delay=delay)
            label = "fully observed" if delay is None else f"r, r_dot; {delay * 1e3:.0f} ms"
            for mode in (("compiled",) if delay is None else ("python", "compiled")):
                sim._ESTIMATED_LOOP = mode
                ocbounce.simulate(gravity=cond, impacts=5, seed=0, **kw)  # compiled, warm
                best = None
                for _ in range(repeat):  # keep numbers only: a trial kept alive while the
                    t0 = time.perf_counter()  # next runs makes it page-fault fresh memory
                    tr = ocbounce.simulate(gravity=cond, impacts=impacts, seed=seed, **kw)
                    call = time.perf_counter() - t0
                    if best is None or call < best[0]:
                        best = (call, tr.wall_time, tr.steps, len(tr.impacts), tr.status)
                    del tr
                call, loop, steps, n_imp, status = best
                print(f"{cond:>4} {label:>22} {mode:>10} {status:>9} {steps:9,d} "
                      f"{steps / loop / 1e6:14.2f} {steps / call / 1e6:14.2f} "
                      f"{n_imp / call:14,.0f}")
    sim._ESTIMATED_LOOP = "compiled"


def _timed(fn, n: int) -> float:
    t0 = time.perf_counter()
    fn(n)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=3000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-gap", action="store_true", help="skip the certainty-equivalence "
                    "table (~1 min)")
    ap.add_argument("--impacts", type=int, default=846, help="impacts of the whole trials")
    ap.add_argument("--seed", type=int, default=2, help="seed of the whole trials (at g1 with "
                    "the 22-ms delay seeds 1 and 3 lose the ball, 2 completes)")
    args = ap.parse_args()
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        trial_speed(args.impacts, args.repeat, args.seed)
    speed(args.trials, args.repeat)
    if not args.no_gap:
        print()
        ce_gap()


if __name__ == "__main__":
    main()
