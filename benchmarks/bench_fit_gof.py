"""Benchmark: the goodness-of-fit check of ``ocbounce.studies.fitting.fit_data``.

For each of ``--seeds`` seeds, a recording of ``--impacts`` impacts at g7 is simulated from the
model (n_vel = 0.05 m/s, the first 6 dropped) and from another model (default: the open-loop
ablation, ``feedback="open_loop"``; ``--other n_pos=0.1`` for the full model with another
n_pos), and ``n_vel`` is fitted to each with the default check (``gof_replicates=199``,
``alpha=0.01``). Prints one line per fit (status, estimate, the fit's J, the check's Q and
p-value, the largest |z|), then the pass rate on the model's own data (target >= 90 %) and
the flag rate (status ``misfit``) on the other model's.

Run:  python benchmarks/bench_fit_gof.py [--seeds 20] [--impacts 300] [--other open_loop]
      [--other-only]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ocbounce.simulation.driver import simulate
from ocbounce.studies.fitting import fit_data


def _recording(seed: int, impacts: int, other: str | None):
    kw: dict = {"n_vel": 0.05}
    if other == "open_loop":
        kw["feedback"] = "open_loop"
    elif other is not None:
        name, value = other.split("=")
        kw[name] = float(value)
    tr = simulate("ronsse2010", gravity="g7", impacts=impacts + 6, seed=1000 + seed,
                  record_series=False, progress=False, **kw)
    return tr.impacts.iloc[6:].reset_index(drop=True)


def _fits(label: str, seeds: int, impacts: int, other: str | None, args) -> list[str]:
    statuses = []
    for s in range(seeds):
        data = _recording(s, impacts, other)
        t0 = time.perf_counter()
        res = fit_data(data, ["n_vel"], gravity="g7", bootstrap=args.bootstrap, seed=s,
                       gof_replicates=args.replicates, alpha=args.alpha, n_jobs=args.jobs,
                       progress=False)
        g = res.gof
        z = res.measures.set_index("measure").z.abs()
        print(f"{label:>10s} seed {s:2d}: {res.status:8s} n_vel {res.table.estimate[0]:.4f} "
              f"J {res.objective:8.3g} Q {g.objective if g else float('nan'):8.3g} "
              f"p {g.p_value if g else float('nan'):.3f} "
              f"max|z| {z.max():5.2f} ({z.idxmax()}) {time.perf_counter() - t0:5.1f} s",
              flush=True)
        statuses.append(res.status)
    return statuses


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--impacts", type=int, default=300)
    ap.add_argument("--bootstrap", type=int, default=50)
    ap.add_argument("--replicates", type=int, default=199)
    ap.add_argument("--alpha", type=float, default=0.01)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--other", default="open_loop",
                    help="open_loop, or NAME=VALUE of the full model (e.g. n_pos=0.1)")
    ap.add_argument("--other-only", action="store_true",
                    help="Fit the other model's data only (no pass rate).")
    args = ap.parse_args()
    print(f"{args.seeds} seeds, {args.impacts} impacts at g7, n_vel fitted; "
          f"{args.replicates} replicates, alpha {args.alpha}, bootstrap {args.bootstrap}")
    if not args.other_only:
        own = _fits("model", args.seeds, args.impacts, None, args)
    other = _fits(args.other, args.seeds, args.impacts, args.other, args)
    if not args.other_only:
        passed = np.mean([s == "fitted" for s in own])
        print(f"pass rate on the model's own data: {100 * passed:.0f} % "
              f"({sum(s == 'fitted' for s in own)}/{len(own)}; target >= 90 %)")
    flagged = np.mean([s == "misfit" for s in other])
    print(f"flag rate on data of {args.other}: {100 * flagged:.0f} % "
          f"({sum(s == 'misfit' for s in other)}/{len(other)})")


if __name__ == "__main__":
    main()
