"""The plant of a statement (:class:`Plant`): the racket of Eqs 8-9 (:data:`RACKET`), or any
other plant a formulation states, of any number of states."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ocbounce.errors import ProblemError
from ocbounce.statement.symbols import (
    STATE_NAMES,
    Symbols,
    checked_name,
    checked_names,
    checked_units,
)

__all__ = ["RACKET_PARAMETERS", "Plant", "RACKET", "racket_dynamics", "racket_guess"]

RACKET_PARAMETERS: dict[str, str] = {
    "inertia": "arm + racket inertia I (Eq 8)",
    "damping": "arm + racket damping gamma (Eq 8)",
    "impact_damping_factor": "damping multiplier during the impact phase",
    "time_constant": "muscle time constant tau (s, Eq 9)",
    "racket_position": "racket position at the start of the cycle (m)",
    "racket_velocity": "racket velocity at the start of the cycle (m/s)",
    "racket_force": "muscle force at the start of the cycle (N)",
}
"""Parameters of the racket plant of Eqs 8-9 (:data:`RACKET`)."""


def racket_dynamics(sym: Symbols, phase: Literal["impact", "free"]) -> ca.SX:
    r"""Right-hand side of the racket plant, Eqs 8-9, for one phase.

    .. math::
        I\ddot r + \gamma_{phase}\dot r = f,\qquad \tau\dot f + f = u,

    with :math:`\gamma_{impact} = \gamma \cdot` ``impact_damping_factor`` during the impact
    phase (Table 2: 0.25 x 10 = 2.5 N m^-1 s). The signal-dependent noise of Eq 9 enters
    through the same channel as ``u`` (see :attr:`CycleProblem.signal_noise`).
    """
    r_dot, f, u = sym.r_dot, sym.f, sym.u[0]
    gamma = sym["damping"]
    if phase == "impact":
        gamma = gamma * sym["impact_damping_factor"]
    elif phase != "free":
        raise ProblemError("phase", phase, "must be 'impact' or 'free'")
    return ca.vertcat(r_dot, (f - gamma * r_dot) / sym["inertia"], (u - f) / sym["time_constant"])


@dataclass(frozen=True, eq=False)
class Plant:
    r"""A plant :math:`\dot x = F(x, u, phase)` and the racket outputs the impact reads.

    The racket of Eqs 8-9 is one instance (:data:`RACKET`); a formulation with another plant
    (a second-order muscle, a racket on a spring) states its own, of any number of states.

    Parameters
    ----------
    rhs
        ``rhs(symbols, phase) -> SX``: the right-hand side (``n_x`` x 1) in ``phase``
        (``"impact"`` or ``"free"``), written in ``symbols.x``, ``symbols.u`` and parameters.
    states
        Names of the states, in the order of ``symbols.x`` (must equal the symbols' names).
    initial
        For each state, the parameter holding its value at the start of the cycle.
    position, velocity
        The states that are the racket's position and velocity: the ball meets the racket
        position, Eq 3 reads the racket velocity, and the racket starts a cycle at the ball.
    parameters
        The plant's own parameters (name -> description), required by every statement with it.
    positive, nonnegative
        Parameters that must be > 0 or >= 0.
    name
        A label for reports.
    guess
        Optional ``guess(parameters, (r, r_dot, r_ddot, r_dddot, r_ddddot)) -> (X, u)``: the
        states ``(n_x, m)`` and input ``(m,)`` that move the racket along a given position
        profile (its inverse dynamics), for the initial guess of a transcription.
    units
        The unit of each state, in the order of ``states`` (default: those of the racket,
        :data:`STATE_UNITS`, for its states; no unit, ``""``, otherwise).
    input_units
        The unit of each input (default ``("N",)``: the neural command of Eq 9, a force).
    """

    rhs: Callable[[Symbols, str], ca.SX]
    states: tuple[str, ...] = STATE_NAMES
    initial: tuple[str, ...] = ("racket_position", "racket_velocity", "racket_force")
    position: str = "r"
    velocity: str = "r_dot"
    parameters: Mapping[str, str] = field(default_factory=dict)
    positive: tuple[str, ...] = ()
    nonnegative: tuple[str, ...] = ()
    name: str = "plant"
    guess: Callable[[Mapping[str, float], tuple], tuple[Any, Any]] | None = None
    units: tuple[str, ...] = ()
    input_units: tuple[str, ...] = ("N",)

    def __post_init__(self) -> None:
        if not callable(self.rhs):
            raise ProblemError("plant", self.rhs,
                               "must be a callable plant(symbols, phase) -> SX")
        states = checked_names("plant states", self.states)
        initial = checked_names("plant initial", self.initial)
        if len(initial) != len(states):
            raise ProblemError("plant initial", initial,
                               f"must name one parameter per state ({len(states)})")
        object.__setattr__(self, "states", states)
        object.__setattr__(self, "initial", initial)
        for what in ("position", "velocity"):
            if getattr(self, what) not in states:
                raise ProblemError(f"plant {what}", getattr(self, what),
                                   f"must be one of the states {states}")
        if self.position == self.velocity:
            raise ProblemError("plant velocity", self.velocity, "must differ from the position")
        if not isinstance(self.parameters, Mapping):
            raise ProblemError("plant parameters", self.parameters, "must be a mapping")
        object.__setattr__(self, "parameters", dict(self.parameters))
        for what in ("positive", "nonnegative"):
            object.__setattr__(self, what, tuple(getattr(self, what)))
        checked_name("plant name", self.name)
        if self.guess is not None and not callable(self.guess):
            raise ProblemError("plant guess", self.guess, "must be callable or None")
        object.__setattr__(self, "units", checked_units("plant units", self.units, states))
        object.__setattr__(self, "input_units",
                           checked_units("plant input_units", self.input_units))

    def __call__(self, sym: Symbols, phase: str) -> ca.SX:
        return self.rhs(sym, phase)

    @property
    def required(self) -> dict[str, str]:
        """The parameters a statement with this plant must give: its own and the initial
        state's."""
        out = dict(self.parameters)
        for state, par in zip(self.states, self.initial, strict=True):
            out.setdefault(par, f"value of the state {state} at the start of the cycle")
        return out

    @property
    def position_index(self) -> int:
        """Index of the racket position in the state."""
        return self.states.index(self.position)

    @property
    def velocity_index(self) -> int:
        """Index of the racket velocity in the state."""
        return self.states.index(self.velocity)


def racket_guess(parameters: Mapping[str, float], r: tuple) -> tuple[NDArray, NDArray]:
    """The racket state and input of Eqs 8-9 along a position profile ``r = (r, r_dot,
    r_ddot, r_dddot, ...)`` (the free-phase damping): ``f = I r_ddot + gamma r_dot``,
    ``u = tau f_dot + f``."""
    p = parameters
    f = p["inertia"] * r[2] + p["damping"] * r[1]
    fd = p["inertia"] * r[3] + p["damping"] * r[2]
    u = p["time_constant"] * fd + f
    return np.vstack([r[0], r[1], f]), u


RACKET = Plant(
    racket_dynamics, parameters=RACKET_PARAMETERS, positive=("inertia", "time_constant"),
    nonnegative=("damping", "impact_damping_factor"), name="racket (Eqs 8-9)",
    guess=racket_guess)
"""The racket of Ronsse et al. (2010), Eqs 8-9: ``x = [r, r_dot, f]``, one input ``u``."""


def racket_like(rhs: Callable[[Symbols, str], ca.SX]) -> Plant:
    """A bare right-hand side of the racket's state (Eqs 8-9 layout) as a :class:`Plant`; one
    per function, so that problems with the same function share one statement."""
    hit = _RACKET_LIKE.get(id(rhs))
    if hit is None or hit.rhs is not rhs:
        if rhs is racket_dynamics:
            hit = RACKET
        else:
            hit = dataclasses.replace(RACKET, rhs=rhs, name=getattr(rhs, "__name__", "plant"))
        if len(_RACKET_LIKE) > 64:
            _RACKET_LIKE.clear()
        _RACKET_LIKE[id(rhs)] = hit
    return hit


_RACKET_LIKE: dict[int, Plant] = {}
