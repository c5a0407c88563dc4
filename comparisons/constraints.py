"""Constrained against unconstrained: no early contact (with clearances) and force bounds.

For each condition: does the unconstrained optimum violate the constraint, and what do the
constrained solutions of osqp and collocation cost and choose for T*?

Run:  python -m comparisons.constraints --out results/constraints
Writes ``constraints.csv/.md``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

import ocbounce
from comparisons._common import write_table
from formulations import ronsse2010 as R
from ocbounce.statement.problem import bound, no_early_contact


def _violation(p, sol, kind, value, end=0.0) -> float:
    t, X = sol.time, sol.states
    if kind == "no_early_contact":
        b, _ = p.ball_at(t)
        m = (t >= p.impact_duration) & (t < sol.impact_time - max(end, 1e-12))
        return float(np.max(X[0][m] - (b[m] - value)))  # > 0: violated
    return float(np.abs(X[2]).max() - value)


def study(out: Path, conditions=None) -> pd.DataFrame:
    """One row per condition and constraint case."""
    rows = []
    for cond in conditions or R.GRAVITY_CONDITIONS:
        p = R.build(cond, signal_noise=0.0)
        free = ocbounce.solve(p, "osqp", cost_discretization="exact")
        fpeak = float(np.abs(free.states[2]).max())
        # clearances hold until 10 ms before the impact (a clearance up to the impact
        # contradicts the contact; see ocbounce.statement.problem.no_early_contact)
        cases = [("no_early_contact", 0.0, 0.0), ("no_early_contact", 0.02, 0.01),
                 ("no_early_contact", 0.05, 0.01), ("force_bound", 0.8 * fpeak, 0.0)]
        for kind, v, end in cases:
            c = (no_early_contact(p.symbols, margin=v, end=end) if kind == "no_early_contact"
                 else bound(p.symbols, "f", -v, v))
            q = p.with_constraint(c)
            row = dict(condition=cond, constraint=kind, value=v, until_before_impact_s=end,
                       unconstrained_violation=_violation(p, free, kind, v, end),
                       unconstrained_T=free.impact_time, unconstrained_cost=free.cost)
            for be, o in (("osqp", {"cost_discretization": "exact"}), ("collocation", {})):
                s = ocbounce.solve(q, be, **o)
                row[f"{be}_status"] = s.status.name.lower()
                row[f"{be}_T"] = s.impact_time
                row[f"{be}_cost_increase"] = s.cost / free.cost - 1
            rows.append(row)
    df = pd.DataFrame(rows)
    write_table(df, out, "constraints", "Constrained vs unconstrained cycles",
                "unconstrained_violation > 0 means the unconstrained optimum breaks the "
                "constraint (m for no early contact, N for the force bound).")
    return df


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--conditions", default="all", help="all or e.g. g1,g7")
    a = ap.parse_args()
    conds = None if a.conditions == "all" else a.conditions.split(",")
    print(study(a.out, conds).to_string(index=False))


if __name__ == "__main__":
    main()
