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

The pieces live by job: the symbols in :mod:`ocbounce.statement.symbols`, the plant in
:mod:`ocbounce.statement.plant`, the cost terms in :mod:`ocbounce.statement.costs`, the
constraints in :mod:`ocbounce.statement.constraints`; their public names are imported from here
too.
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
from ocbounce.statement.constraints import Constraint, admissible_range, bound, no_early_contact
from ocbounce.statement.costs import CostTerm, paper_cost_terms
from ocbounce.statement.plant import (
    RACKET,
    RACKET_PARAMETERS,
    Plant,
    racket_dynamics,
    racket_guess,
    racket_like,
)
from ocbounce.statement.sensing import ObservationModel
from ocbounce.statement.symbols import (
    STATE_NAMES,
    STATE_UNITS,
    TARGET_NAMES,
    NoSuchName,
    Symbols,
    checked_name,
)
from ocbounce.statement.validation import (
    check_constraints,
    check_free_symbols,
    check_scale,
    check_terms,
    check_values,
)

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
    "racket_guess",
]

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
REQUIRED_PARAMETERS: dict[str, str] = {
    k: {**TASK_PARAMETERS, **RACKET_PARAMETERS}[k] for k in (
        "gravity", "restitution", "target_apex", "rest_position", "inertia", "damping",
        "impact_damping_factor", "impact_duration", "time_constant", "signal_noise", "n_pos",
        "n_vel", "ball_position", "ball_velocity", "racket_position", "racket_velocity",
        "racket_force", "lowest_impact_height")}
"""The parameters of the paper's statement: :data:`TASK_PARAMETERS` and those of
:data:`RACKET`."""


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


def impact_target(sym: Symbols) -> ca.SX:
    r"""The impact target as a function of the impact time ``T`` (Eqs 1 and 6).

    .. math::
        r_{des}(T) = b(T),\qquad
        \dot r_{des}(T) = \frac{\alpha\dot b^-(T) + \sqrt{2g(b^*_{apex} - b(T))}}{1+\alpha}
    """
    b, r_dot_des = ballmod.impact_target(sym.T, sym["ball_position"], sym["ball_velocity"],
                                         sym["gravity"], sym["restitution"], sym["target_apex"])
    return ca.vertcat(b, r_dot_des)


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
            params[checked_name("parameter name", k)] = V.real(k, v)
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
        check_values(self)
        check_terms(self)
        check_constraints(self)
        for phase in ("impact", "free"):
            check_free_symbols(self, f"plant ({phase} phase)", self.dynamics(phase), "running")
        check_scale(self)

    def _validate_fields(self) -> None:
        """Types of the fields (the values are checked by
        :func:`ocbounce.statement.validation.check_values`)."""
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
            object.__setattr__(self, "plant", racket_like(self.plant))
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
        raise NoSuchName("cost term", name, "names no cost term of the problem",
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
        try:
            return self.replace(parameters={**self.parameters, **values})
        except ProblemError as e:  # a derived check blames the parameter it cites
            raise V.blamed(e, values) from None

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
