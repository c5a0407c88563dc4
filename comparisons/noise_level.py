"""The signal-dependent noise level c against T* and the gains (lqg).

Run:  python -m comparisons.noise_level --out results/noise_level
Writes ``noise_level.csv/.md`` and ``noise_level.png`` (T*, expected cost, and the peak of the
target gains L_4, L_5 per c, for g1, g4, g7).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

import ocbounce
from comparisons._common import write_table
from formulations import ronsse2010 as R

CS = (0.0, 0.5, 1.0, 1.3, 2.0, 3.0)


def study(out: Path, conditions=("g1", "g4", "g7"), cs=CS) -> pd.DataFrame:
    rows = []
    for cond in conditions:
        for c in cs:
            s = ocbounce.solve(R.build(cond, signal_noise=c), "lqg")
            L = s.extras["gains"]
            rows.append(dict(condition=cond, c=c, impact_time=s.impact_time, cost=s.cost,
                             noise_cost=s.cost - s.extras["nominal_cost"],
                             peak_L1=float(np.abs(L[:, 0]).max()),
                             peak_L4=float(np.abs(L[:, 3]).max()),
                             peak_L5=float(np.abs(L[:, 4]).max()),
                             final_L5=float(L[-1, 4])))
    df = pd.DataFrame(rows)
    write_table(df, out, "noise_level", "Signal-dependent noise c against T* and the gains")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.5))
    for cond, g in df.groupby("condition"):
        axes[0].plot(g.c, g.impact_time, "o-", label=cond)
        axes[1].plot(g.c, g.cost, "o-", label=cond)
        axes[2].plot(g.c, g.peak_L5, "o-", label=cond)
    for ax, lab in zip(axes, ["T* (s)", "expected cost", "peak |L5|"], strict=True):
        ax.set(xlabel="c", ylabel=lab)
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(out / "noise_level.png", dpi=130)
    plt.close(fig)
    return df


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    print(study(a.out).to_string(index=False))


if __name__ == "__main__":
    main()
