r"""The ``collocation`` backend: CasADi direct collocation with a free final time (IPOPT).

The cycle is transcribed in two phases: the impact phase of fixed duration ``impact_duration``
(damping x ``impact_damping_factor``), then a free phase of duration ``T - impact_duration``
with the impact time ``T`` a decision variable — in place of the paper's gradient-descent outer
loop. Each phase is split into intervals; on each interval the state is a Lagrange polynomial
through its start and ``degree`` Radau or Legendre points, and the input is either a polynomial
through the collocation points (``control="collocated"``, default) or constant over the interval.

The cost is the problem's named terms, *any* smooth expression: running terms are integrated by
the collocation quadrature (exact for polynomials of degree ``2*degree - 2`` (Radau) or
``2*degree - 1`` (Legendre)), terminal terms are evaluated at ``x(T)`` with the target of Eqs 1
and 6 substituted as a symbolic function of ``T``. Path constraints are enforced at the
interval starts and the collocation points strictly before the impact.

The impact time is bounded to the problem's admissible range (the ball's descending branch) by
default; with bounds that include the rising branch IPOPT can converge to the spurious short-T
minimum (hitting the rising ball), so a wider range must be asked for explicitly
(``impact_time_bounds``).

The symbolic NLP is built once per statement and mesh and cached on the backend instance; a new
cycle with new numbers (``problem.with_parameters``) re-solves it without rebuilding.
"""

from __future__ import annotations

import dataclasses
import math
import time as _time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from .. import ball as ballmod
from ..errors import ProblemError
from ..problem import CycleProblem
from ..solution import CheckTolerances, CycleSolution, Status
from .base import Backend, noise_refusal, register_backend
from .common import (
    check_impact_time_bounds,
    option_bool,
    option_choice,
    option_float,
    option_int,
    option_interval,
    option_mapping,
)

__all__ = ["CollocationOptions", "CollocationBackend", "collocation_coefficients",
           "quadrature_weights", "IPOPT_STATUS"]

IPOPT_STATUS: Mapping[str, Status] = {
    "Solve_Succeeded": Status.OPTIMAL,
    "Solved_To_Acceptable_Level": Status.INACCURATE,
    "Feasible_Point_Found": Status.INACCURATE,
    "Infeasible_Problem_Detected": Status.INFEASIBLE,
    "Maximum_Iterations_Exceeded": Status.MAX_ITER,
    "Maximum_CpuTime_Exceeded": Status.TIME_LIMIT,
    "Maximum_WallTime_Exceeded": Status.TIME_LIMIT,
}
"""IPOPT's return statuses mapped to the package's vocabulary (anything else is ``FAILED``)."""


@dataclass(frozen=True)
class CollocationOptions:
    """Options of the ``collocation`` backend.

    Parameters
    ----------
    degree
        Degree of the collocation polynomial (number of collocation points per interval).
    scheme
        ``"radau"`` (default) or ``"legendre"``.
    step
        Target interval length of the free phase (s); the number of intervals is
        ``ceil((T_guess - impact_duration) / step)``.
    n_intervals
        Number of free-phase intervals (overrides ``step``).
    impact_intervals
        Number of intervals of the impact phase (default ``ceil(impact_duration / step)``).
    control
        ``"collocated"``: the input is a polynomial through the collocation points;
        ``"constant"``: constant over each interval.
    impact_time_guess
        Initial guess of ``T`` (s); default: from ``warm_start`` or the time the ball falls back
        to the racket's starting height, clipped to the bounds.
    impact_time_bounds
        Bounds on ``T`` (s) replacing the problem's admissible range (e.g. to include the rising
        branch); default: the admissible range.
    ignore_noise
        Solve the deterministic problem even if the statement has signal-dependent noise
        (otherwise such a statement is refused).
    objective_scale
        Factor (> 0) applied to the objective inside IPOPT (default: the inverse of the
        initial guess's cost, so the scaled optimum is O(1)).
    tol
        IPOPT's ``tol`` (> 0).
    max_iter
        IPOPT's ``max_iter`` (a positive integer).
    max_time
        Wall-time limit of one IPOPT solve (s); a solve that reaches it ends ``TIME_LIMIT``.
    global_search
        How T* is certified global over the admissible range (a free-time NLP can converge to
        a local minimum in T): ``"auto"`` (default) uses ``"scan"`` for a linear-quadratic
        unconstrained statement and ``"coarse"`` otherwise; ``"scan"``: start from, and verify
        against, the exact cost of every impact time of a 2-ms zero-order-hold grid (the
        Riccati scan of the deterministic problem): a ZOH input is an admissible continuous
        input, so a grid cost below the NLP's proves the NLP's minimum is local — the backend
        then re-solves from that impact time and reports ``LOCAL_OPTIMUM`` if it still loses;
        ``"coarse"``: fixed-T solves at ``coarse_points`` impact times across the range, the
        free-time solve started from the best; ``"none"``: a single local solve.
    coarse_points
        Impact times of the ``"coarse"`` search.
    ipopt_options
        Further IPOPT options, passed through (e.g. ``{"print_level": 5}``); unknown names or
        values of the wrong type are refused.
    """

    degree: int = 3
    scheme: Literal["radau", "legendre"] = "radau"
    step: float = 0.01
    n_intervals: int | None = None
    impact_intervals: int | None = None
    control: Literal["collocated", "constant"] = "collocated"
    impact_time_guess: float | None = None
    impact_time_bounds: tuple[float, float] | None = None
    ignore_noise: bool = False
    objective_scale: float | None = None
    tol: float = 1e-10
    max_iter: int = 500
    max_time: float = 60.0
    global_search: Literal["auto", "scan", "coarse", "none"] = "auto"
    coarse_points: int = 9
    ipopt_options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        option_int("degree", self.degree, minimum=1, maximum=9)
        option_choice("scheme", self.scheme, ("radau", "legendre"))
        option_float("step", self.step, positive=True)
        option_int("n_intervals", self.n_intervals, minimum=1, maximum=MAX_INTERVALS,
                   allow_none=True)
        option_int("impact_intervals", self.impact_intervals, minimum=1, maximum=MAX_INTERVALS,
                   allow_none=True)
        option_choice("control", self.control, ("collocated", "constant"))
        option_float("impact_time_guess", self.impact_time_guess, positive=True,
                      allow_none=True)
        object.__setattr__(self, "impact_time_bounds",
                           option_interval("impact_time_bounds", self.impact_time_bounds))
        option_bool("ignore_noise", self.ignore_noise)
        option_float("objective_scale", self.objective_scale, positive=True, allow_none=True)
        option_float("tol", self.tol, positive=True)
        option_int("max_iter", self.max_iter, minimum=1)
        option_float("max_time", self.max_time, positive=True)
        option_choice("global_search", self.global_search, ("auto", "scan", "coarse", "none"))
        option_int("coarse_points", self.coarse_points, minimum=2, maximum=200)
        opts = option_mapping("ipopt_options", self.ipopt_options,
                              forbidden=("tol", "max_iter", "max_wall_time"))
        object.__setattr__(self, "ipopt_options", opts)
        if opts:
            _check_ipopt_options(opts)


