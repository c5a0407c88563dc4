r"""The symbolic statement of one cycle of the hybrid ball-bouncing problem.

A :class:`CycleProblem` states, once and in CasADi symbols, everything a backend needs to
plan the racket movement from one impact to the next (Ronsse, Wei & Sternad 2010):

* the racket plant, Eqs 8-9, in two phases: an *impact phase* (damping multiplied by
  ``impact_damping_factor`` for ``impact_duration`` seconds after the impact) then a free phase;
* the ball flight after the last impact (Eq 1) and the impact target
  :math:`x_{des}(T) = (r_{des}, \dot r_{des})` as a symbolic function of the free impact time
  ``T`` (Eqs 1 and 6);
* the cost of Eq 7 as a tuple of named :class:`CostTerm` objects that a user can extend;
* the noise model (signal-dependent noise of Eqs 9-10 and internal target noise of Eq 12);
* optional :class:`Constraint` objects (bounds, no early contact).

Numeric values are bound by parameter name (:attr:`CycleProblem.parameters`); a problem is
immutable, and ``with_*`` methods return modified copies that share the symbolic expressions.
Construction validates every value and raises :class:`~ocbounce.errors.ProblemError` naming the
parameter and its value.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ocbounce import _validate as V
from ocbounce.errors import ProblemError
from ocbounce.statement import ball as ballmod
from ocbounce.statement.sensing import ObservationModel

__all__ = [
    "STATE_NAMES",
    "STATE_UNITS",
    "TARGET_NAMES",
    "TASK_PARAMETERS",
    "RACKET_PARAMETERS",
    "REQUIRED_PARAMETERS",
    "Symbols",
    "Plant",
    "RACKET",
    "CostTerm",
    "Constraint",
    "NoiseReadings",
    "CycleProblem",
    "racket_dynamics",
    "paper_cost_terms",
    "no_early_contact",
    "bound",
    "admissible_range",
    "impact_target",
    "statement_key",
]

STATE_NAMES: tuple[str, ...] = ("r", "r_dot", "f")
"""Racket state: position (m), velocity (m/s), muscle force (N) — Eqs 8-9."""

STATE_UNITS: tuple[str, ...] = ("m", "m/s", "N")
"""Units of the racket state :data:`STATE_NAMES`."""

TARGET_NAMES: tuple[str, ...] = ("r_des", "r_dot_des")
"""Impact target: racket position and velocity to reach at the next impact (Eq 6)."""

TASK_PARAMETERS: dict[str, str] = {
    "gravity": "gravity acting on the ball, g (m/s^2)",
    "restitution": "coefficient of restitution, alpha (Eq 3)",
    "target_apex": "target apex height b*_apex (m)",
    "rest_position": "racket rest position r0 (m)",
    "impact_duration": "duration of the impact phase (s)",
    "signal_noise": "signal-dependent noise strength c (Eqs 9-10)",
    "n_pos": "internal noise on the desired impact position (Eq 12)",
    "n_vel": "internal noise on the desired impact velocity (Eq 12)",
    "ball_position": "ball position just after the last impact, b_k (m)",
    "ball_velocity": "ball velocity just after the last impact (m/s)",
    "lowest_impact_height": "lowest admissible impact height (m)",
}
"""Parameters of the task every statement needs, whatever its plant: the ball, the impact
target (Eq 6), the noise model and the rest position of the cost (Eq 7)."""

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

REQUIRED_PARAMETERS: dict[str, str] = {
    k: {**TASK_PARAMETERS, **RACKET_PARAMETERS}[k] for k in (
        "gravity", "restitution", "target_apex", "rest_position", "inertia", "damping",
        "impact_damping_factor", "impact_duration", "time_constant", "signal_noise", "n_pos",
        "n_vel", "ball_position", "ball_velocity", "racket_position", "racket_velocity",
        "racket_force", "lowest_impact_height")}
"""The parameters of the paper's statement: :data:`TASK_PARAMETERS` and those of
:data:`RACKET`."""

_POSITIVE = ("gravity",)


class _NoSuchName(ProblemError, KeyError):
    """A name (symbol, cost term) that the problem does not have; also a ``KeyError``."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


