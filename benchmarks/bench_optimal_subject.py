"""Benchmark: the optimal subject of a simulated trial with a sensory channel
(``ocbounce.simulation.joint``) against the certainty-equivalent one.

Printed:

* the Monte Carlo table: at g7, the channel observing r and r_dot with 2 mm and 2 cm/s noise,
  for the delays 0, 22 and 50 ms, one simulated cycle of ``--horizon`` steps after an impact
  (ball out of reach, the nominal initial state known exactly, no internal target noise):
  the joint optimum's predicted expected cost (Todorov's iteration), the mean realized cost
  (discretized Eq 7) of the optimal subject's cycle +- 2 standard errors, that of the
  certainty-equivalent subject on the same motor noise, and their ratio;
* the speed of whole trials (``--impacts`` impacts, g7, 22 ms): the optimal subject (tables
  cached: the second call) against the certainty-equivalent compiled loop, in M steps/s, and
  the time to build the tables once;
* with ``--study``: the study row at g1..g7 for the delays 0, 22 and 50 ms: ball kept or lost
  (impacts done), SD of the apex error and mean period (impacts 6 on), for both subjects.

Run:  python benchmarks/bench_optimal_subject.py [--trials 4000] [--horizon 344]
      [--impacts 846] [--study | --only-study] [--gravities g1,...,g7] [--delays 0,0.022,0.05]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from formulations import ronsse2010  # noqa: E402
from ocbounce import simulate  # noqa: E402
from ocbounce.simulation import joint  # noqa: E402

NOISE = {"position": 0.002, "velocity": 0.02}
DELAYS = (0.0, 0.022, 0.05)


def mc_table(trials: int, horizon: int) -> None:
    print(f"one cycle of {horizon} steps at g7, {trials} trials, channel r/r_dot 2 mm, 2 cm/s")
    print(f"{'delay':>6} {'predicted':>11} {'MC optimal':>11} {'+-2SE':>9} {'rel':>8} "
          f"{'MC CE':>11} {'+-2SE':>9} {'CE/opt':>7} {'time':>6}")
    for d in DELAYS:
        t = time.perf_counter()
        mc = joint.cycle_monte_carlo(ronsse2010.build(gravity="g7", sensory_delay=d,
                                                      sensory_noise=NOISE),
                                     horizon, trials, seed=7)
        mo, so = mc.summary(mc.optimal)
        mce, sce = mc.summary(mc.certainty_equivalent)
        print(f"{1000 * d:4.0f}ms {mc.predicted:11.5e} {mo:11.5e} {so:9.2e} "
              f"{(mo - mc.predicted) / mc.predicted:+8.4f} {mce:11.5e} {sce:9.2e} "
              f"{mce / mo:7.3f} {time.perf_counter() - t:5.0f}s")


def speed(impacts: int) -> None:
    kw = dict(gravity="g7", sensory_delay="apparatus", sensory_noise=NOISE, impacts=impacts,
              seed=3, record_series=False)
    t = time.perf_counter()
    simulate("ronsse2010", subject="optimal", **dict(kw, impacts=2))
    print(f"tables (22 ms, band of 31 horizons) and first call: {time.perf_counter() - t:.1f} s")
    for subject in ("optimal", "certainty_equivalent"):
        simulate("ronsse2010", subject=subject, **dict(kw, impacts=2))  # compiled, cached
        t = time.perf_counter()
        tr = simulate("ronsse2010", subject=subject, **kw)
        el = time.perf_counter() - t
        print(f"{subject:>21}: {tr.status}, {len(tr.impacts)} impacts, {tr.steps} steps in "
              f"{el:.2f} s: {tr.steps / el / 1e6:.3f} M steps/s")


def study(impacts: int, gravities: list[str], delays: list[float]) -> None:
    print(f"study: {impacts} impacts, seed 11, channel r/r_dot 2 mm, 2 cm/s")
    print(f"{'g':>3} {'delay':>6} {'subject':>21} {'status':>10} {'impacts':>7} "
          f"{'SD apex':>8} {'period':>7}")
    for g in gravities:
        for d in delays:
            for subject in ("optimal", "certainty_equivalent"):
                tr = simulate("ronsse2010", gravity=g, sensory_delay=d, sensory_noise=NOISE,
                              impacts=impacts, seed=11, subject=subject, record_series=False)
                im = tr.impacts.iloc[6:]
                print(f"{g:>3} {1000 * d:4.0f}ms {subject:>21} {tr.status:>10} "
                      f"{len(tr.impacts):7d} {im['height_error'].std():8.4f} "
                      f"{im['period'].mean():7.4f}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=4000)
    ap.add_argument("--horizon", type=int, default=344)
    ap.add_argument("--impacts", type=int, default=846)
    ap.add_argument("--study", action="store_true")
    ap.add_argument("--only-study", action="store_true")
    ap.add_argument("--gravities", default="g1,g2,g3,g4,g5,g6,g7")
    ap.add_argument("--delays", default="0,0.022,0.05")
    a = ap.parse_args()
    if not a.only_study:
        mc_table(a.trials, a.horizon)
        speed(a.impacts)
    if a.study or a.only_study:
        study(a.impacts, a.gravities.split(","), [float(d) for d in a.delays.split(",")])


if __name__ == "__main__":
    main()
