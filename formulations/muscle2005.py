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

import math
from collections.abc import Mapping
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from formulations import ronsse2010 as _paper
from formulations.ronsse2010 import (
    GRAVITY_CONDITIONS,
    HUMAN_DATA,
    OPTIONS,
    QUALITATIVE_RESULTS,
    TABLE1_PERIODS,
    Parameter,
    gravity_value,
    human_data,
    steady_state,
    w_rest,
)
from ocbounce import _validate as V
from ocbounce.errors import ProblemError
from ocbounce.statement.problem import (
    TASK_PARAMETERS,
    CycleProblem,
    NoiseReadings,
    Plant,
    Symbols,
    paper_cost_terms,
)

__all__ = [
    "Parameter",
    "PARAMETERS",
    "GRAVITY_CONDITIONS",
    "TABLE1_PERIODS",
    "HUMAN_DATA",
    "QUALITATIVE_RESULTS",
    "OPTIONS",
    "STATE_NAMES",
    "MUSCLE",
    "MUSCLE_PARAMETERS",
    "muscle_dynamics",
    "gravity_value",
    "w_rest",
    "steady_state",
    "build",
    "human_data",
]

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

_SYMBOLS: Symbols | None = None
_DERIVED = ("w_rest", "energy_weight_step", "rest_weight_step")


def _symbols() -> Symbols:
    # one set of symbols for every build, so problems share their compiled statement
    global _SYMBOLS
    if _SYMBOLS is None:
        names = [*TASK_PARAMETERS, *MUSCLE.required, "w_position", "w_velocity", "w_energy",
                 *_DERIVED]
        _SYMBOLS = Symbols(names, states=STATE_NAMES)
    return _SYMBOLS


def _checked_overrides(overrides: Mapping[str, Any]) -> dict[str, float]:
    """Known parameter names, each value a real number (checked under its own name)."""
    known = {*PARAMETERS, *TASK_PARAMETERS, *MUSCLE.required, *_DERIVED} - {"gravity"}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ProblemError("overrides", unknown, "are not parameters of muscle2005",
                           f"known parameters: {', '.join(sorted(known))}")
    return {k: V.real(k, v) for k, v in overrides.items()}


def _check_choices(**choices: Any) -> None:
    for name, value in choices.items():
        allowed = OPTIONS[name][1]
        if not isinstance(value, str) or value not in allowed:
            raise ProblemError(name, value, f"must be one of {allowed}")


def _default_ball(values: Mapping[str, float], default_drop: float) -> dict[str, float]:
    """The steady state of Eqs 2 and 4-6 for ``default_drop``, inside the workspace."""
    try:
        ss = steady_state(values["gravity"], default_drop, values["restitution"],
                          values["target_apex"])
    except ProblemError as e:
        if e.parameter != "drop":
            raise
        raise ProblemError("default_drop", default_drop, e.requirement, e.hint) from None
    if ss["ball_position"] < values["lowest_impact_height"]:
        raise ProblemError("default_drop", default_drop,
                           f"puts the default ball state below the ground (b = "
                           f"{ss['ball_position']:g} m < lowest_impact_height="
                           f"{values['lowest_impact_height']:g} m)",
                           "pass ball=(position, velocity) or a smaller default_drop")
    return ss


