"""Lower bounds of the QPs of many horizons: the unconstrained optimum and the Lagrangian dual
bound."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from ocbounce.numerics.discretize import (
    CycleGrid,
    augmented_initial_state,
    augmented_layout,
    psd_factor,
)
from ocbounce.numerics.qp.constraints import (
    affine_rows,
)
from ocbounce.numerics.riccati import backward_sweep, horizon_costs
from ocbounce.statement.problem import CycleProblem

BOUND_RTOL = 1e-9
"""A horizon is ruled out when its lower bound is at least ``best * (1 - BOUND_RTOL)``: the
slack covers the rounding of the bounds (relative ~1e-15) and of the QP costs compared."""


@dataclass(frozen=True)
class Sweep:
    """The unconstrained free-phase Riccati sweep shared by every horizon of a search."""

    S_free: NDArray
    L_free: NDArray


def unconstrained_costs(problem: CycleProblem, grid: CycleGrid, Ns: NDArray
                        ) -> tuple[NDArray, Sweep]:
    """The optimal cost of every horizon without the constraints (one Riccati sweep, on the
    stable cost of :func:`ocbounce.numerics.riccati.horizon_costs`): a lower bound of each QP."""
    S_free, L_free = backward_sweep(grid.free, grid.model.terminal_total,
                                    int(Ns[-1]) - grid.n_impact + 1)
    hc = horizon_costs(grid.impact, grid.free, grid.n_impact, S_free, L_free, Ns,
                       augmented_initial_state(problem, Ns * grid.dt),
                       grid.model.terminal_total, evaluate_all=False)
    # where the forms were not trusted, only candidates were evaluated; the others' forms are
    # upper-bounded by their own error, so use form - error as a safe lower bound there
    return np.where(hc.evaluated, hc.cost, hc.form - hc.form_error), Sweep(S_free, L_free)


class HorizonRows(Protocol):
    """What :meth:`LagrangianBounds.bounds` reads of a solved horizon: its length, and the
    row range (in the multiplier vector) and grid nodes of each constraint's rows."""

    n_steps: int
    rows: Mapping[str, tuple[int, int]]
    nodes: Mapping[str, NDArray]


