"""A 2-state formulation: the paper's task with a racket that is a damped point mass,
``I r_ddot + gamma r_dot = u`` (the input is the force itself; no muscle filter).

One file; the last line registers it. Its parameters are the paper's (Table 2), so
``build(gravity, **options)`` takes the options of ``formulations.ronsse2010.build``.
"""

import sys

import casadi as ca

from formulations import ronsse2010
from ocbounce.statement.formulation import register_formulation
from ocbounce.statement.problem import (
    TASK_PARAMETERS,
    CycleProblem,
    Plant,
    Symbols,
    paper_cost_terms,
)

GRAVITY_CONDITIONS = dict(ronsse2010.GRAVITY_CONDITIONS)
PARAMETERS = ronsse2010.PARAMETERS


def _point_mass(sym: Symbols, phase: str) -> ca.SX:
    gamma = sym["damping"] * (sym["impact_damping_factor"] if phase == "impact" else 1.0)
    return ca.vertcat(sym["r_dot"], (sym.u[0] - gamma * sym["r_dot"]) / sym["inertia"])


PLANT = Plant(_point_mass, states=("r", "r_dot"), initial=("racket_position", "racket_velocity"),
              parameters={"inertia": "inertia I", "damping": "damping gamma",
                          "impact_damping_factor": "damping multiplier of the impact phase"},
              positive=("inertia",), name="point mass")
NAMES = [*TASK_PARAMETERS, *PLANT.required, "w_position", "w_velocity", "w_rest", "w_energy",
         "energy_weight_step", "rest_weight_step"]
SYMBOLS = Symbols(NAMES, states=("r", "r_dot"))


def build(gravity=9.81, **options) -> CycleProblem:
    """The paper's cycle (same ball, target, noise, cost and weights) with the 2-state racket."""
    paper = ronsse2010.build(gravity=gravity, **options)
    s = SYMBOLS
    terms = paper_cost_terms(s, energy_weight=s["w_energy"] / s["energy_weight_step"],
                             rest_weight=s["w_rest"] / s["rest_weight_step"])
    return CycleProblem(symbols=s, parameters={k: paper.parameters[k] for k in NAMES},
                        cost_terms=terms, plant=PLANT, name=f"two_state g={paper['gravity']:g}")


register_formulation(sys.modules[__name__], "two_state")
