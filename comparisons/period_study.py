"""What sets the steady cycle period: the noiseless period under each reading, and elasticities.

The mean period of the model is, to within a few ms, the period of the noiseless closed loop's
period-1 pattern (the noise shifts it by -2 ms at g6). This study measures that period at every
gravity condition

* under each reading of the model the paper leaves open (rows of ``periods.csv``): the cost
  rule of the LQG backend, the brake of the impact phase, the rest and energy weights'
  readings; and
* its local sensitivity to every parameter of Table 2 (``elasticities.csv``): the elasticity
  ``d ln T* / d ln p`` of the discrete layer's choice ``T*`` from the steady state, by central
  differences of +-10 % (+-20 % for ``impact_duration``, to keep whole 2-ms steps).

The periods are compared with Table 3 (human means) and Table 1 (nominal periods).

Run:  python -m comparisons.period_study --out results/period [--gravity g6,g7]
Writes ``periods.csv``, ``periods.md``, ``elasticities.csv`` and ``elasticities.md``.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pandas as pd

import ocbounce
from comparisons._common import write_table
from formulations import ronsse2010 as R
from ocbounce.simulation.driver import simulate

#: ``(label, build options, controller options)``; the first row is the default model.
READINGS: list[tuple[str, dict, dict]] = [
    ("defaults", {}, {}),
    ("LQG cost integrated exactly over each step", {}, {"cost_discretization": "exact"}),
    ("control grid dt = 1 ms (weights per paper_dt step)", {}, {"dt": 0.001}),
    ("no brake after impact (damping x1)", {"impact_damping_factor": 1.0}, {}),
    ("rest weight per step", {"rest_cost": "per_step"}, {}),
    ("energy weight on the integral", {"energy_cost": "integral"}, {}),
]

#: Table 2 parameters whose elasticity is measured.
PARAMETERS = ["w_rest_coefficient", "w_energy", "signal_noise", "time_constant", "inertia",
              "damping", "rest_position", "impact_damping_factor", "impact_duration",
              "w_position", "w_velocity", "restitution"]

_QUIET = dict(signal_noise=0.0, n_pos=0.0, n_vel=0.0)


def steady_cycle(condition: str, impacts: int = 30, controller_options: dict | None = None,
                 **build: float | str):
    """The noiseless closed loop's period-1 pattern: its period (s) and last impact.

    Noiseless as in :func:`ocbounce.simulation.driver.steady_impact_target`: ``c``, ``n_pos`` and
    ``n_vel`` are zero (the effect of ``c`` on the recursion alone is in the elasticities).
    Returns ``(NaN, None)`` if the loop did not settle.
    """
    quiet = R.build(condition, **build).with_parameters(**_QUIET)
    tr = simulate(quiet, impacts=impacts, seed=0, record_series=False,
                  controller_options=controller_options)
    if tr.status != "completed":
        return float("nan"), None
    im = tr.impacts
    return float(im["period"].iloc[-5:].mean()), im.iloc[-1]


def periods(conditions: list[str], impacts: int = 30) -> pd.DataFrame:
    """The steady period per reading and condition, against Tables 1 and 3."""
    rows = []
    for label, build, copts in READINGS:
        row: dict[str, object] = {"reading": label}
        worst = 0.0
        for c in conditions:
            T, _ = steady_cycle(c, impacts, copts, **build)
            human = R.HUMAN_DATA[c]["mean_period_ms"] / 1000
            rel = T / human - 1
            row[f"{c} T (ms)"] = round(1000 * T, 1)
            row[f"{c} vs Table 3 (%)"] = round(100 * rel, 2)
            worst = max(worst, abs(rel)) if math.isfinite(rel) else math.inf
        row["max |vs Table 3| (%)"] = round(100 * worst, 2)
        rows.append(row)
    ref = {"reading": "Table 3 (human)"}
    ref.update({f"{c} T (ms)": R.HUMAN_DATA[c]["mean_period_ms"] for c in conditions})
    ref1 = {"reading": "Table 1 (nominal)"}
    ref1.update({f"{c} T (ms)": 1000 * R.TABLE1_PERIODS[c] for c in conditions})
    return pd.DataFrame(rows + [ref, ref1])


def elasticities(conditions: list[str], step: float = 0.1) -> pd.DataFrame:
    """``d ln T* / d ln p`` of one cycle planned from the noiseless steady state."""
    rows = []
    states = {}
    for c in conditions:
        _, im = steady_cycle(c)
        states[c] = dict(ball=(im.ball_position, im.ball_velocity_after),
                         racket=(im.racket_position, im.racket_velocity, im.racket_force))

    def t_star(c: str, **ov: float) -> float:
        return ocbounce.solve(R.build(c, **states[c], **ov), "lqg").impact_time

    base = {c: t_star(c) for c in conditions}
    rows.append({"parameter": "T* (ms)", **{c: round(1000 * base[c], 2) for c in conditions}})
    defaults = {k: p.value for k, p in R.PARAMETERS.items()}
    for name in PARAMETERS:
        v = defaults[name]
        # the impact phase must stay a whole number of 2-ms steps
        h = 0.2 if name == "impact_duration" else step
        row: dict[str, object] = {"parameter": name}
        for c in conditions:
            up = t_star(c, **{name: v * (1 + h)})
            down = t_star(c, **{name: v * (1 - h)})
            row[c] = round(float(np.log(up / down) / np.log((1 + h) / (1 - h))), 4)
        rows.append(row)
    return pd.DataFrame(rows)


def study(out: Path, conditions: list[str] | None = None,
          impacts: int = 30) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Both tables, written into ``out``; returns ``(periods, elasticities)``."""
    conds = list(conditions or R.GRAVITY_CONDITIONS)
    p = periods(conds, impacts)
    write_table(p, out, "periods", "Noiseless steady period under each reading",
                "Period of the period-1 pattern of the noiseless closed loop (mean of the last "
                "5 of the impacts), against the human means of Table 3.")
    e = elasticities(conds)
    write_table(e, out, "elasticities", "Elasticity of T* to the parameters of Table 2",
                "d ln T* / d ln p of one cycle planned from the noiseless steady state "
                "(central differences, +-10 %; +-20 % for impact_duration).")
    return p, e


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("results/period"))
    ap.add_argument("--gravity", default="all", help="conditions, e.g. g6,g7 (default all)")
    ap.add_argument("--impacts", type=int, default=30)
    a = ap.parse_args(argv)
    conds = list(R.GRAVITY_CONDITIONS) if a.gravity == "all" else a.gravity.split(",")
    p, e = study(a.out, conds, a.impacts)
    print(p.to_string(index=False))
    print(e.to_string(index=False))


if __name__ == "__main__":
    main()
