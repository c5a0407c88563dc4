"""All seven gravity conditions x all backends: T*, cost, agreement and timings.

Run:  python -m comparisons.all_conditions --out results/all_conditions
Writes ``all_conditions.csv/.md`` (one row per condition and backend), the agreement of every
pair (``agreement.csv/.md``) and one comparison figure per condition.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from comparisons._common import write_table
from formulations import ronsse2010 as R
from ocbounce.studies.comparison import compare


def study(out: Path, conditions=None) -> tuple[pd.DataFrame, pd.DataFrame]:
    rows, pairs = [], []
    for cond in conditions or R.GRAVITY_CONDITIONS:
        comp = compare(R.build(cond))
        for _, r in comp.table.iterrows():
            rows.append({"condition": cond, **r.to_dict()})
        for _, r in comp.pairs.iterrows():
            pairs.append({"condition": cond, **r.to_dict()})
        for name, why in comp.refusals.items():
            rows.append({"condition": cond, "backend": name, "status": f"not run: {why}"})
        out.mkdir(parents=True, exist_ok=True)
        comp.plot(out / f"compare_{cond}.png")
    df, pf = pd.DataFrame(rows), pd.DataFrame(pairs)
    write_table(df, out, "all_conditions", "All conditions x all backends",
                "Deterministic cycle (signal_noise = 0), exact cost integration on the grid.")
    write_table(pf, out, "agreement", "Agreement of every pair of backends")
    return df, pf


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    df, pf = study(a.out)
    print(pf[["condition", "pair", "dT_s", "dcost_rel", "ok"]].to_string(index=False))


if __name__ == "__main__":
    main()