def _name(what: str, value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise ProblemError(what, value, "must be a non-empty string")
    return value


def _names(what: str, names: Iterable[str]) -> tuple[str, ...]:
    """A non-empty tuple of distinct identifiers."""
    if isinstance(names, str) or not isinstance(names, Iterable):
        raise ProblemError(what, names, "must be a sequence of names")
    out = tuple(names)
    if not out or not all(isinstance(n, str) and n.isidentifier() for n in out):
        raise ProblemError(what, out, "must be a non-empty sequence of identifiers")
    if len(set(out)) != len(out):
        raise ProblemError(what, out, "must be distinct")
    return out


def _units(what: str, units: Iterable[str], states: tuple[str, ...] | None = None
           ) -> tuple[str, ...]:
    """A tuple of unit strings; for ``states``, one per state (``()``: the racket's units for
    the racket's states, no unit otherwise)."""
    if isinstance(units, str) or not isinstance(units, Iterable):
        raise ProblemError(what, units, "must be a sequence of unit strings")
    out = tuple(units)
    if not all(isinstance(u, str) for u in out):
        raise ProblemError(what, out, "must be a sequence of unit strings")
    if states is None:
        return out
    if not out:
        racket = dict(zip(STATE_NAMES, STATE_UNITS, strict=True))
        return tuple(racket.get(n, "") for n in states)
    if len(out) != len(states):
        raise ProblemError(what, out, f"must give one unit per state ({len(states)})")
    return out


def _symbols_arg(sym: Any) -> None:
    if not isinstance(sym, Symbols):
        raise ProblemError("sym", sym, "must be the problem's Symbols (problem.symbols)")


def _scalar_expr(what: str, expr: Any) -> ca.SX:
    """``expr`` as a scalar CasADi SX expression (a number is a constant expression)."""
    if isinstance(expr, (bool, np.bool_, str, bytes)) or expr is None:
        raise ProblemError(what, expr, "must be a scalar CasADi expression")
    try:
        out = ca.SX(expr)
    except (TypeError, ValueError, NotImplementedError, RuntimeError):
        raise ProblemError(what, expr, "must be a scalar CasADi expression") from None
    if out.shape != (1, 1):
        raise ProblemError(what, out.shape, "must be a scalar expression (1x1)")
    return out
_NONNEGATIVE = ("impact_duration", "signal_noise", "n_pos", "n_vel")


class Symbols:
    """The CasADi symbols a problem statement is written in.

    Parameters
    ----------
    parameter_names
        Names of the parameters (each becomes a scalar symbol).
    states
        Names of the plant's states, in order (default the racket of Eqs 8-9, ``r, r_dot, f``).
    inputs
        Names of the inputs (default ``u``, the neural command of Eq 9).
    targets
        Names of the impact target's entries (default ``r_des, r_dot_des``, Eq 6).

    Attributes
    ----------
    x
        State (``n_x`` x 1 SX), entries named :attr:`state_names`.
    u
        Control input (``n_u`` x 1 SX).
    t
        Time since the start of the cycle (the last impact), s.
    T
        Free impact time (cycle duration), s.
    target
        The impact target (``n_target`` x 1 SX), entries named :attr:`target_names`.
    p
        Column of every parameter symbol, in :attr:`names` order.
    names
        Parameter names.
    """

    def __init__(self, parameter_names: Iterable[str], states: Iterable[str] = STATE_NAMES,
                 inputs: Iterable[str] = ("u",), targets: Iterable[str] = TARGET_NAMES):
        self.state_names = _names("states", states)
        self.input_names = _names("inputs", inputs)
        self.target_names = _names("targets", targets)
        taken = [*self.state_names, *self.input_names, *self.target_names, "t", "T"]
        if len(set(taken)) != len(taken):
            raise ProblemError("states, inputs and targets", taken,
                               "must have distinct names (and not t or T)")
        self.x = ca.SX.sym("x", len(self.state_names))
        self.u = ca.SX.sym("u", len(self.input_names))
        self.t = ca.SX.sym("t")
        self.T = ca.SX.sym("T")
        self.target = ca.SX.sym("target", len(self.target_names))
        self.names: tuple[str, ...] = tuple(dict.fromkeys(parameter_names))
        clash = sorted(set(self.names) & set(taken))
        if clash:
            raise ProblemError("parameter names", clash,
                               "must differ from the state, input and target names")
        self._p = {n: ca.SX.sym(n) for n in self.names}
        self.p = ca.vertcat(*self._p.values()) if self._p else ca.SX(0, 1)

    @property
    def n_x(self) -> int:
        """Number of states."""
        return len(self.state_names)

    @property
    def n_u(self) -> int:
        """Number of inputs."""
        return len(self.input_names)

    @property
    def n_target(self) -> int:
        """Number of entries of the impact target."""
        return len(self.target_names)

    def extended(self, names: Iterable[str]) -> Symbols:
        """A copy that also holds ``names`` as parameters (existing symbols are shared)."""
        new = object.__new__(Symbols)
        new.__dict__.update({k: v for k, v in self.__dict__.items() if k not in ("_p", "p")})
        new._p = dict(self._p)
        for n in names:
            if n not in new._p:
                new._p[n] = ca.SX.sym(n)
        new.names = tuple(new._p)
        new.p = ca.vertcat(*new._p.values())
        return new

    def state(self, name: str) -> ca.SX:
        """The state called ``name``."""
        return self.x[self.state_index(name)]

    def state_index(self, name: str) -> int:
        """Position of the state called ``name`` in :attr:`x`."""
        if name not in self.state_names:
            raise _NoSuchName("state", name, "names no state of the problem",
                              f"states: {', '.join(self.state_names)}")
        return self.state_names.index(name)

    def target_entry(self, name: str) -> ca.SX:
        """The target entry called ``name``."""
        if name not in self.target_names:
            raise _NoSuchName("target", name, "names no target entry of the problem",
                              f"targets: {', '.join(self.target_names)}")
        return self.target[self.target_names.index(name)]

    # convenient names from the paper
    @property
    def r(self) -> ca.SX:
        return self.state("r")

    @property
    def r_dot(self) -> ca.SX:
        return self.state("r_dot")

    @property
    def f(self) -> ca.SX:
        return self.state("f")

    @property
    def r_des(self) -> ca.SX:
        return self.target_entry("r_des")

    @property
    def r_dot_des(self) -> ca.SX:
        return self.target_entry("r_dot_des")

    def __getitem__(self, name: str) -> ca.SX:
        if name in self._p:
            return self._p[name]
        if name in self.state_names:
            return self.state(name)
        if name in self.input_names:
            return self.u[self.input_names.index(name)]
        if name in self.target_names:
            return self.target_entry(name)
        if name in ("t", "T"):
            return getattr(self, name)
        raise _NoSuchName("symbol", name,
                          "names no symbol of the problem",
                          f"states and inputs: {', '.join(self.state_names + self.input_names)}"
                          f"; parameters: {', '.join(self.names)}")

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and name in self._p

    def ball(self) -> tuple[ca.SX, ca.SX]:
        """Ball position and velocity at time ``t`` of the cycle (Eq 1), symbolically."""
        return ballmod.flight(self.t, self["ball_position"], self["ball_velocity"],
                              self["gravity"])


@dataclass(frozen=True)
class CostTerm:
    r"""One named term of the cycle cost (Eq 7 and its extensions).

    Parameters
    ----------
    name
        Unique name, e.g. ``"terminal_position"`` or ``"energy"``.
    kind
        ``"terminal"`` (evaluated at the impact, in ``x``, ``target``, parameters) or
        ``"running"`` (integrated over the cycle, :math:`\int_0^T \ell\,dt`, in ``x``, ``u``,
        ``t``, ``target``, parameters).
    expr
        The scalar CasADi expression, *without* the weight.
    weight
        A parameter name, a number, or a CasADi expression in the parameters.
    description
        One line for reports.
    """

    name: str
    kind: Literal["terminal", "running"]
    expr: ca.SX
    weight: str | float | ca.SX = 1.0
    description: str = ""

    def __post_init__(self) -> None:
        _name("cost term name", self.name)
        where = f"cost term {self.name!r}"
        if self.kind not in ("terminal", "running"):
            raise ProblemError(f"{where} kind", self.kind, "must be 'terminal' or 'running'")
        object.__setattr__(self, "expr", _scalar_expr(f"{where} expr", self.expr))
        w = self.weight
        if isinstance(w, str):
            _name(f"{where} weight", w)
        elif isinstance(w, (ca.SX, ca.MX)):
            _scalar_expr(f"{where} weight", w)
        else:
            w = V.real(f"{where} weight", w)
            if w < 0:
                raise ProblemError(f"{where} weight", w, "must be >= 0")
            object.__setattr__(self, "weight", w)
        if not isinstance(self.description, str):
            raise ProblemError(f"{where} description", self.description, "must be a string")

    def weight_expr(self, sym: Symbols) -> ca.SX:
        """The weight as a CasADi expression in the parameters."""
        if isinstance(self.weight, str):
            return sym[self.weight]
        return ca.SX(self.weight) if not isinstance(self.weight, ca.SX) else self.weight

    def weighted(self, sym: Symbols) -> ca.SX:
        """``weight * expr``."""
        return self.weight_expr(sym) * self.expr


@dataclass(frozen=True)
class Constraint:
    """An optional constraint on the cycle (honoured by the backends that support constraints).

    Parameters
    ----------
    name
        Unique name.
    expr
        Scalar CasADi expression in ``x``, ``u``, ``t``, ``T``, ``target`` and parameters.
    lower, upper
        Bounds, ``lower <= expr <= upper`` (use ``-inf``/``inf`` for one-sided constraints).
    kind
        ``"path"``: enforced at every time of the cycle with ``t >= start``;
        ``"terminal"``: at the impact.
    start
        For path constraints, the time after the last impact from which the constraint holds
        (s), or ``"impact_phase"`` for the end of the impact phase (no early contact starts
        there, when ball and racket have separated).
    end
        For path constraints, the constraint holds until ``T - end`` (s before the impact).
    description
        One line for reports.
    """

    name: str
    expr: ca.SX
    lower: float = -math.inf
    upper: float = math.inf
    kind: Literal["path", "terminal"] = "path"
    start: float | Literal["impact_phase"] = 0.0
    end: float = 0.0
    description: str = ""

    def __post_init__(self) -> None:
        _name("constraint name", self.name)
        where = f"constraint {self.name!r}"
        object.__setattr__(self, "expr", _scalar_expr(f"{where} expr", self.expr))
        lo = V.real(f"{where} lower", self.lower, allow_inf=True)
        hi = V.real(f"{where} upper", self.upper, allow_inf=True)
        if not lo <= hi:
            raise ProblemError(f"{where} bounds", (lo, hi), "lower must not exceed upper")
        if lo == math.inf or hi == -math.inf:
            raise ProblemError(f"{where} bounds", (lo, hi), "can never hold")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)
        if self.kind not in ("path", "terminal"):
            raise ProblemError(f"{where} kind", self.kind, "must be 'path' or 'terminal'")
        if not (isinstance(self.start, str) and self.start == "impact_phase"):
            start = V.real(f"{where} start", self.start)
            if start < 0:
                raise ProblemError(f"{where} start", start,
                                   "must be >= 0 (s after the last impact) or 'impact_phase'")
            object.__setattr__(self, "start", start)
        end = V.real(f"{where} end", self.end)
        if end < 0:
            raise ProblemError(f"{where} end", end, "must be >= 0 (s before the impact)")
        object.__setattr__(self, "end", end)
        if not isinstance(self.description, str):
            raise ProblemError(f"{where} description", self.description, "must be a string")


