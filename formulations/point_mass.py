r"""The ball-bouncing task of Ronsse et al. (2010) with the racket a point mass driven by a
force: the smallest plant of the task, two states.

The ball, the impact law, the impact target (Eq 6), the cost (Eq 7), the noise model (Eqs 9-12)
and the gravity conditions are those of :mod:`formulations.ronsse2010`; only the plant differs.
The command ``u`` is the force on the racket itself (no muscle filter, no arm damping in flight):

.. math::
    m\ddot r = u - \gamma_{phase}\dot r,\qquad \gamma_{free} = 0,\quad
    \gamma_{impact} = \gamma_{contact},

so the state is ``x = [r, r_dot]`` and the free phase is a double integrator,
:math:`\dot x = \begin{pmatrix} 0 & 1 \\ 0 & 0 \end{pmatrix} x
+ \begin{pmatrix} 0 \\ 1/m \end{pmatrix} u`, whose zero-order hold over a step :math:`h` is
:math:`A_d = \begin{pmatrix} 1 & h \\ 0 & 1 \end{pmatrix}`,
:math:`B_d = \begin{pmatrix} h^2/2m \\ h/m \end{pmatrix}`. In the impact phase the contact
brakes the racket with the damping of the paper's impact phase (Table 2: 0.25 x 10 = 2.5 N
m^-1 s). The mass defaults to Table 2's inertia (0.05). The signal-dependent noise of Eq 9 is
added to ``u``, as in the paper.

The module has the names of :mod:`formulations.ronsse2010` (the task's tables, found there),
with its own :data:`PARAMETERS` (Table 2 with the mass and the contact damping in place of the
arm and the muscle), the plant :data:`POINT_MASS` and :func:`build`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

import casadi as ca
import numpy as np

from formulations import ronsse2010 as _paper
from formulations.ronsse2010 import Parameter, TaskPlant
from ocbounce.errors import ProblemError
from ocbounce.statement.problem import Plant, Symbols

__all__ = ["PARAMETERS", "STATE_NAMES", "POINT_MASS", "POINT_MASS_PARAMETERS",
           "point_mass_dynamics", "point_mass_guess", "build", "TASK", *_paper.TASK_NAMES]

__getattr__ = _paper.task_attributes(__name__)  # the task's tables: ronsse2010.TASK_NAMES


REFERENCE = ("Ronsse R, Wei K, Sternad D (2010) J Neurophysiol 103:2482-2493, with the racket a "
             "point mass driven by a force.")

STATE_NAMES: tuple[str, ...] = ("r", "r_dot")
"""Racket position (m) and velocity (m/s)."""

_DROPPED = ("inertia", "damping", "impact_damping_factor", "time_constant")

PARAMETERS: Mapping[str, Parameter] = {
    **{k: v for k, v in _paper.PARAMETERS.items() if k not in _DROPPED},
    "mass": Parameter(0.05, "kg", "m", "Table 2's inertia I of arm and racket"),
    "contact_damping": Parameter(2.5, "N m^-1 s", "gamma_contact",
                                 "the paper's impact-phase damping, 0.25 x 10 (Table 2)"),
}
"""Table 2 with the point mass's two parameters (and the fixed quantities of METHODS)."""

POINT_MASS_PARAMETERS: dict[str, str] = {
    "mass": "mass m of the racket (kg)",
    "contact_damping": "damping of the contact in the impact phase (N m^-1 s)",
    "racket_position": "racket position at the start of the cycle (m)",
    "racket_velocity": "racket velocity at the start of the cycle (m/s)",
}
"""The parameters of the plant :data:`POINT_MASS`."""


def point_mass_dynamics(sym: Symbols, phase: Literal["impact", "free"]) -> ca.SX:
    r"""Right-hand side of the point-mass racket for one phase: :math:`\dot r = \dot r`,
    :math:`\ddot r = u/m` in flight, :math:`\ddot r = (u - \gamma_{contact}\dot r)/m` in the
    impact phase."""
    r_dot, u, m = sym["r_dot"], sym.u[0], sym["mass"]
    if phase == "impact":
        return ca.vertcat(r_dot, (u - sym["contact_damping"] * r_dot) / m)
    if phase != "free":
        raise ProblemError("phase", phase, "must be 'impact' or 'free'")
    return ca.vertcat(r_dot, u / m)


def point_mass_guess(parameters: Mapping[str, float], r: tuple) -> tuple[np.ndarray, Any]:
    r"""States and input that move the racket along ``r = (r, r_dot, r_ddot, ...)`` in flight:
    :math:`u = m\ddot r` (the initial guess of a transcription)."""
    return np.vstack([r[0], r[1]]), parameters["mass"] * r[2]


POINT_MASS = Plant(
    point_mass_dynamics, states=STATE_NAMES, initial=("racket_position", "racket_velocity"),
    parameters=POINT_MASS_PARAMETERS, positive=("mass",), nonnegative=("contact_damping",),
    name="racket as a point mass driven by a force", guess=point_mass_guess,
    units=("m", "m/s"), input_units=("N",))
"""The plant: a point mass, its position and velocity, driven by the force ``u``."""

TASK = TaskPlant("point_mass", POINT_MASS, PARAMETERS)
"""The paper's task with the point-mass racket (:func:`build`)."""


build = _paper.task_builder(TASK, """\
``(r, r_dot)`` at the start of the cycle; default at the ball, with the steady-state
        impact velocity of Eq 6.""")
