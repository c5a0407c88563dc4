r"""The ball-bouncing task of Ronsse et al. (2010) with the racket driven through a second-order
muscle (activation and force, two time constants), as in the arm models of Todorov & Jordan
(2002) and Todorov (2005).

The ball, the impact law, the impact target (Eq 6), the cost (Eq 7), the noise model (Eqs 9-12)
and the gravity conditions are those of :mod:`formulations.ronsse2010`; only the plant differs.
Eq 9's first-order muscle :math:`\tau\dot f + f = u` becomes a cascade of two first-order
filters, the neural command ``u`` driving the activation ``a`` and the activation the force
``f``:

.. math::
    I\ddot r + \gamma_{phase}\dot r = f,\qquad \tau_f\dot f = a - f,\qquad
    \tau_a\dot a = u - a,

so the state has four entries ``x = [r, r_dot, f, a]``. The signal-dependent noise of Eq 9 is
added to ``u`` (:math:`u(1 + c\varepsilon)`), as in the paper. The two time constants default
to 40 ms each (Todorov 2005's single-joint arm: :math:`\tau_1 = \tau_2 = 40` ms); the other
parameters are Table 2's.

Contents (the names of :mod:`formulations.ronsse2010`)
-----------------------------------------------------
PARAMETERS
    Table 2 with the muscle's two time constants in place of ``time_constant``.
GRAVITY_CONDITIONS, TABLE1_PERIODS, HUMAN_DATA, QUALITATIVE_RESULTS, OPTIONS
    Those of :mod:`formulations.ronsse2010` (the same task and the same human data).
MUSCLE
    The plant, a :class:`~ocbounce.statement.problem.Plant` of four states.
build
    A :class:`~ocbounce.statement.problem.CycleProblem` for one cycle.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Literal

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from formulations import ronsse2010 as _paper
from formulations.ronsse2010 import Parameter, TaskPlant
from ocbounce.errors import ProblemError
from ocbounce.statement.problem import Plant, Symbols

__all__ = [
    "PARAMETERS",
    "STATE_NAMES",
    "MUSCLE",
    "MUSCLE_PARAMETERS",
    "muscle_dynamics",
    "build",
    "TASK",
    *_paper.TASK_NAMES,
]

__getattr__ = _paper.task_attributes(__name__)  # the task's tables: ronsse2010.TASK_NAMES


REFERENCE = ("Ronsse R, Wei K, Sternad D (2010) J Neurophysiol 103:2482-2493, with the muscle "
             "of Todorov E (2005) Neural Comput 17:1084-1108 and Todorov E, Jordan MI (2002) "
             "Nat Neurosci 5:1226-1235.")

STATE_NAMES: tuple[str, ...] = ("r", "r_dot", "f", "a")
"""Racket position (m), velocity (m/s), muscle force (N) and activation (N)."""

PARAMETERS: Mapping[str, Parameter] = {
    **{k: v for k, v in _paper.PARAMETERS.items() if k != "time_constant"},
    "force_time_constant": Parameter(0.040, "s", "tau_f",
                                     "activation -> force (Todorov 2005: 40 ms)"),
    "activation_time_constant": Parameter(0.040, "s", "tau_a",
                                          "command -> activation (Todorov 2005: 40 ms)"),
}
"""Table 2 with the muscle's two time constants (and the fixed quantities of METHODS)."""

MUSCLE_PARAMETERS: dict[str, str] = {
    "inertia": "arm + racket inertia I (Eq 8)",
    "damping": "arm + racket damping gamma (Eq 8)",
    "impact_damping_factor": "damping multiplier during the impact phase",
    "force_time_constant": "time constant tau_f of activation -> force (s)",
    "activation_time_constant": "time constant tau_a of command -> activation (s)",
    "racket_position": "racket position at the start of the cycle (m)",
    "racket_velocity": "racket velocity at the start of the cycle (m/s)",
    "racket_force": "muscle force at the start of the cycle (N)",
    "racket_activation": "muscle activation at the start of the cycle (N)",
}
"""The parameters of the plant :data:`MUSCLE`."""


def muscle_dynamics(sym: Symbols, phase: Literal["impact", "free"]) -> ca.SX:
    r"""Right-hand side of the racket with the second-order muscle, for one phase.

    .. math::
        \dot r = \dot r,\quad \ddot r = (f - \gamma_{phase}\dot r)/I,\quad
        \dot f = (a - f)/\tau_f,\quad \dot a = (u - a)/\tau_a,

    with :math:`\gamma_{impact} = \gamma\cdot` ``impact_damping_factor`` in the impact phase.
    """
    gamma = sym["damping"]
    if phase == "impact":
        gamma = gamma * sym["impact_damping_factor"]
    elif phase != "free":
        raise ProblemError("phase", phase, "must be 'impact' or 'free'")
    r_dot, f, a, u = sym["r_dot"], sym["f"], sym["a"], sym.u[0]
    return ca.vertcat(r_dot, (f - gamma * r_dot) / sym["inertia"],
                      (a - f) / sym["force_time_constant"],
                      (u - a) / sym["activation_time_constant"])


def muscle_guess(parameters: Mapping[str, float], r: tuple) -> tuple[NDArray, NDArray]:
    r"""States and input that move the racket along ``r = (r, r_dot, r_ddot, r_dddot,
    r_ddddot)`` (free phase): :math:`f = I\ddot r + \gamma\dot r`, :math:`a = \tau_f\dot f + f`,
    :math:`u = \tau_a\dot a + a` (the initial guess of a transcription)."""
    p = parameters
    I_, g, tf, ta = (p["inertia"], p["damping"], p["force_time_constant"],
                     p["activation_time_constant"])
    f = I_ * r[2] + g * r[1]
    fd = I_ * r[3] + g * r[2]
    fdd = I_ * r[4] + g * r[3]
    a = tf * fd + f
    ad = tf * fdd + fd
    u = ta * ad + a
    return np.vstack([r[0], r[1], f, a]), u


MUSCLE = Plant(
    muscle_dynamics, states=STATE_NAMES,
    initial=("racket_position", "racket_velocity", "racket_force", "racket_activation"),
    parameters=MUSCLE_PARAMETERS,
    positive=("inertia", "force_time_constant", "activation_time_constant"),
    nonnegative=("damping", "impact_damping_factor"),
    name="racket with a second-order muscle (Todorov 2005)", guess=muscle_guess,
    units=("m", "m/s", "N", "N"))
"""The plant: the racket of Eq 8 driven through activation and force."""

TASK = TaskPlant("muscle2005", MUSCLE, PARAMETERS, (
    *_paper.TASK_PARAMETERS, *MUSCLE.required, "w_position", "w_velocity", "w_energy",
    *_paper.DERIVED, "paper_dt"))
"""The paper's task with the muscle-driven racket (:func:`build`). Its symbols name every
parameter a build sets (``paper_dt`` too, last, where a problem would add it), so that every
build shares them and the functions compiled for them (a problem given a parameter its
symbols lack extends them, a new statement)."""


build = _paper.task_builder(TASK, """\
``(r, r_dot, f, a)`` at the start of the cycle; default at the ball, with the steady-state
        impact velocity of Eq 6 and zero force and activation.""")
