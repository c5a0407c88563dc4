r"""Linear-quadratic data of a cycle problem and its zero-order-hold discretization.

Shared by the grid backends (``lqg`` and ``osqp``), so that their differences are the solvers',
never the data's.

The *augmented state* is the plant state, the impact target and a constant 1,

.. math:: z = [x, x_{des}, 1]^\top \quad (= [r, \dot r, f, r_{des}, \dot r_{des}, 1]^\top
    \text{ for the racket of Eqs 8-9}),

of size ``n_z = n_x + n_target + 1`` (:func:`augmented_layout`), the impact target entering as
constant states (so one Riccati sweep serves every horizon) and
the constant 1 carrying every affine term exactly (the rest position :math:`r_0` of Eq 7, an
affine plant). A stage cost is :math:`[z; u]^\top W [z; u]` and the terminal cost
:math:`z^\top W_f z`.
"""

from __future__ import annotations

import contextlib
import math
import sys
import threading
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ocbounce.errors import ProblemError, UnsupportedProblem
from ocbounce.numerics.cache import StatementCache
from ocbounce.statement.problem import CycleProblem, statement_key

__all__ = [
    "AUGMENTED_STATE_NAMES",
    "N_Z",
    "AugmentedLayout",
    "augmented_layout",
    "LinearPlant",
    "linear_plant",
    "plant_steps",
    "one_blas_thread",
    "LinearQuadraticModel",
    "DiscreteStep",
    "linear_quadratic",
    "zoh",
    "integrated_cost",
    "discretize",
    "impact_steps",
    "CycleGrid",
    "cycle_grid",
    "split_horizon",
    "augmented_initial_state",
    "trajectory_cost_terms",
    "psd_factor",
]

AUGMENTED_STATE_NAMES: tuple[str, ...] = ("r", "r_dot", "f", "r_des", "r_dot_des", "1")
"""The augmented state of the racket of Eqs 8-9 (see :func:`augmented_layout` for any plant)."""
N_Z = 6
"""Size of the racket's augmented state (see :attr:`AugmentedLayout.n_z` for any plant)."""


@dataclass(frozen=True)
class AugmentedLayout:
    """Where the plant state, the target and the constant sit in the augmented state ``z``.

    Attributes
    ----------
    n_x, n_target
        Sizes of the plant state and of the impact target.
    names
        Names of the entries of ``z``: the states, the target entries, then ``"1"``.
    """

    n_x: int
    n_target: int
    names: tuple[str, ...]

    @property
    def n_z(self) -> int:
        """Size of ``z``: ``n_x + n_target + 1``."""
        return self.n_x + self.n_target + 1

    @property
    def x(self) -> slice:
        """The plant state in ``z``."""
        return slice(0, self.n_x)

    @property
    def target(self) -> slice:
        """The target in ``z``."""
        return slice(self.n_x, self.n_x + self.n_target)

    @property
    def one(self) -> int:
        """Index of the constant 1 in ``z``."""
        return self.n_x + self.n_target


def augmented_layout(problem: CycleProblem) -> AugmentedLayout:
    """The layout of the augmented state of ``problem``, from its statement."""
    s = problem.symbols
    return AugmentedLayout(n_x=s.n_x, n_target=s.n_target,
                           names=(*s.state_names, *s.target_names, "1"))

_PHASES = ("impact", "free")

_BLAS_LOCK = threading.RLock()
_BLAS_CONTROLLER: list[Any] = []  # [threadpoolctl.ThreadpoolController or None, scipy seen]


