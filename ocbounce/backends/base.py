"""The backend interface and registry.

A backend solves one cycle of a :class:`~ocbounce.statement.problem.CycleProblem`. It declares the
modules it needs (checked without importing them), a typed options dataclass (unknown options
raise :class:`TypeError`), its :class:`Capabilities` as data (what it handles: noise, constraint
kinds, non-quadratic terms, a fixed impact time, a closed-loop controller, grid-exact accuracy,
its interpolant), and optionally :meth:`Backend.unsupported_reason` for refusals specific to it.
:meth:`Backend.refusal` says — before any work is done — why it cannot solve a given statement:
first the generic refusals derived from the capabilities, then the backend's own.

``compare``, ``simulate``, the CLI and the documentation tables read the capabilities; none of
them names a backend. Adding a backend is one module that subclasses :class:`Backend` and is
registered with :func:`register_backend` (and, to be built in, declared as an entry point of
the package and named in :data:`BUILTIN_BACKENDS`).
"""

from __future__ import annotations

import abc
import dataclasses
import enum
import importlib.util
import logging
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from ocbounce import registry
from ocbounce.errors import (
    BackendNotFound,
    BackendUnavailable,
    ProblemError,
    UnknownOption,
    UnsupportedProblem,
)
from ocbounce.numerics.discretize import linear_quadratic
from ocbounce.results.solution import INTERPOLANTS, CheckTolerances, CycleSolution, Status
from ocbounce.statement.problem import CycleProblem

log = logging.getLogger(__name__)

__all__ = [
    "Backend",
    "Capabilities",
    "NoiseHandling",
    "CONSTRAINT_KINDS",
    "DEFAULT_BACKEND",
    "CAPABILITY_COLUMNS",
    "capability_table",
    "capability_refusal",
    "option_table",
    "on_bound_note",
    "Plan",
    "Controller",
    "register_backend",
    "available_backends",
    "registered_backends",
    "get_backend",
    "make_options",
]


DEFAULT_BACKEND = "lqg"
"""The backend :func:`ocbounce.solve` uses when none is named, and the default controller of
:func:`ocbounce.simulate` (it declares ``controller=True``)."""

CONSTRAINT_KINDS = ("path", "terminal")
"""The kinds of :class:`~ocbounce.statement.problem.Constraint` a backend may declare it honours."""


class NoiseHandling(str, enum.Enum):
    """What a backend does with signal-dependent noise (``signal_noise > 0``, Eqs 9-10)."""

    MODELLED = "modelled"
    """The noise is part of the solution: the cost is the expected cost under it."""
    IGNORABLE = "ignorable"
    """Refused, unless the option :attr:`Capabilities.ignore_noise_option` is set: then the
    deterministic problem is solved."""
    REFUSED = "refused"
    """Refused: set ``signal_noise=0`` or use a backend that models it."""

    def __str__(self) -> str:
        return self.value


