"""Write ``generality_reference.npz``: the paper's numbers before the plant became general.

``tests/test_plant_size.py`` compares today's output with it: the lqg impact time, cost and
gains, the osqp and collocation impact times and costs at g7 and g1 on the default problem,
and one simulated trial's impact table (fixed seed). Regenerate only on purpose:

    python tests/data/make_generality_reference.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import ocbounce
from formulations import ronsse2010
from ocbounce.simulation.driver import simulate

CONDITIONS = ("g7", "g1")
SIMULATION = dict(gravity="g7", impacts=40, seed=11)


def main() -> None:
    out: dict[str, np.ndarray] = {}
    for cond in CONDITIONS:
        p = ronsse2010.build(cond)
        for backend in ("lqg", "osqp", "collocation"):
            opts = {} if backend == "lqg" else {"ignore_noise": True}
            sol = ocbounce.solve(p, backend, **opts)
            assert sol.success, (cond, backend, sol.message)
            out[f"{cond}/{backend}/impact_time"] = np.array(sol.impact_time)
            out[f"{cond}/{backend}/cost"] = np.array(sol.cost)
            out[f"{cond}/{backend}/states"] = np.asarray(sol.states)
            out[f"{cond}/{backend}/inputs"] = np.asarray(sol.inputs)
            if backend == "lqg":
                out[f"{cond}/lqg/gains"] = np.asarray(sol.extras["gains"])
                out[f"{cond}/lqg/landscape"] = np.asarray(sol.landscape[1])
            print(cond, backend, repr(sol.impact_time), repr(sol.cost))
    tr = simulate(progress=False, **SIMULATION)
    assert tr.status == "completed", tr.message
    for c in tr.impacts.columns:
        out[f"simulate/impacts/{c}"] = tr.impacts[c].to_numpy()
    np.savez_compressed(Path(__file__).with_name("generality_reference.npz"), **out)


if __name__ == "__main__":
    main()