MAX_INTERVALS = 4000
"""Most intervals of one phase (a mesh beyond it is refused by name before it is built)."""


def _check_ipopt_options(opts: Mapping[str, Any]) -> None:
    """Refuse IPOPT options IPOPT does not know or whose values have the wrong type, by
    building a one-variable NLP with them (IPOPT checks its options when it is created)."""
    x = ca.SX.sym("x")
    try:
        ca.nlpsol("probe", "ipopt", {"x": x, "f": x ** 2},
                  {"ipopt": {"print_level": 0, "sb": "yes", **dict(opts)},
                   "print_time": False})
    except RuntimeError as e:
        last = str(e).strip().splitlines()[-1]
        raise ProblemError("ipopt_options", dict(opts), f"are not valid IPOPT options ({last})",
                           "see the IPOPT options reference") from None


def collocation_coefficients(degree: int, scheme: str) -> tuple[NDArray, NDArray, NDArray,
                                                                 NDArray]:
    """Collocation points and the coefficients of the collocation, continuity and quadrature
    equations.

    Returns
    -------
    (tau, C, D, B)
        ``tau`` = [0, collocation points] on [0, 1]; ``C[r, j]`` the derivative at ``tau[j]`` of
        the ``r``-th Lagrange basis polynomial; ``D[r]`` its value at 1; ``B[r]`` its integral
        over [0, 1].
    """
    tau = np.r_[0.0, ca.collocation_points(degree, scheme)]
    n = degree + 1
    C = np.zeros((n, n))
    D = np.zeros(n)
    B = np.zeros(n)
    for r in range(n):
        p = np.poly1d([1.0])
        for s in range(n):
            if s != r:
                p *= np.poly1d([1.0, -tau[s]]) / (tau[r] - tau[s])
        D[r] = p(1.0)
        dp = np.polyder(p)
        C[r] = dp(tau)
        B[r] = np.polyint(p)(1.0)
    return tau, C, D, B


def _lagrange_sym(nodes: NDArray, r: int, x: Any) -> Any:
    """The ``r``-th Lagrange basis polynomial of ``nodes`` at ``x`` (numeric or symbolic)."""
    out = 1.0
    for m in range(len(nodes)):
        if m != r:
            out = out * (x - nodes[m]) / (nodes[r] - nodes[m])
    return out


def quadrature_weights(nodes: NDArray) -> NDArray:
    """Interpolatory quadrature weights on [0, 1] for ``nodes`` (integrals of their Lagrange
    basis): Gauss-Legendre or Gauss-Radau weights for the collocation points."""
    w = np.zeros(len(nodes))
    for r in range(len(nodes)):
        p = np.poly1d([1.0])
        for s in range(len(nodes)):
            if s != r:
                p *= np.poly1d([1.0, -nodes[s]]) / (nodes[r] - nodes[s])
        w[r] = np.polyint(p)(1.0)
    return w