@dataclass(frozen=True)
class Capabilities:
    """What a backend handles, as data (read by :meth:`Backend.refusal`, ``compare``,
    ``simulate``, the CLI's ``backends`` command and the documentation tables).

    Attributes
    ----------
    noise
        What the backend does with signal-dependent noise (:class:`NoiseHandling`).
    ignore_noise_option
        For ``NoiseHandling.IGNORABLE``: the boolean option that solves the deterministic
        problem instead (``simulate`` sets it for a controller that does not model noise).
    constraints
        The constraint kinds it honours (of :data:`CONSTRAINT_KINDS`); empty: none.
    nonlinear_constraints
        Its constraints may be non-linear in the state and input (False: affine only).
    nonquadratic_costs
        It takes smooth non-quadratic cost terms and non-linear plants (False: it needs the
        linear-quadratic statement of :func:`ocbounce.numerics.discretize.linear_quadratic`).
    fixed_impact_time
        Name of the option (a time in s) that imposes the impact time, or ``None``.
    impact_time_bounds
        Name of the option (a pair of times in s) that bounds the impact time, or ``None``.
    controller
        It provides a closed-loop :class:`Controller` (:meth:`Backend.controller`).
    grid_exact
        It solves the zero-order-hold problem on its grid exactly (to solver precision), so two
        such backends on the same grid are held to each other at ``compare``'s solver
        precision; its solutions report the grid step as :attr:`CycleSolution.dt`.
    grid_step_option
        Name of the option that sets that grid step (s), or ``None``.
    interpolant
        How :meth:`CycleSolution.sample` reads its solutions between the nodes: ``"zoh"``
        (input held over each step, the exact plant state between the nodes),
        ``"lagrange"`` (the Lagrange polynomials of each collocation interval) or ``"linear"``
        (states linear, input held): the ``kind`` of the interpolant its solutions carry.
    compare_options
        Options ``compare`` passes by default, so that every backend states the same
        continuous objective (e.g. ``{"cost_discretization": "exact"}``).
    observation
        It solves a statement with a sensory channel (:attr:`CycleProblem.observation`:
        delayed, noisy observations and an estimator, :mod:`ocbounce.statement.sensing`); False: it
        refuses one.
    """

    noise: NoiseHandling = NoiseHandling.REFUSED
    ignore_noise_option: str | None = None
    constraints: frozenset[str] = frozenset()
    nonlinear_constraints: bool = False
    nonquadratic_costs: bool = False
    fixed_impact_time: str | None = None
    impact_time_bounds: str | None = None
    controller: bool = False
    grid_exact: bool = False
    grid_step_option: str | None = None
    interpolant: str = "linear"
    compare_options: Mapping[str, Any] = field(default_factory=dict)
    observation: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "noise", NoiseHandling(self.noise))
        kinds = frozenset(self.constraints)
        unknown = sorted(kinds - set(CONSTRAINT_KINDS))
        if unknown:
            raise TypeError(f"Capabilities.constraints: unknown kind(s) {unknown}; "
                            f"known: {', '.join(CONSTRAINT_KINDS)}")
        object.__setattr__(self, "constraints", kinds)
        if (self.noise is NoiseHandling.IGNORABLE) != (self.ignore_noise_option is not None):
            raise TypeError("Capabilities: ignore_noise_option is the option of "
                            "NoiseHandling.IGNORABLE, and only of it")
        if self.interpolant not in INTERPOLANTS:
            raise TypeError(f"Capabilities.interpolant: {self.interpolant!r} is not one of "
                            f"{', '.join(map(repr, INTERPOLANTS))}")
        for name in ("nonlinear_constraints", "nonquadratic_costs", "controller",
                     "grid_exact", "observation"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"Capabilities.{name} must be True or False")
        object.__setattr__(self, "compare_options",
                           MappingProxyType(dict(self.compare_options)))

    def option_names(self) -> list[str]:
        """The option names the capabilities refer to (each must be a field of the backend's
        options; checked by :func:`register_backend`)."""
        return [n for n in (self.ignore_noise_option, self.fixed_impact_time,
                            self.impact_time_bounds, self.grid_step_option) if n is not None]

    def summary(self) -> dict[str, str]:
        """The capabilities in words, one entry per column of the documentation tables."""
        if self.noise is NoiseHandling.IGNORABLE:
            noise = f"ignorable (`{self.ignore_noise_option}=True`)"
        else:
            noise = self.noise.value
        if not self.constraints:
            cons = "none"
        else:
            kinds = ", ".join(k for k in CONSTRAINT_KINDS if k in self.constraints)
            cons = f"{kinds} ({'non-linear' if self.nonlinear_constraints else 'affine'})"
        fixed = [f"`{n}`" for n in (self.fixed_impact_time, self.impact_time_bounds) if n]
        grid = (f"exact on its grid (`{self.grid_step_option}`)" if self.grid_exact
                else "no")
        return {"noise": noise, "constraints": cons,
                "non-quadratic terms": "yes" if self.nonquadratic_costs else "no",
                "impact time imposed by": ", ".join(fixed) or "no",
                "controller": "yes" if self.controller else "no",
                "grid-exact": grid, "interpolant": self.interpolant,
                "sensory channel": "yes" if self.observation else "no"}