class LagrangianBounds:
    r"""Lower bounds of the constrained QPs of many horizons from one set of multipliers.

    For multipliers ``y`` of a horizon's constraint rows (OSQP's sign convention: ``y > 0`` on
    an upper bound, ``y < 0`` on a lower bound), the Lagrangian dual function

    .. math::
        g_N(y) = \min_{v:\ \text{dynamics, } x_0} f_N(v) + \sum_i y_i^+ (a_i^\top v - u_i)
                 + y_i^- (l_i - a_i^\top v) \;\le\; QP(N)

    is a lower bound of the constrained optimum of horizon ``N`` (weak duality), with equality
    at the multipliers of ``N``'s own solution (strong duality). The minimization is an LQ
    problem whose stage costs gain linear terms: in the augmented state (the constant 1 carries
    them) only the column of the 1 changes, so the quadratic part of the cost-to-go is the
    unconstrained sweep's and its affine part obeys a linear backward recursion, batched over
    the horizons. :math:`g_N` is then the Lagrangian of the minimizing trajectory, summed
    forward (non-negative stage costs through their factors, plus the linear terms), so it is
    not a difference of large quadratic forms.

    Parameters
    ----------
    problem, grid
        The statement and its (deterministic) grid.
    sweep
        The free-phase sweep of :func:`unconstrained_costs`.
    constraint_functions
        The statement's compiled constraint coefficients.
    """

    def __init__(self, problem: CycleProblem, grid: CycleGrid, sweep: Sweep,
                 constraint_functions: list):
        self.problem, self.grid, self.cfuns = problem, grid, constraint_functions
        self.n_imp = grid.n_impact
        lay = self.layout = augmented_layout(problem)
        one, nz = lay.one, lay.n_z  # the constant 1 in z; u in [z; u]
        fr = grid.free
        self.S_free = sweep.S_free
        # (J, n_z - 1): gain on (x, target) with j + 1 steps remaining
        self.L1 = sweep.L_free[:, 0, :one]
        self.A11, self.a, self.B5 = fr.A[:one, :one], fr.A[:one, one], fr.B[:one, 0]
        S11 = sweep.S_free[:-1, :one, :one]  # S_{t+1} with j steps remaining after step t
        self.Sa = S11 @ self.a  # (J, n_z - 1)
        self.aSa = self.Sa @ self.a  # (J,)
        self.H = fr.W[nz, nz] + np.einsum("i,jik,k->j", self.B5, S11, self.B5)
        self.M = self.A11[None] - self.B5[None, :, None] * self.L1[:, None, :]
        self.F_imp = psd_factor(grid.impact.W)
        self.F_free = psd_factor(fr.W)
        self.F_term = psd_factor(grid.model.terminal_total)

    def map_multipliers(self, qp: HorizonRows, y: NDArray, Ns: NDArray
                        ) -> list[tuple[NDArray, NDArray, NDArray, NDArray, NDArray]]:
        """The events ``(batch, k, y, coefficients, constants)`` of the multipliers of ``qp``
        carried to the horizons ``Ns``, one list per alignment of a path constraint's rows:
        at the same grid times; at the same times before the impact; and each row by the
        nearer end of its window (rows nearer the start at the same time, the others at the
        same time before the impact). Any alignment gives a valid bound; when no multiplier
        lies in the middle half of its window, the last one alone is used."""
        out = []
        seen: set[bytes] = set()
        aligns = ("time", "end", "nearer") if self._middle_active(qp, y) else ("nearer",)
        for align in aligns:
            parts = [self._carry(con, fn, qp, y, Ns, align) for con, fn in self.cfuns
                     if con.name in qp.rows]
            parts = [p for p in parts if p is not None]
            if parts:
                ev = tuple(np.concatenate(x) for x in zip(*parts, strict=True))
                key = ev[0].tobytes() + ev[1].tobytes()
                if key not in seen:  # an alignment that coincides with an earlier one
                    seen.add(key)
                    out.append(ev)
        return out

    def _middle_active(self, qp: HorizonRows, y: NDArray) -> bool:
        """Whether a multiplier of a path constraint lies in the middle half of its
        window."""
        middle = False
        for con, _ in self.cfuns:
            if con.kind == "terminal" or con.name not in qp.rows:
                continue
            a, b = qp.rows[con.name]
            yc = np.abs(y[a:b])
            nodes = qp.nodes[con.name]
            if yc.size and yc.max() > 0:
                k_act = nodes[yc > 1e-9 * yc.max()]
                w0, w1 = nodes[0], nodes[-1]
                middle |= bool(np.any((k_act > w0 + (w1 - w0) / 4)
                                      & (k_act < w1 - (w1 - w0) / 4)))
        return middle

    def _carry(self, con: Any, fn: Any, qp: HorizonRows, y: NDArray, Ns: NDArray,
               align: str) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray] | None:
        """The events of one constraint's multipliers carried to the horizons ``Ns`` under
        one alignment; None when none reaches a horizon."""
        dt, p = self.grid.dt, self.problem.p
        a, b = qp.rows[con.name]
        yc = np.asarray(y[a:b], float)
        if not math.isfinite(con.upper):
            yc = np.minimum(yc, 0.0)
        if not math.isfinite(con.lower):
            yc = np.maximum(yc, 0.0)
        big = np.abs(yc).max() if yc.size else 0.0
        sel = np.flatnonzero(np.abs(yc) > 1e-9 * big) if big > 0 else np.zeros(0, int)
        if sel.size == 0:
            return None
        nN = Ns.size
        kk = self._carried_nodes(con, qp, sel, Ns, align)
        bb = np.repeat(np.arange(nN)[:, None], sel.size, 1)
        yy = np.broadcast_to(yc[sel][None, :], (nN, sel.size))
        if con.kind != "terminal":
            start = self.problem.constraint_start(con)
            t = dt * kk
            inside = ((t >= start - 1e-12) & (t <= (Ns * dt)[:, None] - con.end + 1e-12)
                      & (kk >= 0) & (kk <= Ns[:, None]))
        else:
            inside = np.ones_like(kk, dtype=bool)
        bb, kk, yy = bb[inside], kk[inside], yy[inside]
        if bb.size == 0:
            return None
        T = Ns[bb] * dt
        J, e0 = affine_rows(fn, dt * kk, T, self.problem.target_at(T).reshape(
            self.layout.n_target, -1), p)
        # no row at N with an input term
        ok = ~((kk == Ns[bb]) & (J[:, self.layout.n_x] != 0))
        bb, kk, yy, J, e0 = bb[ok], kk[ok], yy[ok], J[ok], e0[ok]
        yp, ym = np.maximum(yy, 0.0), np.maximum(-yy, 0.0)
        up = np.where(yp > 0, con.upper - e0, 0.0)
        lw = np.where(ym > 0, con.lower - e0, 0.0)
        return bb, kk, yy, J, -(yp * up) + ym * lw

    @staticmethod
    def _carried_nodes(con: Any, qp: HorizonRows, sel: NDArray, Ns: NDArray,
                       align: str) -> NDArray:
        """The grid nodes ``(len(Ns), sel.size)`` of the selected rows in each horizon."""
        kM = qp.nodes[con.name][sel]
        if con.kind == "terminal":
            return np.repeat(Ns[:, None], sel.size, 1)
        nodes = qp.nodes[con.name]
        if align == "time":
            late = np.zeros(sel.size, dtype=bool)
        elif align == "end":
            late = np.ones(sel.size, dtype=bool)
        else:
            late = kM - nodes[0] > nodes[-1] - kM
        return kM[None, :] + np.where(late[None, :], (Ns - qp.n_steps)[:, None], 0)

    def bounds(self, qp: HorizonRows, y: NDArray, Ns: NDArray) -> NDArray:
        """``max`` over the alignments of :math:`g_N(y)` for each horizon of ``Ns`` (sorted);
        ``-inf`` where no multiplier reaches a horizon (no information)."""
        Ns = np.asarray(Ns, dtype=int)
        if y is None or not np.all(np.isfinite(y)):
            return np.full(Ns.size, -np.inf)
        maps = self.map_multipliers(qp, y, Ns)
        if not maps:
            return np.full(Ns.size, -np.inf)
        m = len(maps)
        # one batch: entry m * b + j is horizon b under alignment j (still sorted by N)
        ev = [np.concatenate(x) for x in zip(*[(m * bb + j, kk, yy[:, None] * J, cst)
                                               for j, (bb, kk, yy, J, cst) in enumerate(maps)],
                                             strict=True)]
        g = self.dual_values(np.repeat(Ns, m), *ev)
        reached = np.zeros(m * Ns.size, dtype=bool)
        reached[ev[0]] = True
        return np.where(reached, g, -np.inf).reshape(Ns.size, m).max(axis=1)

    def dual_values(self, Ns: NDArray, ev_b: NDArray, ev_k: NDArray, ev_h: NDArray,
                    ev_c: NDArray) -> NDArray:
        r"""The dual function of each horizon ``Ns[b]`` (sorted ascending) with the linear
        terms ``ev_h[e] . [x_k; u_k]`` at ``k = ev_k[e]`` of horizon ``ev_b[e]`` and the
        constants ``ev_c``.

        Both passes run over the free steps by steps remaining ``r`` (``k = N - r - 1``), so
        that every horizon still in its free phase uses the same gains and matrices at the
        same iteration; the impact phase (the first ``n_impact`` steps) is batched with per-
        horizon matrices.
        """
        ev = _Events(Ns, ev_b, ev_k, ev_h, self.n_imp)
        s, sig, l5 = self._affine_backward(Ns, ev)
        L_imp = self._impact_gains(Ns, ev, s, sig)
        cost, lag = self._forward(Ns, ev, L_imp, l5)
        out = cost + lag + np.bincount(ev_b, weights=ev_c, minlength=Ns.size)
        return np.where(np.isfinite(out), out, -np.inf)

    def _affine_backward(self, Ns: NDArray, ev: _Events
                         ) -> tuple[NDArray, NDArray, NDArray]:
        """The backward pass over the free steps: the affine part ``s = S[:one, one]``
        (``(n_z - 1, nb)``) and ``sigma = S[one, one]`` of the cost-to-go at the end of the
        impact phase, and the affine gain on the 1 at each number of steps remaining."""
        nx, one, nz = self.layout.n_x, self.layout.one, self.layout.n_z
        nb = Ns.size
        Wf, fr = self.grid.model.terminal_total, self.grid.free
        ev_b, ev_h, fin = ev.b, ev.h, ev.fin
        s = np.repeat(Wf[:one, one][:, None], nb, axis=1)
        sig = np.full(nb, Wf[one, one])
        np.add.at(s[:nx].T, ev_b[fin], 0.5 * ev_h[fin, :nx])
        l5 = np.zeros((ev.R_max, nb))  # affine gain on the 1 at steps remaining r, horizon b
        q_base, q55, n5_base = fr.W[:one, one], fr.W[one, one], fr.W[one, nz]
        a = self.a
        for r in range(ev.R_max):
            i0 = int(ev.starts[r])
            if i0 >= nb:
                break
            ss = s[:, i0:]
            e = ev.at(r)
            s_add = None
            n5: NDArray | float = n5_base  # the same numbers as a full array of it
            if e.size:
                n5 = np.full(nb - i0, n5_base)
                np.add.at(n5, ev_b[e] - i0, 0.5 * ev_h[e, nx])
                s_add = np.zeros((nb - i0, nx))
                np.add.at(s_add, ev_b[e] - i0, 0.5 * ev_h[e, :nx])
            w = ss + self.Sa[r][:, None]
            lr = self.B5 @ w
            lr += n5
            lr /= self.H[r]
            l5[r, i0:] = lr
            sig[i0:] += q55 + self.aSa[r] + 2.0 * (a @ ss) - self.H[r] * lr ** 2
            s_new = self.M[r].T @ w
            s_new -= self.L1[r][:, None] * n5
            s_new += q_base[:, None]
            if s_add is not None:
                s_new[:nx] += s_add.T
            s[:, i0:] = s_new
        return s, sig, l5

    def _impact_gains(self, Ns: NDArray, ev: _Events, s: NDArray, sig: NDArray) -> NDArray:
        """The gains ``(max(n_impact, 1), nb, n_z)`` of the impact phase: full steps per
        horizon (their quadratic part depends on ``N``)."""
        n_imp = self.n_imp
        nx, one, nz = self.layout.n_x, self.layout.one, self.layout.n_z
        nb = Ns.size
        im = self.grid.impact
        ev_b, ev_k, ev_h, imp_ev = ev.b, ev.k, ev.h, ev.imp
        L_imp = np.zeros((max(n_imp, 1), nb, nz))
        if not n_imp:
            return L_imp
        S = self.S_free[Ns - n_imp].copy()
        S[:, :one, one] = s.T
        S[:, one, :one] = s.T
        S[:, one, one] = sig
        A, B = im.A, im.B
        for k in range(n_imp - 1, -1, -1):
            W = np.broadcast_to(im.W, (nb, nz + 1, nz + 1)).copy()
            e = imp_ev[ev_k[imp_ev] == k]
            for j, col in (*((i, i) for i in range(nx)), (nx, nz)):
                np.add.at(W[:, col, one], ev_b[e], 0.5 * ev_h[e, j])
                np.add.at(W[:, one, col], ev_b[e], 0.5 * ev_h[e, j])
            SA = S @ A
            SB = (S @ B)[:, :, 0]
            H = W[:, nz, nz] + SB @ B[:, 0]
            G = B[:, 0] @ SA + W[:, :nz, nz]
            L = G / H[:, None]
            S = W[:, :nz, :nz] + np.swapaxes(SA, 1, 2) @ A - G[:, :, None] * L[:, None, :]
            S = 0.5 * (S + np.swapaxes(S, 1, 2))
            L_imp[k] = L
        return L_imp

    def _forward(self, Ns: NDArray, ev: _Events, L_imp: NDArray, l5: NDArray
                 ) -> tuple[NDArray, NDArray]:
        """The forward pass: the minimizing trajectory's cost (non-negative stage costs
        through their factors) and its linear terms, per horizon."""
        n_imp = self.n_imp
        nx, one, nz = self.layout.n_x, self.layout.one, self.layout.n_z
        nb = Ns.size
        fr, im = self.grid.free, self.grid.impact
        ev_b, ev_k, ev_h, imp_ev, fin = ev.b, ev.k, ev.h, ev.imp, ev.fin
        z = augmented_initial_state(self.problem, Ns * self.grid.dt).T.copy()  # (n_z, nb)
        cost = np.zeros(nb)
        lag = np.zeros(nb)
        Fi, Ff = self.F_imp, self.F_free
        for k in range(n_imp):
            u = -np.einsum("bi,ib->b", L_imp[k], z)
            cost += np.sum((Fi[:, :nz] @ z + Fi[:, nz:] * u) ** 2, axis=0)
            e = imp_ev[ev_k[imp_ev] == k]
            if e.size:
                xu = np.vstack([z[:nx], u])[:, ev_b[e]]
                np.add.at(lag, ev_b[e], np.einsum("ei,ie->e", ev_h[e], xu))
            z = im.A @ z + im.B * u
        A6, B6 = fr.A, fr.B
        # rows of z that the free step leaves as they are (the target and the 1: identity rows
        # of A, zero rows of B): only the others are stepped
        nm = nz if not _constant_rows(A6, B6, nx) else nx
        A6, B6 = A6[:nm], B6[:nm]
        for r in range(ev.R_max - 1, -1, -1):
            i0 = int(ev.starts[r])
            if i0 >= nb:
                continue
            zz = z[:, i0:]
            u = self.L1[r] @ zz[:one]
            u += l5[r, i0:]
            np.negative(u, out=u)
            c = Ff[:, :nz] @ zz
            c += Ff[:, nz:] * u
            c *= c
            cost[i0:] += c.sum(axis=0)
            e = ev.at(r)
            if e.size:
                pos = ev_b[e] - i0
                xu = np.vstack([zz[:nx, pos], u[pos]])
                np.add.at(lag, ev_b[e], np.einsum("ei,ie->e", ev_h[e], xu))
            xn = A6 @ zz
            xn += B6 * u
            z[:nm, i0:] = xn
        cost += np.sum((self.F_term @ z) ** 2, axis=0)
        # impact-instant rows (k = N): linear terms on the final state
        if fin.size:
            np.add.at(lag, ev_b[fin], np.einsum("ei,ie->e", ev_h[fin, :nx],
                                                z[:nx, ev_b[fin]]))
        return cost, lag