@contextlib.contextmanager
def one_blas_thread() -> Iterator[None]:
    """Run the enclosed linear algebra on one BLAS thread (and restore the setting after).

    The matrices here are 6x6 to 14x14: threads gain nothing on them, and on a loaded machine
    a multi-threaded BLAS waits for its threads (a 7x7 ``expm`` measured 16 ms with two
    threads against 11 us with one). The results are the same bits either way. Re-entrant and
    thread-safe (one limit at a time); a no-op without ``threadpoolctl``.
    """
    with _BLAS_LOCK:
        scipy_seen = "scipy.linalg" in sys.modules  # its own BLAS, seen once it is loaded
        if not _BLAS_CONTROLLER or _BLAS_CONTROLLER[1] != scipy_seen:
            try:
                from threadpoolctl import ThreadpoolController
                _BLAS_CONTROLLER[:] = [ThreadpoolController(), scipy_seen]
            except Exception:  # pragma: no cover - threadpoolctl missing or unusable
                _BLAS_CONTROLLER[:] = [None, scipy_seen]
        ctl = _BLAS_CONTROLLER[0]
        depth = getattr(_BLAS_STATE, "depth", 0)
        if ctl is None or depth:
            _BLAS_STATE.depth = depth + 1
            try:
                yield
            finally:
                _BLAS_STATE.depth = depth
            return
        _BLAS_STATE.depth = 1
        try:
            with ctl.limit(limits=1, user_api="blas"):
                yield
        finally:
            _BLAS_STATE.depth = 0


_BLAS_STATE = threading.local()


@dataclass(frozen=True)
class LinearQuadraticModel:
    """The continuous-time linear-quadratic content of a :class:`CycleProblem`.

    Attributes
    ----------
    A, B
        ``phase -> (n_z x n_z, n_z x 1)`` continuous-time matrices on the augmented state.
    running
        ``term name -> (n_z + 1) x (n_z + 1)`` weighted continuous-time stage weight on
        ``[z; u]``.
    terminal
        ``term name -> n_z x n_z`` weighted terminal weight on ``z``.
    signal_noise_gain
        ``c`` such that the noise added to ``u`` is ``c * u * eps`` (Eqs 9-10).
    """

    A: Mapping[str, NDArray]
    B: Mapping[str, NDArray]
    running: Mapping[str, NDArray]
    terminal: Mapping[str, NDArray]
    signal_noise_gain: float

    @property
    def n_z(self) -> int:
        """Size of the augmented state."""
        return int(self.A["free"].shape[0])

    @property
    def running_total(self) -> NDArray:
        return sum(self.running.values(), np.zeros((self.n_z + 1, self.n_z + 1)))

    @property
    def terminal_total(self) -> NDArray:
        return sum(self.terminal.values(), np.zeros((self.n_z, self.n_z)))


# Compiled CasADi functions p -> matrices, one per symbolic statement (plant + terms), so a new
# cycle with new numbers only evaluates them. The values keep the expressions alive, so the
# ids in the key cannot be reused while the entry exists.
_LQ_FUNCTIONS: StatementCache[tuple] = StatementCache()


def _quadratic_check(name: str, expr: ca.SX, v: ca.SX, forbidden: ca.SX) -> None:
    if ca.depends_on(expr, forbidden):
        raise UnsupportedProblem(
            f"{name} depends on the time t or the impact time T explicitly; a time-varying "
            "term breaks the single Riccati sweep. Express it through r_des/r_dot_des or use "
            "the collocation backend.")
    H = ca.hessian(expr, v)[0]
    if ca.depends_on(H, v):
        raise UnsupportedProblem(
            f"{name} is not quadratic in the state and input (its Hessian varies); the LQ "
            "backends need quadratic terms. Use the collocation backend for smooth "
            "non-quadratic terms.")


def _plant_matrices(problem: CycleProblem) -> list[ca.SX]:
    """``[A_impact, B_impact, A_free, B_free]`` on the augmented state, symbolic in the
    parameters: the Jacobians of the plant (its affine part in the column of the constant 1).

    Raises
    ------
    UnsupportedProblem
        If the plant is not linear and time-invariant, or has more than one input.
    """
    s = problem.symbols
    lay = augmented_layout(problem)
    nx, nz = lay.n_x, lay.n_z
    if s.n_u != 1:
        raise UnsupportedProblem(
            f"the plant has {s.n_u} inputs ({', '.join(s.input_names)}); the LQ backends "
            "(lqg, osqp) handle one input. Use the collocation backend.")
    tT = ca.vertcat(s.t, s.T)
    xu = ca.vertcat(s.x, s.u)
    outs: list[ca.SX] = []
    for phase in _PHASES:
        rhs = problem.dynamics(phase)
        if ca.depends_on(rhs, tT) or ca.depends_on(rhs, s.target):
            raise UnsupportedProblem(
                f"the {phase}-phase plant depends on t, T or the target; the LQ backends need "
                "a time-invariant linear plant.")
        J = ca.jacobian(rhs, xu)
        if ca.depends_on(J, xu):
            raise UnsupportedProblem(
                f"the {phase}-phase plant is non-linear in the racket state or input; the LQ "
                "backends (lqg, osqp) need linear dynamics. Use the collocation backend.")
        a0 = ca.substitute(rhs, xu, ca.DM.zeros(xu.shape))
        A = ca.SX.zeros(nz, nz)
        A[:nx, :nx] = J[:, :nx]
        A[:nx, lay.one] = a0
        B = ca.SX.zeros(nz, 1)
        B[:nx, 0] = J[:, nx]
        outs += [A, B]
    return outs