def grid_qp_capabilities(*, controller: bool) -> Capabilities:
    """The capabilities of a QP on the lqg grid (the ``osqp`` and ``cvxpy`` backends): the
    deterministic problem (noise ignorable), affine path and terminal constraints, a fixed
    impact time by ``impact_time``, exact on the ``dt`` grid with a zero-order-hold input, and
    compared with the exact cost of a ZOH input."""
    return Capabilities(
        noise=NoiseHandling.IGNORABLE, ignore_noise_option="ignore_noise",
        constraints=frozenset({"path", "terminal"}), fixed_impact_time="impact_time",
        controller=controller, grid_exact=True, grid_step_option="dt", interpolant="zoh",
        compare_options={"cost_discretization": "exact"})


CAPABILITY_COLUMNS = ("noise", "constraints", "non-quadratic terms", "impact time imposed by",
                      "controller", "grid-exact", "interpolant")
"""The columns of :func:`capability_table` (the keys of :meth:`Capabilities.summary`)."""


def capability_table(names: Iterable[str] | None = None) -> str:
    """The Markdown table of the registered backends' capabilities (README, docs/backends.md
    hold this table; a test checks them against the declarations)."""
    rows = ["| backend | " + " | ".join(CAPABILITY_COLUMNS) + " |",
            "|---|" + "---|" * len(CAPABILITY_COLUMNS)]
    for n in (registered_backends() if names is None else names):
        s = _lookup(n).capabilities.summary()
        rows.append(f"| `{n}` | " + " | ".join(s[c] for c in CAPABILITY_COLUMNS) + " |")
    return "\n".join(rows)


def on_bound_note(lo: float, hi: float) -> str:
    """The message suffix of a T* on a bound of the searched impact times (every backend)."""
    return f"; T* lies on a bound of the searched impact times [{lo:.6g}, {hi:.6g}] s"


@dataclass(frozen=True)
class Plan:
    """The continuous layer's plan for one cycle, as a closed-loop policy on the grid.

    Attributes
    ----------
    n_steps
        Planned horizon (grid steps); the planned impact time is ``n_steps * dt``.
    impact_time
        Planned impact time after the cycle start (s).
    target
        ``[r_des, r_dot_des]`` to reach at the impact.
    dt
        Grid step (s).
    gains
        For a linear policy: ``(n_steps, 6)`` gains with ``u_k = -gains[k] @ [x, target, 1]``
        (Eq 11), which a compiled simulation loop can run; ``None`` otherwise.
    policy
        For any other policy: ``policy(k, x, target_estimate) -> u``.
    """

    n_steps: int
    impact_time: float
    target: NDArray
    dt: float
    gains: NDArray | None = None
    policy: Callable[[int, NDArray, NDArray], float] | None = None

    def control(self, k: int, x: NDArray, target_estimate: NDArray | None = None) -> float:
        """The input at step ``k`` for the measured racket state ``x``."""
        tgt = self.target if target_estimate is None else target_estimate
        if self.gains is not None:
            return float(-(self.gains[k, :3] @ x + self.gains[k, 3:5] @ tgt + self.gains[k, 5]))
        assert self.policy is not None
        return float(self.policy(k, np.asarray(x, float), np.asarray(tgt, float)))


