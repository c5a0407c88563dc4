"""Benchmark: ``ocbounce.studies.fitting.fit_data`` with ``n_jobs=1`` against ``n_jobs=2``.

A synthetic recording (846 impacts at g7, n_vel = 0.05 m/s, seed 1) is fitted for ``n_vel``
with 200 bootstrap replicates, interleaved A/B runs in this process (the first fit, which
loads the compiled kernels, is not counted). Prints each run's wall time and the 1-minute load
average before it, then the medians and their ratio; the estimates and intervals of the two
settings are the same numbers (each simulation's seed is fixed by its stream).

Run:  python benchmarks/bench_fit_jobs.py [--repeat 3] [--bootstrap 200]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

from ocbounce.simulation.driver import simulate
from ocbounce.studies.fitting import fit_data


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--bootstrap", type=int, default=200)
    args = ap.parse_args()
    tr = simulate("ronsse2010", gravity="g7", impacts=846, seed=1, n_vel=0.05,
                  record_series=False, progress=False)
    data = tr.impacts.iloc[6:]
    kw = dict(gravity="g7", bootstrap=args.bootstrap, seed=0, progress=False)
    fit_data(data.iloc[:100], ["n_vel"], bootstrap=2, gravity="g7", progress=False)  # warm-up
    walls: dict[int, list[float]] = {1: [], 2: []}
    tables = {}
    for i in range(args.repeat):
        for jobs in ((1, 2) if i % 2 == 0 else (2, 1)):
            load = os.getloadavg()[0]
            t0 = time.perf_counter()
            res = fit_data(data, ["n_vel"], n_jobs=jobs, **kw)
            walls[jobs].append(time.perf_counter() - t0)
            tables[jobs] = res.table
            print(f"run {i + 1} n_jobs={jobs}: wall {walls[jobs][-1]:6.2f} s  load before "
                  f"{load:.2f}  ({res.evaluations} objective evaluations)", flush=True)
    med = {j: statistics.median(w) for j, w in walls.items()}
    print(f"median wall: n_jobs=1 {med[1]:.2f} s, n_jobs=2 {med[2]:.2f} s; ratio "
          f"{med[2] / med[1]:.2f}; same table: {tables[1].equals(tables[2])}")
    print(tables[2].to_string(index=False))


if __name__ == "__main__":
    main()