def build(
    gravity: float | str = 9.81,
    ball: tuple[float, float] | None = None,
    racket: tuple[float, float, float, float] | None = None,
    *,
    energy_cost: str = "per_step",
    rest_cost: str = "integral",
    signal_noise_scaling: str = "per_step",
    internal_noise_scale: str = "std",
    internal_noise_redraw: str = "step",
    default_drop: float = 0.6,
    impact_time_bounds: tuple[float, float] | None = None,
    **overrides: float,
) -> CycleProblem:
    """The cycle that starts right after an impact, with the muscle-driven racket.

    Parameters
    ----------
    gravity
        m/s^2, or a condition name ``"g1"`` .. ``"g7"`` (Table 1).
    ball
        ``(b, b_dot)`` just after the last impact; default the steady state for
        ``default_drop`` (as in :func:`formulations.ronsse2010.build`).
    racket
        ``(r, r_dot, f, a)`` at the start of the cycle; default at the ball, with the
        steady-state impact velocity of Eq 6 and zero force and activation.
    energy_cost, rest_cost, signal_noise_scaling, internal_noise_scale, internal_noise_redraw,
    default_drop
        The paper's ambiguities, read as in :mod:`formulations.ronsse2010` (:data:`OPTIONS`).
    impact_time_bounds
        Optional bounds on the impact time (s).
    **overrides
        Any parameter by name (those of :data:`PARAMETERS`, ``w_rest``, ...).

    Returns
    -------
    CycleProblem
    """
    _check_choices(energy_cost=energy_cost, rest_cost=rest_cost,
                   signal_noise_scaling=signal_noise_scaling,
                   internal_noise_scale=internal_noise_scale,
                   internal_noise_redraw=internal_noise_redraw)
    overrides = _checked_overrides(overrides)
    g = gravity_value(gravity)
    default_drop = V.real("default_drop", default_drop)
    if not default_drop > 0:
        raise ProblemError("default_drop", default_drop, "must be > 0 (m below the target apex)")
    given_ball = None if ball is None else V.pair("ball", ball, 2)
    if racket is not None:
        racket = V.pair("racket", racket, 4)
    values: dict[str, float] = {k: p.value for k, p in PARAMETERS.items()}
    values["gravity"] = g
    values.update({k: v for k, v in overrides.items() if k in PARAMETERS})
    V.restitution(values["restitution"])
    ss = (steady_state(g, default_drop, values["restitution"], values["target_apex"])
          if given_ball is not None else _default_ball(values, default_drop))
    ball = given_ball or (ss["ball_position"], ss["ball_velocity"])
    if racket is None:
        racket = (ball[0], ss["racket_velocity"], 0.0, 0.0)
    values.update(ball_position=ball[0], ball_velocity=ball[1], racket_position=racket[0],
                  racket_velocity=racket[1], racket_force=racket[2],
                  racket_activation=racket[3])
    dt = values["paper_dt"]
    if not dt > 0:
        raise ProblemError("paper_dt", dt, "must be > 0 (s)")
    coefficient = values.pop("w_rest_coefficient")
    if coefficient < 0:
        raise ProblemError("w_rest_coefficient", coefficient, "must be >= 0")
    values["w_rest"] = w_rest(g, coefficient)
    values["energy_weight_step"] = dt if energy_cost == "per_step" else 1.0
    values["rest_weight_step"] = dt if rest_cost == "per_step" else 1.0
    values.update(overrides)
    values.pop("w_rest_coefficient", None)
    sym = _symbols()
    terms = paper_cost_terms(sym, energy_weight=sym["w_energy"] / sym["energy_weight_step"],
                             rest_weight=sym["w_rest"] / sym["rest_weight_step"])
    units = {k: p.unit for k, p in PARAMETERS.items()}
    units.update(gravity="m/s^2", ball_position="m", ball_velocity="m/s", racket_position="m",
                 racket_velocity="m/s", racket_force="N", racket_activation="N",
                 w_rest="m^-2 s^-1")
    options = dict(formulation="muscle2005", energy_cost=energy_cost, rest_cost=rest_cost,
                   signal_noise_scaling=signal_noise_scaling,
                   internal_noise_scale=internal_noise_scale,
                   internal_noise_redraw=internal_noise_redraw, default_drop=default_drop)
    cond = next((c for c, v in GRAVITY_CONDITIONS.items() if math.isclose(v, g)), None)
    return CycleProblem(
        symbols=sym, parameters=values, cost_terms=terms, plant=MUSCLE,
        noise=NoiseReadings(signal_noise_scaling, internal_noise_scale, internal_noise_redraw),
        impact_time_bounds=impact_time_bounds, units=units, options=options,
        name=f"muscle2005 {cond or f'g={g:g}'}")