class Controller(abc.ABC):
    """A closed-loop controller of the cycles of one problem (both layers' planning part).

    Built once per problem statement and parameter values (:meth:`Backend.controller`); each
    :meth:`plan` call plans one cycle from the current ball and racket states.
    """

    dt: float

    @abc.abstractmethod
    def plan(self, ball_position: float, ball_velocity: float, racket_state: NDArray, *,
             after_impact: bool = True, impact_time: float | None = None,
             target: NDArray | None = None,
             impact_time_bounds: tuple[float, float] | None = None) -> Plan:
        """Plan the cycle.

        Parameters
        ----------
        ball_position, ball_velocity
            Ball state now (just after the impact when ``after_impact``).
        racket_state
            ``[r, r_dot, f]`` now.
        after_impact
            The cycle starts with the impact phase (False for a re-plan during the flight).
        impact_time
            Impose the impact time (s) instead of choosing it.
        target
            Impose the impact target ``[r_des, r_dot_des]`` instead of Eq 6 (e.g. the open-loop
            ablation with a constant desired impact state).
        impact_time_bounds
            Restrict the impact time to this range (s from now), within the admissible range.
        """


class Backend(abc.ABC):
    """Base class of every backend.

    Subclasses set :attr:`name`, :attr:`requires`, :attr:`Options` and :attr:`capabilities`,
    implement :meth:`_solve`, and may override :meth:`unsupported_reason` for refusals the
    capabilities do not express.
    """

    name: ClassVar[str]
    requires: ClassVar[tuple[str, ...]] = ()
    Options: ClassVar[type]
    description: ClassVar[str] = ""
    capabilities: ClassVar[Capabilities] = Capabilities()

    def check_tolerances(self, options: Any) -> CheckTolerances:
        """The residual tolerances this backend guarantees for its solutions (see
        :meth:`CycleSolution.check`); a solution outside them is not reported as a success."""
        return CheckTolerances()

    @classmethod
    def is_available(cls) -> bool:
        """True if every module in :attr:`requires` can be imported."""
        return all(importlib.util.find_spec(m) is not None for m in cls.requires)

    @classmethod
    def missing(cls) -> list[str]:
        """Modules of :attr:`requires` that cannot be found."""
        return [m for m in cls.requires if importlib.util.find_spec(m) is None]

    def unsupported_reason(self, problem: CycleProblem, options: Any = None) -> str | None:
        """Why this backend cannot solve ``problem`` for a reason its :attr:`capabilities` do
        not express (``None`` if there is none); see :meth:`refusal`."""
        return None

    def refusal(self, problem: CycleProblem, options: Any = None) -> str | None:
        """Why this backend cannot solve ``problem`` with ``options`` (``None`` if it can).

        First the refusals derived from :attr:`capabilities` (each naming the capability and
        what to do), then :meth:`unsupported_reason`.
        """
        opts = options if isinstance(options, self.Options) else make_options(
            self.Options, options)
        return (capability_refusal(self.capabilities, problem, opts, self.name)
                or self.unsupported_reason(problem, opts))

    @abc.abstractmethod
    def _solve(self, problem: CycleProblem, options: Any, warm_start: Any) -> CycleSolution:
        """Solve a supported problem with validated options."""

    def solve(self, problem: CycleProblem, options: Any = None, *,
              warm_start: CycleSolution | None = None, **kwargs: Any) -> CycleSolution:
        """Solve one cycle.

        Parameters
        ----------
        problem
            The statement.
        options
            An instance of :attr:`Options`, a mapping, or ``None``; ``kwargs`` are merged in.
        warm_start
            A previous solution the backend may start from.

        Raises
        ------
        BackendUnavailable
            A dependency is missing.
        UnsupportedProblem
            The backend cannot solve this statement (the message says why and what to do).
        TypeError
            An unknown option.
        """
        if not isinstance(problem, CycleProblem):
            raise ProblemError("problem", problem, "must be a CycleProblem",
                               "build one, e.g. formulations.ronsse2010.build(gravity='g7')")
        if not self.is_available():
            raise BackendUnavailable(
                f"backend {self.name!r} needs {', '.join(self.missing())}; install it with "
                f"pip install {' '.join(self.missing())}")
        opts = make_options(self.Options, options, kwargs)
        reason = self.refusal(problem, opts)
        if reason:
            raise UnsupportedProblem(f"backend {self.name!r} cannot solve {problem.name!r}: "
                                     f"{reason}")
        if warm_start is not None and not isinstance(warm_start, CycleSolution):
            raise ProblemError("warm_start", type(warm_start).__name__,
                               "must be a CycleSolution or None")
        log.info("solving %s with %s", problem.name, self.name)
        log.debug("%s options: %s", self.name, opts)
        sol = self.certify(problem, self._solve(problem, opts, warm_start), opts)
        log.info("%s: %s, T* = %.6g s, cost %.6g (setup %.1f ms, solve %.1f ms)", self.name,
                 sol.status.name, sol.impact_time, sol.cost, 1e3 * sol.setup_time,
                 1e3 * sol.solve_time)
        return sol

    def failure(self, problem: CycleProblem, status: Status, message: str,
                setup_time: float = 0.0, solve_time: float = 0.0,
                **fields: Any) -> CycleSolution:
        """A solution of this backend that carries no answer (see
        :meth:`CycleSolution.failure`); ``fields`` sets typed fields such as ``landscape``."""
        return CycleSolution.failure(self.name, problem, status, message, setup_time,
                                     solve_time, **fields)

    def options_at_impact_time(self, problem: CycleProblem, options: Any, T: float) -> Any:
        """``options`` with the impact time imposed at ``T`` (s), through the option the
        capabilities name: :attr:`Capabilities.fixed_impact_time`, else a window of 2e-9 s
        about ``T`` (inside the admissible range) in :attr:`Capabilities.impact_time_bounds`.

        Raises
        ------
        UnsupportedProblem
            The backend declares neither option.
        """
        caps = self.capabilities
        opts = make_options(self.Options, options)
        if caps.fixed_impact_time is not None:
            return dataclasses.replace(opts, **{caps.fixed_impact_time: T})
        if caps.impact_time_bounds is not None:
            lo, hi = problem.admissible_impact_times()
            a, b = T - 1e-9, T + 1e-9
            if b > hi:
                a, b = hi - 2e-9, hi
            if a < lo:
                a, b = lo, lo + 2e-9
            return dataclasses.replace(opts, **{caps.impact_time_bounds: (a, b)})
        raise UnsupportedProblem(
            f"backend {self.name!r} cannot impose an impact time (its capabilities name no "
            "fixed_impact_time or impact_time_bounds option)"
            + _alternatives(lambda c: c.fixed_impact_time is not None
                            or c.impact_time_bounds is not None, self.name))

    def certify(self, problem: CycleProblem, sol: CycleSolution, options: Any
                ) -> CycleSolution:
        """Attach the problem and the residuals of :meth:`CycleSolution.check` to a solution;
        a success whose residuals exceed :meth:`check_tolerances` becomes ``CHECK_FAILED``,
        and a success with a non-finite number becomes ``FAILED``."""
        sol = dataclasses.replace(sol, problem=problem)
        if not sol.success:
            return sol
        numbers = [sol.impact_time, sol.cost, *sol.cost_terms.values()]
        if not np.all(np.isfinite(numbers)):
            return dataclasses.replace(sol, status=Status.FAILED,
                                       message=f"{sol.message}; a reported number is not finite")
        chk = sol.check(problem, self.check_tolerances(options))
        sol = dataclasses.replace(sol, residuals=chk)
        if not chk.passed:
            sol = dataclasses.replace(sol, status=Status.CHECK_FAILED,
                                      message=f"{sol.message}; check failed: "
                                              + "; ".join(chk.failures))
        return sol

    def controller(self, problem: CycleProblem, options: Any = None,
                   **kwargs: Any) -> Controller:
        """A closed-loop :class:`Controller` for repeated cycles of ``problem``.

        Raises
        ------
        UnsupportedProblem
            If this backend provides no closed-loop controller.
        """
        raise UnsupportedProblem(f"backend {self.name!r} provides no closed-loop controller "
                                 "(capability controller=False)"
                                 + _alternatives(lambda c: c.controller, self.name))

    def __repr__(self) -> str:
        c = self.capabilities
        cons = ",".join(sorted(c.constraints)) or "none"
        return (f"<{type(self).__name__} {self.name!r}: noise {c.noise.value}, constraints "
                f"{cons}, controller {'yes' if c.controller else 'no'}>")


