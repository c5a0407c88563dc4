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

Contents (the names of :mod:`formulations.ronsse2010`)
-----------------------------------------------------
PARAMETERS
    Table 2 with the mass and the contact damping in place of the racket's arm and muscle.
GRAVITY_CONDITIONS, TABLE1_PERIODS, HUMAN_DATA, QUALITATIVE_RESULTS, OPTIONS
    Those of :mod:`formulations.ronsse2010` (the same task and the same human data).
POINT_MASS
    The plant, a :class:`~ocbounce.statement.problem.Plant` of two states.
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
from formulations.ronsse2010 import (
    DERIVED,
    GRAVITY_CONDITIONS,
    HUMAN_DATA,
    OPTIONS,
    QUALITATIVE_RESULTS,
    TABLE1_PERIODS,
    Parameter,
    TaskPlant,
    build_task,
    gravity_value,
    human_data,
    steady_state,
    w_rest,
)
from ocbounce.errors import ProblemError
from ocbounce.statement.problem import TASK_PARAMETERS, CycleProblem, Plant, Symbols

__all__ = [
    "Parameter",
    "PARAMETERS",
    "GRAVITY_CONDITIONS",
    "TABLE1_PERIODS",
    "HUMAN_DATA",
    "QUALITATIVE_RESULTS",
    "OPTIONS",
    "STATE_NAMES",
    "POINT_MASS",
    "POINT_MASS_PARAMETERS",
    "point_mass_dynamics",
    "gravity_value",
    "w_rest",
    "steady_state",
    "build",
    "TASK",
    "TaskPlant",
    "build_task",
    "human_data",
]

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


def point_mass_guess(parameters: Mapping[str, float], r: tuple) -> tuple[NDArray, NDArray]:
    r"""States and input that move the racket along ``r = (r, r_dot, r_ddot, ...)`` in flight:
    :math:`u = m\ddot r` (the initial guess of a transcription)."""
    return np.vstack([r[0], r[1]]), parameters["mass"] * r[2]


POINT_MASS = Plant(
    point_mass_dynamics, states=STATE_NAMES, initial=("racket_position", "racket_velocity"),
    parameters=POINT_MASS_PARAMETERS, positive=("mass",), nonnegative=("contact_damping",),
    name="racket as a point mass driven by a force", guess=point_mass_guess,
    units=("m", "m/s"), input_units=("N",))
"""The plant: a point mass, its position and velocity, driven by the force ``u``."""

_SYMBOLS: Symbols | None = None


def _symbols() -> Symbols:
    # one set of symbols for every build, so problems share their compiled statement
    global _SYMBOLS
    if _SYMBOLS is None:
        names = [*TASK_PARAMETERS, *POINT_MASS.required, "w_position", "w_velocity",
                 "w_energy", *DERIVED]
        _SYMBOLS = Symbols(names, states=STATE_NAMES)
    return _SYMBOLS


TASK = TaskPlant("point_mass", POINT_MASS, PARAMETERS, _symbols)
"""The paper's task with the point-mass racket (:func:`build`)."""


def build(
    gravity: float | str = 9.81,
    ball: tuple[float, float] | None = None,
    racket: tuple[float, float] | None = None,
    *,
    energy_cost: str = "per_step",
    rest_cost: str = "integral",
    signal_noise_scaling: str = "per_step",
    internal_noise_scale: str = "std",
    internal_noise_redraw: str = "step",
    default_drop: float = 0.6,
    impact_time_bounds: tuple[float, float] | None = None,
    sensory_delay: float | str = 0.0,
    sensory_noise: float | Mapping[str, float] | None = None,
    **overrides: float,
) -> CycleProblem:
    """The cycle that starts right after an impact, with the point-mass racket
    (:func:`formulations.ronsse2010.build_task` with :data:`POINT_MASS`).

    Parameters
    ----------
    gravity
        m/s^2, or a condition name ``"g1"`` .. ``"g7"`` (Table 1).
    ball
        ``(b, b_dot)`` just after the last impact; default the steady state for
        ``default_drop`` (as in :func:`formulations.ronsse2010.build`).
    racket
        ``(r, r_dot)`` at the start of the cycle; default at the ball, with the steady-state
        impact velocity of Eq 6.
    energy_cost, rest_cost, signal_noise_scaling, internal_noise_scale, internal_noise_redraw,
    default_drop
        The paper's ambiguities, read as in :mod:`formulations.ronsse2010` (:data:`OPTIONS`).
    impact_time_bounds
        Optional bounds on the impact time (s).
    sensory_delay, sensory_noise
        The sensory channel of :func:`formulations.ronsse2010.build` (racket position and
        velocity).
    **overrides
        Any parameter by name (those of :data:`PARAMETERS`, ``w_rest``, ...).

    Returns
    -------
    CycleProblem
    """
    return build_task(TASK, gravity, ball, racket, energy_cost=energy_cost,
                      rest_cost=rest_cost, signal_noise_scaling=signal_noise_scaling,
                      internal_noise_scale=internal_noise_scale,
                      internal_noise_redraw=internal_noise_redraw, default_drop=default_drop,
                      impact_time_bounds=impact_time_bounds, sensory_delay=sensory_delay,
                      sensory_noise=sensory_noise, **overrides)
