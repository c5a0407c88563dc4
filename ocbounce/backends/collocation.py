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

The NLP is built from one function per interval (collocation equations, quadrature and path
constraints at its nodes, :func:`ocbounce.numerics.nlp.collocation_interval`) mapped over the
intervals
of each phase, and IPOPT is given the gradient, Jacobian and Lagrangian Hessian assembled from
that function's own derivatives (:class:`ocbounce.numerics.nlp.StagedNLP`): building costs a few
calls
whatever the mesh. It is built once per statement and mesh and cached on the backend instance;
a new cycle with new numbers (``problem.with_parameters``) re-solves it without rebuilding, and
the zero-order-hold scan that certifies T* keeps its Riccati tables while the plant and the
weights are unchanged.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time as _time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ocbounce._validate import (
    option_bool,
    option_choice,
    option_float,
    option_int,
    option_interval,
    option_mapping,
)
from ocbounce.backends.base import (
    Backend,
    Capabilities,
    NoiseHandling,
    on_bound_note,
    register_backend,
)
from ocbounce.errors import ProblemError
from ocbounce.numerics import nlp
from ocbounce.numerics.grid import check_impact_time_bounds
from ocbounce.numerics.nlp import collocation_coefficients, collocation_interval, quadrature_weights
from ocbounce.results.solution import CheckTolerances, CollocationInterpolant, CycleSolution, Status
from ocbounce.statement import ball as ballmod
from ocbounce.statement.problem import CycleProblem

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


STIFFNESS_STEP = 0.5
"""Largest ``h * rho`` on the impact phase's intervals by default, ``rho`` the spectral radius
of its plant (the damping is multiplied there): on the paper's cycles (rho = 50 /s) it gives
the 3 intervals of ``step``; where the impact phase is stiffer it refines, so the collocation
defect stays ~1e-6 (measured: rho = 94 /s left a 3.3e-5 defect at 3 intervals, 8.7e-7 at 6)."""


def _impact_intervals(problem: CycleProblem, o: CollocationOptions) -> int:
    """Intervals of the impact phase: ``impact_intervals``, else enough for both
    ``duration / step`` and ``h * rho <= STIFFNESS_STEP`` (see :data:`STIFFNESS_STEP`)."""
    if o.impact_intervals:
        return o.impact_intervals
    D = problem.impact_duration
    n = max(1, int(math.ceil(D / o.step - 1e-9)))
    rho = _spectral_radius(problem, "impact")
    if math.isfinite(rho) and rho > 0:
        n = max(n, int(math.ceil(D * rho / STIFFNESS_STEP - 1e-9)))
    if n > MAX_STIFF_INTERVALS:
        raise ProblemError("impact_intervals", None,
                           f"would need {n} intervals for the impact phase: its plant is stiff "
                           f"(spectral radius {rho:.3g} 1/s over {D:g} s; check the damping, "
                           "inertia and time constant)",
                           f"set impact_intervals explicitly (at most {MAX_INTERVALS})")
    return n


MAX_STIFF_INTERVALS = 200
"""Most impact-phase intervals the stiffness rule chooses by itself (beyond, it asks)."""


_PLANT_JACOBIANS: dict[tuple, tuple[ca.Function, Any, Any]] = {}
"""The plant Jacobian's function by (symbols, plant, phase) ids, with the two objects kept alive
so that the ids stay unique (bounded in size)."""


def _plant_jacobian(problem: CycleProblem, phase: str) -> ca.Function:
    """``(x, u, p) -> df/dx`` of the plant in ``phase`` (built once per plant and symbols: a
    new cycle with new numbers reuses it)."""
    s = problem.symbols
    key = (id(s), id(problem.plant), phase)
    hit = _PLANT_JACOBIANS.get(key)
    if hit is not None:
        return hit[0]
    J = ca.Function("plant_jacobian", [s.x, s.u, s.p], [ca.jacobian(problem.dynamics(phase), s.x)])
    if len(_PLANT_JACOBIANS) >= 64:
        _PLANT_JACOBIANS.clear()
    _PLANT_JACOBIANS[key] = (J, s, problem.plant)
    return J


def _spectral_radius(problem: CycleProblem, phase: str) -> float:
    """Largest |eigenvalue| of the plant's Jacobian in ``phase`` at the initial state."""
    J = _plant_jacobian(problem, phase)
    A = np.array(J(problem.initial_state, 0.0, problem.p), dtype=float)
    if not np.all(np.isfinite(A)):
        return float("nan")
    return float(np.max(np.abs(np.linalg.eigvals(A))))


def _ipopt_options(o: CollocationOptions) -> dict[str, Any]:
    """IPOPT's options for the transcription: the backend's, then the user's."""
    ip = {"tol": o.tol, "max_iter": o.max_iter, "print_level": 0, "sb": "yes",
          "mu_strategy": "adaptive", "max_wall_time": float(o.max_time),
          # QAMD: the fastest of MUMPS's orderings on these KKT systems (measured at
          # 70-300 intervals; the solution is the same, the pivots' order differs)
          "mumps_pivot_order": 6}
    ip.update(dict(o.ipopt_options))
    return ip


WARM_LINEAR_ALGEBRA: Mapping[str, Any] = {
    "mu_oracle": "loqo", "mumps_scaling": 0, "mumps_permuting_scaling": 0,
    "min_refinement_steps": 0}