@dataclass(frozen=True)
class NoiseReadings:
    """How the paper's noise parameters are read (design notes section 6).

    Parameters
    ----------
    signal_noise_scaling
        ``"per_step"`` (default): Eq 10 as written, ``x+ = A x + B (u + c u eps)`` with
        ``eps ~ N(0, 1)`` per time step, no ``sqrt(dt)``; ``"brownian"``: Eq 9 read as a
        Brownian increment, the input noise of one step having variance ``(c u)^2 / dt``.
    internal_noise_scale
        ``"std"`` (default): ``n_pos`` and ``n_vel`` of Eq 12 are standard deviations;
        ``"variance"``: they are the variances the equation writes.
    internal_noise_redraw
        ``"step"`` (default): the internal target noise of Eq 12 is redrawn every time step
        (eta_t); ``"cycle"``: drawn once per cycle.
    """

    signal_noise_scaling: Literal["per_step", "brownian"] = "per_step"
    internal_noise_scale: Literal["std", "variance"] = "std"
    internal_noise_redraw: Literal["step", "cycle"] = "step"

    def __post_init__(self) -> None:
        for f, allowed in (("signal_noise_scaling", ("per_step", "brownian")),
                           ("internal_noise_scale", ("std", "variance")),
                           ("internal_noise_redraw", ("step", "cycle"))):
            v = getattr(self, f)
            if not isinstance(v, str) or v not in allowed:
                raise ProblemError(f, v, f"must be one of {allowed}")

    def internal_std(self, n_pos: float, n_vel: float) -> tuple[float, float]:
        """Standard deviations of the Eq 12 noise on ``(r_des, r_dot_des)``."""
        if self.internal_noise_scale == "std":
            return float(n_pos), float(n_vel)
        return math.sqrt(n_pos), math.sqrt(n_vel)


# --------------------------------------------------------------------------------------------
# Standard pieces of the statement
# --------------------------------------------------------------------------------------------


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
        states = _names("plant states", self.states)
        initial = _names("plant initial", self.initial)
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
        _name("plant name", self.name)
        if self.guess is not None and not callable(self.guess):
            raise ProblemError("plant guess", self.guess, "must be callable or None")
        object.__setattr__(self, "units", _units("plant units", self.units, states))
        object.__setattr__(self, "input_units", _units("plant input_units", self.input_units))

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


def impact_target(sym: Symbols) -> ca.SX:
    r"""The impact target as a function of the impact time ``T`` (Eqs 1 and 6).

    .. math::
        r_{des}(T) = b(T),\qquad
        \dot r_{des}(T) = \frac{\alpha\dot b^-(T) + \sqrt{2g(b^*_{apex} - b(T))}}{1+\alpha}
    """
    b, r_dot_des = ballmod.impact_target(sym.T, sym["ball_position"], sym["ball_velocity"],
                                         sym["gravity"], sym["restitution"], sym["target_apex"])
    return ca.vertcat(b, r_dot_des)


