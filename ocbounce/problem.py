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

from . import _validate as V
from . import ball as ballmod
from .errors import ProblemError

__all__ = [
    "STATE_NAMES",
    "TARGET_NAMES",
    "REQUIRED_PARAMETERS",
    "Symbols",
    "CostTerm",
    "Constraint",
    "NoiseReadings",
    "CycleProblem",
    "racket_dynamics",
    "paper_cost_terms",
    "no_early_contact",
    "bound",
    "admissible_range",
]

STATE_NAMES: tuple[str, ...] = ("r", "r_dot", "f")
"""Racket state: position (m), velocity (m/s), muscle force (N) — Eqs 8-9."""

TARGET_NAMES: tuple[str, ...] = ("r_des", "r_dot_des")
"""Impact target: racket position and velocity to reach at the next impact (Eq 6)."""

REQUIRED_PARAMETERS: dict[str, str] = {
    "gravity": "gravity acting on the ball, g (m/s^2)",
    "restitution": "coefficient of restitution, alpha (Eq 3)",
    "target_apex": "target apex height b*_apex (m)",
    "rest_position": "racket rest position r0 (m)",
    "inertia": "arm + racket inertia I (Eq 8)",
    "damping": "arm + racket damping gamma (Eq 8)",
    "impact_damping_factor": "damping multiplier during the impact phase",
    "impact_duration": "duration of the impact phase (s)",
    "time_constant": "muscle time constant tau (s, Eq 9)",
    "signal_noise": "signal-dependent noise strength c (Eqs 9-10)",
    "n_pos": "internal noise on the desired impact position (Eq 12)",
    "n_vel": "internal noise on the desired impact velocity (Eq 12)",
    "ball_position": "ball position just after the last impact, b_k (m)",
    "ball_velocity": "ball velocity just after the last impact (m/s)",
    "racket_position": "racket position at the start of the cycle (m)",
    "racket_velocity": "racket velocity at the start of the cycle (m/s)",
    "racket_force": "muscle force at the start of the cycle (N)",
    "lowest_impact_height": "lowest admissible impact height (m)",
}

_POSITIVE = ("gravity", "inertia", "time_constant")
_STATE_AND_INPUT = ("r", "r_dot", "f", "u")


