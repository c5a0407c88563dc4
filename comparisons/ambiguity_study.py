"""The paper's ambiguous choices: the same metrics under each reading, as one table.

Each row changes one reading of design notes section 6 from the defaults (first row) and runs
the reproduction (full model and open-loop ablation); the columns are the measures behind the
fidelity targets and how many of those targets the reading meets.

Run:  python -m comparisons.ambiguity_study --out results/ambiguity [--impacts 846]
Writes ``ambiguity.csv`` and ``ambiguity.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from comparisons._common import write_table
from ocbounce.studies.reproduce import reproduce

READINGS: list[tuple[str, dict]] = [
    ("defaults", {}),
    ("energy weight on the integral (not per step)", {"energy_cost": "integral"}),
    ("rest weight per step (not on the integral)", {"rest_cost": "per_step"}),
    ("Eq 10 noise as a Brownian increment (sqrt(dt))", {"signal_noise_scaling": "brownian"}),
    ("n_pos, n_vel as variances", {"internal_noise_scale": "variance"}),
    ("internal noise drawn once per cycle", {"internal_noise_redraw": "cycle"}),
]


def study(out: Path, impacts: int = 846, gravity: str = "all", seed: int = 2010,
          n_jobs: int | None = None) -> pd.DataFrame:
    rows = []
    for label, opts in READINGS:
        rep = reproduce(out / _slug(label), gravity=gravity, impacts=impacts, seed=seed,
                        n_jobs=n_jobs, progress=False, figures=False, **opts)
        s = rep.summary.set_index("gravity")
        c = rep.comparison
        row = {"reading": label,
               "options": ", ".join(f"{k}={v}" for k, v in opts.items()) or "-",
               "completed": all(r.get("status") == "completed" for r in rep.runs)}
        if len(c):
            row["max |T - Table 3| %"] = 100 * c["period_rel_diff"].abs().max()
            row["SD HE max |rel diff| % (g1-g5)"] = 100 * c.loc[
                c.condition.isin(["g1", "g2", "g3", "g4", "g5"]), "sd_he_rel_diff"].abs().max()
        row["SD HE g1..g7 (mm)"] = " / ".join(f"{v:.0f}" for v in s["sd_he_mm"])
        row["V/HE / Eq 13"] = " / ".join(f"{v:.2f}" for v in s["vhe_gain"] / s["vhe_gain_eq13"])
        row["max |AC-1|"] = float(s["ac1"].abs().max())
        if len(s) > 1:
            row["AP g7, g1 (%)"] = f"{s['ap_pct'].iloc[-1]:.0f}, {s['ap_pct'].iloc[0]:.0f}"
            row["RA g7/g1"] = float(s["ra_cm"].iloc[-1] / s["ra_cm"].iloc[0])
        if len(rep.ablation):
            row["ablation SD HE +%"] = (f"{rep.ablation.sd_he_increase_pct.min():.0f}.."
                                        f"{rep.ablation.sd_he_increase_pct.max():.0f}")
            row["ablation AC-1"] = f"{rep.ablation.ac1.min():.2f}..{rep.ablation.ac1.max():.2f}"
        row["targets met"] = f"{sum(v[0] for v in rep.checks.values())}/{len(rep.checks)}"
        rows.append(row)
    df = pd.DataFrame(rows)
    write_table(df, out, "ambiguity", "The paper's ambiguous readings",
                f"{impacts} impacts per condition, gravity {gravity}, seed {seed}.")

    return df


def _slug(label: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in label.lower())[:40]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--impacts", type=int, default=846)
    ap.add_argument("--gravity", default="all")
    ap.add_argument("--seed", type=int, default=2010)
    ap.add_argument("--jobs", type=int, default=None)
    a = ap.parse_args()
    df = study(a.out, a.impacts, a.gravity, a.seed, a.jobs)
    print(df.to_string(index=False))


if __name__ == "__main__":
    main()