def paper_cost_terms(sym: Symbols, energy_weight: str | ca.SX = "w_energy",
                     rest_weight: str | ca.SX = "w_rest") -> tuple[CostTerm, ...]:
    r"""The four terms of Eq 7.

    .. math::
        Q = \|r(T) - r_{des}\|^2 + \|\dot r(T) - \dot r_{des}\|^2
            + w_{rest}\int_0^T \|r - r_0\|^2 dt + w_{energy}\int_0^T \|u\|^2 dt

    The weights are continuous-time weights; how the paper's per-step values map onto them is
    the formulation's choice (see :mod:`formulations.ronsse2010`).
    """
    return (
        CostTerm("terminal_position", "terminal", (sym.r - sym.r_des) ** 2, "w_position",
                 "squared racket position error at impact (Eq 7, term 1)"),
        CostTerm("terminal_velocity", "terminal", (sym.r_dot - sym.r_dot_des) ** 2,
                 "w_velocity", "squared racket velocity error at impact (Eq 7, term 2)"),
        CostTerm("rest", "running", (sym.r - sym["rest_position"]) ** 2, rest_weight,
                 "excursion from the rest position r0 (Eq 7, term 3)"),
        CostTerm("energy", "running", sym.u[0] ** 2, energy_weight,
                 "control effort (Eq 7, term 4)"),
    )


def no_early_contact(sym: Symbols, margin: float = 0.0, start: str | float = "impact_phase",
                     end: float | None = None, name: str = "no_early_contact") -> Constraint:
    """The hybrid constraint ``r(t) <= b(t) - margin`` before the impact.

    Parameters
    ----------
    sym
        The problem's symbols.
    margin
        Clearance between racket and ball (m, >= 0).
    start
        Time after the last impact from which it holds; ``"impact_phase"`` (default) means the
        end of the impact phase, when ball and racket have separated.
    end
        It holds until ``T - end``. Required (> 0) with a clearance: a margin > 0 up to the
        impact contradicts the contact at ``T`` (the racket would have to jump the margin in
        an instant), so the answer would depend on where a backend samples the constraint.
        Default 0 for ``margin = 0``.
    """
    _symbols_arg(sym)
    margin = V.real("margin", margin)
    V.nonnegative("margin", margin)
    if end is None:
        if margin > 0:
            raise ProblemError("end", end, "must be given (> 0) with a clearance margin > 0",
                               "e.g. end=0.03: the clearance holds until 30 ms before impact")
        end = 0.0
    end = V.real("end", end)
    V.nonnegative("end", end)
    if isinstance(start, str) and start == "impact_phase":
        start_val: float | str = start
    else:
        start_val = V.real("start", start)
        V.nonnegative("start", start_val)
    _name("name", name)
    b, _ = sym.ball()
    return Constraint(name, sym.r - b, upper=-margin, kind="path", start=start_val,
                      end=end,
                      description=f"racket stays {margin:g} m below the ball until "
                                  f"{end:g} s before impact")


def bound(sym: Symbols, variable: str, lower: float = -math.inf, upper: float = math.inf,
          name: str | None = None) -> Constraint:
    """A bound on a state or input along the cycle, e.g. ``bound(sym, "f", -5, 5)``.

    Parameters
    ----------
    sym
        The problem's symbols.
    variable
        A state or input name, e.g. ``"r"``, ``"r_dot"``, ``"f"`` (the state of Eqs 8-9) or
        ``"u"`` (the input).
    lower, upper
        The bounds (``-inf``/``inf`` for one side); ``lower <= upper``.
    name
        Default ``"<variable>_bounds"``.
    """
    _symbols_arg(sym)
    names = (*sym.state_names, *sym.input_names)
    if not isinstance(variable, str) or variable not in names:
        raise ProblemError("variable", variable, f"must be one of {names}")
    lower = V.real("lower", lower, allow_inf=True)
    upper = V.real("upper", upper, allow_inf=True)
    if not lower <= upper:
        raise ProblemError("lower", lower, f"must not exceed upper={upper!r}")
    if lower == math.inf or upper == -math.inf:
        raise ProblemError("lower" if lower == math.inf else "upper",
                           lower if lower == math.inf else upper, "leaves no admissible value")
    if name is not None:
        _name("name", name)
    return Constraint(name or f"{variable}_bounds", sym[variable], lower=lower, upper=upper,
                      kind="path", description=f"{lower:g} <= {variable} <= {upper:g}")


def admissible_range(ball_position: float, ball_velocity: float, gravity: float,
                     target_apex: float, lowest_impact_height: float, min_time: float = 0.0,
                     bounds: tuple[float, float] | None = None) -> tuple[float, float]:
    """Admissible impact times of a ball flight (Eq 1): the descending branch, below the target
    apex, above ``lowest_impact_height``, not before ``min_time``, within ``bounds``.

    Raises
    ------
    ProblemError
        If the range is empty.
    """
    inputs = dict(ball_position=ball_position, ball_velocity=ball_velocity,
                  target_apex=target_apex, lowest_impact_height=lowest_impact_height,
                  min_time=min_time)
    x = {k: V.real(k, v) for k, v in inputs.items()}
    g = V.real("gravity", gravity)
    V.gravity(g)
    x["gravity"] = g
    if bounds is not None:
        bounds = V.pair("impact_time_bounds", bounds, allow_inf=True)
    b0, v0 = x["ball_position"], x["ball_velocity"]
    try:
        lo = max(v0 / g, 0.0, x["min_time"])
        t_apex_target = ballmod.time_at_height(b0, v0, g, x["target_apex"], "descending")
        hi = ballmod.time_at_height(b0, v0, g, x["lowest_impact_height"], "descending")
    except ProblemError:  # an overflow, reported under this function's names
        V.finite_result(math.inf, x)
    V.finite_result(lo, x)
    if not math.isnan(t_apex_target):
        lo = max(lo, t_apex_target)
    if math.isnan(hi):
        hi = 0.0
    if bounds is not None:
        lo = max(lo, bounds[0])
        hi = min(hi, bounds[1])
    if not hi > lo:
        given = ", ".join(f"{k}={v:g}" for k, v in x.items())
        raise ProblemError(
            "impact_time_bounds" if bounds else "ball state", bounds or (b0, v0),
            f"leave no admissible impact time (descending branch gives [{lo:.4g}, "
            f"{hi:.4g}] s with {given})",
            "check the ball state, lowest_impact_height and impact_time_bounds",
        )
    return float(lo), float(hi)


