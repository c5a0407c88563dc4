"""Writes ``lqg_reference.npz``: the outputs of the ``lqg`` backend on the paper's conditions.

The file pins the results of the implementation at commit fc6a0ef (pure-numpy kernels) so that
faster kernels can be checked against it (``tests/test_lqg_reference.py``). For each gravity
condition g1..g7, with and without signal-dependent noise, and both cost discretizations, it
stores the free-time solution on the grid (``refine=False``) and the refined one (default).

Run from the checkout whose outputs are to be pinned:  python tests/data/make_lqg_reference.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import ocbounce
from formulations import ronsse2010 as R

CONDITIONS = ("g1", "g2", "g3", "g4", "g5", "g6", "g7")
COSTS = ("per_step", "exact")
NOISE = (True, False)


def case_key(cond: str, cost: str, noise: bool, refine: bool) -> str:
    return f"{cond}_{cost}_{'noise' if noise else 'nonoise'}_{'refined' if refine else 'grid'}"


def main() -> None:
    out: dict[str, np.ndarray] = {}
    for cond in CONDITIONS:
        p = R.build(cond)
        for cost in COSTS:
            for noise in NOISE:
                for refine in (False, True):
                    s = ocbounce.solve(p, "lqg", cost_discretization=cost, signal_noise=noise,
                                       refine=refine)
                    assert s.success, s.message
                    k = case_key(cond, cost, noise, refine)
                    terms = [s.cost_terms[t.name] for t in p.cost_terms]
                    out[k + "/scalars"] = np.array([
                        s.impact_time, s.grid_impact_time, s.cost,
                        s.extras["quadratic_form_cost"], s.extras["nominal_cost"],
                        float(s.refined), *terms])
                    out[k + "/cost_curve"] = np.asarray(s.extras["cost_curve"], float)
                    out[k + "/impact_times"] = np.asarray(s.extras["impact_times"], float)
                    if not refine:  # a refined T* may move within its tolerance
                        out[k + "/inputs"] = np.asarray(s.inputs[0], float)
    path = Path(__file__).with_name("lqg_reference.npz")
    np.savez_compressed(path, **out)
    print(f"wrote {path} ({len(out)} arrays)")


if __name__ == "__main__":
    main()
