r"""The shared NLP layer of the transcription backends: statement keys, collocation
coefficients and the per-interval functions that a transcription maps over its intervals.

A cycle is transcribed interval by interval (direct collocation or multiple shooting): on each
interval the same equations hold with different numbers, so they are written once, as one
CasADi :class:`~casadi.Function` of the interval's variables, its start time ``t0``, its length
``h``, the impact time ``T``, the impact target and the parameters, and evaluated on all the
intervals of a phase at once with :meth:`casadi.Function.map`. Building the NLP then costs a few
calls whatever the mesh; the expression graph is the one a loop over intervals would build.

Contents
--------
statement_key, constraints_key
    The identity of a symbolic statement (plant and cost terms; its constraints): equal keys
    mean the same NLP up to parameter values.
collocation_coefficients, quadrature_weights, lagrange_basis
    Lagrange interpolation on the collocation points (derivative, end-value and quadrature
    coefficients).
IntervalLayout, collocation_interval
    The collocation equations, quadrature and path constraints of one interval, and where each
    constraint row lies in the interval's block of rows.
sample_collocation, sample_collocation_inputs
    States and inputs of a collocation solution at any times (its interval polynomials),
    vectorized over the times; the inputs alone.
BufferedCall
    A CasADi function called on numpy arrays through its zero-copy buffer (a re-solve's
    vectors are not converted to and from ``DM``).
StageGroup, StagedNLP
    An NLP whose objective and constraints are sums and stacks of one local function per stage
    (interval), with its gradient, constraint Jacobian and Lagrangian Hessian assembled from
    the mapped derivatives of the local functions -- so neither building nor differentiating
    it visits the whole expression graph.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ocbounce.errors import ProblemError
from ocbounce.statement.problem import Constraint, CycleProblem
from ocbounce.statement.problem import statement_key as _problem_statement_key

__all__ = [
    "statement_key",
    "constraints_key",
    "collocation_coefficients",
    "quadrature_weights",
    "lagrange_basis",
    "IntervalLayout",
    "collocation_interval",
    "sample_collocation",
    "sample_collocation_inputs",
    "BufferedCall",
    "StageGroup",
    "StagedNLP",
]


def statement_key(problem: CycleProblem) -> tuple:
    """The identity of the symbolic statement of ``problem``
    (:func:`ocbounce.statement.problem.statement_key`): equal keys mean the same NLP up to parameter
    values."""
    return _problem_statement_key(problem)


def constraints_key(problem: CycleProblem) -> tuple:
    """The identity of the constraints of ``problem`` (name, expression, bounds, kind and
    window), to extend :func:`statement_key` for a transcription that enforces them."""
    return tuple((c.name, id(c.expr), c.lower, c.upper, c.kind, problem.constraint_start(c),
                  c.end) for c in problem.constraints)


def lagrange_basis(nodes: NDArray, r: int, x: Any) -> Any:
    """The ``r``-th Lagrange basis polynomial of ``nodes`` at ``x`` (a number or a CasADi
    expression)."""
    out = 1.0
    for m in range(len(nodes)):
        if m != r:
            out = out * (x - nodes[m]) / (nodes[r] - nodes[m])
    return out


def _basis_poly(nodes: NDArray, r: int) -> np.poly1d:
    p = np.poly1d([1.0])
    for s in range(len(nodes)):
        if s != r:
            p *= np.poly1d([1.0, -nodes[s]]) / (nodes[r] - nodes[s])
    return p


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
    return tuple(a.copy() for a in _coefficients(int(degree), str(scheme)))  # type: ignore


@functools.lru_cache(maxsize=32)
def _coefficients(degree: int, scheme: str) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    tau = np.r_[0.0, ca.collocation_points(degree, scheme)]
    n = degree + 1
    C = np.zeros((n, n))
    D = np.zeros(n)
    B = np.zeros(n)
    for r in range(n):
        p = _basis_poly(tau, r)
        D[r] = p(1.0)
        C[r] = np.polyder(p)(tau)
        B[r] = np.polyint(p)(1.0)
    return tau, C, D, B


def quadrature_weights(nodes: NDArray) -> NDArray:
    """Interpolatory quadrature weights on [0, 1] for ``nodes`` (integrals of their Lagrange
    basis): Gauss-Legendre or Gauss-Radau weights for the collocation points."""
    return np.array(_weights(tuple(float(x) for x in np.asarray(nodes, float))))


@functools.lru_cache(maxsize=32)
def _weights(nodes: tuple[float, ...]) -> tuple[float, ...]:
    x = np.array(nodes)
    return tuple(float(np.polyint(_basis_poly(x, r))(1.0)) for r in range(len(x)))


@dataclass(frozen=True)
class IntervalLayout:
    """Where the rows of one interval's block lie.

    Attributes
    ----------
    n_rows
        Rows of the block.
    path_rows, path_fracs, path_index
        For each path-constraint row: its row in the block, the fraction of the interval where
        it is evaluated (0 = the interval's start, ``tau[j]`` a collocation point, 1 = its end)
        and the index of its constraint in the problem's path constraints.
    end_rows, end_index
        Rows of the constraints evaluated at ``T - end`` (windows that close before the impact)
        and the index of their constraint.
    """

    n_rows: int
    path_rows: NDArray
    path_fracs: NDArray
    path_index: NDArray
    end_rows: NDArray
    end_index: NDArray


def collocation_interval(problem: CycleProblem, phase: str, degree: int, scheme: str,
                         control: str, *, with_end: bool = False, with_impact_instant: bool = False,
                         name: str = "interval") -> tuple[ca.Function, IntervalLayout]:
    r"""The collocation equations of one interval as a CasADi function.

    On an interval ``[t0, t0 + h]`` the state is the Lagrange polynomial through its start ``X``
    and the ``degree`` collocation points ``Xc`` (``tau`` of :func:`collocation_coefficients`);
    the input is the polynomial through ``U`` at the collocation points (``control =
    "collocated"``) or the constant ``U``.

    Inputs: ``X`` (``n_x``), ``Xc`` (``n_x`` x degree, stacked by point), ``U`` (degree or 1),
    ``Xn`` (the next interval's start, ``n_x``), ``t0``, ``h``, ``T``, ``target``
    (``n_target``), ``p`` (parameters).

    Outputs:

    ``g``
        The interval's rows, in this order: every path constraint at the start; for each
        collocation point ``j`` the defects :math:`h f(x_j, u_j) - \sum_r C_{rj} x_r` (``n_x``) and
        every path constraint at the point; with ``with_impact_instant`` (the cycle's last
        interval, when its last point is not its end) every path constraint at the end; with
        ``with_end`` every path constraint with ``end > 0`` at :math:`T - end` (on the
        interval's polynomials, meaningful in the interval that holds that instant); the
        continuity :math:`\sum_r D_r x_r - X_n` (``n_x``).
    ``q``
        The quadrature :math:`h\sum_j B_j\,l(x_j, u_j, t_j)` of each running cost term (in the
        order of ``problem.terms("running")``).

    Returns
    -------
    (function, layout)
        The function and the :class:`IntervalLayout` of its rows.
    """
    s = problem.symbols
    d = degree
    tau, C, D, _ = collocation_coefficients(d, scheme)
    Bq = quadrature_weights(tau[1:])
    nu = d if control == "collocated" else 1
    nx = s.n_x
    X = ca.SX.sym("X", nx)
    Xc = ca.SX.sym("Xc", nx * d)
    U = ca.SX.sym("U", nu)
    Xn = ca.SX.sym("Xn", nx)
    t0, h, T = ca.SX.sym("t0"), ca.SX.sym("h"), ca.SX.sym("T")
    tgt = ca.SX.sym("target", s.n_target)
    p = ca.SX.sym("p", s.p.numel())
    f, running, path = _interval_functions(problem, phase)
    pts = [X] + [Xc[nx * j:nx * j + nx] for j in range(d)]

    def u_at(theta: Any) -> Any:
        if nu == d:
            return sum(lagrange_basis(tau[1:], r, theta) * U[r] for r in range(d))
        return U[0]

    rows = _Rows(path, (T, tgt, p))
    rows.add_path(X, u_at(0.0), t0, 0.0)
    q = [0.0] * len(running)
    for j in range(1, d + 1):
        xp = sum(C[r, j] * pts[r] for r in range(d + 1))
        uj = U[j - 1] if nu == d else U[0]
        rows.add(h * f(pts[j], uj, p) - xp, nx)
        tj = t0 + tau[j] * h
        for i, fn in enumerate(running):
            q[i] = q[i] + Bq[j - 1] * h * fn(pts[j], uj, tj, T, tgt, p)
        rows.add_path(pts[j], uj, tj, float(tau[j]))
    if with_impact_instant:
        x_end = sum(D[r] * pts[r] for r in range(d + 1))
        rows.add_path(x_end, u_at(1.0), T, 1.0)
    if with_end:
        for i, c, fn in path:
            if c.end > 0:
                theta = (T - c.end - t0) / h
                xs = sum(lagrange_basis(tau, r, theta) * pts[r] for r in range(d + 1))
                rows.erow.append(rows.add(fn(xs, u_at(theta), T - c.end, T, tgt, p)))
                rows.eidx.append(i)
    rows.add(sum(D[r] * pts[r] for r in range(d + 1)) - Xn, nx)
    g = ca.vertcat(*rows.rows) if rows.rows else ca.SX(0, 1)
    qv = ca.vertcat(*q) if q else ca.SX(0, 1)
    fn = ca.Function(name, [X, Xc, U, Xn, t0, h, T, tgt, p], [g, qv],
                     ["X", "Xc", "U", "Xn", "t0", "h", "T", "target", "p"], ["g", "q"])
    return fn, rows.layout()


def _interval_functions(problem: CycleProblem, phase: str
                        ) -> tuple[ca.Function, list[ca.Function],
                                   list[tuple[int, Constraint, ca.Function]]]:
    """The dynamics ``f(x, u, p)`` of ``phase``, the weighted running terms and the path
    constraints (with their index among the path constraints) as functions of
    ``(x, u, t, T, target, p)``."""
    s = problem.symbols
    args = [s.x, s.u, s.t, s.T, s.target, s.p]
    f = ca.Function("f", [s.x, s.u, s.p], [problem.dynamics(phase)])
    running = [ca.Function(f"l_{t.name}", args, [t.weighted(s)])
               for t in problem.terms("running")]
    path = [(i, c, ca.Function(f"c_{c.name}", args, [ca.SX(c.expr)]))
            for i, c in enumerate(c for c in problem.constraints if c.kind == "path")]
    return f, running, path


class _Rows:
    """The rows of an interval's function as they are added, and where its path-constraint
    rows are (:class:`IntervalLayout`)."""

    def __init__(self, path: list[tuple[int, Constraint, ca.Function]], common: tuple) -> None:
        self.path = path
        self.common = common  # (T, target, p), the trailing arguments of the path functions
        self.rows: list[Any] = []
        self.prow: list[int] = []
        self.pfrac: list[float] = []
        self.pidx: list[int] = []
        self.erow: list[int] = []
        self.eidx: list[int] = []
        self.n = 0

    def add(self, expr: Any, size: int = 1) -> int:
        """Append ``size`` rows; returns the index of the first."""
        self.rows.append(expr)
        self.n += size
        return self.n - size

    def add_path(self, x: Any, u: Any, t: Any, frac: float) -> None:
        """Every path constraint at ``(x, u, t)``, the fraction ``frac`` into the interval."""
        for i, _, fn in self.path:
            self.prow.append(self.add(fn(x, u, t, *self.common)))
            self.pfrac.append(frac)
            self.pidx.append(i)

    def layout(self) -> IntervalLayout:
        return IntervalLayout(n_rows=self.n, path_rows=np.array(self.prow, int),
                              path_fracs=np.array(self.pfrac, float),
                              path_index=np.array(self.pidx, int),
                              end_rows=np.array(self.erow, int),
                              end_index=np.array(self.eidx, int))


def sample_collocation(tau: NDArray, starts: NDArray, states: NDArray, points: NDArray,
                       inputs: NDArray, t: NDArray) -> tuple[NDArray, NDArray]:
    """States and inputs of a collocation solution at times ``t``, from the polynomials of the
    intervals that hold them.

    Parameters
    ----------
    tau
        ``[0, tau_1 .. tau_d]`` on [0, 1] (:func:`collocation_coefficients`).
    starts
        Interval bounds, ``(n + 1,)``.
    states
        States at the bounds, ``(n_x, n + 1)``.
    points
        States at the collocation points, ``(n_x, n, d)``.
    inputs
        Inputs at the collocation points, ``(n, d)``; an interval whose inputs are all equal
        holds that value exactly (a constant input).
    t
        Times, ``(m,)``; outside ``[starts[0], starts[-1]]`` the first or last interval's
        polynomials are extrapolated.

    Returns
    -------
    (states, inputs)
        ``(n_x, m)`` and ``(m,)``.
    """
    tau = np.asarray(tau, float)
    k, s = _locate(np.asarray(starts, float), np.asarray(t, float))
    Bx = np.stack([lagrange_basis(tau, r, s) * np.ones_like(s) for r in range(tau.size)])
    pts = np.concatenate([np.asarray(states, float)[:, :-1, None], np.asarray(points, float)],
                         axis=2)  # (n_x, n, d + 1)
    X = np.einsum("ikr,rk->ik", pts[:, k, :], Bx)
    return X, _inputs_at(tau, np.asarray(inputs, float), k, s)


def sample_collocation_inputs(tau: NDArray, starts: NDArray, inputs: NDArray, t: NDArray
                              ) -> NDArray:
    """The inputs alone of :func:`sample_collocation` (the same numbers), ``(m,)``.

    Parameters
    ----------
    tau, starts, inputs, t
        As for :func:`sample_collocation`.
    """
    k, s = _locate(np.asarray(starts, float), np.asarray(t, float))
    return _inputs_at(np.asarray(tau, float), np.asarray(inputs, float), k, s)


def _locate(starts: NDArray, t: NDArray) -> tuple[NDArray, NDArray]:
    """The interval ``k`` holding each time and the time's fraction ``s`` of it (outside the
    bounds: the first or last interval, ``s`` outside [0, 1])."""
    k = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, starts.size - 2)
    return k, (t - starts[k]) / (starts[k + 1] - starts[k])


def _inputs_at(tau: NDArray, Uc: NDArray, k: NDArray, s: NDArray) -> NDArray:
    """The input polynomial of interval ``k`` through ``Uc[k]`` at ``tau[1:]``, at fraction
    ``s`` (an interval whose inputs are all equal holds that value exactly)."""
    U = Uc[k, 0].copy()
    vary = np.ptp(Uc, axis=1)[k] > 0 if Uc.shape[1] > 1 else np.zeros(s.size, bool)
    if np.any(vary):
        Bu = np.stack([lagrange_basis(tau[1:], r, s[vary]) * np.ones(int(vary.sum()))
                       for r in range(tau.size - 1)])
        U[vary] = np.einsum("kr,rk->k", Uc[k[vary]], Bu)
    return U


class BufferedCall:
    """A CasADi function of dense inputs called on numpy arrays through its zero-copy buffer
    (:meth:`casadi.Function.buffer`).

    An ordinary call converts every numpy input to a ``DM`` and every output back (measured
    ~0.2 ms each way for a 4000-element vector: ~3 ms of an IPOPT re-solve of a 300-interval
    cycle); the buffer reads the arrays in place and writes the outputs into fresh arrays. The
    values are the same: the same function is evaluated on the same numbers.

    A buffer has no default inputs, so every input is given, each with exactly the number of
    elements of its (dense) input, flattened in column-major order (as CasADi stores a matrix:
    pass the transpose of a C-ordered ``(rows, cols)`` array), and the outputs come back in
    the same order; a call whose arrays do not fit, or that finds the buffer in use by another
    thread, is made the ordinary way (the same result, in the same order).

    Parameters
    ----------
    fn
        The function.
    """

    def __init__(self, fn: ca.Function):
        self.fn = fn
        self._n_in = [fn.sparsity_in(i).numel() for i in range(fn.n_in())]
        self._n_out = [fn.sparsity_out(i).nnz() for i in range(fn.n_out())]
        self._dense = all(fn.sparsity_in(i).is_dense() for i in range(fn.n_in())) and all(
            fn.sparsity_out(i).is_dense() for i in range(fn.n_out()))
        self._buffer: Any = None
        self._trigger: Any = None
        self._lock = threading.Lock()

    def __call__(self, *args: Any) -> tuple[list[NDArray], dict[str, Any]]:
        """The outputs (flat arrays, in the function's order) and the call's statistics
        (:meth:`casadi.Function.stats` of the memory that made it).

        Raises
        ------
        RuntimeError
            From the function, as an ordinary call raises it (e.g. a failed evaluation).
        """
        ins = [np.ascontiguousarray(a, dtype=float).reshape(-1) for a in args]
        fits = self._dense and len(ins) == len(self._n_in) and all(
            a.size == n for a, n in zip(ins, self._n_in, strict=True))
        if not fits or not self._lock.acquire(blocking=False):
            out = self.fn.call([ca.reshape(ca.DM(a), self.fn.sparsity_in(i).shape)
                                for i, a in enumerate(ins)] if fits else list(args))
            return [np.array(o, float).ravel(order="F") for o in out], dict(self.fn.stats())
        try:
            if self._buffer is None:
                self._buffer, self._trigger = self.fn.buffer()
            outs = [np.empty(n) for n in self._n_out]
            for i, a in enumerate(ins):
                self._buffer.set_arg(i, memoryview(a))
            for i, a in enumerate(outs):
                self._buffer.set_res(i, memoryview(a))
            self._trigger()
            if self._buffer.ret():
                raise RuntimeError(f"evaluation of {self.fn.name()} failed "
                                   f"(return flag {self._buffer.ret()})")
            return outs, dict(self._buffer.stats())
        finally:
            self._lock.release()


@dataclass(frozen=True)
class StageGroup:
    """Stages that share one local function.

    Attributes
    ----------
    fn
        ``(v, c, p) -> (g, f)``, an SX function: ``v`` the stage's decision variables, ``c``
        the stage's constants (e.g. its start time), ``p`` the NLP's parameters; ``g`` its
        constraint rows, ``f`` its share of the objective (a scalar).
    var_index
        ``(n_stages, n_v)``: where each stage's ``v`` lies in the decision vector, increasing
        along each row.
    constants
        ``(n_c, n_stages)`` values of ``c``.
    """

    fn: ca.Function
    var_index: NDArray
    constants: NDArray = field(default_factory=lambda: np.zeros((0, 1)))

    def __post_init__(self) -> None:
        idx = np.asarray(self.var_index)
        if idx.ndim != 2 or idx.shape[1] != self.fn.size1_in(0):
            raise ProblemError("var_index", idx.shape,
                               f"must be (n_stages, {self.fn.size1_in(0)}) for {self.fn.name()}")
        if idx.shape[1] > 1 and not np.all(np.diff(idx, axis=1) > 0):
            raise ProblemError("var_index", self.fn.name(), "must increase along each stage",
                               "order each stage's variables as in the decision vector")
        object.__setattr__(self, "var_index", idx.astype(int))

    @property
    def n(self) -> int:
        return int(self.var_index.shape[0])

    @property
    def n_rows(self) -> int:
        return int(self.fn.size1_out(0))


def _ccs(n_rows: int, n_cols: int, rows: NDArray, cols: NDArray) -> tuple[ca.Sparsity, ca.DM]:
    """The sparsity of the entries ``(rows, cols)`` (repeated entries summed) and the sparse
    0/1 matrix that maps the entries' values onto its nonzeros."""
    key = cols.astype(np.int64) * n_rows + rows
    uniq, which = np.unique(key, return_inverse=True)  # sorted: column-major, as CCS
    r, c = uniq % n_rows, uniq // n_rows
    colind = np.r_[0, np.cumsum(np.bincount(c, minlength=n_cols))]
    sp = ca.Sparsity(n_rows, n_cols, colind.tolist(), r.tolist())
    n = rows.size
    S = ca.DM(ca.Sparsity.triplet(uniq.size, n, which.tolist(), list(range(n))), 1.0)
    return sp, S


def _assembled(n_rows: int, n_cols: int, values: list[Any], rows: list[NDArray],
               cols: list[NDArray]) -> Any:
    """The sparse matrix with the entries ``values`` at ``(rows, cols)`` (repeated entries
    summed)."""
    sp, S = _ccs(n_rows, n_cols, np.concatenate(rows), np.concatenate(cols))
    return ca.MX(sp, ca.mtimes(S, ca.vertcat(*values)))


@dataclass(frozen=True)
class _GroupParts:
    """One group's share of a :class:`StagedNLP`, mapped over its stages: its rows of ``g``,
    its part of ``f``, and its gradient, Jacobian and Hessian entries with their positions in
    the decision vector (``*_rows``, ``*_cols``)."""

    g: Any
    f: Any
    g_with_jac: Any  # the same values from the map that also gives the Jacobian
    f_with_grad: Any  # and from the one that also gives the gradient
    grad: Any
    grad_rows: NDArray
    jac: Any
    jac_rows: NDArray
    jac_cols: NDArray
    hess: Any
    hess_rows: NDArray
    hess_cols: NDArray


def _group_parts(gr: StageGroup, w: Any, p: Any, lam_f: Any, lam_g: Any, row0: int
                 ) -> _GroupParts:
    """The :class:`_GroupParts` of ``gr``, whose rows start at ``row0`` of ``g`` (``lam_g``
    are their multipliers)."""
    v, c, ps = (ca.SX.sym(n, gr.fn.size1_in(i)) for i, n in enumerate(("v", "c", "p")))
    lam, sigma = ca.SX.sym("lam", gr.n_rows), ca.SX.sym("sigma")
    g_loc, f_loc = gr.fn(v, c, ps)
    J = ca.jacobian(g_loc, v)
    H = ca.triu(ca.hessian(sigma * f_loc + ca.dot(lam, g_loc), v)[0])
    name, ins = gr.fn.name(), [v, c, ps]
    # value-only functions for IPOPT's f and g, and value-and-derivative ones (sharing their
    # subexpressions) for its gradient and Jacobian
    fns = [ca.Function(f"{name}_g", ins, [g_loc]), ca.Function(f"{name}_f", ins, [f_loc]),
           ca.Function(f"{name}_grad_f", ins, [f_loc, ca.gradient(f_loc, v)]),
           ca.Function(f"{name}_jac_g", ins, [g_loc, ca.vertcat(*J.nonzeros())]),
           ca.Function(f"{name}_hess", [*ins, lam, sigma], [ca.vertcat(*H.nonzeros())])]
    m = gr.n
    V = ca.reshape(w[gr.var_index.ravel().tolist()], gr.var_index.shape[1], m)
    C = ca.DM(np.asarray(gr.constants, float).reshape(-1, m))
    L = ca.reshape(lam_g, gr.n_rows, m)

    def mapped(fn: ca.Function, *args: Any) -> Any:
        return fn(*args) if m == 1 else fn.map(m)(*args)

    G, F = mapped(fns[0], V, C, p), mapped(fns[1], V, C, p)
    (F2, Gf), (G2, Jnz) = mapped(fns[2], V, C, p), mapped(fns[3], V, C, p)
    Hnz = mapped(fns[4], V, C, p, L, lam_f)
    jrow, jcol = (np.asarray(a, int) for a in J.sparsity().get_triplet())
    hrow, hcol = (np.asarray(a, int) for a in H.sparsity().get_triplet())
    stage_rows = row0 + gr.n_rows * np.arange(m)[:, None]
    return _GroupParts(g=ca.vec(G), f=ca.sum2(F), g_with_jac=ca.vec(G2),
                       f_with_grad=ca.sum2(F2), grad=ca.vec(Gf),
                       grad_rows=gr.var_index.ravel(), jac=ca.vec(Jnz),
                       jac_rows=(stage_rows + jrow).ravel(),
                       jac_cols=gr.var_index[:, jcol].ravel(), hess=ca.vec(Hnz),
                       hess_rows=gr.var_index[:, hrow].ravel(),
                       hess_cols=gr.var_index[:, hcol].ravel())


class StagedNLP:
    """An NLP ``min f(w; p)  s.t.  g(w; p)`` assembled from stage groups, with the functions
    IPOPT needs (``grad_f``, ``jac_g``, ``hess_lag``) built from the derivatives of the local
    functions, mapped over the stages.

    ``g`` stacks the groups in order, each group's stages in order; ``f`` sums every stage's
    ``f``. Everything is MX around mapped SX functions: the graph has a few nodes per group
    whatever the number of stages, and its evaluation runs the SX functions stage after stage.

    Parameters
    ----------
    groups
        The stage groups.
    nw
        Length of the decision vector.
    n_p
        Length of the parameter vector.
    """

    def __init__(self, groups: Sequence[StageGroup], nw: int, n_p: int):
        self.groups = list(groups)
        self.nw, self.n_p = nw, n_p
        w = self.w = ca.MX.sym("w", nw)
        p = self.p = ca.MX.sym("p", n_p)
        lam_f = ca.MX.sym("lam_f")
        self.ng = ng = sum(gr.n * gr.n_rows for gr in self.groups)
        lam_g = ca.MX.sym("lam_g", ng)
        parts, row0 = [], 0
        for gr in self.groups:
            parts.append(_group_parts(gr, w, p, lam_f, lam_g[row0:row0 + gr.n * gr.n_rows],
                                      row0))
            row0 += gr.n * gr.n_rows

        def cat(name: str) -> list[Any]:
            return [getattr(part, name) for part in parts]

        g = ca.vertcat(*cat("g"))
        f = sum(cat("f")[1:], cat("f")[0])
        grad = _assembled(nw, 1, cat("grad"), cat("grad_rows"),
                          [np.zeros_like(r) for r in cat("grad_rows")])
        jac = _assembled(ng, nw, cat("jac"), cat("jac_rows"), cat("jac_cols"))
        hess = _assembled(nw, nw, cat("hess"), cat("hess_rows"), cat("hess_cols"))
        self.f, self.g = f, g
        self.nlp = {"x": w, "p": p, "f": f, "g": g}
        f2 = sum(cat("f_with_grad")[1:], cat("f_with_grad")[0])
        self.grad_f = ca.Function("nlp_grad_f", [w, p], [f2, ca.densify(grad)],
                                  ["x", "p"], ["f", "grad_f_x"])
        self.jac_g = ca.Function("nlp_jac_g", [w, p], [ca.vertcat(*cat("g_with_jac")), jac],
                                 ["x", "p"], ["g", "jac_g_x"])
        self.hess_lag = ca.Function("nlp_hess_l", [w, p, lam_f, lam_g], [hess],
                                    ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])

    def solver(self, name: str, ipopt: dict[str, Any]) -> ca.Function:
        """An IPOPT solver of this NLP with the assembled derivatives (built in milliseconds:
        nothing is differentiated again)."""
        return ca.nlpsol(name, "ipopt", self.nlp, {
            "ipopt": ipopt, "print_time": False, "calc_lam_p": False,
            "grad_f": self.grad_f, "jac_g": self.jac_g, "hess_lag": self.hess_lag})