# --------------------------------------------------------------------------------------------
# The problem
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CycleProblem:
    r"""One cycle of the hybrid problem, from the last impact to the next (free) impact.

    Build one with :func:`formulations.ronsse2010.build`; construct directly only to state a
    different task. All fields are validated at construction.

    Parameters
    ----------
    symbols
        The :class:`Symbols` every expression is written in.
    parameters
        Numeric value of every parameter, by name (must cover :data:`REQUIRED_PARAMETERS`
        and every parameter a term uses).
    cost_terms
        The named cost terms (Eq 7 and extensions).
    constraints
        Optional constraints (backends without constraint support refuse a problem with any).
    noise
        How the noise parameters are read.
    impact_time_bounds
        Optional user bounds ``(lower, upper)`` on ``T`` (s), intersected with the admissible
        range (see :meth:`admissible_impact_times`).
    units, options
        Units of the parameters and the formulation's named options (recorded in reports).
    name
        A label, e.g. ``"ronsse2010 g7"``.
    plant
        The :class:`Plant` (default :data:`RACKET`, Eqs 8-9), or a callable
        ``plant(symbols, phase) -> SX`` giving the right-hand side of the racket state of Eqs
        8-9 in ``phase`` (``"impact"`` or ``"free"``).
    target_law
        ``target_law(symbols) -> SX``: the impact target (``n_target`` x 1) in ``symbols.T``
        and the parameters; default :func:`impact_target` (Eqs 1 and 6).
    target_noise
        For each target entry, the parameter holding the internal noise of Eq 12 on it
        (default ``r_des -> n_pos``, ``r_dot_des -> n_vel``); entries not named are noiseless.
    observation
        An optional sensory channel (:class:`~ocbounce.statement.sensing.ObservationModel`: which
        states are observed, observation and estimation noise, a sensory delay); ``None``
        (default): the state is observed exactly and at once, as in the paper. Backends
        declaring the ``observation`` capability solve it with an optimal estimator (Todorov
        2005); the others refuse it.

    Notes
    -----
    Expressions available to a user who extends the problem: ``problem.symbols.r``,
    ``.r_dot``, ``.f``, ``.u``, ``.t``, ``.T``, ``.r_des``, ``.r_dot_des`` and
    ``problem.symbols["<parameter>"]``.
    """

    symbols: Symbols
    parameters: Mapping[str, float]
    cost_terms: tuple[CostTerm, ...]
    constraints: tuple[Constraint, ...] = ()
    noise: NoiseReadings = field(default_factory=NoiseReadings)
    impact_time_bounds: tuple[float, float] | None = None
    units: Mapping[str, str] = field(default_factory=dict)
    options: Mapping[str, Any] = field(default_factory=dict)
    name: str = "cycle"
    plant: Plant | Callable[[Symbols, str], ca.SX] = RACKET
    target_law: Callable[[Symbols], ca.SX] = impact_target
    target_noise: Mapping[str, str] = field(
        default_factory=lambda: {"r_des": "n_pos", "r_dot_des": "n_vel"})
    observation: Any = None

    # ---------------------------------------------------------------- construction
    def __post_init__(self) -> None:
        self._validate_fields()
        params = {}
        for k, v in dict(self.parameters).items():
            params[_name("parameter name", k)] = V.real(k, v)
        object.__setattr__(self, "parameters", params)
        missing = [k for k in self.symbols.names if k not in params]
        if missing:
            raise ProblemError("parameters", sorted(missing), "have no value",
                               "pass a value for each parameter symbol")
        unknown = [k for k in params if k not in self.symbols]
        if unknown:
            sym = self.symbols.extended(unknown)
            object.__setattr__(self, "symbols", sym)
        required = {**TASK_PARAMETERS, **self.plant.required}
        req = [k for k in required if k not in params]
        if req:
            raise ProblemError("parameters", req, "are required",
                               "; ".join(f"{k}: {required[k]}" for k in req))
        self._validate_values()
        self._validate_terms()
        self._validate_constraints()
        for phase in ("impact", "free"):
            self._check_free_symbols(f"plant ({phase} phase)", self.dynamics(phase), "running")
        self._check_scale()

    def _check_scale(self) -> None:
        """The admissible range is not empty and the target of Eq 6 is finite over it: values
        so large or small that the ball flight overflows are named here, not in a backend."""
        lo, hi = self.admissible_impact_times()  # raises if empty
        p = self.parameters
        names = ("gravity", "ball_position", "ball_velocity", "target_apex", "restitution")
        if not self.target_is_eq6:
            try:
                self.target_at(np.array([lo, hi]))
            except ProblemError:
                raise ProblemError(
                    "target_law", self.target_law,
                    f"gives a target that is not finite at the admissible impact times "
                    f"[{lo:.6g}, {hi:.6g}] s",
                    "e.g. Eq 6's square root at the apex, negative by rounding: clamp the "
                    "height with casadi.fmin(b, target_apex)") from None
            return
        try:
            target = self.target_at(np.array([lo, hi]))
        except ProblemError:
            target = np.array([math.inf])
        V.finite_result(target, {k: p[k] for k in names})

    def _validate_fields(self) -> None:
        """Types of the fields (the values are checked by :meth:`_validate_values`)."""
        if self.observation is not None:
            if not isinstance(self.observation, ObservationModel):
                raise ProblemError("observation", self.observation,
                                   "must be an ocbounce.statement.sensing.ObservationModel or None")
            if self.observation.n_plant != self.symbols.n_x:
                raise ProblemError("observation.H", self.observation.H.shape,
                                   f"must have one column per plant state ({self.symbols.n_x}: "
                                   f"{', '.join(self.symbols.state_names)})")
        if not isinstance(self.symbols, Symbols):
            raise ProblemError("symbols", self.symbols, "must be a Symbols instance")
        if not isinstance(self.parameters, Mapping):
            raise ProblemError("parameters", self.parameters,
                               "must be a mapping of parameter names to numbers")
        for f, cls in (("cost_terms", CostTerm), ("constraints", Constraint)):
            items = getattr(self, f)
            if isinstance(items, (str, bytes, Mapping)) or not isinstance(items, Iterable):
                raise ProblemError(f, items, f"must be a sequence of {cls.__name__}")
            items = tuple(items)
            bad = [i for i in items if not isinstance(i, cls)]
            if bad:
                raise ProblemError(f, bad[0], f"must be a sequence of {cls.__name__}")
            object.__setattr__(self, f, items)
        if not isinstance(self.noise, NoiseReadings):
            raise ProblemError("noise", self.noise, "must be a NoiseReadings instance")
        if self.impact_time_bounds is not None:
            object.__setattr__(self, "impact_time_bounds",
                               V.pair("impact_time_bounds", self.impact_time_bounds,
                                      allow_inf=True))
        for f in ("units", "options"):
            if not isinstance(getattr(self, f), Mapping):
                raise ProblemError(f, getattr(self, f), "must be a mapping")
        if not isinstance(self.name, str):
            raise ProblemError("name", self.name, "must be a string")
        if not isinstance(self.plant, Plant):
            if not callable(self.plant):
                raise ProblemError("plant", self.plant,
                                   "must be a Plant or a callable plant(symbols, phase) -> SX")
            object.__setattr__(self, "plant", _racket_like(self.plant))
        if self.plant.states != self.symbols.state_names:
            raise ProblemError("plant states", self.plant.states,
                               f"must be the symbols' states {self.symbols.state_names}")
        if not callable(self.target_law):
            raise ProblemError("target_law", self.target_law,
                               "must be a callable target_law(symbols) -> SX")
        if not isinstance(self.target_noise, Mapping):
            raise ProblemError("target_noise", self.target_noise, "must be a mapping")
        object.__setattr__(self, "target_noise", dict(self.target_noise))
        stray = sorted(set(self.target_noise) - set(self.symbols.target_names))
        if stray:
            raise ProblemError("target_noise", stray, "names no target entry",
                               f"targets: {', '.join(self.symbols.target_names)}")

    def _validate_values(self) -> None:
        p = self.parameters
        V.gravity(p["gravity"])
        V.restitution(p["restitution"])
        for k in (*_POSITIVE, *self.plant.positive):
            V.positive(k, p[k])
        for k in (*_NONNEGATIVE, *self.plant.nonnegative):
            V.nonnegative(k, p[k])
        for k in self.target_noise.values():
            V.nonnegative(k, p[k])
        apex = p["target_apex"]
        start = self.plant.initial[self.plant.position_index]
        if not apex > p[start]:
            raise ProblemError("target_apex", apex,
                               f"must be above the racket ({start}={p[start]!r})",
                               "the ball must be sent up to a target above the impact")
        if p[start] > p["ball_position"] + 1e-9:
            raise ProblemError(start, p[start],
                               f"must not be above the ball (ball_position={p['ball_position']})")
        if not p["lowest_impact_height"] < apex:
            raise ProblemError("lowest_impact_height", p["lowest_impact_height"],
                               f"must be below target_apex={apex}")
        if p["ball_position"] < p["lowest_impact_height"]:
            raise ProblemError("ball_position", p["ball_position"],
                               f"is below the lowest impact height (lowest_impact_height="
                               f"{p['lowest_impact_height']} m)",
                               "the last impact cannot have happened below the ground")
        if self.impact_time_bounds is not None:
            lo, hi = self.impact_time_bounds
            if lo < 0:
                raise ProblemError("impact_time_bounds", self.impact_time_bounds,
                                   "must not start before the last impact (lower >= 0)")
            if not lo < hi:
                raise ProblemError("impact_time_bounds", self.impact_time_bounds,
                                   "must be an increasing pair (lower, upper)")
            if hi <= p["impact_duration"]:
                raise ProblemError(
                    "impact_time_bounds", self.impact_time_bounds,
                    f"must end after the impact phase (impact_duration={p['impact_duration']} s)",
                    "a cycle cannot be shorter than the impact phase",
                )

    def _allowed(self, kind: str) -> list[ca.SX]:
        s = self.symbols
        base = [s.x, s.t, s.T, s.target, s.p]
        return base if kind == "terminal" else base + [s.u]

    def _validate_terms(self) -> None:
        names = [t.name for t in self.cost_terms]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ProblemError("cost_terms", sorted(dup), "names must be unique")
        for term in self.cost_terms:
            if term.kind not in ("terminal", "running"):
                raise ProblemError(f"cost term {term.name!r} kind", term.kind,
                                   "must be 'terminal' or 'running'")
            expr = ca.SX(term.expr)
            if expr.shape != (1, 1):
                raise ProblemError(f"cost term {term.name!r}", expr.shape, "must be scalar")
            if term.kind == "terminal" and ca.depends_on(expr, self.symbols.u):
                raise ProblemError(f"cost term {term.name!r}", "depends on u",
                                   "a terminal term is a function of the impact state only")
            if isinstance(term.weight, str) and term.weight not in self.parameters:
                raise ProblemError(f"cost term {term.name!r} weight", term.weight,
                                   "names no parameter", "add it to the parameters")
            self._check_free_symbols(f"cost term {term.name!r}", expr, "running")
            w = self.evaluate(term.weight_expr(self.symbols))
            if not (np.isfinite(w) and w >= 0):
                if isinstance(term.weight, str):
                    raise ProblemError(term.weight, self.parameters[term.weight],
                                       f"must be >= 0 (weight of cost term {term.name!r})")
                used = [v.name() for v in ca.symvar(term.weight_expr(self.symbols))]
                values = ", ".join(f"{k}={self.parameters[k]!r}" for k in used
                                   if k in self.parameters)
                raise ProblemError(f"weight of cost term {term.name!r}", w,
                                   f"must be a finite number >= 0 (from {values})")

    def _validate_constraints(self) -> None:
        names = [c.name for c in self.constraints]
        if len(set(names)) != len(names):
            raise ProblemError("constraints", names, "names must be unique")
        for c in self.constraints:
            self._check_free_symbols(f"constraint {c.name!r}", ca.SX(c.expr), "running")
            if not c.lower <= c.upper:
                raise ProblemError(f"constraint {c.name!r} bounds", (c.lower, c.upper),
                                   "lower must not exceed upper")
            if c.kind not in ("path", "terminal"):
                raise ProblemError(f"constraint {c.name!r} kind", c.kind,
                                   "must be 'path' or 'terminal'")
            V.nonnegative(f"constraint {c.name!r} end", c.end)

    def _check_free_symbols(self, what: str, expr: ca.SX, kind: str) -> None:
        allowed = ca.vertcat(*[ca.vec(a) for a in self._allowed(kind)])
        allowed_names = {allowed[i].name() for i in range(allowed.numel())}
        stray = [s.name() for s in ca.symvar(expr) if s.name() not in allowed_names]
        if stray:
            raise ProblemError(what, stray, "uses symbols that are not part of the problem",
                               "build expressions from problem.symbols")

    # ---------------------------------------------------------------- numeric access
    @property
    def p(self) -> NDArray:
        """Parameter values in :attr:`Symbols.names` order."""
        return np.array([self.parameters[n] for n in self.symbols.names], dtype=float)

    def __getitem__(self, name: str) -> float:
        return self.parameters[name]

    def evaluate(self, expr: ca.SX, **values: Any) -> Any:
        """Evaluate an expression with the parameters bound; ``values`` binds other symbols
        by name (``x``, ``u``, ``t``, ``T``, ``target``). Returns a float or an array."""
        s = self.symbols
        unknown = sorted(set(values) - {"x", "u", "t", "T", "target"})
        if unknown:
            raise TypeError(f"evaluate() got unknown symbols {unknown}; "
                            "use x, u, t, T, target")
        expr = expr if isinstance(expr, ca.SX) else ca.SX(V.real("expr", expr))
        ins = [s.x, s.u, s.t, s.T, s.target, s.p]
        f = ca.Function("eval", ins, [expr], {"allow_free": True})
        shapes = {"x": s.n_x, "u": s.n_u, "t": 1, "T": 1, "target": s.n_target}
        args = []
        for k, n in shapes.items():
            if k not in values:
                args.append(np.zeros(n))
                continue
            V.finite(k, values[k])
            v = np.asarray(values[k], dtype=float).reshape(-1)
            if v.size != n:
                raise ProblemError(k, values[k], f"must hold {n} number(s)")
            args.append(v)
        out = np.array(f(*args, self.p), dtype=float)
        return float(out.squeeze()) if out.size == 1 else out.squeeze()

    @property
    def initial_state(self) -> NDArray:
        """The plant's state at the start of the cycle (``[r, r_dot, f]`` for the racket)."""
        p = self.parameters
        return np.array([p[k] for k in self.plant.initial], dtype=float)

    @property
    def n_x(self) -> int:
        """Number of plant states."""
        return self.symbols.n_x

    @property
    def n_target(self) -> int:
        """Number of entries of the impact target."""
        return self.symbols.n_target

    @property
    def signal_units(self) -> dict[str, str]:
        """The unit of each state and input, by name, in the order of the symbols (the
        plant's :attr:`Plant.units` and :attr:`Plant.input_units`; ``""`` where none is
        given)."""
        s, plant = self.symbols, self.plant
        ins = (*plant.input_units, *("",) * s.n_u)[:s.n_u]
        return {**dict(zip(s.state_names, plant.units, strict=True)),
                **dict(zip(s.input_names, ins, strict=True))}

    @property
    def target_is_eq6(self) -> bool:
        """Whether the impact target is the paper's, Eqs 1 and 6 (``[r_des, r_dot_des]``)."""
        return (self.target_law is impact_target
                and self.symbols.target_names == TARGET_NAMES)

    def target_noise_std(self) -> NDArray:
        """Standard deviation of the internal noise of Eq 12 on each target entry."""
        p = self.parameters
        sd = np.zeros(self.n_target)
        names = self.symbols.target_names
        if self.target_is_eq6 and self.target_noise == {"r_des": "n_pos", "r_dot_des": "n_vel"}:
            sd[:] = self.noise.internal_std(p["n_pos"], p["n_vel"])
            return sd
        for k, par in self.target_noise.items():
            sd[names.index(k)] = self.noise.internal_std(p[par], p[par])[0]
        return sd

    @property
    def impact_duration(self) -> float:
        """Duration of the impact phase (s)."""
        return self.parameters["impact_duration"]

    def ball_at(self, t: Any) -> tuple[NDArray, NDArray]:
        """Ball position and velocity at times ``t`` after the last impact (Eq 1)."""
        p = self.parameters
        V.finite("t", t)
        b, bd = ballmod.flight(np.asarray(t, dtype=float), p["ball_position"],
                               p["ball_velocity"], p["gravity"])
        return b, bd

    def target_at(self, T: Any) -> NDArray:
        """Impact target (``[r_des, r_dot_des]``, Eqs 1 and 6) for impact times ``T``.

        Returns an array of shape ``(n_target,)`` for scalar ``T`` or ``(n_target, len(T))``.
        """
        p = self.parameters
        V.finite("T", T)
        if not self.target_is_eq6:
            Ta = np.asarray(T, dtype=float)
            n = max(Ta.size, 1)
            fn = _target_function(self)
            fn = fn if n == 1 else fn.map(n)
            out = np.array(fn(Ta.reshape(1, -1), np.repeat(self.p[:, None], n, 1)),
                           dtype=float).reshape(self.n_target, n)
            if not np.all(np.isfinite(out)):
                raise ProblemError("T", T, "gives a target that is not finite")
            return out[:, 0] if Ta.ndim == 0 else out.reshape(self.n_target, *Ta.shape)
        b, rd = ballmod.impact_target(np.asarray(T, dtype=float), p["ball_position"],
                                      p["ball_velocity"], p["gravity"], p["restitution"],
                                      p["target_apex"])
        return np.stack([b, rd])

    def admissible_impact_times(self) -> tuple[float, float]:
        """The range of impact times ``T`` the free-time search may use.

        The *admissible range* is the ball's descending branch (after its apex, so the racket
        never meets a rising ball — that short-``T`` spurious minimum of the cost is excluded),
        below the target apex (Eq 6 needs ``b(T) <= b*_apex``), after the impact phase, and
        above ``lowest_impact_height``; intersected with :attr:`impact_time_bounds`.

        Raises
        ------
        ProblemError
            If the range is empty.
        """
        p = self.parameters
        try:
            return admissible_range(p["ball_position"], p["ball_velocity"], p["gravity"],
                                    p["target_apex"], p["lowest_impact_height"],
                                    p["impact_duration"], self.impact_time_bounds)
        except ProblemError as e:  # the range's min_time is this problem's impact_duration
            raise ProblemError(e.parameter, e.value,
                               e.requirement.replace("min_time", "impact_duration"),
                               e.hint) from None

    # ---------------------------------------------------------------- symbolic access
    def dynamics(self, phase: Literal["impact", "free"]) -> ca.SX:
        """Right-hand side of the plant in ``phase`` (Eqs 8-9 by default)."""
        rhs = ca.SX(self.plant(self.symbols, phase))
        n = self.symbols.n_x
        if rhs.shape != (n, 1):
            raise ProblemError("plant", rhs.shape, f"must return a {n}x1 right-hand side")
        return rhs

    @property
    def signal_noise(self) -> ca.SX:
        """Amplitude of the signal-dependent noise added to ``u`` (Eq 9): ``c * u``."""
        return self.symbols["signal_noise"] * self.symbols.u[0]

    @property
    def target(self) -> ca.SX:
        """The impact target (``[r_des(T), r_dot_des(T)]``, Eqs 1 and 6) in the symbols ``T``
        and parameters."""
        tg = ca.SX(self.target_law(self.symbols))
        n = self.symbols.n_target
        if tg.shape != (n, 1):
            raise ProblemError("target_law", tg.shape, f"must return a {n}x1 target")
        return tg

    def constraint_start(self, constraint: Constraint) -> float:
        """The time (s) from which a path constraint holds, with ``"impact_phase"`` resolved."""
        if constraint.start == "impact_phase":
            return self.impact_duration
        return float(constraint.start)

    def term(self, name: str) -> CostTerm:
        """The cost term called ``name``."""
        for t in self.cost_terms:
            if t.name == name:
                return t
        raise _NoSuchName("cost term", name, "names no cost term of the problem",
                          f"terms: {', '.join(t.name for t in self.cost_terms)}")

    def terms(self, kind: str) -> tuple[CostTerm, ...]:
        """The cost terms of one kind (``"terminal"`` or ``"running"``)."""
        return tuple(t for t in self.cost_terms if t.kind == kind)

    # ---------------------------------------------------------------- modified copies
    def replace(self, **changes: Any) -> CycleProblem:
        """A copy with dataclass fields replaced (validated again)."""
        return dataclasses.replace(self, **changes)

    def with_parameters(self, **values: float) -> CycleProblem:
        """A copy with parameter values replaced or added, e.g. ``with_parameters(gravity=1.57)``.

        The symbolic expressions are shared, so a backend that compiled the statement can
        re-solve without rebuilding.
        """
        return self.replace(parameters={**self.parameters, **values})

    def with_cost_term(self, term: CostTerm, **parameters: float) -> CycleProblem:
        """A copy with ``term`` appended (``parameters`` adds the values it needs)."""
        if not isinstance(term, CostTerm):
            raise ProblemError("term", term, "must be a CostTerm")
        if any(t.name == term.name for t in self.cost_terms):
            raise ProblemError("cost term", term.name, "already exists",
                               "use with_weight() or without_cost_term() first")
        return self.replace(cost_terms=(*self.cost_terms, term),
                            parameters={**self.parameters, **parameters})

    def without_cost_term(self, name: str) -> CycleProblem:
        """A copy without the term called ``name``."""
        self.term(name)
        return self.replace(cost_terms=tuple(t for t in self.cost_terms if t.name != name))

    def with_weight(self, name: str, weight: str | float | ca.SX) -> CycleProblem:
        """A copy in which the term ``name`` has a new weight."""
        self.term(name)
        return self.replace(cost_terms=tuple(
            dataclasses.replace(t, weight=weight) if t.name == name else t
            for t in self.cost_terms))

    def with_constraint(self, constraint: Constraint) -> CycleProblem:
        """A copy with ``constraint`` added."""
        if not isinstance(constraint, Constraint):
            raise ProblemError("constraint", constraint, "must be a Constraint")
        return self.replace(constraints=(*self.constraints, constraint))

    def with_observation(self, observation: Any) -> CycleProblem:
        """A copy with the sensory channel ``observation`` (an
        :class:`~ocbounce.statement.sensing.ObservationModel`, or ``None``: fully observed, the
        paper)."""
        return self.replace(observation=observation)

    def with_impact_time_bounds(self, lower: float, upper: float) -> CycleProblem:
        """A copy whose free-time search is restricted to ``[lower, upper]`` (s)."""
        return self.replace(impact_time_bounds=(lower, upper))

    def __repr__(self) -> str:
        terms = ", ".join(t.name for t in self.cost_terms)
        return (f"CycleProblem({self.name!r}, g={self.parameters['gravity']:g}, "
                f"terms=[{terms}], constraints={len(self.constraints)})")