def _alternatives(pred: Callable[[Capabilities], bool], exclude: str, what: str = "do") -> str:
    """``"; backends that {what}: a, b"`` for the registered backends (but ``exclude``) whose
    capabilities satisfy ``pred`` (empty when there are none)."""
    names = [n for n in available_backends() if n != exclude and pred(_REGISTRY[n].capabilities)]
    return f"; backends that {what}: {', '.join(names)}" if names else ""


def capability_refusal(caps: Capabilities, problem: CycleProblem, options: Any,
                       backend: str = "") -> str | None:
    """The generic refusal of a statement by a backend with capabilities ``caps`` (or None).

    In order: signal-dependent noise the backend neither models nor was told to ignore;
    constraints of a kind it does not honour; non-affine constraints where it needs affine
    ones; a statement that is not linear-quadratic where it needs one. Each message names the
    capability and what to do. A sensory channel comes first: it changes what is solved.
    """
    if getattr(problem, "observation", None) is not None and not caps.observation:
        return ("the statement has a sensory channel (observation: delayed, noisy "
                "observations of the racket) and this backend has no estimator (capability "
                "observation=False); set observation=None"
                + _alternatives(lambda k: k.observation, backend, "estimate the state"))
    c = float(problem["signal_noise"])
    if c > 0 and caps.noise is not NoiseHandling.MODELLED:
        opt = caps.ignore_noise_option
        ignored = opt is not None and getattr(options, opt, False) is True
        if not ignored:
            fix = (f"pass {opt}=True (CLI: -o {opt}=true), " if opt is not None else "")
            return (f"the statement has signal-dependent noise (signal_noise={c:g}) and this "
                    f"backend solves the deterministic problem (capability noise="
                    f"{caps.noise.value!r}); {fix}set signal_noise=0 (CLI: -p signal_noise=0)"
                    + _alternatives(lambda k: k.noise is NoiseHandling.MODELLED, backend,
                                    "model it"))
    refused = [k.name for k in problem.constraints if k.kind not in caps.constraints]
    if refused:
        kinds = sorted({k.kind for k in problem.constraints if k.kind not in caps.constraints})
        return (f"it cannot honour {' or '.join(kinds)} constraints ({', '.join(refused)}; "
                f"capability constraints={sorted(caps.constraints)}); drop them"
                + _alternatives(lambda k: set(kinds) <= k.constraints, backend, "honour them"))
    if problem.constraints and not caps.nonlinear_constraints:
        bad = _nonaffine_constraints(problem)
        if bad:
            return (f"constraint {bad[0]!r} is not affine in the racket state and input "
                    "(capability nonlinear_constraints=False)"
                    + _alternatives(lambda k: k.nonlinear_constraints, backend,
                                    "take non-linear constraints"))
    if not caps.nonquadratic_costs:
        try:
            linear_quadratic(problem)
        except UnsupportedProblem as e:
            return f"{e} (capability nonquadratic_costs=False)"
    return None