class _Transcription:
    """The NLP of one statement on one mesh (built once, solved many times)."""

    def __init__(self, problem: CycleProblem, o: CollocationOptions, n_free: int):
        s = problem.symbols
        d = o.degree
        self.d = d
        self.n_imp = o.impact_intervals or max(
            1, int(math.ceil(problem.impact_duration / o.step - 1e-9)))
        self.n_free = n_free
        self.control = o.control
        tau, C, D, _ = collocation_coefficients(d, o.scheme)
        # quadrature on the collocation points: integrals of their own Lagrange basis (exact for
        # degree 2d-2 (Radau) or 2d-1 (Legendre); for d = 1 this differs from the B of the
        # (d+1)-node basis, which also weighs the interval start)
        B = np.r_[0.0, quadrature_weights(tau[1:])]
        self.tau, self.B = tau, B
        self.u_nodes = tau[1:]
        p = ca.SX.sym("p", s.p.numel())
        T = ca.SX.sym("T")
        args = [s.x, s.u, s.t, s.T, s.target, s.p]
        f_imp = ca.Function("f_imp", [s.x, s.u, s.p], [problem.dynamics("impact")])
        f_free = ca.Function("f_free", [s.x, s.u, s.p], [problem.dynamics("free")])
        target_fn = ca.Function("target", [s.T, s.p], [problem.target])
        self.term_names = [t.name for t in problem.cost_terms]
        running = [ca.Function(f"l_{t.name}", args, [t.weighted(s)])
                   for t in problem.terms("running")]
        terminal = [ca.Function(f"phi_{t.name}", args, [t.weighted(s)])
                    for t in problem.terms("terminal")]
        self.running_names = [t.name for t in problem.terms("running")]
        self.terminal_names = [t.name for t in problem.terms("terminal")]
        cons = [(c, ca.Function(f"c_{c.name}", args, [ca.SX(c.expr)]))
                for c in problem.constraints]
        tau_imp = problem.impact_duration  # fixed by the statement's parameter value
        self.tau_imp = tau_imp
        tgt = target_fn(T, p)
        nu = d if o.control == "collocated" else 1
        self.nu = nu

        w: list[ca.SX] = []
        g: list[ca.SX] = []
        lbg: list[float] = []
        ubg: list[float] = []
        # path-constraint rows: (row, interval, fraction of the interval, constraint), so that
        # rows before a constraint's start time can be relaxed at solve time
        self.path_rows: list[tuple[int, int, float, Any]] = []
        self.end_rows: list[tuple[int, int, Any]] = []
        run = [0] * len(running)
        w.append(T)
        X = ca.SX.sym("X0", 3)
        w.append(X)
        offsets = 4
        x_index, xc_index, u_index = [slice(1, 4)], [], []
        n_int = self.n_imp + n_free
        for k in range(n_int):
            impact = k < self.n_imp
            if impact:
                h = tau_imp / self.n_imp
                t0 = k * h
            else:
                h = (T - tau_imp) / n_free
                t0 = tau_imp + (k - self.n_imp) * h
            Xc = ca.SX.sym(f"Xc{k}", 3, d)
            U = ca.SX.sym(f"U{k}", 1, nu)
            w += [ca.vec(Xc), ca.vec(U)]
            xc_index.append(slice(offsets, offsets + 3 * d))
            offsets += 3 * d
            u_index.append(slice(offsets, offsets + nu))
            offsets += nu
            pts = [X] + [Xc[:, j] for j in range(d)]
            f = f_imp if impact else f_free
            def u_at(theta: float, U: ca.SX = U) -> ca.SX:
                # the interval's input at a fraction theta: its polynomial (or constant)
                if nu == d:
                    return sum(_lagrange_sym(tau[1:], r, theta) * U[0, r] for r in range(d))
                return U[0, 0]

            for c, fn in cons:  # at the interval start (the cycle start and the phase ends)
                if c.kind == "path":
                    self.path_rows.append((len(lbg), k, 0.0, c))
                    g.append(fn(X, u_at(0.0), t0, T, tgt, p))
                    lbg.append(c.lower)
                    ubg.append(c.upper)
            for j in range(1, d + 1):
                xp = sum(C[r, j] * pts[r] for r in range(d + 1))
                uj = U[0, j - 1] if nu == d else U[0, 0]
                g.append(h * f(pts[j], uj, p) - xp)
                lbg += [0.0] * 3
                ubg += [0.0] * 3
                tj = t0 + tau[j] * h
                for i, fn in enumerate(running):
                    run[i] = run[i] + B[j] * h * fn(pts[j], uj, tj, T, tgt, p)
                for c, fn in cons:
                    if c.kind == "path":
                        self.path_rows.append((len(lbg), k, tau[j], c))
                        g.append(fn(pts[j], uj, tj, T, tgt, p))
                        lbg.append(c.lower)
                        ubg.append(c.upper)
            last = k == n_int - 1
            if last and not abs(tau[-1] - 1.0) < 1e-12:  # the impact instant, if no node
                x_end = sum(D[r] * pts[r] for r in range(d + 1))
                for c, fn in cons:
                    if c.kind == "path":
                        self.path_rows.append((len(lbg), k, 1.0, c))
                        g.append(fn(x_end, u_at(1.0), T, T, tgt, p))
                        lbg.append(c.lower)
                        ubg.append(c.upper)
            for c, fn in cons:
                # a window that ends at T - end: the constraint at exactly that instant, on
                # the interval's polynomials (only the row of the interval holding it is kept)
                if c.kind == "path" and c.end > 0 and not impact:
                    theta = (T - c.end - t0) / h
                    xs = sum(_lagrange_sym(tau, r, theta) * pts[r] for r in range(d + 1))
                    if nu == d:
                        us = sum(_lagrange_sym(tau[1:], r, theta) * U[0, r] for r in range(d))
                    else:
                        us = U[0, 0]
                    self.end_rows.append((len(lbg), k, c))
                    g.append(fn(xs, us, T - c.end, T, tgt, p))
                    lbg.append(c.lower)
                    ubg.append(c.upper)
            X_end = sum(D[r] * pts[r] for r in range(d + 1))
            X = ca.SX.sym(f"X{k + 1}", 3)
            w.append(X)
            x_index.append(slice(offsets, offsets + 3))
            offsets += 3
            g.append(X_end - X)
            lbg += [0.0] * 3
            ubg += [0.0] * 3
        term_vals = [fn(X, 0, T, T, tgt, p) for fn in terminal]
        for c, fn in cons:
            if c.kind == "terminal":
                g.append(fn(X, 0, T, T, tgt, p))
                lbg.append(c.lower)
                ubg.append(c.upper)
        # Eq 6 needs the impact below the target apex
        b_T, _ = ballmod.flight(T, p[s.names.index("ball_position")],
                                p[s.names.index("ball_velocity")], p[s.names.index("gravity")])
        g.append(p[s.names.index("target_apex")] - b_T)
        lbg.append(0.0)
        ubg.append(ca.inf)
        self.x_index, self.xc_index, self.u_index = x_index, xc_index, u_index
        scale = ca.SX.sym("scale")
        J = sum(run) + sum(term_vals)
        wv = ca.vertcat(*w)
        self.nw = wv.numel()
        self.lbg, self.ubg = np.array(lbg, float), np.array(ubg, float)
        nlp = {"x": wv, "p": ca.vertcat(p, scale), "f": scale * J, "g": ca.vertcat(*g)}
        ip = {"tol": o.tol, "max_iter": o.max_iter, "print_level": 0, "sb": "yes",
              "mu_strategy": "adaptive", "max_wall_time": float(o.max_time)}
        ip.update(dict(o.ipopt_options))
        self._ipopt_user = dict(o.ipopt_options)
        self.solver = ca.nlpsol("colloc", "ipopt", nlp, {"ipopt": ip, "print_time": False})
        self._nlp, self._ipopt = nlp, ip
        self._warm_solver = None
        self.terms_fn = ca.Function("terms", [wv, p], [*run, *term_vals])

    def warm_solver(self) -> ca.Function:
        """The same NLP with IPOPT's primal-dual warm start (built on first use)."""
        if self._warm_solver is None:
            ip = {**self._ipopt, "warm_start_init_point": "yes", "mu_init": 1e-6,
                  "warm_start_bound_push": 1e-9, "warm_start_mult_bound_push": 1e-9}
            ip.update(self._ipopt_user)
            self._warm_solver = ca.nlpsol("colloc_warm", "ipopt", self._nlp,
                                          {"ipopt": ip, "print_time": False})
        return self._warm_solver

    # time of interval starts and collocation points for a given T
    def times(self, T: float) -> tuple[NDArray, NDArray]:
        hA = self.tau_imp / self.n_imp
        hB = (T - self.tau_imp) / self.n_free
        starts = np.r_[np.arange(self.n_imp) * hA,
                       self.tau_imp + np.arange(self.n_free) * hB, T]
        h = np.r_[np.full(self.n_imp, hA), np.full(self.n_free, hB)]
        colloc = starts[:-1, None] + self.tau[None, 1:] * h[:, None]
        return starts, colloc


