"""Residuals of a solution recomputed from its own trajectory (:meth:`CycleSolution.check`).

A solution is judged on what it reports, independently of how it was computed:

* **dynamics** — over every sample interval the plant of the statement (Eqs 8-9, the impact
  phase included) is integrated from the interval's start state with the solution's own input
  (:meth:`CycleSolution.sample`: held over a grid step, the collocation polynomial otherwise)
  by classical Runge-Kutta, with the number of substeps doubled until two successive results
  agree to 1e-3 of the tolerance, and the end state is compared with the reported one;
* **constraints** — every constraint at every node where the backend enforces it within its
  window ``[start, T - end]``, the start and the impact instant included when they lie in the
  window, and terminal constraints at ``T``;
* **target** — the impact target the solution steers to against Eq 6 at its ``T*``;
* **admissible** — ``T*`` inside the range of impact times that was searched.

How the integration is evaluated. When the plant is affine in the state and the input in a
phase (its Jacobian in ``(x, u)``, taken here from the statement's expression, depends on
neither: :func:`_affine_plant_function`) and the solution holds its input over each interval
(its interpolant declares ``held_input``; the default one does), the classical Runge-Kutta step
of length ``h`` is the linear map :math:`P(hM) = I + hM + (hM)^2/2 + (hM)^3/6 + (hM)^4/24` of
``w = [x; u; 1]`` with the generator ``M = [[df/dx, df/du, f(0, 0)], [0, 0, 0]]``, and ``m``
substeps are :math:`P(hM/m)^m` (:func:`_rk4_maps`): the same integrator, the same substep
doubling, evaluated as the map it is, once per phase and distinct interval length
(:func:`_affine_rk4`). It shares nothing with a grid backend's discretization (neither the
Jacobians and augmented layout of :mod:`ocbounce.numerics.discretize`, nor its matrix
exponential, nor its step lengths and phases), so an error there shows as a dynamics defect.

Otherwise (a collocation polynomial, a plant that is not affine) the inputs are sampled at every
stage and the numbers are those of integrating stage by stage in numpy, to the last bit: for
each phase and substep count ``m`` one CasADi function of the interval's start state, its ``2m +
1`` stage inputs, the substep length and the parameters writes out the ``m`` substeps in the
plant's own operations, in the order of the formula (:func:`_substeps_function`); it is mapped
over all the phase's intervals and called once through its buffer
(:class:`ocbounce.numerics.nlp.BufferedCall`). The inputs are sampled once per stage time, a
doubled substep count reusing the coarser one's. The functions are cached by the identity of the
statement's symbols and plant (so a copy made by
:meth:`~ocbounce.statement.problem.CycleProblem.with_parameters` shares them, its own parameters
passed at each call) and, once mapped, by the number of intervals; an entry keeps those objects
alive, so that their ids stay unique while it lives.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ocbounce.numerics.cache import StatementCache
from ocbounce.numerics.nlp import BufferedCall
from ocbounce.results.status import CheckTolerances, SolutionCheck
from ocbounce.statement.problem import Constraint, CycleProblem

CycleSolution = Any
"""A :class:`~ocbounce.results.solution.CycleSolution`, read here by its attributes (``time``,
``states``, ``sample``, ...): this module sits below :mod:`ocbounce.results.solution`."""

__all__ = ["check_solution", "dynamics_residual", "constraint_violations"]

_PLANTS: StatementCache[ca.Function] = StatementCache(256)
_SUBSTEPS: StatementCache[ca.Function] = StatementCache(256)
_CONSTRAINTS: StatementCache[ca.Function] = StatementCache(256)
_MAPPED: StatementCache[BufferedCall] = StatementCache(256)
_AFFINE: StatementCache[BufferedCall | None] = StatementCache(256)


def _plant_key(problem: CycleProblem) -> tuple[tuple, tuple]:
    """The identity of a statement's plant (its symbols and plant objects, by id) and the
    objects themselves, which a cache entry keeps alive so that the ids stay unique."""
    return (id(problem.symbols), id(problem.plant)), (problem.symbols, problem.plant)


def _cached(cache: StatementCache, key: tuple, owners: object, make: Callable[[], Any]
            ) -> Any:
    """``cache[key]`` (made by ``make`` on a miss, stored with ``owners`` kept alive)."""
    return cache.get(key, make, owners)


def _plant_function(problem: CycleProblem, phase: str) -> ca.Function:
    """``(x, u, p) -> x'``: the plant of ``problem`` in ``phase`` (Eqs 8-9 by default)."""
    key, owners = _plant_key(problem)
    s = problem.symbols
    return _cached(_PLANTS, (*key, phase), owners, lambda: ca.Function(
        f"plant_{phase}", [s.x, s.u, s.p], [problem.dynamics(phase)]))