def _nonaffine_constraints(problem: CycleProblem) -> list[str]:
    """Names of the constraints whose expression is not affine in the state and input."""
    import casadi as ca

    s = problem.symbols
    v = ca.vertcat(s.x, s.u)
    return [k.name for k in problem.constraints
            if ca.depends_on(ca.jacobian(k.expr, v), v)]


def option_table(backend: Backend | type[Backend]) -> list[tuple[str, str, str, str]]:
    """``(name, type, default, first sentence of its doc)`` for each option of a backend, from
    its options dataclass and the ``Parameters`` section of its docstring."""
    cls = backend.Options
    docs = _parameter_docs(cls.__doc__ or "")
    out = []
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            default = repr(f.default)
        elif f.default_factory is not dataclasses.MISSING:
            default = repr(f.default_factory())
        else:
            default = "required"
        typ = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        out.append((f.name, str(typ), default, docs.get(f.name, "")))
    return out


def _parameter_docs(doc: str) -> dict[str, str]:
    """``name -> first sentence`` of each entry of a numpydoc ``Parameters`` section (an entry
    ``a, b`` documents both)."""
    import inspect

    lines = inspect.cleandoc(doc).splitlines()
    try:
        i = next(k for k, ln in enumerate(lines) if ln.strip() == "Parameters") + 2
    except StopIteration:
        return {}
    entries: list[tuple[list[str], list[str]]] = []
    for k in range(i, len(lines)):
        ln = lines[k]
        if ln and not ln.startswith(" "):
            if k + 1 < len(lines) and set(lines[k + 1].strip()) == {"-"}:
                break  # the next section
            entries.append(([n.strip() for n in ln.split(":")[0].split(",")], []))
        elif ln.strip() and entries:
            entries[-1][1].append(ln.strip())
    out: dict[str, str] = {}
    for names, text in entries:
        first = _first_sentence(" ".join(text))
        for n in names:
            out.setdefault(n, first)
    return out