def _hermite_guess(problem: CycleProblem, T: float, t: NDArray) -> tuple[NDArray, NDArray]:
    """A physically consistent initial guess: cubic Hermite racket position from the initial
    state to the target, force and input from Eqs 8-9."""
    p = problem.parameters
    r0, v0, _ = problem.initial_state
    r1, v1 = problem.target_at(T)
    s = np.clip(t / T, 0.0, 1.0)
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, \
        s**3 - s**2
    r = h00 * r0 + h10 * T * v0 + h01 * r1 + h11 * T * v1
    d00, d10, d01, d11 = 6 * s**2 - 6 * s, 3 * s**2 - 4 * s + 1, -6 * s**2 + 6 * s, \
        3 * s**2 - 2 * s
    rd = (d00 * r0 + d10 * T * v0 + d01 * r1 + d11 * T * v1) / T
    a00, a10, a01, a11 = 12 * s - 6, 6 * s - 4, -12 * s + 6, 6 * s - 2
    rdd = (a00 * r0 + a10 * T * v0 + a01 * r1 + a11 * T * v1) / T**2
    f = p["inertia"] * rdd + p["damping"] * rd
    j00, j10, j01, j11 = 12.0, 6.0, -12.0, 6.0
    rddd = (j00 * r0 + j10 * T * v0 + j01 * r1 + j11 * T * v1) / T**3
    fd = p["inertia"] * rddd + p["damping"] * rdd
    u = p["time_constant"] * fd + f
    return np.vstack([r, rd, f]), u