def _constant_rows(A: NDArray, B: NDArray, n: int) -> bool:
    """Whether the rows ``n:`` of ``z+ = A z + B u`` keep ``z[n:]`` exactly (identity rows of
    ``A``, zero rows of ``B``)."""
    return bool(np.array_equal(A[n:], np.eye(A.shape[1])[n:]) and not np.any(B[n:]))


class _Events:
    """The linear terms of :meth:`LagrangianBounds.dual_values` indexed for its passes: by
    steps remaining ``r`` after their step in the free phase, those of the impact phase, and
    those on the impact state ``x_N``."""

    def __init__(self, Ns: NDArray, ev_b: NDArray, ev_k: NDArray, ev_h: NDArray, n_imp: int):
        self.b, self.k, self.h = ev_b, ev_k, ev_h
        self.R_max = int(Ns.max()) - n_imp
        r_ev = Ns[ev_b] - ev_k - 1  # steps remaining after the event's step, -1 at k = N
        self.fin = np.flatnonzero(r_ev < 0)  # rows on the impact state x_N
        free_ev = np.flatnonzero((r_ev >= 0) & (ev_k >= n_imp))
        self.order = free_ev[np.argsort(r_ev[free_ev], kind="stable")]
        self.r_sorted = r_ev[self.order]
        self.imp = np.flatnonzero((ev_k < n_imp) & (r_ev >= 0))
        # the horizons still in their free phase at r: a suffix of the sorted Ns
        self.starts = np.searchsorted(Ns, np.arange(self.R_max) + n_imp, side="right")
        self._cuts = np.searchsorted(self.r_sorted, np.arange(self.R_max + 1)).tolist()

    def at(self, r: int) -> NDArray:
        """The free-phase events with ``r`` steps remaining after their step."""
        return self.order[self._cuts[r]:self._cuts[r + 1]]