_ABBREVIATIONS = ("e.g.", "i.e.", "cf.", "etc.", "vs.", "Eq.", "Eqs.")


def _first_sentence(text: str) -> str:
    """``text`` up to the first full stop that ends a sentence: followed by white space,
    outside parentheses and brackets, and not the end of an abbreviation such as ``e.g.``."""
    depth = 0
    for k, ch in enumerate(text):
        if ch in "([{":
            depth += 1
        elif ch in ")]}":
            depth = max(0, depth - 1)
        elif (ch == "." and depth == 0 and (k + 1 == len(text) or text[k + 1].isspace())
              and not text[:k + 1].endswith(_ABBREVIATIONS)):
            return text[:k + 1]
    return text


def make_options(cls: type, options: Any, extra: Mapping[str, Any] | None = None) -> Any:
    """An instance of the options dataclass ``cls`` from an instance, a mapping and extras.

    Raises
    ------
    TypeError
        For a name that is not a field of ``cls`` (the message lists the valid ones).
    """
    extra = dict(extra or {})
    if isinstance(options, cls):
        base = dataclasses.asdict(options)
    elif options is None:
        base = {}
    elif isinstance(options, Mapping):
        base = dict(options)
    else:
        raise TypeError(f"options must be a {cls.__name__}, a mapping or None, "
                        f"not {type(options).__name__}")
    base.update(extra)
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(base) - fields)
    if unknown:
        raise UnknownOption(f"unknown option(s) {', '.join(map(repr, unknown))} for "
                            f"{cls.__name__}; valid options: {', '.join(sorted(fields))}")
    return cls(**base)


_REGISTRY: dict[str, type[Backend]] = {}
_ORIGIN: dict[str, str] = {}
"""The module that registered each backend (see :func:`ocbounce.registry.reach`)."""


def register_backend(cls: type[Backend]) -> type[Backend]:
    """Class decorator: register a backend under ``cls.name`` (insertion order = preference)."""
    if not getattr(cls, "name", None):
        raise TypeError("a backend class needs a non-empty 'name'")
    opts = getattr(cls, "Options", None)
    if opts is not None and dataclasses.is_dataclass(opts):
        clash = sorted({f.name for f in dataclasses.fields(opts)} & RESERVED_OPTION_NAMES)
        if clash:
            raise TypeError(f"backend {cls.name!r}: option(s) {', '.join(clash)} collide with "
                            "the arguments of ocbounce.solve; rename them")
    caps = getattr(cls, "capabilities", None)
    if not isinstance(caps, Capabilities):
        raise TypeError(f"backend {cls.name!r}: 'capabilities' must be a Capabilities")
    if opts is not None and dataclasses.is_dataclass(opts):
        names = {f.name for f in dataclasses.fields(opts)}
        absent = [n for n in caps.option_names() if n not in names]
        if absent:
            raise TypeError(f"backend {cls.name!r}: its capabilities name option(s) "
                            f"{', '.join(absent)} that {opts.__name__} does not have")
    _REGISTRY[cls.name] = cls
    _ORIGIN[cls.name] = registry.caller_module()
    return cls


