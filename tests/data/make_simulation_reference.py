"""Write ``simulation_reference.npz``: trials of the hybrid simulation for fixed seeds.

The fixture pins the simulation's numbers: ``tests/test_simulation.py`` compares today's output
with it (impact times, ball and racket states at impact, planned impact times and targets,
re-plan counts, and a sample of the time series). It was written by the simulation as it was
before the compiled planning layer; regenerate it only on purpose (a change of the model):

    python tests/data/make_simulation_reference.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ocbounce.simulation.driver import simulate

#: name -> keyword arguments of ``simulate``
CASES: dict[str, dict] = {
    "g1_full": dict(gravity="g1", impacts=100, seed=1),
    "g7_full": dict(gravity="g7", impacts=100, seed=1),
    "g7_open_loop": dict(gravity="g7", impacts=60, seed=2, feedback="open_loop"),
    "g4_hold": dict(gravity="g4", impacts=60, seed=3, replan="hold"),
    "g7_window_none": dict(gravity="g7", impacts=60, seed=4, replan_window=None),
    "g7_dt1ms": dict(gravity="g7", impacts=30, seed=5, controller_options={"dt": 0.001}),
    "g7_osqp": dict(gravity="g7", impacts=4, seed=6, controller="osqp"),
}
SERIES_STRIDE = 397


def run(name: str):
    return simulate(record_series=True, progress=False, **CASES[name])


def main() -> None:
    out: dict[str, np.ndarray] = {}
    for name in CASES:
        tr = run(name)
        assert tr.status == "completed", (name, tr.message)
        for c in tr.impacts.columns:
            out[f"{name}/impacts/{c}"] = tr.impacts[c].to_numpy()
        for c in tr.series.columns:
            out[f"{name}/series/{c}"] = tr.series[c].to_numpy()[::SERIES_STRIDE]
        out[f"{name}/steps"] = np.array(tr.steps)
        print(name, tr.steps, "steps,", int(tr.impacts["replans"].sum()), "re-plans")
    np.savez_compressed(Path(__file__).with_name("simulation_reference.npz"), **out)


if __name__ == "__main__":
    main()