"""IPOPT options of a warm re-solve, which starts next to the optimum (its KKT systems are
those of a converged solve): the barrier parameter from the LOQO rule (no extra
backsolves for the quality function's affine and centring steps), MUMPS without its scaling
and permutation passes, and iterative refinement only where the residual asks for it
(``max_refinement_steps`` unchanged). ``benchmarks/bench_collocation.py --baseline COMMIT``
prints the re-solve times against a tree without them and the agreement of every cycle's T*
and cost: on the paper's cycles within 2e-14 s and 1e-13 relative (a cycle may take one more
IPOPT iteration); with the racket velocity bounded at impact within 3e-11 s and 1e-11 relative
(IPOPT's ``tol`` is 1e-10). A warm re-solve that does not end ``OPTIMAL`` is solved again by
the cold solver (:meth:`CollocationBackend._solve_on_mesh`)."""


class _Transcription:
    """The NLP of one statement on one mesh (built once, solved many times).

    The decision vector is ``w = [T, X_0, (Xc_k, U_k, X_{k+1}) for k in intervals]``: stage
    ``k`` reads ``v_k = [T, X_k, Xc_k, U_k, X_{k+1}]`` (contiguous after ``T``), and the
    equations of every interval of a phase come from one mapped call of its interval function
    (:func:`ocbounce.numerics.nlp.collocation_interval`). The rows of ``g`` are the interval blocks
    in
    order, then the terminal constraints, then Eq 6's ``b(T) <= b*_apex``.
    """

    def __init__(self, problem: CycleProblem, o: CollocationOptions, n_free: int):
        """The mesh (:meth:`_layout`), the stage groups of the intervals and of the impact,
        the row bounds, the terms' function and the IPOPT solver."""
        self._layout(problem, o, n_free)
        groups, quadratures, layouts = self._interval_groups(problem, o, self._v_index)
        impact_group, phi_fn = self._impact_group(problem)
        self.staged = nlp.StagedNLP([*groups, impact_group], self.nw, problem.symbols.p.numel() + 1)
        self._row_bounds(problem, layouts)
        self.terms_fn = self._terms_function(groups, quadratures, phi_fn)
        self._ipopt_user = dict(o.ipopt_options)
        self._ipopt = _ipopt_options(o)
        self.solver = self.staged.solver("colloc", self._ipopt)
        self._warm_solver = None
        self._calls: dict[str, nlp.BufferedCall] = {}
        self._terms_call = nlp.BufferedCall(self.terms_fn)

    def _layout(self, problem: CycleProblem, o: CollocationOptions, n_free: int) -> None:
        """The mesh and where each variable sits in ``w``."""
        d = self.d = o.degree
        self.n_imp = _impact_intervals(problem, o)
        self.n_free = n_free
        self.control = o.control
        tau, _, _, _ = collocation_coefficients(d, o.scheme)
        # quadrature on the collocation points: integrals of their own Lagrange basis (exact for
        # degree 2d-2 (Radau) or 2d-1 (Legendre); for d = 1 this differs from the B of the
        # (d+1)-node basis, which also weighs the interval start)
        self.tau, self.B = tau, np.r_[0.0, quadrature_weights(tau[1:])]
        nu = self.nu = d if o.control == "collocated" else 1
        self.tau_imp = problem.impact_duration  # fixed by the statement's value
        n_int = self.n_imp + n_free
        self.term_names = [t.name for t in problem.cost_terms]
        self.running_names = [t.name for t in problem.terms("running")]
        self.terminal_names = [t.name for t in problem.terms("terminal")]
        self.path = [c for c in problem.constraints if c.kind == "path"]
        nx = self.nx = problem.n_x
        m = nx * d + nu + nx  # one interval's block of w
        self.nw = 1 + nx + m * n_int
        blk = 1 + nx + m * np.arange(n_int)[:, None]
        self.x_idx = np.c_[np.arange(1, 1 + nx)[:, None],
                           (blk.T + nx * d + nu) + np.arange(nx)[:, None]]
        self.xc_idx = blk + np.arange(nx * d)  # (n_int, n_x d), point after point
        self.u_idx = blk + nx * d + np.arange(nu)
        self._v_index = blk - nx + np.arange(m + nx)  # v_k after T

    def _interval_groups(self, problem: CycleProblem, o: CollocationOptions, v_index: NDArray
                         ) -> tuple[list[nlp.StageGroup], list[ca.Function],
                                    list[nlp.IntervalLayout]]:
        """The stage groups of the intervals: the impact phase, the free phase but its last
        interval, and the last interval (which also holds the impact instant if no collocation
        point does); with their quadrature functions and the layout of every interval's rows.
        ``v_index[k]`` locates ``v_k`` after ``T``."""
        d, nu, n_imp, n_free, tau_imp = self.d, self.nu, self.n_imp, self.n_free, self.tau_imp
        nx = self.nx
        m = nx * d + nu + nx
        n_p = problem.symbols.p.numel()
        target = ca.Function("target", [problem.symbols.T, problem.symbols.p], [problem.target])
        kw = dict(degree=d, scheme=o.scheme, control=o.control)
        impact_instant = not abs(self.tau[-1] - 1.0) < 1e-12  # no node at the impact: add one
        F_imp, L_imp = collocation_interval(problem, "impact", **kw, name="interval_impact")
        F_free, L_free = collocation_interval(problem, "free", **kw, with_end=True,
                                              name="interval_free")
        F_last, L_last = collocation_interval(problem, "free", **kw, with_end=True,
                                              with_impact_instant=impact_instant,
                                              name="interval_last")

        def stage(F: ca.Function, impact: bool) -> tuple[ca.Function, ca.Function]:
            # (v, c, [p; scale]) -> (rows, scale * quadrature); c = [t0, h] in the impact
            # phase, [k] in the free phase, whose intervals move with T
            v, c = ca.SX.sym("v", m + 1 + nx), ca.SX.sym("c", 2 if impact else 1)
            pp = ca.SX.sym("p", n_p + 1)
            T, p, scale = v[0], pp[:n_p], pp[n_p]
            if impact:
                t0, h = c[0], c[1]
            else:
                h = (T - tau_imp) / n_free
                t0 = tau_imp + c[0] * h
            a = 1 + nx + nx * d  # U in v
            g, q = F(v[1:1 + nx], v[1 + nx:a], v[a:a + nu], v[m + 1:], t0, h, T, target(T, p), p)
            return (ca.Function(f"stage_{F.name()}", [v, c, pp], [g, scale * ca.sum1(q)]),
                    ca.Function(f"quadrature_{F.name()}", [v, c, pp], [q]))

        v_index = np.c_[np.zeros((v_index.shape[0], 1), int), v_index]
        hA = tau_imp / n_imp
        k_free = np.arange(n_free, dtype=float)[None, :]
        parts = [(F_imp, True, v_index[:n_imp], np.vstack([np.arange(n_imp) * hA,
                                                          np.full(n_imp, hA)]))]
        if n_free > 1:
            parts.append((F_free, False, v_index[n_imp:-1], k_free[:, :-1]))
        parts.append((F_last, False, v_index[-1:], k_free[:, -1:]))
        groups, quadratures = [], []
        for F, impact, idx, consts in parts:
            S, Q = stage(F, impact)
            groups.append(nlp.StageGroup(S, idx, consts))
            quadratures.append(Q)
        layouts = [L_imp] * n_imp + [L_free] * (n_free - 1) + [L_last]
        return groups, quadratures, layouts

    def _impact_group(self, problem: CycleProblem) -> tuple[nlp.StageGroup, ca.Function]:
        """The stage at the impact, ``v = [T, x(T)]``: the terminal terms, the terminal
        constraints and Eq 6's ``b(T) <= b*_apex`` (with the terminal terms' function)."""
        s = problem.symbols
        n_p, nw, nx = s.p.numel(), self.nw, self.nx
        vT, cT, pT = ca.SX.sym("v", 1 + nx), ca.SX.sym("c", 0), ca.SX.sym("p", n_p + 1)
        T, x_T, p = vT[0], vT[1:], pT[:n_p]
        tgt = ca.Function("target", [s.T, s.p], [problem.target])(T, p)
        args = [s.x, s.u, s.t, s.T, s.target, s.p]
        phi = [ca.Function(f"phi_{t.name}", args, [t.weighted(s)])(x_T, 0, T, T, tgt, p)
               for t in problem.terms("terminal")]
        g_T = [ca.Function(f"c_{c.name}", args, [ca.SX(c.expr)])(x_T, 0, T, T, tgt, p)
               for c in problem.constraints if c.kind == "terminal"]
        b_T, _ = ballmod.flight(T, p[s.names.index("ball_position")],
                                p[s.names.index("ball_velocity")], p[s.names.index("gravity")])
        g_T.append(p[s.names.index("target_apex")] - b_T)
        S_T = ca.Function("stage_impact", [vT, cT, pT],
                          [ca.vertcat(*g_T), pT[n_p] * sum(phi, ca.SX(0))])
        phi_fn = ca.Function("phi", [vT, pT], [ca.vertcat(*phi, ca.SX(0, 1))])
        return nlp.StageGroup(S_T, np.r_[0, nw - nx:nw][None, :], np.zeros((0, 1))), phi_fn

    def _row_bounds(self, problem: CycleProblem, layouts: list[nlp.IntervalLayout]) -> None:
        """``lbg``/``ubg`` (the equations 0, each constraint its bounds) and the row tables."""
        offs = np.r_[0, np.cumsum([lay.n_rows for lay in layouts])]
        self._row_tables(layouts, offs)
        terminal = [c for c in problem.constraints if c.kind == "terminal"]
        n_rows = int(offs[-1])
        self.lbg = np.r_[np.zeros(n_rows), [c.lower for c in terminal], 0.0]
        self.ubg = np.r_[np.zeros(n_rows), [c.upper for c in terminal], np.inf]
        lower = np.array([c.lower for c in self.path] + [0.0])
        upper = np.array([c.upper for c in self.path] + [0.0])
        for table, idx in ((self.path_row_table, 3), (self.end_row_table, 2)):
            self.lbg[table[0]] = lower[table[idx]]
            self.ubg[table[0]] = upper[table[idx]]

    def _terms_function(self, groups: list[nlp.StageGroup], quadratures: list[ca.Function],
                        phi_fn: ca.Function) -> ca.Function:
        """``(w, p) -> [each running term's integral, each terminal term]`` (unscaled)."""
        w, pp, nw = self.staged.w, self.staged.p, self.nw
        Q = ca.horzcat(*[
            (Qf if gr.n == 1 else Qf.map(gr.n))(
                ca.reshape(w[gr.var_index.ravel().tolist()], gr.var_index.shape[1], gr.n),
                ca.DM(gr.constants.reshape(-1, gr.n)), pp)
            for Qf, gr in zip(quadratures, groups, strict=True)])
        run = ca.sum2(Q) if self.running_names else ca.MX(0, 1)
        terms = ca.Function("terms_scaled", [w, pp], [ca.vertcat(
            run, phi_fn(w[[0, *range(nw - self.nx, nw)]], pp))])
        p_phys = ca.MX.sym("p", pp.numel() - 1)
        return ca.Function("terms", [w, p_phys], [terms(w, ca.vertcat(p_phys, 1.0))])

    def _row_tables(self, layouts: list[nlp.IntervalLayout], offs: NDArray) -> None:
        """Global rows of the path-constraint rows (row, interval, fraction, constraint) and of
        the rows at ``T - end`` (row, interval, constraint), so that rows outside a window can
        be relaxed at solve time."""
        pr, pk, pf, pi, er, ek, ei = ([] for _ in range(7))
        for k, lay in enumerate(layouts):
            if lay.path_rows.size:
                pr.append(offs[k] + lay.path_rows)
                pk.append(np.full(lay.path_rows.size, k))
                pf.append(lay.path_fracs)
                pi.append(lay.path_index)
            if lay.end_rows.size:
                er.append(offs[k] + lay.end_rows)
                ek.append(np.full(lay.end_rows.size, k))
                ei.append(lay.end_index)

        def cat(v: list[NDArray], dtype: type) -> NDArray:
            return np.concatenate(v).astype(dtype) if v else np.zeros(0, dtype)

        self.path_row_table = (cat(pr, int), cat(pk, int), cat(pf, float), cat(pi, int))
        self.end_row_table = (cat(er, int), cat(ek, int), cat(ei, int))

    def warm_solver(self) -> ca.Function:
        """The same NLP with IPOPT's primal-dual warm start (built on first use), and the
        cheaper linear algebra of :data:`WARM_LINEAR_ALGEBRA` (the user's IPOPT options
        override both)."""
        if self._warm_solver is None:
            self._warm_solver = self.staged.solver("colloc_warm", self.warm_options())
        return self._warm_solver

    def warm_options(self) -> dict[str, Any]:
        """IPOPT's options of :meth:`warm_solver`: the cold solver's, the warm start and
        :data:`WARM_LINEAR_ALGEBRA`, then the user's."""
        return {**self._ipopt, "warm_start_init_point": "yes", "mu_init": 1e-6,
                "warm_start_bound_push": 1e-9, "warm_start_mult_bound_push": 1e-9,
                **WARM_LINEAR_ALGEBRA, **self._ipopt_user}

    def run(self, solver: ca.Function, args: Mapping[str, Any]
            ) -> tuple[dict[str, NDArray], dict[str, Any]]:
        """``solver`` (:attr:`solver` or :meth:`warm_solver`) on ``args`` (its inputs by name;
        a missing one takes its default) through its buffer
        (:class:`ocbounce.numerics.nlp.BufferedCall`):
        the outputs by name, as flat arrays, and the solve's statistics."""
        call = self._calls.get(solver.name())
        if call is None or call.fn is not solver:
            call = self._calls[solver.name()] = nlp.BufferedCall(solver)
        ins = [args[n] if n in args else np.full(solver.numel_in(i), solver.default_in(i))
               for i, n in enumerate(solver.name_in())]
        outs, stats = call(*ins)
        return dict(zip(solver.name_out(), outs, strict=True)), stats

    def terms(self, w: NDArray, pv: NDArray) -> NDArray:
        """Each running term's integral and each terminal term at ``w`` (unscaled; the order of
        :attr:`terms_fn`)."""
        return self._terms_call(w, pv)[0][0]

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
    state to the target; the other states and the input from the plant's
    :attr:`~ocbounce.statement.problem.Plant.guess` (Eqs 8-9 for the racket), else held at their
    initial
    values with a zero input."""
    plant = problem.plant
    x_init = problem.initial_state
    r0, v0 = x_init[plant.position_index], x_init[plant.velocity_index]
    r1, v1 = problem.target_at(T)[:2] if problem.target_is_eq6 else (r0, v0)
    s = np.clip(t / T, 0.0, 1.0)
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, \
        s**3 - s**2
    r = h00 * r0 + h10 * T * v0 + h01 * r1 + h11 * T * v1
    d00, d10, d01, d11 = 6 * s**2 - 6 * s, 3 * s**2 - 4 * s + 1, -6 * s**2 + 6 * s, \
        3 * s**2 - 2 * s
    rd = (d00 * r0 + d10 * T * v0 + d01 * r1 + d11 * T * v1) / T
    a00, a10, a01, a11 = 12 * s - 6, 6 * s - 4, -12 * s + 6, 6 * s - 2
    rdd = (a00 * r0 + a10 * T * v0 + a01 * r1 + a11 * T * v1) / T**2
    j00, j10, j01, j11 = 12.0, 6.0, -12.0, 6.0
    rddd = (j00 * r0 + j10 * T * v0 + j01 * r1 + j11 * T * v1) / T**3 * np.ones_like(s)
    if plant.guess is not None:
        X, u = plant.guess(problem.parameters, (r, rd, rdd, rddd, np.zeros_like(s)))
        return np.asarray(X, float), np.asarray(u, float)
    X = np.repeat(x_init[:, None], s.size, axis=1)
    X[plant.position_index], X[plant.velocity_index] = r, rd
    return X, np.zeros_like(s)


@dataclass
class _ScanTables:
    """The Riccati tables of one grid, for every horizon up to ``n`` free steps: the free-phase
    sweep, and the cost-to-go at the cycle start with the impact-phase gains and the rounding
    magnitudes of :func:`ocbounce.numerics.riccati.horizon_costs` (so a re-scan with a new ball
    state
    only evaluates the quadratic forms)."""

    grid: Any
    S_free: NDArray
    L_free: NDArray
    S0: NDArray  # (n + 1, 6, 6): S0[j] for j free steps, filled on demand
    L_imp: NDArray  # (n_impact, n + 1, 6)
    big: NDArray  # (n + 1, 6, 6)
    done: NDArray  # (n + 1,) which j are filled

    @property
    def n(self) -> int:
        return self.S_free.shape[0] - 1

    def fill(self, j: NDArray) -> None:
        """The impact phase for the horizons of ``j`` free steps not computed yet."""
        from ocbounce.numerics.riccati import impact_phase

        todo = j[~self.done[j]]
        if todo.size:
            # a large batch on one BLAS thread; a few new horizons not worth the switch
            with _one_blas_thread() if todo.size > 64 else contextlib.nullcontext():
                S0, L = impact_phase(self.S_free[todo], self.grid.impact, self.grid.n_impact)
            self.S0[todo], self.L_imp[:, todo] = S0, L
            self.big[todo] = np.maximum(self.big[todo], np.abs(S0))
            self.done[todo] = True


def _one_blas_thread() -> Any:
    """A context in which BLAS runs on one thread (``threadpoolctl``; a no-op without it)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl is optional here
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