BUILTIN_BACKENDS = ("lqg", "collocation", "osqp", "cvxpy")
"""The built-in backends in their order of preference (each an entry point of the package,
imported when first used)."""

RESERVED_OPTION_NAMES = frozenset({"problem", "backend", "warm_start", "options"})
"""Names a backend option may not take: they are the arguments of :func:`ocbounce.solve`."""


def registered_backends() -> list[str]:
    """Names of every backend, available or not, in the order of preference: the built-in ones
    (the package's entry points, loaded or not), the registered ones, then the entry points of
    other distributions in the group ``ocbounce.backends``."""
    return list(dict.fromkeys([*BUILTIN_BACKENDS, *_REGISTRY, *registry.entry_points("backend")]))


def _lookup(name: str) -> type[Backend]:
    """The backend class ``name``: registered, or loaded from its entry point."""
    if name not in _REGISTRY and name in registry.entry_points("backend"):
        cls = registry.load_entry_point("backend", name)
        if not (isinstance(cls, type) and issubclass(cls, Backend)):
            raise BackendNotFound(f"the entry point of backend {name!r} is not a Backend "
                                  f"class: {cls!r}")
        if name not in _REGISTRY:
            register_backend(cls)
        _ORIGIN[name] = registry.ENTRY_POINT
    try:
        return _REGISTRY[name]
    except KeyError:
        raise BackendNotFound(f"no backend named {name!r}; registered backends: "
                              f"{', '.join(registered_backends()) or 'none'}") from None


def backend_origin(name: str) -> str:
    """The module that registered the backend ``name`` (looked up first)."""
    _lookup(name)
    return _ORIGIN.get(name, registry.ENTRY_POINT)


def available_backends() -> list[str]:
    """Names of the registered backends (and of the entry points, loaded now) whose
    dependencies are installed; an entry point that cannot be loaded is not available."""
    out = []
    for name in registered_backends():
        try:
            cls = _lookup(name)
        except (BackendNotFound, ValueError):  # an entry point that cannot be loaded
            continue
        if cls.is_available():
            out.append(name)
    return out


def get_backend(backend: str | Backend | type[Backend]) -> Backend:
    """A backend instance from a name, an instance or a class.

    Raises
    ------
    BackendNotFound
        For an unknown name (the message lists the registered ones).
    """
    if isinstance(backend, Backend):
        return backend
    if isinstance(backend, type) and issubclass(backend, Backend):
        return backend()
    if isinstance(backend, str):
        return _lookup(backend)()
    raise TypeError(f"backend must be a name, a Backend or a Backend class, not {backend!r}")


def solve(problem: CycleProblem, backend: str | Backend | type[Backend] | None = None,
          *, warm_start: CycleSolution | None = None, **options) -> CycleSolution:
    """Solve one cycle with a backend (a name, an instance or a class).

    Parameters
    ----------
    problem
        The cycle, e.g. ``formulations.ronsse2010.build(gravity=9.81)``.
    backend
        Any name of :func:`available_backends`, an instance or a class; positionally or by
        keyword (like scipy's ``method=``); default (``None``):
        :data:`ocbounce.backends.base.DEFAULT_BACKEND`. ``ocbounce backends`` lists them with
        their capabilities and options.
    warm_start
        A previous solution the backend may start from.
    **options
        Fields of the backend's options dataclass (unknown ones raise ``TypeError``).

    Returns
    -------
    CycleSolution
    """
    chosen = DEFAULT_BACKEND if backend is None else backend
    return get_backend(chosen).solve(problem, warm_start=warm_start, **options)
