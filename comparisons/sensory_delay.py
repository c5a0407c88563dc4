"""The paper's measures against a sensory delay and observation noise (simulated trials).

The paper's continuous layer sees the racket state exactly and at once. Here the racket's
position and velocity reach the controller late (``sensory_delay``: 0 to 150 ms; the apparatus
alone adds 22 ms, METHODS) and noisy (``sensory_noise``, SD per sample), the state is estimated
by a delay-compensated Kalman filter and the paper's gains act on the estimate (see
docs/estimation.md, "Simulation with a sensory channel"); the discrete layer (Eq 6, with the
target noise of Eq 12) is unchanged. For each gravity condition, delay and noise level one
846-impact trial (the paper's length; same seed for every row, common random numbers) gives
SD HE, the mean and SD of the period, V/HE, AC-1 and AP.

Which of the paper's fits survive a realistic delay: the table marks each measure within the
paper's own fidelity band of Table 3 (SD HE within 25 %, mean period within 3 %, as in
``reproduce``). Which parameter would have to change to restore Table 3: for each delay, the
target-noise SD ``n_vel`` (Eq 12) that brings SD HE back to Table 3, found by bisection on
common random numbers (SD HE grows with n_vel), is reported beside the paper's 0.08 m/s.

Run:  python -m comparisons.sensory_delay --out docs/studies/sensory_delay
Writes ``sensory_delay.csv/.md``, ``restore_n_vel.csv/.md`` and ``sensory_delay.png``.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

import ocbounce
from comparisons._common import write_table
from formulations import ronsse2010 as R
from ocbounce.results.metrics import summarize

DELAYS = (0.0, 0.022, 0.05, 0.1, 0.15)
NOISES = ({"position": 0.002, "velocity": 0.02}, {"position": 0.01, "velocity": 0.1})
MEASURES = ("sd_he_mm", "mean_period_ms", "sd_period_ms", "vhe_gain", "ac1", "ap_pct")


def run(cond: str, delay: float | None, noise: dict | None, *, impacts: int = 846,
        seed: int = 1, **build: float) -> dict[str, float]:
    """The summary measures of one trial (``delay=None``: no sensory channel at all)."""
    kw = {} if delay is None else dict(sensory_delay=delay, sensory_noise=noise)
    tr = ocbounce.simulate(gravity=cond, impacts=impacts, seed=seed, record_series=True,
                           **kw, **build)
    if tr.status != "completed":
        return {m: np.nan for m in MEASURES} | {"status": tr.status}
    s = summarize(tr)
    return {m: float(s[m]) for m in MEASURES} | {"status": tr.status}


def restore_n_vel(cond: str, delay: float, noise: dict, *, impacts: int = 846, seed: int = 1,
                  hi: float = 0.24, iterations: int = 7) -> float:
    """The ``n_vel`` (m/s) that gives Table 3's SD HE at this delay (NaN if none in [0, hi]).

    Bisection: SD HE increases with the target noise n_vel (Eq 12); with common random
    numbers (one seed) the relation is monotone up to the trial's own sampling noise. A trial
    that loses the ball counts as above the target.
    """
    target = R.HUMAN_DATA[cond]["sd_he_mm"]

    def f(n_vel: float) -> float:
        return run(cond, delay, noise, impacts=impacts, seed=seed, n_vel=n_vel)["sd_he_mm"]

    def above(n_vel: float) -> bool:  # a lost ball counts as too variable
        v = f(n_vel)
        return not v < target

    if above(0.0) or not above(hi):
        return float("nan")
    lo = 0.0
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        if above(mid):
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)


def study(out: Path, conditions: Sequence[str] = ("g1", "g4", "g7"),
          delays: Sequence[float] = DELAYS, noises: Sequence[dict] = NOISES,
          impacts: int = 846, seed: int = 1, restore: bool = True) -> pd.DataFrame:
    """Run the study; write the tables and the figure; return the measures table."""
    rows = []
    for cond in conditions:
        human = R.HUMAN_DATA[cond]
        base = run(cond, None, None, impacts=impacts, seed=seed)
        rows.append(dict(condition=cond, delay_ms=np.nan, position_sd_mm=np.nan,
                         velocity_sd_mm_s=np.nan, **base))
        for noise in noises:
            for delay in delays:
                r = run(cond, delay, noise, impacts=impacts, seed=seed)
                rows.append(dict(condition=cond, delay_ms=1e3 * delay,
                                 position_sd_mm=1e3 * noise["position"],
                                 velocity_sd_mm_s=1e3 * noise["velocity"], **r))
        for r in rows:
            if r["condition"] == cond:
                r["sd_he_within_25pct"] = bool(abs(r["sd_he_mm"] / human["sd_he_mm"] - 1)
                                               <= 0.25)
                r["mean_period_within_3pct"] = bool(
                    abs(r["mean_period_ms"] / human["mean_period_ms"] - 1) <= 0.03)
    table = pd.DataFrame(rows)
    write_table(table, out, "sensory_delay",
                "The paper's measures against sensory delay and observation noise",
                "delay_ms = NaN: no sensory channel (the paper's model). One trial of "
                f"{impacts} impacts per row, seed {seed}, the first 6 impacts dropped. "
                "*_within_*: inside the fidelity band against Table 3 (SD HE 25 %, mean "
                "period 3 %).")
    if restore:
        rr = []
        for cond in conditions:
            for delay in delays:
                rr.append(dict(condition=cond, delay_ms=1e3 * delay,
                               n_vel_paper=R.PARAMETERS["n_vel"].value,
                               n_vel_restoring=restore_n_vel(cond, delay, noises[0],
                                                             impacts=impacts, seed=seed)))
        write_table(pd.DataFrame(rr), out, "restore_n_vel",
                    "The target noise n_vel that restores Table 3's SD HE at each delay",
                    f"Observation noise {noises[0]} (SD per sample, m and m/s); n_vel in m/s; "
                    "NaN: no n_vel in [0, 0.24] m/s reaches Table 3's SD HE.")
    _figure(table, out / "sensory_delay.png")
    return table


def _figure(table: pd.DataFrame, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = {"sd_he_mm": "SD HE (mm)", "mean_period_ms": "mean period (ms)",
              "sd_period_ms": "SD period (ms)", "vhe_gain": "V/HE (1/s)", "ac1": "AC-1 of HE",
              "ap_pct": "AP (% of cycle)"}
    fig, axes = plt.subplots(2, 3, figsize=(12, 6.5))
    d = table.dropna(subset=["delay_ms"])
    for ax, m in zip(axes.flat, MEASURES, strict=True):
        for (cond, psd), g in d.groupby(["condition", "position_sd_mm"]):
            ax.plot(g["delay_ms"], g[m], marker="o", ms=3,
                    ls="-" if psd == d["position_sd_mm"].min() else "--",
                    label=f"{cond}, position SD {psd:g} mm")
        ax.set_xlabel("sensory delay (ms)")
        ax.set_ylabel(labels[m])
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("results/sensory_delay"))
    ap.add_argument("--conditions", nargs="+", default=["g1", "g4", "g7"])
    ap.add_argument("--impacts", type=int, default=846)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-restore", action="store_true")
    a = ap.parse_args(argv)
    print(study(a.out, a.conditions, impacts=a.impacts, seed=a.seed,
                restore=not a.no_restore).to_string(index=False))


if __name__ == "__main__":
    main()