def _zoh_scan(problem: CycleProblem, lo: float, hi: float) -> tuple[float, float] | None:
    """The best impact time of ``[lo, hi]`` on a ~2-ms grid and its cost, for a linear-quadratic
    statement without constraints (else ``None``): the exact (Van Loan) cost of the optimal
    zero-order-hold input of every grid horizon, from one Riccati sweep. A ZOH input is an
    admissible continuous input, so each grid cost bounds the continuous optimum at that
    impact time from above."""
    from ..discretize import augmented_initial_state, cycle_grid, linear_quadratic
    from ..errors import UnsupportedProblem
    from ..riccati import RiccatiBreakdown, backward_sweep, horizon_costs
    from .common import MAX_HORIZON_STEPS, grid_horizons

    if problem.constraints:
        return None
    try:
        linear_quadratic(problem)
    except UnsupportedProblem:
        return None
    D = problem.impact_duration
    dt = D / max(1, math.ceil(D / 0.002 - 1e-9)) if D > 0 else 0.002
    while hi / dt > MAX_HORIZON_STEPS / 4:
        dt *= 2  # a coarser grid bounds the optimum all the same
    try:
        grid = cycle_grid(problem, dt, cost="exact", include_noise=False)
        Ns = grid_horizons(problem, dt, grid.n_impact, lo, hi)
        S_free, L_free = backward_sweep(grid.free, grid.model.terminal_total,
                                        int(Ns[-1]) - grid.n_impact + 1)
        hc = horizon_costs(grid.impact, grid.free, grid.n_impact, S_free, L_free, Ns,
                           augmented_initial_state(problem, Ns * dt),
                           grid.model.terminal_total)
    except (ProblemError, RiccatiBreakdown):
        return None
    return float(Ns[hc.best] * dt), float(hc.landscape[hc.best])


def _interp_solution(sol: CycleSolution, t: NDArray) -> tuple[NDArray, NDArray]:
    """States (linear) and inputs (piecewise constant) of a solution at times ``t``."""
    x = np.vstack([np.interp(t, sol.time, sol.states[i]) for i in range(3)])
    idx = np.clip(np.searchsorted(sol.time, t, side="right") - 1, 0, sol.inputs.shape[1] - 1)
    return x, sol.inputs[0, idx]