class _NoSuchName(ProblemError, KeyError):
    """A name (symbol, cost term) that the problem does not have; also a ``KeyError``."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


def _name(what: str, value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise ProblemError(what, value, "must be a non-empty string")
    return value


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
_NONNEGATIVE = ("damping", "impact_damping_factor", "impact_duration", "signal_noise",
                "n_pos", "n_vel")


class Symbols:
    """The CasADi symbols a problem statement is written in.

    Attributes
    ----------
    x
        Racket state ``[r, r_dot, f]`` (3x1 SX).
    u
        Control input (1x1 SX), the neural command of Eq 9.
    t
        Time since the start of the cycle (the last impact), s.
    T
        Free impact time (cycle duration), s.
    target
        ``[r_des, r_dot_des]`` (2x1 SX), the impact target.
    p
        Column of every parameter symbol, in :attr:`names` order.
    names
        Parameter names.
    """

    def __init__(self, parameter_names: Iterable[str]):
        self.x = ca.SX.sym("x", 3)
        self.u = ca.SX.sym("u", 1)
        self.t = ca.SX.sym("t")
        self.T = ca.SX.sym("T")
        self.target = ca.SX.sym("target", 2)
        self.names: tuple[str, ...] = tuple(dict.fromkeys(parameter_names))
        self._p = {n: ca.SX.sym(n) for n in self.names}
        self.p = ca.vertcat(*self._p.values()) if self._p else ca.SX(0, 1)

    def extended(self, names: Iterable[str]) -> Symbols:
        """A copy that also holds ``names`` as parameters (existing symbols are shared)."""
        new = object.__new__(Symbols)
        new.x, new.u, new.t, new.T, new.target = self.x, self.u, self.t, self.T, self.target
        new._p = dict(self._p)
        for n in names:
            if n not in new._p:
                new._p[n] = ca.SX.sym(n)
        new.names = tuple(new._p)
        new.p = ca.vertcat(*new._p.values())
        return new

    # convenient names from the paper
    @property
    def r(self) -> ca.SX:
        return self.x[0]

    @property
    def r_dot(self) -> ca.SX:
        return self.x[1]

    @property
    def f(self) -> ca.SX:
        return self.x[2]

    @property
    def r_des(self) -> ca.SX:
        return self.target[0]

    @property
    def r_dot_des(self) -> ca.SX:
        return self.target[1]

    def __getitem__(self, name: str) -> ca.SX:
        if name in self._p:
            return self._p[name]
        for attr in ("r", "r_dot", "f", "u", "t", "T", "r_des", "r_dot_des"):
            if name == attr:
                return getattr(self, attr)
        raise _NoSuchName("symbol", name,
                          "names no symbol of the problem",
                          f"states and input: r, r_dot, f, u; parameters: {', '.join(self.names)}")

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
        ``"r"``, ``"r_dot"``, ``"f"`` (the state of Eqs 8-9) or ``"u"`` (the input).
    lower, upper
        The bounds (``-inf``/``inf`` for one side); ``lower <= upper``.
    name
        Default ``"<variable>_bounds"``.
    """
    _symbols_arg(sym)
    if not isinstance(variable, str) or variable not in _STATE_AND_INPUT:
        raise ProblemError("variable", variable, f"must be one of {_STATE_AND_INPUT}")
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
        ``plant(symbols, phase) -> SX`` gives the right-hand side of the racket state in
        ``phase`` (``"impact"`` or ``"free"``); default :func:`racket_dynamics` (Eqs 8-9).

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
    plant: Callable[[Symbols, str], ca.SX] = racket_dynamics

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
        req = [k for k in REQUIRED_PARAMETERS if k not in params]
        if req:
            raise ProblemError("parameters", req, "are required",
                               "; ".join(f"{k}: {REQUIRED_PARAMETERS[k]}" for k in req))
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
        try:
            target = self.target_at(np.array([lo, hi]))
        except ProblemError:
            target = np.array([math.inf])
        V.finite_result(target, {k: p[k] for k in names})

    def _validate_fields(self) -> None:
        """Types of the fields (the values are checked by :meth:`_validate_values`)."""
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
        if not callable(self.plant):
            raise ProblemError("plant", self.plant,
                               "must be a callable plant(symbols, phase) -> SX")

    def _validate_values(self) -> None:
        p = self.parameters
        V.gravity(p["gravity"])
        V.restitution(p["restitution"])
        for k in _POSITIVE:
            V.positive(k, p[k])
        for k in _NONNEGATIVE:
            V.nonnegative(k, p[k])
        apex = p["target_apex"]
        if not apex > p["racket_position"]:
            raise ProblemError("target_apex", apex,
                               f"must be above the racket (racket_position="
                               f"{p['racket_position']!r})",
                               "the ball must be sent up to a target above the impact")
        if p["racket_position"] > p["ball_position"] + 1e-9:
            raise ProblemError("racket_position", p["racket_position"],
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
        shapes = {"x": 3, "u": 1, "t": 1, "T": 1, "target": 2}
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
        """Racket state ``[r, r_dot, f]`` at the start of the cycle."""
        p = self.parameters
        return np.array([p["racket_position"], p["racket_velocity"], p["racket_force"]])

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
        """Impact target ``[r_des, r_dot_des]`` for impact times ``T`` (Eqs 1 and 6).

        Returns an array of shape ``(2,)`` for scalar ``T`` or ``(2, len(T))``.
        """
        p = self.parameters
        V.finite("T", T)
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
        """Right-hand side of the racket plant in ``phase`` (Eqs 8-9 by default)."""
        rhs = ca.SX(self.plant(self.symbols, phase))
        if rhs.shape != (3, 1):
            raise ProblemError("plant", rhs.shape, "must return a 3x1 right-hand side")
        return rhs

    @property
    def signal_noise(self) -> ca.SX:
        """Amplitude of the signal-dependent noise added to ``u`` (Eq 9): ``c * u``."""
        return self.symbols["signal_noise"] * self.symbols.u[0]

    @property
    def target(self) -> ca.SX:
        """``[r_des(T), r_dot_des(T)]`` in the symbols ``T`` and parameters (Eqs 1 and 6)."""
        return impact_target(self.symbols)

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

    def with_impact_time_bounds(self, lower: float, upper: float) -> CycleProblem:
        """A copy whose free-time search is restricted to ``[lower, upper]`` (s)."""
        return self.replace(impact_time_bounds=(lower, upper))

    def __repr__(self) -> str:
        terms = ", ".join(t.name for t in self.cost_terms)
        return (f"CycleProblem({self.name!r}, g={self.parameters['gravity']:g}, "
                f"terms=[{terms}], constraints={len(self.constraints)})")