def _racket_like(rhs: Callable[[Symbols, str], ca.SX]) -> Plant:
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


def _target_function(problem: CycleProblem) -> ca.Function:
    """``(T, p) -> target`` of a statement whose target is not Eq 6 (compiled once)."""
    key = (id(problem.symbols), id(problem.target_law))
    hit = _TARGETS.get(key)
    if hit is None:
        s = problem.symbols
        fn = ca.Function("target", [s.T, s.p], [problem.target])
        if len(_TARGETS) > 64:
            _TARGETS.clear()
        hit = _TARGETS[key] = (fn, problem.symbols, problem.target_law)
    return hit[0]


_TARGETS: dict[tuple, tuple] = {}


def statement_key(problem: CycleProblem) -> tuple:
    """The identity of the symbolic statement of ``problem``: its symbols, plant, target law
    and cost terms (name, kind, expression and weight).

    Two problems with equal keys differ only in parameter values (e.g. the copies made by
    :meth:`CycleProblem.with_parameters`), so a function compiled for one serves the other.
    The key holds object ids: a cache that stores it must keep the objects alive with the
    entry (e.g. ``problem.cost_terms`` and ``problem.plant``), so that the ids stay unique.
    """
    terms = tuple((t.name, t.kind, id(t.expr),
                   t.weight if isinstance(t.weight, (str, float, int)) else id(t.weight))
                  for t in problem.cost_terms)
    return (id(problem.symbols), id(problem.plant), id(problem.target_law), terms)
