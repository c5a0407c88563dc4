"""Benchmark: do the backends agree on random valid cycles?

Draws N cycles at random (fixed seed): gravity 0.7-15 m/s^2, restitution 0.3-0.9, target apex
0.4-1.2 m, and each Table 2 value of the model (r0, I, gamma, the impact damping factor, tau,
the w_rest coefficient, w_energy) within +-30 % of the paper's; the ball starts at the steady
state of a drop of 0.75 x the target apex (the default 0.6 m of 0.8 m). Each cycle goes through
:func:`ocbounce.compare` (deterministic, every registered backend), and the script prints

* the number of cycles and the verdict counts (agree, disagree, inconclusive);
* per pair: the cycles in which both succeeded, how many agree, the agreement rate, and the
  largest deviation of every checked quantity over the agreeing cycles (the premise of the
  tolerances of :mod:`ocbounce.studies.comparison`);
* every disagreement and failure with its reason, and whether a non-OPTIMAL status explains it;
* the count of OPTIMAL results more than one grid step or 0.1 % cost from the best of all
  backends ("OPTIMAL-but-not-global").

Run:  python benchmarks/random_cycles.py [--n 120] [--seed 2010] [--backends lqg,osqp]
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from formulations import ronsse2010 as R
from ocbounce.results.solution import Status
from ocbounce.statement.problem import CycleProblem
from ocbounce.studies.comparison import Comparison, compare, discretization

TABLE2 = ("rest_position", "inertia", "damping", "impact_damping_factor", "time_constant",
          "w_rest_coefficient", "w_energy")
"""The Table 2 values drawn within +-30 % (the noise parameters do not enter the
deterministic comparison)."""

GRAVITY = (0.7, 15.0)
RESTITUTION = (0.3, 0.9)
TARGET_APEX = (0.4, 1.2)
SPREAD = 0.3
DROP_FRACTION = 0.75
NOT_GLOBAL_COST = 1e-3
"""An OPTIMAL cost more than this fraction above the best of all backends is not global."""
PLAIN_GRID_COST = 5e-4
"""A plain relative cost tolerance for two grid backends that ignores sub-grid refinement;
the report counts the agreeing pairs it would have failed."""

PAIR_COLUMNS = ("dT_s", "dcost_rel", "cost_gap_rel", "dr_rel", "dr_dot_rel", "df_rel", "du_rel",
                "same_horizon_rel")


@dataclass(frozen=True)
class Cycle:
    """One random cycle: the values passed to :func:`formulations.ronsse2010.build`."""

    index: int
    gravity: float
    restitution: float
    target_apex: float
    parameters: dict[str, float]

    def build(self) -> CycleProblem:
        """The cycle's problem."""
        return R.build(self.gravity, restitution=self.restitution,
                       target_apex=self.target_apex,
                       default_drop=DROP_FRACTION * self.target_apex, **self.parameters)

    def label(self) -> str:
        """A short description: gravity, restitution, apex."""
        return (f"#{self.index} g={self.gravity:.3f} alpha={self.restitution:.3f} "
                f"apex={self.target_apex:.3f}")


def random_cycles(n: int, seed: int = 2010) -> list[Cycle]:
    """``n`` random valid cycles drawn with ``numpy.random.default_rng(seed)``."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        g = float(rng.uniform(*GRAVITY))
        alpha = float(rng.uniform(*RESTITUTION))
        apex = float(rng.uniform(*TARGET_APEX))
        params = {k: float(R.PARAMETERS[k].value * rng.uniform(1 - SPREAD, 1 + SPREAD))
                  for k in TABLE2}
        out.append(Cycle(i, g, alpha, apex, params))
    return out


@dataclass
class Outcome:
    """What one cycle's comparison found."""

    cycle: Cycle
    verdict: str
    reason: str
    statuses: dict[str, str]
    pairs: list[dict[str, Any]]
    failures: dict[str, str]
    not_global: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def unexplained(self) -> list[str]:
        """Disagreeing pairs of two OPTIMAL backends (no status explains them)."""
        out = []
        for p in self.pairs:
            a, b = p["pair"].split(" vs ")
            if not p["ok"] and self.statuses[a] == self.statuses[b] == "optimal":
                out.append(f"{p['pair']}: {p['failed']}")
        return out