def _signal_noise_gain(problem: CycleProblem) -> ca.SX:
    """``c`` of the signal-dependent noise ``c * u`` (Todorov 2005), symbolic."""
    s = problem.symbols
    sn = problem.signal_noise
    if ca.depends_on(sn, ca.vertcat(s.x, s.target, s.t, s.T)) or ca.depends_on(
            ca.jacobian(sn, s.u), s.u):
        raise UnsupportedProblem(
            "the signal-dependent noise is not of the form c * u (Todorov 2005); lqg supports "
            "control-multiplicative noise only.")
    return ca.jacobian(sn, s.u)


def _packed(outs: list[ca.SX], p: ca.SX, name: str
            ) -> tuple[ca.Function, tuple[tuple[int, int], ...]]:
    """One function ``p -> every matrix`` (column-major blocks): one conversion to numpy
    instead of one per matrix."""
    shapes = tuple((o.size1(), o.size2()) for o in outs)
    return ca.Function(name, [p], [ca.vertcat(*[ca.vec(o) for o in outs])]), shapes


def _unpacked(fn: ca.Function, shapes: tuple[tuple[int, int], ...], p: NDArray) -> list[NDArray]:
    flat = np.array(fn(p), dtype=float).ravel()
    vals = []
    start = 0
    for rows, cols in shapes:
        vals.append(flat[start:start + rows * cols].reshape((rows, cols), order="F").copy())
        start += rows * cols
    return vals


def _compile(problem: CycleProblem):
    return _LQ_FUNCTIONS.get(statement_key(problem), lambda: _derive(problem), problem)


def _derive(problem: CycleProblem):
    s = problem.symbols
    lay = augmented_layout(problem)
    n_w = lay.n_x + lay.n_target
    w = ca.vertcat(s.x, s.target)  # the physical entries of z
    v = ca.vertcat(w, s.u)
    tT = ca.vertcat(s.t, s.T)

    def lifted(expr: ca.SX, vars_: ca.SX, order: list[int]) -> ca.SX:
        # expr = 1/2 v'Hv + g'v + c  ->  [v;1]' M [v;1] with M in the requested order
        H = ca.hessian(expr, vars_)[0]
        g = ca.substitute(ca.gradient(expr, vars_), vars_, ca.DM.zeros(vars_.shape))
        c = ca.substitute(expr, vars_, ca.DM.zeros(vars_.shape))
        n = vars_.numel()
        M = ca.SX.zeros(n + 1, n + 1)
        M[:n, :n] = 0.5 * ca.substitute(H, vars_, ca.DM.zeros(vars_.shape))
        M[:n, n] = 0.5 * g
        M[n, :n] = 0.5 * g.T
        M[n, n] = c
        return M[order, order]

    outs: list[ca.SX] = _plant_matrices(problem)
    # order of [z; u] = (x, target, one, u) from [v; 1] = (x, target, u, one)
    run_order = [*range(n_w), n_w + 1, n_w]
    running_names, terminal_names = [], []
    for term in problem.cost_terms:
        e = term.weighted(s)
        label = f"cost term {term.name!r}"
        if term.kind == "running":
            _quadratic_check(label, e, v, tT)
            outs.append(lifted(e, v, run_order))
            running_names.append(term.name)
        else:
            _quadratic_check(label, e, w, tT)
            outs.append(lifted(e, w, list(range(n_w + 1))))
            terminal_names.append(term.name)
    outs.append(_signal_noise_gain(problem))
    fn, shapes = _packed(outs, s.p, "lq_data")
    return fn, tuple(running_names), tuple(terminal_names), problem.cost_terms, shapes