def _substeps_function(problem: CycleProblem, phase: str, m: int) -> ca.Function:
    r"""``(x0, u, h, p) -> x_m``: ``m`` classical Runge-Kutta substeps of length ``h`` of the
    plant in ``phase`` from ``x0`` (``n_x``), with the input ``u[2j]``, ``u[2j + 1]``,
    ``u[2j + 1]``, ``u[2j + 2]`` at the four stages of substep ``j`` (``u``: ``2m + 1`` values).

    One substep is :math:`x + (h/6)(k_1 + 2k_2 + 2k_3 + k_4)` with :math:`k_1 = f(x)`,
    :math:`k_2 = f(x + (h/2) k_1)`, :math:`k_3 = f(x + (h/2) k_2)`, :math:`k_4 = f(x + h k_3)`,
    every operation in this order (an SX graph of the plant's own operations).
    """
    key, owners = _plant_key(problem)

    def make() -> ca.Function:
        nx, n_p = problem.symbols.n_x, problem.symbols.p.numel()
        x0, u = ca.SX.sym("x0", nx), ca.SX.sym("u", 2 * m + 1)
        h, p = ca.SX.sym("h"), ca.SX.sym("p", n_p)
        if m > _UNROLLED and m % 2 == 0:  # m/2 substeps twice: the same operations
            half_m = _substeps_function(problem, phase, m // 2)
            x = half_m(half_m(x0, u[:m + 1], h, p), u[m:], h, p)
        else:
            x = _unrolled_substeps(_plant_function(problem, phase), x0, u, h, p, m)
        return ca.Function(f"rk4_{phase}_{m}", [x0, u, h, p], [ca.densify(x)])

    return _cached(_SUBSTEPS, (*key, phase, m), owners, make)


_UNROLLED = 4
"""Substeps written out one by one; more are composed from halves (:func:`_substeps_function`),
so a function of 256 substeps costs a few compositions to build, not 1024 plant calls."""


def _unrolled_substeps(F: ca.Function, x0: ca.SX, u: ca.SX, h: ca.SX, p: ca.SX, m: int
                       ) -> ca.SX:
    """The end state of ``m`` RK4 substeps (see :func:`_substeps_function`), written out."""
    half, sixth = 0.5 * h, h / 6.0
    x = x0
    for j in range(m):
        k1 = F(x, u[2 * j], p)
        k2 = F(x + half * k1, u[2 * j + 1], p)
        k3 = F(x + half * k2, u[2 * j + 1], p)
        k4 = F(x + h * k3, u[2 * j + 2], p)
        x = x + sixth * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def _mapped_substeps(problem: CycleProblem, phase: str, m: int, n: int) -> BufferedCall:
    """:func:`_substeps_function` over ``n`` intervals at once (the parameters shared),
    called through its buffer."""
    key, owners = _plant_key(problem)
    return _cached(_MAPPED, (*key, phase, m, n), owners, lambda: BufferedCall(
        _substeps_function(problem, phase, m).map(n, [False, False, False, True], [False])))


def _mapped_constraint(problem: CycleProblem, c: Constraint, n: int) -> BufferedCall:
    """``(x, u, t, T, target, p) -> c`` over ``n`` nodes at once (``T``, the target and the
    parameters shared), called through its buffer."""
    s = problem.symbols
    key = (id(s), id(c.expr))
    owners = (s, c.expr)
    fn = _cached(_CONSTRAINTS, key, owners, lambda: ca.Function(
        "c", [s.x, s.u, s.t, s.T, s.target, s.p], [ca.densify(ca.SX(c.expr))]))
    return _cached(_MAPPED, ("constraint", *key, n), owners, lambda: BufferedCall(
        fn.map(n, [False, False, False, True, True, True], [False])))


def _stage_times(t0: NDArray, t1: NDArray, m: int) -> NDArray:
    """The stage times ``t0 + (k / 2m)(t1 - t0)``, ``k = 0 .. 2m``, of ``m`` RK4 substeps over
    each interval ``[t0, t1]`` ``(2m + 1, n)``, the last one just inside the interval (a held
    input is not the next step's)."""
    eps_t = 1e-12 * np.maximum(1.0, np.abs(t1))
    frac = np.arange(2 * m + 1) / (2 * m)
    tt = t0[None, :] + frac[:, None] * (t1 - t0)[None, :]
    return np.minimum(tt, (t1 - eps_t)[None, :])


def _stage_inputs(sol: CycleSolution, tt: NDArray, known: tuple[NDArray, NDArray] | None = None
                  ) -> NDArray:
    """The solution's input at the stage times ``tt`` ``(2m + 1, n)`` of :func:`_stage_times`.

    ``known`` holds the stage times and inputs of ``m / 2`` substeps: the fractions
    ``k / 2m`` with ``k`` even are those of ``m / 2`` substeps (exactly, in floating point:
    dyadic fractions), so when those times are equal the inputs are taken from ``known`` and
    only the new, odd rows are sampled."""
    n_rows, n = tt.shape
    if known is not None and known[0].shape == (n_rows // 2 + 1, n) and np.array_equal(
            known[0], tt[::2]):
        u = np.empty((n_rows, n))
        u[::2] = known[1]
        u[1::2] = np.asarray(sol.sample_inputs(tt[1::2].ravel()), float).reshape(-1, n)
        return u
    return np.asarray(sol.sample_inputs(tt.ravel()), float).reshape(n_rows, n)


def _phases(problem: CycleProblem, t0: NDArray, t1: NDArray) -> tuple[tuple[str, NDArray], ...]:
    """``(phase, indices)`` of the intervals ``[t0, t1]`` in each phase (by their midpoint)."""
    impact = (0.5 * (t0 + t1)) < problem.impact_duration
    return ("impact", np.flatnonzero(impact)), ("free", np.flatnonzero(~impact))


def _rk4(problem: CycleProblem, t0: NDArray, t1: NDArray, x0: NDArray, m: int,
         u_all: NDArray) -> NDArray:
    """End states ``(n_x, n)`` of ``m`` RK4 substeps over each interval ``[t0, t1]`` from
    ``x0`` (:func:`_substeps_function`) with the stage inputs ``u_all`` ``(2m + 1, n)``
    (:func:`_stage_inputs`), each phase's intervals in one mapped call."""
    n = t0.size
    h = (t1 - t0) / m
    p = np.asarray(problem.p, float)
    out = np.empty((x0.shape[0], n))
    for phase, idx in _phases(problem, t0, t1):
        if idx.size == 0:
            continue
        call = _mapped_substeps(problem, phase, m, idx.size)
        # column-major data of (n_x, k), (2m + 1, k) and (1, k): the transposes' rows
        (x,), _ = call(x0[:, idx].T, u_all[:, idx].T, h[idx], p)
        out[:, idx] = x.reshape(idx.size, -1).T
    return out


def _affine_plant_function(problem: CycleProblem, phase: str) -> BufferedCall | None:
    """``p -> (J, f_0)``: the Jacobian ``[df/dx, df/du]`` ``(n_x, n_x + n_u)`` of the plant in
    ``phase`` (from the statement's expression) and its value at ``x = 0, u = 0``; ``None``
    when the Jacobian depends on ``x`` or ``u`` (the plant is not affine in that phase)."""
    key, owners = _plant_key(problem)

    def make() -> BufferedCall | None:
        s = problem.symbols
        f = ca.SX(problem.dynamics(phase))
        xu = ca.vertcat(s.x, s.u)
        J = ca.jacobian(f, xu)
        if ca.depends_on(J, xu):
            return None
        f0 = ca.substitute(f, xu, ca.SX.zeros(xu.shape))
        return BufferedCall(ca.Function(f"affine_{phase}", [s.p],
                                        [ca.densify(J), ca.densify(f0)]))

    return _cached(_AFFINE, (*key, phase), owners, make)


def _generator(problem: CycleProblem, phase: str) -> NDArray | None:
    """``M = [[df/dx, df/du, f_0], [0, 0, 0]]`` ``(n_w, n_w)``, ``n_w = n_x + n_u + 1``: the
    plant in ``phase`` as ``w' = M w`` on ``w = [x; u; 1]`` with ``u`` held (``None`` when it
    is not affine, :func:`_affine_plant_function`)."""
    fn = _affine_plant_function(problem, phase)
    if fn is None:
        return None
    (J, f0), _ = fn(np.asarray(problem.p, float))
    n_x = f0.size
    n_w = J.size // n_x + 1
    M = np.zeros((n_w, n_w))
    M[:n_x, :-1] = J.reshape(n_w - 1, n_x).T  # column-major data
    M[:n_x, -1] = f0
    return M


def _rk4_maps(M: NDArray, h: NDArray, m: int) -> NDArray:
    r"""``(k, n_w, n_w)``: ``m`` classical Runge-Kutta substeps of ``w' = M_i w`` over ``h_i``,
    :math:`P(Z)^m` with :math:`Z = M_i h_i / m` and the RK4 step of a linear system
    :math:`P(Z) = I + Z + Z^2/2 + Z^3/6 + Z^4/24` (``m`` a power of 2: squared ``log2 m``
    times)."""
    Z = M * (h / m)[:, None, None]
    eye = np.eye(M.shape[1])
    P = eye + Z @ (eye + (Z / 2) @ (eye + (Z / 3) @ (eye + Z / 4)))
    for _ in range(int(round(math.log2(m)))):
        P = P @ P
    return P


def _affine_rk4(problem: CycleProblem, sol: CycleSolution, t0: NDArray, t1: NDArray,
                x0: NDArray) -> Callable[[int], NDArray] | None:
    """``m -> (n_x, n)``: the end states of ``m`` RK4 substeps over each interval from ``x0``
    with the solution's held input, by the maps of :func:`_rk4_maps` (one per phase and
    distinct interval length); ``None`` when the input is not held or the plant is not affine
    in a phase that has intervals (see the module)."""
    fn = sol.interpolant
    if fn is not None and not getattr(fn, "held_input", False):
        return None
    n_x, n = x0.shape
    gens, phase = [], np.empty(n, np.int64)
    for i, (name, idx) in enumerate(_phases(problem, t0, t1)):
        M = _generator(problem, name) if idx.size else np.zeros((0, 0))
        if M is None:
            return None
        gens.append(M)
        phase[idx] = i
    u = np.asarray(sol.sample_inputs(0.5 * (t0 + t1)), float).reshape(-1, n)
    w = np.concatenate([x0, u, np.ones((1, n))]).T[:, :, None]  # (n, n_w, 1)
    if w.shape[1] != max(M.shape[0] for M in gens):
        return None
    h, inv_h = np.unique(t1 - t0, return_inverse=True)
    keys, inv = np.unique(phase * h.size + inv_h.ravel(), return_inverse=True)
    inv = inv.ravel()
    M_keys = np.stack([gens[i] for i in keys // h.size])
    h_keys = h[keys % h.size]

    def integrate(m: int) -> NDArray:
        P = _rk4_maps(M_keys, h_keys, m)[:, :n_x]
        return (P[inv] @ w)[:, :, 0].T

    return integrate


def _stagewise_rk4(problem: CycleProblem, sol: CycleSolution, t0: NDArray, t1: NDArray,
                   x0: NDArray) -> Callable[[int], NDArray]:
    """``m -> (n_x, n)``: the end states of ``m`` RK4 substeps over each interval from ``x0``
    with the solution's input sampled at every stage (:func:`_rk4`), a doubled substep count
    reusing the samples of the one before."""
    known: list[tuple[NDArray, NDArray] | None] = [None]

    def integrate(m: int) -> NDArray:
        tt = _stage_times(t0, t1, m)
        u = _stage_inputs(sol, tt, known[0])
        known[0] = (tt, u)
        return _rk4(problem, t0, t1, x0, m, u)

    return integrate


def dynamics_residual(problem: CycleProblem, sol: CycleSolution, tol: float) -> float:
    """Largest defect of the plant over one sample interval, relative to each state's peak.

    The substeps are doubled (from 4, up to 256) until two successive integrations agree to
    ``tol / 1000`` relative, so the integrator's own error does not count as a defect.
    """
    t = np.asarray(sol.time, float)
    X = np.asarray(sol.states, float)
    if t.size < 2:
        return float("nan")
    scale = np.maximum(np.abs(X).max(axis=1), 1e-9)[:, None]
    t0, t1 = t[:-1], t[1:]
    integrate = (_affine_rk4(problem, sol, t0, t1, X[:, :-1])
                 or _stagewise_rk4(problem, sol, t0, t1, X[:, :-1]))
    m = 4
    prev = integrate(m)
    while m < 256:
        m *= 2
        cur = integrate(m)
        if np.nanmax(np.abs(cur - prev) / scale) <= 1e-3 * tol:
            prev = cur
            break
        prev = cur
    return float(np.nanmax(np.abs(prev - X[:, 1:]) / scale))


def constraint_violations(problem: CycleProblem, sol: CycleSolution) -> dict[str, float]:
    """Worst relative violation of each constraint at the nodes of its window (see module)."""
    out: dict[str, float] = {}
    if not problem.constraints:
        return out
    T = float(sol.impact_time)
    nodes = np.asarray(sol.time, float)
    if sol.nodes is not None:
        nodes = np.union1d(nodes, np.asarray(sol.nodes, float))
    nodes = np.union1d(nodes, [0.0, T])
    nodes = nodes[(nodes >= -1e-12) & (nodes <= T + 1e-12)]
    target = problem.target_at(T)
    for c in problem.constraints:
        if c.kind == "terminal":
            ts = np.array([T])
        else:
            a = problem.constraint_start(c)
            b = T - c.end
            slack = 1e-9 * max(1.0, T)
            ts = nodes[(nodes >= a - slack) & (nodes <= b + slack)]
        if ts.size == 0:
            out[c.name] = 0.0
            continue
        X, U = sol.sample(ts)
        n = ts.size
        # column-major data of (n_x, n), (n_u, n) and (1, n): the transposes' rows
        (v,), _ = _mapped_constraint(problem, c, n)(
            np.asarray(X, float).T, np.asarray(U, float).reshape(-1, n).T, ts, T, target,
            np.asarray(problem.p, float))
        v = v.reshape(n, -1).T.ravel()  # (rows, n), row by row
        viol = np.maximum.reduce([np.zeros(n), c.lower - v, v - c.upper])
        scale = max(1.0, *(abs(b) for b in (c.lower, c.upper) if math.isfinite(b)))
        worst = float(np.max(viol) / scale) if n else 0.0
        out[c.name] = worst if np.all(np.isfinite(v)) else float("inf")
    return out


def check_solution(problem: CycleProblem, sol: CycleSolution,
                   tol: CheckTolerances) -> SolutionCheck:
    """The :class:`~ocbounce.results.status.SolutionCheck` of ``sol`` against ``tol``."""
    T = float(sol.impact_time)
    if not (np.isfinite(T) and np.asarray(sol.time).size > 1
            and np.all(np.isfinite(sol.states)) and np.all(np.isfinite(sol.inputs))):
        return SolutionCheck(dynamics=float("inf"), constraints={
            c.name: float("inf") for c in problem.constraints}, target=float("nan"),
            admissible=False, tolerances=tol)
    dyn = dynamics_residual(problem, sol, tol.dynamics)
    cons = constraint_violations(problem, sol)
    target = float("nan")
    if sol.target is not None:
        target = float(np.max(np.abs(np.asarray(sol.target, float) - problem.target_at(T))))
    lo, hi = sol.impact_time_range or problem.admissible_impact_times()
    slack = 1e-7 * max(1.0, hi)  # an interior-point solver relaxes its bounds by ~1e-8
    admissible = bool(lo - slack <= T <= hi + slack)
    return SolutionCheck(dynamics=dyn, constraints=cons, target=target, admissible=admissible,
                         tolerances=tol)
