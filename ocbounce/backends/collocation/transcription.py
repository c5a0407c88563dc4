"""The NLP of one statement on one collocation mesh, and its initial guess."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ocbounce.backends.collocation.options import (
    WARM_LINEAR_ALGEBRA,
    CollocationOptions,
    _impact_intervals,
    _ipopt_options,
)
from ocbounce.numerics import nlp
from ocbounce.numerics.nlp import collocation_coefficients, collocation_interval, quadrature_weights
from ocbounce.statement import ball as ballmod
from ocbounce.statement.problem import CycleProblem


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