def linear_quadratic(problem: CycleProblem) -> LinearQuadraticModel:
    """Derive the linear plant and quadratic cost from the symbolic statement.

    Jacobians of the plant and Hessians of every cost term are taken with CasADi; a plant that
    is not linear, or a term that is not quadratic (or depends on ``t``/``T`` explicitly), is
    refused with :class:`~ocbounce.errors.UnsupportedProblem` naming it.
    """
    fn, running_names, terminal_names, _, shapes = _compile(problem)
    vals = _unpacked(fn, shapes, problem.p)
    A = {"impact": vals[0], "free": vals[2]}
    B = {"impact": vals[1], "free": vals[3]}
    k = 4
    running, terminal = {}, {}
    for term in problem.cost_terms:
        M = 0.5 * (vals[k] + vals[k].T)
        (running if term.kind == "running" else terminal)[term.name] = M
        k += 1
    c = float(vals[k].squeeze())
    for name, M in {**running, **terminal}.items():
        if not np.all(np.isfinite(M)):
            raise ProblemError(f"cost term {name!r}", "non-finite coefficients",
                               "check its parameters")
        if np.min(np.linalg.eigvalsh(M)) < -1e-12 * max(1.0, np.abs(M).max()):
            raise UnsupportedProblem(
                f"cost term {name!r} is not convex (its quadratic form is indefinite); the LQ "
                "backends need positive semidefinite terms.")
    return LinearQuadraticModel(A=A, B=B, running=running, terminal=terminal,
                                signal_noise_gain=c)


@dataclass(frozen=True)
class LinearPlant:
    """The linear plant of a :class:`CycleProblem`, from its dynamics alone (no cost terms).

    Attributes
    ----------
    A, B
        ``phase -> (n_z x n_z, n_z x 1)`` continuous-time matrices on the augmented state (the
        rows of the target and of the constant are zero; the plant's affine part is the column
        of the constant).
    signal_noise_gain
        ``c`` of the signal-dependent noise ``c * u * eps`` (Eqs 9-10).
    layout
        Where the state, target and constant sit in ``z``.
    """

    A: Mapping[str, NDArray]
    B: Mapping[str, NDArray]
    signal_noise_gain: float
    layout: AugmentedLayout


_PLANT_FUNCTIONS: StatementCache[tuple] = StatementCache()


def linear_plant(problem: CycleProblem) -> LinearPlant:
    """The Jacobians of the plant of ``problem`` (the same matrices as
    :func:`linear_quadratic`'s, without deriving the cost).

    Raises
    ------
    UnsupportedProblem
        If the plant is not linear and time-invariant.
    """
    def make() -> tuple:
        outs = [*_plant_matrices(problem), _signal_noise_gain(problem)]
        return _packed(outs, problem.symbols.p, "plant_data")

    hit = _PLANT_FUNCTIONS.get((id(problem.symbols), id(problem.plant)), make,
                               (problem.symbols, problem.plant))
    vals = _unpacked(hit[0], hit[1], problem.p)
    return LinearPlant(A={"impact": vals[0], "free": vals[2]},
                       B={"impact": vals[1], "free": vals[3]},
                       signal_noise_gain=float(vals[4].squeeze()),
                       layout=augmented_layout(problem))


@dataclass(frozen=True)
class PlantSteps:
    """The plant's zero-order-hold steps on a grid, with the noise of Eq 10.

    Attributes
    ----------
    plant
        The continuous-time plant.
    dt
        Grid step (s).
    n_impact
        Grid steps of the impact phase.
    A, B
        ``phase -> (n_z x n_z, n_z x 1)`` ZOH matrices (exact, :func:`zoh`).
    kappa
        Variance factor of the signal-dependent noise of one full step.
    """

    plant: LinearPlant
    dt: float
    n_impact: int
    A: Mapping[str, NDArray]
    B: Mapping[str, NDArray]
    kappa: float


