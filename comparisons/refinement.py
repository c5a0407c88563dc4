"""Refinement: T* and the cost as the grid step (lqg, osqp) and the mesh (collocation) shrink.

Run:  python -m comparisons.refinement --out results/refinement [--condition g7]
Writes ``refinement.csv/.md`` and ``refinement.png`` (errors against the finest collocation
solution, log-log, with the observed orders).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

import ocbounce
from comparisons._common import write_table
from formulations import ronsse2010 as R

DTS = (0.005, 0.0025, 0.002, 0.001, 0.0005)
STEPS = (0.04, 0.02, 0.01, 0.005)


def study(out: Path, condition: str = "g7", dts=DTS, steps=STEPS) -> pd.DataFrame:
    p = R.build(condition, signal_noise=0.0)
    ref = ocbounce.solve(p, "collocation", degree=4, step=min(steps) / 2)
    rows = []
    for dt in dts:
        for cost in ("exact", "per_step"):
            s = ocbounce.solve(p, "lqg", dt=dt, cost_discretization=cost)
            rows.append(dict(backend="lqg", setting=f"dt={dt:g}", h=dt, cost_rule=cost,
                             impact_time=s.impact_time, cost=s.cost))
        s = ocbounce.solve(p, "osqp", dt=dt, cost_discretization="exact")
        rows.append(dict(backend="osqp", setting=f"dt={dt:g}", h=dt, cost_rule="exact",
                         impact_time=s.impact_time, cost=s.cost))
    for deg in (2, 3):
        for h in steps:
            s = ocbounce.solve(p, "collocation", degree=deg, step=h)
            rows.append(dict(backend=f"collocation d={deg}", setting=f"step={h:g}", h=h,
                             cost_rule="quadrature", impact_time=s.impact_time, cost=s.cost))
    df = pd.DataFrame(rows)
    df["dT_us"] = 1e6 * (df.impact_time - ref.impact_time)
    df["dcost_rel"] = df.cost / ref.cost - 1
    write_table(df, out, "refinement", f"Refinement ({condition}, c = 0)",
                f"Reference: collocation degree 4, step {min(steps) / 2:g} s "
                f"(T* = {ref.impact_time:.9f} s, cost {ref.cost:.9e}).")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for (b, rule), g in df.groupby(["backend", "cost_rule"]):
        for ax, col in zip(axes, ["dT_us", "dcost_rel"], strict=True):
            y = np.abs(g[col].to_numpy())
            ax.loglog(g.h, np.where(y > 0, y, np.nan), "o-", label=f"{b} ({rule})")
    axes[0].set(xlabel="dt or mesh step (s)", ylabel="|T* - T*_ref| (us)")
    axes[1].set(xlabel="dt or mesh step (s)", ylabel="|J/J_ref - 1|")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "refinement.png", dpi=130)
    plt.close(fig)
    return df


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--condition", default="g7")
    a = ap.parse_args()
    print(study(a.out, a.condition).to_string(index=False))


if __name__ == "__main__":
    main()