_SCANS: dict[tuple, _ScanTables] = {}
"""Scan tables by grid (step, impact steps and the exact LQ matrices), bounded in size."""


def _scan_tables(problem: CycleProblem, model: Any, dt: float, n_needed: int) -> _ScanTables:
    """The tables of ``problem``'s grid (``model`` its linear-quadratic data) reaching
    ``n_needed`` free steps (cached: a cycle whose plant and weights are unchanged, e.g. a new
    ball state, reuses them)."""
    from ocbounce.numerics.discretize import cycle_grid, impact_steps
    from ocbounce.numerics.riccati import backward_sweep

    n_imp = impact_steps(problem, dt)
    mats = [model.A["impact"], model.B["impact"], model.A["free"], model.B["free"],
            *model.running.values(), *model.terminal.values()]
    key = (dt, n_imp, problem.noise.signal_noise_scaling, tuple(model.running),
           tuple(model.terminal), tuple(np.asarray(M, float).tobytes() for M in mats))
    hit = _SCANS.get(key)
    if hit is not None and hit.n >= n_needed:
        return hit
    # a margin, so that the next cycles (a slightly different ball) fit the same tables
    n = max(n_needed + n_needed // 10, hit.n * 2 if hit is not None else 0)
    with _one_blas_thread():  # 6x6 matrices: threads only add latency (100x for expm)
        grid = cycle_grid(problem, dt, cost="exact", include_noise=False)
        S_free, L_free = backward_sweep(grid.free, grid.model.terminal_total, n)
    if len(_SCANS) >= 16:
        _SCANS.clear()
    tables = _SCANS[key] = _ScanTables(
        grid, S_free, L_free, np.full_like(S_free, np.nan),
        np.full((grid.n_impact, n + 1, S_free.shape[1]), np.nan),
        np.maximum.accumulate(np.abs(S_free), axis=0), np.zeros(n + 1, bool))
    return tables


def _zoh_scan(problem: CycleProblem, lo: float, hi: float
              ) -> tuple[float, float, float] | None:
    """The best impact time of ``[lo, hi]`` on a ~2-ms grid, its cost, and the vertex of the
    parabola through the costs of that horizon and its neighbours (a sub-grid estimate of the
    ZOH optimum's T, the start of a re-solve), for a linear-quadratic statement without
    constraints (else ``None``): the exact (Van Loan) cost of the optimal zero-order-hold input
    of every grid horizon, from one Riccati sweep. A ZOH input is an admissible continuous
    input, so each grid cost bounds the continuous optimum at that impact time from above.

    The minimum is decided as :func:`ocbounce.numerics.riccati.horizon_costs` decides it: on the
    quadratic forms where their rounding bounds single one horizon out, else on the forward
    (cancellation-free) costs of the candidates."""
    from ocbounce.errors import UnsupportedProblem
    from ocbounce.numerics.discretize import augmented_initial_state, linear_quadratic
    from ocbounce.numerics.grid import MAX_HORIZON_STEPS, grid_horizons
    from ocbounce.numerics.riccati import FORM_ERROR_FACTOR, RiccatiBreakdown, expected_costs

    if problem.constraints:
        return None
    try:
        model = linear_quadratic(problem)
    except UnsupportedProblem:
        return None
    D = problem.impact_duration
    dt = D / max(1, math.ceil(D / 0.002 - 1e-9)) if D > 0 else 0.002
    while hi / dt > MAX_HORIZON_STEPS / 4:
        dt *= 2  # a coarser grid bounds the optimum all the same
    try:
        n_imp = int(round(D / dt))
        Ns = grid_horizons(problem, dt, n_imp, lo, hi)
        tb = _scan_tables(problem, model, dt, int(Ns[-1]) - n_imp + 1)
        grid = tb.grid
        j = Ns - grid.n_impact
        tb.fill(j)
        Z0 = augmented_initial_state(problem, Ns * dt)
        form = np.einsum("ni,nij,nj->n", Z0, tb.S0[j], Z0)
        err = FORM_ERROR_FACTOR * np.finfo(float).eps * np.einsum(
            "ni,nij,nj->n", np.abs(Z0), tb.big[j], np.abs(Z0))
        if not (np.all(np.isfinite(form)) and np.all(np.isfinite(err))):
            return None
        cand = np.flatnonzero(form - err <= np.min(form + err))
        landscape = form.copy()
        if cand.size == 1:
            best = int(cand[0])
        else:
            cost = expected_costs(grid.impact, grid.free, grid.n_impact, tb.L_imp[:, j[cand]],
                                  tb.L_free, Ns[cand], Z0[cand], grid.model.terminal_total)
            if not np.all(np.isfinite(cost)):
                return None
            landscape[cand] = cost
            best = int(cand[np.argmin(cost)])
    except (ProblemError, RiccatiBreakdown):
        return None
    T_best = float(Ns[best] * dt)
    return T_best, float(landscape[best]), _vertex(landscape, best, T_best, dt)


def _vertex(J: NDArray, k: int, T_k: float, dt: float) -> float:
    """The vertex of the parabola through ``J[k-1], J[k], J[k+1]`` (grid step ``dt``, ``J[k]``
    at ``T_k``), within one step of ``T_k``; ``T_k`` at the ends or without curvature."""
    if not 0 < k < J.size - 1:
        return T_k
    a, b, c = J[k - 1], J[k], J[k + 1]
    curv = a - 2 * b + c
    if not curv > 0:
        return T_k
    return T_k + dt * float(np.clip(0.5 * (a - c) / curv, -1.0, 1.0))


def _predicted_impact_time(warm_start: CycleSolution, scan: tuple[float, float, float]
                           ) -> float:
    """The start of a re-solve: this cycle's sub-grid ZOH optimum shifted by the previous
    cycle's offset between its T* and its own ZOH estimate (collocation and ZOH differ by
    microseconds; a start within ~0.1 ms saves IPOPT one to three iterations)."""
    prev = warm_start.extras.get("zoh_fit")
    offset = 0.0
    if prev is not None and np.isfinite(prev) and np.isfinite(warm_start.impact_time):
        offset = float(warm_start.impact_time) - float(prev)
        if abs(offset) > 0.004:  # not the same kind of estimate: do not trust it
            offset = 0.0
    return scan[2] + offset


@register_backend
class CollocationBackend(Backend):
    """CasADi direct collocation, two phases, free impact time, IPOPT."""

    name = "collocation"
    requires = ("casadi",)
    Options = CollocationOptions
    description = "direct collocation with a free impact time (CasADi + IPOPT), any smooth cost"
    capabilities = Capabilities(
        noise=NoiseHandling.IGNORABLE, ignore_noise_option="ignore_noise",
        constraints=frozenset({"path", "terminal"}), nonlinear_constraints=True,
        nonquadratic_costs=True, impact_time_bounds="impact_time_bounds",
        interpolant="lagrange")

    def __init__(self) -> None:
        self._cache: dict[tuple, dict[int, tuple[_Transcription, tuple]]] = {}

    def _bounds(self, problem: CycleProblem, o: CollocationOptions) -> tuple[float, float]:
        if o.impact_time_bounds is None:
            return problem.admissible_impact_times()
        lo, hi = check_impact_time_bounds(problem, o.impact_time_bounds)
        return max(lo, problem.impact_duration + 1e-6), hi

    def _transcription(self, problem: CycleProblem, o: CollocationOptions,
                       T_guess: float) -> tuple[_Transcription, bool]:
        """The cached NLP for this statement, reusing a mesh whose free-phase step stays within
        [0.8, 1.25] x ``step`` at ``T_guess`` (so consecutive cycles do not rebuild)."""
        key = (nlp.statement_key(problem), nlp.constraints_key(problem),
               problem.impact_duration, _impact_intervals(problem, o), o.degree, o.scheme,
               o.control, o.tol, o.max_iter, o.max_time,
               tuple(sorted(dict(o.ipopt_options).items())))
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
            if scan is not None:
                T_mesh = _predicted_impact_time(warm_start, scan)
        elif scan is not None:
            T_mesh = scan[0]
        else:  # the time the ball falls back to the racket's starting height
            T_mesh = ballmod.time_at_height(problem["ball_position"], problem["ball_velocity"],
                                            problem["gravity"],
                                            problem.initial_state[problem.plant.position_index],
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
            T_b, J_b = scan[0], scan[1]
            sol = dataclasses.replace(sol, extras={**sol.extras, "zoh_fit": scan[2]})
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
        """One IPOPT solve on the mesh built for ``T_mesh`` from the guess at ``T0``."""
        tr, built = self._transcription(problem, o, T_mesh)
        same_mesh = (warm_start is not None and warm_start.backend == self.name
                     and warm_start.extras.get("mesh") == (tr.n_imp, tr.n_free, tr.d,
                                                           tr.control))
        if same_mesh:  # the previous cycle's primal point, from the impact time asked for
            T0 = float(np.clip(T0, lo, hi))
        x0 = self._initial_point(tr, problem, warm_start if same_mesh else None, warm_start,
                                 T0)
        lbx = np.full(tr.nw, -np.inf)
        ubx = np.full(tr.nw, np.inf)
        lbx[0], ubx[0] = lo, hi
        lbx[1:1 + tr.nx] = ubx[1:1 + tr.nx] = problem.initial_state
        x0[1:1 + tr.nx] = problem.initial_state
        # path constraints hold on [start, T - end]: rows outside are relaxed
        lbg, ubg = self._constraint_bounds(tr, problem, T0)
        pv = problem.p
        scale = self._objective_scale(tr, o, warm_start if same_mesh else None, x0, pv)
        args = dict(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, p=np.r_[pv, scale])
        warm = same_mesh and "nlp_lam_g" in warm_start.extras
        cold_args = dict(args)
        if warm:
            args["lam_x0"] = warm_start.extras["nlp_lam_x"]
            args["lam_g0"] = warm_start.extras["nlp_lam_g"]
        setup = _time.perf_counter() - t_setup
        t_solve = _time.perf_counter()
        sol = self._ipopt_solution(tr, problem, tr.warm_solver() if warm else tr.solver, args,
                                   pv, scale, built, lo, hi, setup, t_solve)
        if warm and sol.status not in (Status.OPTIMAL, Status.TIME_LIMIT):
            # the warm start's multipliers or its lighter linear algebra did not carry this
            # cycle: the cold solver from the same primal point decides
            first = sol
            sol = self._ipopt_solution(tr, problem, tr.solver, cold_args, pv, scale, built, lo,
                                       hi, setup, _time.perf_counter())
            n_first = int(first.extras.get("iterations", 0))
            sol = dataclasses.replace(
                sol, solve_time=first.solve_time + sol.solve_time,
                iterations=(sol.iterations or 0) + n_first,
                extras={**sol.extras, "iterations": sol.extras.get("iterations", 0) + n_first},
                message=f"{sol.message} (re-solved without the warm start, which ended "
                        f"{first.status.name}: {first.message})")
        return sol

    def _ipopt_solution(self, tr: _Transcription, problem: CycleProblem, solver: ca.Function,
                        args: dict[str, Any], pv: NDArray, scale: float, built: bool,
                        lo: float, hi: float, setup: float, t_solve: float) -> CycleSolution:
        """IPOPT (``solver``) on ``args`` and the :class:`CycleSolution` of its result."""
        try:
            res, stats, lbg, ubg = self._run_ipopt(tr, problem, solver, args)
        except RuntimeError as e:  # a hard failure inside IPOPT / CasADi
            return self._failed(problem, f"IPOPT raised: {e}", setup,
                                _time.perf_counter() - t_solve)
        solve = _time.perf_counter() - t_solve
        return self._solution(tr, problem, stats, res, lbg, ubg, pv, scale, built, lo, hi,
                              setup, solve)

    @staticmethod
    def _initial_point(tr: _Transcription, problem: CycleProblem,
                       same_mesh: CycleSolution | None, warm_start: CycleSolution | None,
                       T0: float) -> NDArray:
        """The NLP's initial point: the previous cycle's primal point on the same mesh, else
        the previous solution interpolated, else the Hermite guess (:func:`_hermite_guess`)."""
        if same_mesh is not None:  # the previous cycle's primal point, from T0
            x0 = np.array(same_mesh.extras["nlp_x"], float)
            x0[0] = T0
            return x0
        x0 = np.zeros(tr.nw)
        starts, colloc = tr.times(T0)
        if warm_start is not None and warm_start.time.size > 1:
            def guess(t):
                return warm_start.sample(t)
        else:
            def guess(t):
                return _hermite_guess(problem, T0, t)
        x0[0] = T0
        xs, _ = guess(starts)
        xc, uc = guess(colloc.ravel())
        xc = xc.reshape(tr.nx, *colloc.shape)
        uc = uc.reshape(colloc.shape)
        x0[tr.x_idx] = xs
        x0[tr.xc_idx] = xc.transpose(1, 2, 0).reshape(tr.xc_idx.shape)
        x0[tr.u_idx] = uc if tr.nu == tr.d else uc.mean(axis=1, keepdims=True)
        return x0

    @staticmethod
    def _objective_scale(tr: _Transcription, o: CollocationOptions,
                         same_mesh: CycleSolution | None, x0: NDArray, pv: NDArray) -> float:
        """The objective's scale: the option, the previous cycle's on the same mesh (its
        multipliers, the dual warm start, are in it), else one over the cost at ``x0``."""
        if o.objective_scale is not None:
            return float(o.objective_scale)
        if same_mesh is not None and np.isfinite(same_mesh.extras.get("objective_scale",
                                                                      np.nan)):
            return float(same_mesh.extras["objective_scale"])
        J0 = float(sum(tr.terms(x0, pv)))
        return 1.0 / J0 if np.isfinite(J0) and J0 > 1e-12 else 1.0

    def _run_ipopt(self, tr: _Transcription, problem: CycleProblem, solver: ca.Function,
                   args: dict[str, Any]
                   ) -> tuple[dict[str, NDArray], dict[str, Any], NDArray, NDArray]:
        """IPOPT, re-solved (at most 3 times) until the rows of the path constraints whose
        window moves with ``T`` match the solution's ``T``; ``(result, statistics, lbg,
        ubg)``."""
        res, stats = tr.run(solver, args)
        lbg, ubg = args["lbg"], args["ubg"]
        for _ in range(3):
            lbg2, ubg2 = self._constraint_bounds(tr, problem, float(res["x"][0]))
            if np.array_equal(np.isinf(lbg2), np.isinf(args["lbg"])) and \
                    np.array_equal(np.isinf(ubg2), np.isinf(args["ubg"])):
                break
            args.update(x0=res["x"], lbg=lbg2, ubg=ubg2, lam_x0=res["lam_x"],
                        lam_g0=res["lam_g"])
            lbg, ubg = lbg2, ubg2
            res, stats = tr.run(solver, args)
        return res, stats, lbg, ubg

    def _solution(self, tr: _Transcription, problem: CycleProblem, stats: Mapping[str, Any],
                  res: Mapping[str, NDArray], lbg: NDArray, ubg: NDArray, pv: NDArray,
                  scale: float, built: bool, lo: float, hi: float, setup: float,
                  solve: float) -> CycleSolution:
        """The :class:`CycleSolution` of an IPOPT result (``stats`` its statistics): status,
        cost by term, states at the interval bounds, the collocation polynomials and the
        warm-start data."""
        ret = str(stats.get("return_status", "unknown"))
        status = IPOPT_STATUS.get(ret, Status.FAILED)
        w = res["x"]
        T = float(w[0])
        vals = tr.terms(w, pv)
        terms = dict(zip(tr.running_names + tr.terminal_names, vals, strict=True))
        terms = {k: float(terms[k]) for k in tr.term_names}
        cost = float(sum(terms.values()))
        starts, colloc = tr.times(T)
        states = w[tr.x_idx]
        Uc = np.broadcast_to(w[tr.u_idx], (tr.u_idx.shape[0], tr.d))  # (n_int, d)
        u_mean = Uc @ tr.B[1:]
        Xc = w[tr.xc_idx].reshape(-1, tr.d, tr.nx).transpose(2, 0, 1)  # (n_x, n_int, d)
        g_val = res["g"]
        viol = float(np.max(np.r_[0.0, lbg - g_val, g_val - ubg]))
        if not (np.isfinite(cost) and np.all(np.isfinite(states))):
            status = Status.FAILED
        msg = f"IPOPT: {ret} after {stats.get('iter_count', '?')} iterations"
        on_bound = min(T - lo, hi - T) < 1e-7 * max(1.0, hi)
        if on_bound and status.success:
            msg += on_bound_note(lo, hi)
        tgt = problem.target_at(T) if np.isfinite(T) else None
        extras = {
            "iterations": int(stats.get("iter_count", -1)),
            "return_status": ret,
            "constraint_violation": viol,
            "mesh": (tr.n_imp, tr.n_free, tr.d, tr.control),
            "built": built,
            "impact_time_bounds": (lo, hi),
            "on_bound": on_bound,
            "target": tgt if tgt is not None else np.full(problem.n_target, np.nan),
            "collocation_tau": tr.tau.copy(),
            "collocation_time": colloc.ravel(),
            "collocation_states": Xc.reshape(tr.nx, -1),
            "collocation_inputs": Uc.reshape(1, -1),
            "objective_scale": scale,
            "nlp_x": w,
            "nlp_lam_x": res["lam_x"],
            "nlp_lam_g": res["lam_g"],
        }
        return CycleSolution(
            backend=self.name, status=status, message=msg, impact_time=T, cost=cost,
            cost_terms=terms, time=starts, states=states, inputs=u_mean[None, :],
            setup_time=setup, solve_time=solve, extras=extras, problem_name=problem.name,
            target=tgt.copy() if tgt is not None else np.full(2, np.nan),
            on_bound=on_bound, impact_time_range=(lo, hi), iterations=extras["iterations"],
            nodes=colloc.ravel(),
            interpolant=CollocationInterpolant(tau=tr.tau.copy(), points=Xc,
                                               input_points=np.array(Uc)), problem=problem)

    @staticmethod
    def _constraint_bounds(tr: _Transcription, problem: CycleProblem,
                           T: float) -> tuple[NDArray, NDArray]:
        lbg, ubg = tr.lbg.copy(), tr.ubg.copy()
        if not tr.path:
            return lbg, ubg
        starts, _ = tr.times(T)
        h = np.diff(starts)
        c_start = np.array([problem.constraint_start(c) for c in tr.path])
        c_end = np.array([c.end for c in tr.path])
        rows, k, frac, ci = tr.path_row_table
        t = starts[k] + frac * h[k]
        out = (t < c_start[ci] - 1e-12) | (t > T - c_end[ci] + 1e-12)
        lbg[rows[out]], ubg[rows[out]] = -np.inf, np.inf
        rows, k, ci = tr.end_row_table
        te = T - c_end[ci]
        out = ~((starts[k] <= te) & (te < starts[k] + h[k])) | (te < c_start[ci])
        lbg[rows[out]], ubg[rows[out]] = -np.inf, np.inf
        return lbg, ubg

    def _failed(self, problem: CycleProblem, msg: str, setup: float,
                solve: float) -> CycleSolution:
        return self.failure(problem, Status.FAILED, msg, setup, solve)

    def check_tolerances(self, options: Any) -> CheckTolerances:
        """Collocation's residuals: the plant between the nodes is the collocation
        polynomial's (error ~1e-9 relative on the default mesh, 2d-1 order), so the dynamics
        tolerance is 1e-5 of the state's peak; constraints at the nodes to IPOPT's
        feasibility, ~1e-8."""
        return CheckTolerances(dynamics=1e-5, constraints=1e-6, target=1e-9)