def not_global(comp: Comparison, cost_tol: float = NOT_GLOBAL_COST) -> list[str]:
    """OPTIMAL results more than one grid step or ``cost_tol`` (relative) in cost from the
    best of all successful backends, described; the grid step is the coarsest ``dt`` among
    the solutions (2 ms by default)."""
    ok = {n: s for n, s in comp.solutions.items() if s.success}
    if len(ok) < 2:
        return []
    best = min(ok, key=lambda n: ok[n].cost)
    dts = [d.dt for d in map(discretization, ok.values()) if d.dt is not None]
    step = max(dts, default=0.002)
    out = []
    for n, s in ok.items():
        if s.status is not Status.OPTIMAL or n == best:
            continue
        dT = s.impact_time - ok[best].impact_time
        dJ = s.cost / ok[best].cost - 1
        if abs(dT) > step * (1 + 1e-9) or dJ > cost_tol:
            out.append(f"{n}: T* {1e3 * dT:+.1f} ms, cost {100 * dJ:+.3g} % from {best}'s")
    return out


def run_cycle(cycle: Cycle, backends: Sequence[str] | None = None) -> Outcome:
    """Compare the backends on one cycle."""
    t0 = time.perf_counter()
    comp = compare(cycle.build(), list(backends) if backends is not None else None)
    pairs = [{k: r[k] for k in ("pair", "ok", "failed", "cost_check", *PAIR_COLUMNS) if k in r}
             for r in comp.pairs.to_dict(orient="records")]
    return Outcome(cycle=cycle, verdict=comp.verdict.value, reason=comp.reason,
                   statuses={n: s.status.name.lower() for n, s in comp.solutions.items()},
                   pairs=pairs, failures=dict(comp.failures), not_global=not_global(comp),
                   seconds=time.perf_counter() - t0)


def summary(outcomes: Sequence[Outcome]) -> list[str]:
    """The printed report (see the module docstring)."""
    lines = [f"cycles: {len(outcomes)}"]
    counts = {v: sum(o.verdict == v for o in outcomes)
              for v in ("agree", "disagree", "inconclusive")}
    lines.append("verdicts: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    by_pair: dict[str, list[dict[str, Any]]] = {}
    for o in outcomes:
        for p in o.pairs:
            by_pair.setdefault(p["pair"], []).append(p)
    lines.append("per pair (cycles in which both succeeded):")
    for name, rows in by_pair.items():
        n_ok = sum(bool(r["ok"]) for r in rows)
        lines.append(f"  {name}: {n_ok}/{len(rows)} agree ({100 * n_ok / len(rows):.1f} %)")
        agreeing = [r for r in rows if r["ok"]]
        worst = []
        for c in PAIR_COLUMNS:
            vals = [abs(r[c]) for r in agreeing if c in r and _finite(r[c])]
            if vals:
                worst.append(f"{c} {max(vals):.3g}")
        if worst:
            lines.append("    largest over agreeing cycles: " + ", ".join(worst))
        bounded = [r for r in agreeing if r.get("cost_check") == "bounds"]
        if bounded:
            wide = sum(abs(r["dcost_rel"]) > PLAIN_GRID_COST for r in bounded)
            lines.append(f"    cost judged by bounds in {len(bounded)} agreeing cycles; in {wide} "
                         f"the costs differ by more than {PLAIN_GRID_COST:g} (relative)")
    total = sum(len(r) for r in by_pair.values())
    agree = sum(bool(r["ok"]) for rows in by_pair.values() for r in rows)
    if total:
        lines.append(f"all pairs: {agree}/{total} agree ({100 * agree / total:.2f} %)")
    lines.append("disagreements and failures:")
    bad = [o for o in outcomes if o.verdict != "agree"]
    for o in bad:
        why = "unexplained (both OPTIMAL)" if o.unexplained() else "explained by a status"
        lines.append(f"  {o.cycle.label()}: {o.verdict} [{why}]: {o.reason}")
    if not bad:
        lines.append("  none")
    ng = [(o, m) for o in outcomes for m in o.not_global]
    lines.append(f"OPTIMAL-but-not-global: {len(ng)}")
    for o, m in ng:
        lines.append(f"  {o.cycle.label()}: {m} (verdict {o.verdict})")
    secs = [o.seconds for o in outcomes]
    if secs:
        lines.append(f"time: {sum(secs):.0f} s in all, {max(secs):.1f} s at most per cycle")
    return lines


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float, np.floating)) and math.isfinite(float(v))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=120, help="number of random cycles")
    ap.add_argument("--seed", type=int, default=2010)
    ap.add_argument("--backends", default=None, help="comma-separated (default: all)")
    a = ap.parse_args()
    backends = a.backends.split(",") if a.backends else None
    outcomes = [run_cycle(c, backends) for c in random_cycles(a.n, a.seed)]
    print("\n".join(summary(outcomes)))


if __name__ == "__main__":
    main()