@register_backend
class CollocationBackend(Backend):
    """CasADi direct collocation, two phases, free impact time, IPOPT."""

    name = "collocation"
    requires = ("casadi",)
    Options = CollocationOptions
    description = "direct collocation with a free impact time (CasADi + IPOPT), any smooth cost"

    def __init__(self) -> None:
        self._cache: dict[tuple, dict[int, tuple[_Transcription, tuple]]] = {}

    def unsupported_reason(self, problem: CycleProblem, options: Any = None) -> str | None:
        o = options if isinstance(options, CollocationOptions) else CollocationOptions()
        return noise_refusal(problem, o.ignore_noise,
                             "collocation solves the deterministic problem")

    def _bounds(self, problem: CycleProblem, o: CollocationOptions) -> tuple[float, float]:
        if o.impact_time_bounds is None:
            return problem.admissible_impact_times()
        lo, hi = check_impact_time_bounds(problem, o.impact_time_bounds)
        return max(lo, problem.impact_duration + 1e-6), hi

    def _transcription(self, problem: CycleProblem, o: CollocationOptions,
                       T_guess: float) -> tuple[_Transcription, bool]:
        """The cached NLP for this statement, reusing a mesh whose free-phase step stays within
        [0.8, 1.25] x ``step`` at ``T_guess`` (so consecutive cycles do not rebuild)."""
        from ..discretize import _statement_key

        key = (_statement_key(problem), tuple((c.name, id(c.expr), c.lower, c.upper, c.kind,
                                               problem.constraint_start(c))
                                              for c in problem.constraints),
               problem.impact_duration, o.degree, o.scheme, o.impact_intervals,
               o.control, o.tol, o.max_iter, tuple(sorted(dict(o.ipopt_options).items())))
        span = T_guess - problem.impact_duration
        if o.n_intervals is not None:
            wanted = [o.n_intervals]
        else:
            n0 = max(1, int(math.ceil(span / o.step - 1e-9)))
            if n0 > MAX_INTERVALS:
                raise ProblemError("step", o.step, f"would need {n0} intervals for a free phase "
                                   f"of {span:.6g} s; the limit is {MAX_INTERVALS}",
                                   "use a larger step, or set n_intervals")
            wanted = [n0]
        meshes = self._cache.setdefault(key, {})
        if o.n_intervals is None:
            fits = [n for n in meshes if 0.8 * o.step <= span / n <= 1.25 * o.step]
            if fits:
                n = min(fits, key=lambda n: abs(span / n - o.step))
                return meshes[n][0], False
        n = wanted[0]
        if n in meshes:
            return meshes[n][0], False
        if sum(len(m) for m in self._cache.values()) > 32:
            self._cache.clear()
            meshes = self._cache.setdefault(key, {})
        tr = _Transcription(problem, o, n)
        # keep the statement alive with the entry, so the ids in the key stay unique
        meshes[n] = (tr, (problem.cost_terms, problem.constraints))
        return tr, True

    def _solve(self, problem: CycleProblem, o: CollocationOptions,
               warm_start: CycleSolution | None) -> CycleSolution:
        t_setup = _time.perf_counter()
        lo, hi = self._bounds(problem, o)
        inner = 1e-6 * (hi - lo)
        mode = o.global_search
        if hi - lo <= 1e-6 * max(1.0, hi):
            mode = "none"  # a fixed impact time: nothing to search
        scan = None
        if mode in ("auto", "scan"):
            scan = _zoh_scan(problem, lo, hi)
            if scan is None and mode == "scan":
                raise ProblemError("global_search", "scan", "needs a linear-quadratic statement "
                                   "without constraints", "use global_search='coarse'")
            if scan is None:
                mode = "coarse"
        coarse: tuple[NDArray, NDArray] | None = None
        guessed = warm_start is not None or o.impact_time_guess is not None
        if warm_start is not None and np.isfinite(warm_start.impact_time):
            T_mesh = float(warm_start.impact_time)
        elif scan is not None:
            T_mesh = scan[0]
        else:  # the time the ball falls back to the racket's starting height
            T_mesh = ballmod.time_at_height(problem["ball_position"], problem["ball_velocity"],
                                            problem["gravity"], problem.initial_state[0],
                                            "descending")
            if not np.isfinite(T_mesh):
                T_mesh = 0.5 * (lo + hi)
        if mode == "coarse" and not guessed:
            coarse = self._coarse(problem, o, lo, hi)
            ok = np.isfinite(coarse[1])
            if np.any(ok):
                T_mesh = float(coarse[0][ok][np.argmin(coarse[1][ok])])
        T_mesh = float(np.clip(T_mesh, lo + inner, hi - inner))
        T0 = T_mesh if o.impact_time_guess is None else float(
            np.clip(o.impact_time_guess, lo + inner, hi - inner))
        sol = self._local(problem, o, warm_start, lo, hi, T0, T_mesh, t_setup)
        if not sol.success:
            return sol
        # global: the best impact time seen elsewhere must not beat the local solve
        if scan is not None:
            T_b, J_b = scan
            rule, seen = 1e-4, "the exact cost of a zero-order-hold input on a 2-ms grid"
        elif coarse is not None and np.any(np.isfinite(coarse[1])):
            ok = np.isfinite(coarse[1])
            k = int(np.argmin(np.where(ok, coarse[1], np.inf)))
            T_b, J_b = float(coarse[0][k]), float(coarse[1][k])
            rule, seen = 1e-3, f"fixed-T solves at {len(coarse[0])} impact times"
        else:
            return sol
        if sol.cost > J_b * (1 + rule):
            retry = self._local(problem, o, None, lo, hi, float(np.clip(T_b, lo + inner,
                                                                         hi - inner)),
                                float(np.clip(T_b, lo + inner, hi - inner)),
                                _time.perf_counter())
            first = sol
            if retry.success and retry.cost < first.cost:
                sol = dataclasses.replace(
                    retry, setup_time=first.setup_time + retry.setup_time,
                    solve_time=first.solve_time + retry.solve_time)
            if sol.cost > J_b * (1 + rule):
                return dataclasses.replace(
                    sol, status=Status.LOCAL_OPTIMUM,
                    message=f"{sol.message}; a local optimum: T = {T_b:.6g} s has cost "
                            f"{J_b:.6g} < {sol.cost:.6g} by {seen}")
        if scan is None:
            sol = dataclasses.replace(sol, message=f"{sol.message}; T* checked against {seen} "
                                                   "(global over that scan)")
        else:
            sol = dataclasses.replace(sol, message=f"{sol.message}; T* certified global by "
                                                   f"{seen}")
        return sol

    def _local(self, problem: CycleProblem, o: CollocationOptions,
               warm_start: CycleSolution | None, lo: float, hi: float, T0: float,
               T_mesh: float, t_setup: float) -> CycleSolution:
        """One local free-time solve, re-meshed once if T* moved off the target step."""
        sol = self._solve_on_mesh(problem, o, warm_start, lo, hi, T0, T_mesh, t_setup)
        # honour the target step at the solution: one re-solve on a matching mesh if needed
        n = sol.extras.get("mesh", (0, 0))[1]
        if (sol.success and o.n_intervals is None and n
                and not 0.8 * o.step <= (sol.impact_time - problem.impact_duration) / n
                <= 1.25 * o.step):
            first = sol
            sol = self._solve_on_mesh(problem, o, first, lo, hi, first.impact_time,
                                      first.impact_time, _time.perf_counter())
            sol = dataclasses.replace(
                sol, setup_time=first.setup_time + sol.setup_time,
                solve_time=first.solve_time + sol.solve_time,
                iterations=(first.iterations or 0) + (sol.iterations or 0),
                extras={**sol.extras, "iterations": first.extras["iterations"]
                        + sol.extras["iterations"], "remeshed": True})
        return sol

    def _coarse(self, problem: CycleProblem, o: CollocationOptions, lo: float, hi: float
                ) -> tuple[NDArray, NDArray]:
        """Fixed-T optima at ``coarse_points`` impact times spread over ``[lo, hi]``, on one
        mesh (each warm-started from its neighbour)."""
        Ts = np.linspace(lo, hi, o.coarse_points + 2)[1:-1]
        span = float(np.median(Ts)) - problem.impact_duration
        n = o.n_intervals or max(1, int(math.ceil(span / o.step - 1e-9)))
        o2 = dataclasses.replace(o, n_intervals=min(n, MAX_INTERVALS), global_search="none")
        J = np.full(Ts.size, np.nan)
        prev = None
        for i, T in enumerate(Ts):
            s = self._solve_on_mesh(problem, o2, prev, float(T), float(T), float(T),
                                    float(T), _time.perf_counter())
            if s.success:
                J[i] = s.cost
                prev = s
        return Ts, J

    def _solve_on_mesh(self, problem: CycleProblem, o: CollocationOptions,
                       warm_start: CycleSolution | None, lo: float, hi: float, T0: float,
                       T_mesh: float, t_setup: float) -> CycleSolution:
        tr, built = self._transcription(problem, o, T_mesh)
        # initial guess
        starts, colloc = tr.times(T0)
        x0 = np.zeros(tr.nw)
        same_mesh = (warm_start is not None and warm_start.backend == self.name
                     and warm_start.extras.get("mesh") == (tr.n_imp, tr.n_free, tr.d,
                                                           tr.control))
        if same_mesh:
            x0 = np.array(warm_start.extras["nlp_x"], float)
            T0 = float(np.clip(x0[0], lo, hi))
            x0[0] = T0
        else:
            if warm_start is not None and warm_start.time.size > 1:
                def guess(t):
                    return _interp_solution(warm_start, t)
            else:
                def guess(t):
                    return _hermite_guess(problem, T0, t)
            x0[0] = T0
            xs, _ = guess(starts)
            xc, uc = guess(colloc.ravel())
            xc = xc.reshape(3, *colloc.shape)
            uc = uc.reshape(colloc.shape)
            for k, sl in enumerate(tr.x_index):
                x0[sl] = xs[:, k]
            for k in range(len(tr.xc_index)):
                x0[tr.xc_index[k]] = xc[:, k, :].T.ravel()
                x0[tr.u_index[k]] = uc[k] if tr.nu == tr.d else uc[k].mean()
        lbx = np.full(tr.nw, -np.inf)
        ubx = np.full(tr.nw, np.inf)
        lbx[0], ubx[0] = lo, hi
        lbx[1:4] = ubx[1:4] = problem.initial_state
        x0[1:4] = problem.initial_state
        # path constraints hold on [start, T - end]: rows outside are relaxed
        lbg, ubg = self._constraint_bounds(tr, problem, T0)
        pv = problem.p
        if o.objective_scale is not None:
            scale = float(o.objective_scale)
        else:
            J0 = float(sum(np.array(tr.terms_fn(x0, pv), float).ravel()))
            scale = 1.0 / J0 if np.isfinite(J0) and J0 > 1e-12 else 1.0
        args = dict(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, p=np.r_[pv, scale])
        solver = tr.solver
        if same_mesh and "nlp_lam_g" in warm_start.extras:
            args["lam_x0"] = warm_start.extras["nlp_lam_x"]
            args["lam_g0"] = warm_start.extras["nlp_lam_g"]
            solver = tr.warm_solver()
        setup = _time.perf_counter() - t_setup
        t_solve = _time.perf_counter()
        try:
            res = solver(**args)
            # path constraints that start or end at times moving with T: their rows were
            # chosen at the guess; re-solve until the rows match the solution's T
            for _ in range(3):
                lbg2, ubg2 = self._constraint_bounds(tr, problem, float(res["x"][0]))
                if np.array_equal(np.isinf(lbg2), np.isinf(args["lbg"])) and \
                        np.array_equal(np.isinf(ubg2), np.isinf(args["ubg"])):
                    break
                args.update(x0=res["x"], lbg=lbg2, ubg=ubg2, lam_x0=res["lam_x"],
                            lam_g0=res["lam_g"])
                lbg, ubg = lbg2, ubg2
                res = solver(**args)
        except RuntimeError as e:  # a hard failure inside IPOPT / CasADi
            return self._failed(problem, f"IPOPT raised: {e}", setup,
                                _time.perf_counter() - t_solve)
        solve = _time.perf_counter() - t_solve
        stats = solver.stats()
        ret = str(stats.get("return_status", "unknown"))
        status = IPOPT_STATUS.get(ret, Status.FAILED)
        w = np.array(res["x"], float).ravel()
        T = float(w[0])
        vals = np.array(tr.terms_fn(w, pv), float).ravel()
        terms = dict(zip(tr.running_names + tr.terminal_names, vals, strict=True))
        terms = {k: float(terms[k]) for k in tr.term_names}
        cost = float(sum(terms.values()))
        starts, colloc = tr.times(T)
        states = np.column_stack([w[sl] for sl in tr.x_index])
        Uc = np.vstack([np.broadcast_to(w[sl], (tr.d,)) if tr.nu == 1 else w[sl]
                        for sl in tr.u_index])  # (n_int, d)
        u_mean = Uc @ tr.B[1:]
        Xc = np.stack([w[sl].reshape(tr.d, 3).T for sl in tr.xc_index], axis=1)  # 3,n,d
        g_val = np.array(res["g"], float).ravel()
        viol = float(np.max(np.r_[0.0, lbg - g_val, g_val - ubg]))
        if not (np.isfinite(cost) and np.all(np.isfinite(states))):
            status = Status.FAILED
        msg = f"IPOPT: {ret} after {stats.get('iter_count', '?')} iterations"
        on_bound = min(T - lo, hi - T) < 1e-7 * max(1.0, hi)
        if on_bound and status.success:
            msg += f"; T* lies on its bound [{lo:.6g}, {hi:.6g}] s"
        extras = {
            "iterations": int(stats.get("iter_count", -1)),
            "return_status": ret,
            "constraint_violation": viol,
            "mesh": (tr.n_imp, tr.n_free, tr.d, tr.control),
            "built": built,
            "impact_time_bounds": (lo, hi),
            "on_bound": on_bound,
            "target": problem.target_at(T) if np.isfinite(T) else np.full(2, np.nan),
            "collocation_tau": tr.tau.copy(),
            "collocation_time": colloc.ravel(),
            "collocation_states": Xc.reshape(3, -1),
            "collocation_inputs": Uc.reshape(1, -1),
            "objective_scale": scale,
            "nlp_x": w,
            "nlp_lam_x": np.array(res["lam_x"], float).ravel(),
            "nlp_lam_g": np.array(res["lam_g"], float).ravel(),
        }
        return CycleSolution(
            backend=self.name, status=status, message=msg, impact_time=T, cost=cost,
            cost_terms=terms, time=starts, states=states, inputs=u_mean[None, :],
            setup_time=setup, solve_time=solve, extras=extras, problem_name=problem.name,
            target=extras["target"], on_bound=on_bound, impact_time_range=(lo, hi),
            iterations=extras["iterations"], nodes=colloc.ravel(), problem=problem)

    @staticmethod
    def _constraint_bounds(tr: _Transcription, problem: CycleProblem,
                           T: float) -> tuple[NDArray, NDArray]:
        lbg, ubg = tr.lbg.copy(), tr.ubg.copy()
        starts, _ = tr.times(T)
        h = np.diff(starts)
        for row, k, frac, c in tr.path_rows:
            t = starts[k] + frac * h[k]
            if t < problem.constraint_start(c) - 1e-12 or t > T - c.end + 1e-12:
                lbg[row], ubg[row] = -np.inf, np.inf
        for row, k, c in tr.end_rows:
            te = T - c.end
            if not (starts[k] <= te < starts[k] + h[k]) or te < problem.constraint_start(c):
                lbg[row], ubg[row] = -np.inf, np.inf
        return lbg, ubg

    def _failed(self, problem: CycleProblem, msg: str, setup: float,
                solve: float) -> CycleSolution:
        return CycleSolution.failure(self.name, problem, Status.FAILED, msg, setup, solve)

    def check_tolerances(self, options: Any) -> CheckTolerances:
        """Collocation's residuals: the plant between the nodes is the collocation
        polynomial's (error ~1e-9 relative on the default mesh, 2d-1 order), so the dynamics
        tolerance is 1e-5 of the state's peak; constraints at the nodes to IPOPT's
        feasibility, ~1e-8."""
        return CheckTolerances(dynamics=1e-5, constraints=1e-6, target=1e-9)