def plant_steps(problem: CycleProblem, dt: float) -> PlantSteps:
    """The plant of ``problem`` discretized on ``dt`` by zero-order hold, from its dynamics
    alone (the true plant of a simulation, whatever the cost)."""
    h = _step_duration(dt)
    with one_blas_thread():
        plant = linear_plant(problem)
        n_imp = impact_steps(problem, h)
        AB = {ph: zoh(plant.A[ph], plant.B[ph], h) for ph in _PHASES}
    kappa = _noise_variance_factor(plant.signal_noise_gain ** 2, h, h,
                                   problem.noise.signal_noise_scaling)
    return PlantSteps(plant=plant, dt=h, n_impact=n_imp, A={ph: AB[ph][0] for ph in _PHASES},
                      B={ph: AB[ph][1] for ph in _PHASES}, kappa=kappa)


def zoh(A: NDArray, B: NDArray, h: float) -> tuple[NDArray, NDArray]:
    """Exact zero-order-hold discretization: ``(expm(A h), int_0^h expm(A s) ds B)``."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    from scipy.linalg import expm  # imported on first use: it costs ~0.4 s at start-up

    with one_blas_thread():
        E = expm(M * h)
    return E[:n, :n], E[:n, n:]


def integrated_cost(A: NDArray, B: NDArray, W: NDArray, h: float) -> NDArray:
    r"""Stage weight of the running cost integrated exactly over one ZOH step (Van Loan 1978).

    .. math:: W_d = \int_0^h e^{F^\top s} W e^{F s} ds,\qquad
        F = \begin{pmatrix} A & B \\ 0 & 0 \end{pmatrix}

    so that :math:`[z_t; u_t]^\top W_d [z_t; u_t] = \int_0^h \ell(z(s), u_t) ds` exactly.
    """
    n, m = B.shape
    k = n + m
    F = np.zeros((k, k))
    F[:n, :n] = A
    F[:n, n:] = B
    M = np.zeros((2 * k, 2 * k))
    M[:k, :k] = -F.T
    M[:k, k:] = W
    M[k:, k:] = F
    from scipy.linalg import expm

    with one_blas_thread():
        E = expm(M * h)
    Wd = E[k:, k:].T @ E[:k, k:]
    return 0.5 * (Wd + Wd.T)


@dataclass(frozen=True)
class DiscreteStep:
    """One discrete step of the cycle: ``z+ = A z + B (u + sqrt(kappa) u eps)``.

    Attributes
    ----------
    A, B
        ``n_z x n_z`` and ``n_z x 1`` ZOH matrices.
    W
        Total ``(n_z + 1) x (n_z + 1)`` stage weight on ``[z; u]``.
    W_terms
        Stage weight of each running term.
    kappa
        Variance factor of the signal-dependent noise in this step (``c^2`` for a full step
        under the per-step reading of Eq 10).
    h
        Step duration (s).
    """

    A: NDArray
    B: NDArray
    W: NDArray
    W_terms: Mapping[str, NDArray]
    kappa: float
    h: float


def discretize(
    model: LinearQuadraticModel,
    phase: str,
    h: float,
    *,
    cost: Literal["per_step", "exact"] = "per_step",
    noise_scaling: Literal["per_step", "brownian"] = "per_step",
    dt: float | None = None,
    include_noise: bool = True,
) -> DiscreteStep:
    r"""Discretize one phase over a step of duration ``h``.

    Parameters
    ----------
    model
        From :func:`linear_quadratic`.
    phase
        ``"impact"`` or ``"free"``.
    h
        Step duration (s).
    cost
        ``"per_step"``: the running cost sampled at the step start, :math:`\ell(z_t,u_t)\,h`
        (the paper's per-step sum); ``"exact"``: integrated over the step (Van Loan).
    noise_scaling
        ``"per_step"``: Eq 10 as written, variance ``c^2 u^2`` per step of the grid, scaled by
        ``h/dt`` for a partial step; ``"brownian"``: a Brownian increment held over the step,
        variance ``c^2 u^2 / h``.
    dt
        The grid step the per-step reading refers to (default ``h``).
    include_noise
        False sets ``kappa = 0`` (deterministic LQR).
    """
    h = _step_duration(h)
    A, B = zoh(model.A[phase], model.B[phase], h)
    if cost == "per_step":
        W_terms = {k: W * h for k, W in model.running.items()}
    elif cost == "exact":
        W_terms = {k: integrated_cost(model.A[phase], model.B[phase], W, h)
                   for k, W in model.running.items()}
    else:
        raise ProblemError("cost_discretization", cost, "must be 'per_step' or 'exact'")
    W = sum(W_terms.values(), np.zeros((model.n_z + 1, model.n_z + 1)))
    c2 = model.signal_noise_gain ** 2 if include_noise else 0.0
    return DiscreteStep(A=A, B=B, W=W, W_terms=W_terms,
                        kappa=_noise_variance_factor(c2, h, dt, noise_scaling), h=h)


def _step_duration(h: Any) -> float:
    try:
        h = float(h)
    except (TypeError, ValueError, OverflowError):
        raise ProblemError("dt", h, "must be a positive, finite step (s)") from None
    if not (math.isfinite(h) and h > 0):
        raise ProblemError("dt", h, "must be a positive, finite step (s)")
    return h


def _noise_variance_factor(c2: float, h: float, dt: float | None, scaling: str) -> float:
    """``kappa`` of one step of duration ``h`` on the grid ``dt`` (Eq 10, in either reading)."""
    if scaling == "per_step":
        return c2 * h / (dt or h)
    if scaling == "brownian":
        return c2 / h
    raise ProblemError("signal_noise_scaling", scaling, "must be 'per_step' or 'brownian'")


def impact_steps(problem: CycleProblem, dt: float) -> int:
    """Number of grid steps in the impact phase; ``impact_duration`` must be a multiple of
    ``dt``."""
    D = problem.impact_duration
    n = D / dt
    if not math.isfinite(n):
        raise ProblemError("dt", dt, f"is too small: impact_duration={D:g} s / dt is not a "
                           "finite number of steps")
    k = int(round(n))
    if abs(n - k) > 1e-9 * max(1.0, n):
        lo, hi = max(int(math.floor(n)), 1), int(math.ceil(n))
        dts = ", ".join(f"{D / m:.6g}" for m in sorted({lo, hi}))
        durs = ", ".join(f"{m * dt:.6g}" for m in sorted({lo, hi}))
        raise ProblemError("dt", dt, f"must divide impact_duration={D:g} s into whole steps",
                           f"use dt = {dts} s, or an impact_duration of {durs} s")
    return k


@dataclass(frozen=True)
class CycleGrid:
    """The discretized cycle: the impact-phase and free-phase steps on the grid.

    Built by :func:`cycle_grid`; shared by the grid backends, so ``lqg`` and ``osqp`` (and the
    tests, benchmarks and simulation) work on exactly the same matrices.
    """

    model: LinearQuadraticModel
    dt: float
    n_impact: int
    impact: DiscreteStep
    free: DiscreteStep
    cost_discretization: str
    noise_scaling: str
    include_noise: bool

    def partial(self, h: float) -> DiscreteStep:
        """A free-phase step of duration ``h`` (for sub-grid horizons)."""
        return discretize(self.model, "free", h, cost=self.cost_discretization,
                          noise_scaling=self.noise_scaling, dt=self.dt,
                          include_noise=self.include_noise)

    def steps(self, n_steps: int, partial: float = 0.0) -> list[DiscreteStep]:
        """The step list of a horizon: impact phase, optional partial step, free steps."""
        n_free = n_steps - self.n_impact
        if n_free < 0:
            raise ProblemError("horizon", n_steps * self.dt, "is shorter than the impact phase")
        out = [self.impact] * self.n_impact
        if partial > 0:
            out.append(self.partial(partial))
        return out + [self.free] * n_free



def cycle_grid(problem: CycleProblem, dt: float, *,
               cost: Literal["per_step", "exact"] = "per_step",
               include_noise: bool = True,
               model: LinearQuadraticModel | None = None) -> CycleGrid:
    """Derive the linear-quadratic data of ``problem`` and discretize both phases on ``dt``.

    ``model`` is ``linear_quadratic(problem)`` when the caller has already derived it.
    """
    with one_blas_thread():
        if model is None:
            model = linear_quadratic(problem)
        n_imp = impact_steps(problem, dt)
        kw = dict(cost=cost, noise_scaling=problem.noise.signal_noise_scaling, dt=dt,
                  include_noise=include_noise)
        return CycleGrid(model=model, dt=dt, n_impact=n_imp,
                         impact=discretize(model, "impact", dt, **kw),
                         free=discretize(model, "free", dt, **kw),
                         cost_discretization=cost,
                         noise_scaling=problem.noise.signal_noise_scaling,
                         include_noise=include_noise)


def split_horizon(T: float, dt: float, n_impact: int) -> tuple[int, float]:
    """Impact time -> (whole grid steps, partial step), the partial step placed right after the
    impact phase."""
    n = (T - n_impact * dt) / dt
    j = int(math.floor(n + 1e-9))
    delta = T - (n_impact + j) * dt
    if delta < 1e-12 * max(1.0, T):
        delta = 0.0
    return n_impact + j, delta


def augmented_initial_state(problem: CycleProblem, T) -> NDArray:
    """Augmented initial states ``[x0, target(T), 1]`` for impact times ``T``,
    ``(n_T, n_z)``."""
    lay = augmented_layout(problem)
    T = np.atleast_1d(np.asarray(T, dtype=float))
    tg = problem.target_at(T).reshape(lay.n_target, -1)
    z = np.empty((T.size, lay.n_z))
    z[:, lay.x] = problem.initial_state
    z[:, lay.target] = tg.T
    z[:, lay.one] = 1.0
    return z


def psd_factor(W: NDArray) -> NDArray:
    r"""A factor :math:`F` with :math:`W = F^\top F` of a positive semidefinite weight.

    A quadratic cost :math:`z^\top W z` evaluated as :math:`\|F z\|^2` does not cancel digits
    (e.g. a terminal weight of 1e15 on :math:`r - r_{des}`: the form sums terms of 1e14 to
    give ~1e-4, while :math:`F z` subtracts before it squares). Eigenvalues below 1e-14 of the
    largest are dropped. Recently factored weights are remembered (a copy is returned).
    """
    W = np.ascontiguousarray(W, dtype=float)
    key = (W.shape, W.tobytes())
    hit = _FACTORS.get(key)
    if hit is None:
        lam, V = np.linalg.eigh(0.5 * (W + W.T))
        top = float(lam.max()) if lam.size else 0.0
        if not top > 0:
            hit = np.zeros((0, W.shape[0]))
        else:
            keep = lam > 1e-14 * top
            hit = np.sqrt(lam[keep])[:, None] * V[:, keep].T
        if len(_FACTORS) >= 256:
            _FACTORS.clear()
        _FACTORS[key] = hit
    return hit.copy()


_FACTORS: dict[tuple, NDArray] = {}
"""Factors of the weights met recently (the grid's steps and terminal weights recur from one
solve to the next); keyed by the bytes of the weight, so a hit is the same result."""


def trajectory_cost_terms(steps, z: NDArray, u: NDArray,
                          terminal_terms: Mapping[str, NDArray]) -> dict[str, float]:
    """Cost by term of a deterministic trajectory on the grid.

    Parameters
    ----------
    steps
        The horizon's :class:`DiscreteStep` list (length ``n``).
    z
        Augmented states, ``(n + 1, n_z)``.
    u
        Inputs, ``(n,)``.
    terminal_terms
        ``n_z x n_z`` weight of each terminal term.
    """
    zu = np.hstack([z[:-1], np.asarray(u, float).reshape(-1, 1)])
    out: dict[str, float] = {}
    kinds: dict[int, list[int]] = {}
    for t, st in enumerate(steps):
        kinds.setdefault(id(st), []).append(t)
    first = {key: steps[ts[0]] for key, ts in kinds.items()}
    for k in (steps[0].W_terms if len(steps) else {}):
        total = 0.0
        for key, ts in kinds.items():
            F = psd_factor(first[key].W_terms[k])
            total += float(np.sum((zu[ts] @ F.T) ** 2))
        out[k] = total
    for k, Wf in terminal_terms.items():
        out[k] = float(np.sum((psd_factor(Wf) @ z[-1]) ** 2))
    return out
