"""Parametric re-solve of one horizon's QP in the same OSQP object."""

from __future__ import annotations

import time as _time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.linalg import splu

from ocbounce import _validate as V
from ocbounce._validate import option_bool
from ocbounce.backends.base import (
    make_options,
)
from ocbounce.backends.osqp.backend import OSQPBackend
from ocbounce.backends.osqp.options import OSQPOptions
from ocbounce.backends.osqp.qp import (
    build_cycle_qp,
)
from ocbounce.backends.osqp.solvers import (
    SolvedQP,
    grid_solution,
    new_osqp,
    osqp_status,
    qp_settings,
)
from ocbounce.errors import BackendUnavailable, ProblemError, UnsupportedProblem
from ocbounce.numerics.discretize import (
    cycle_grid,
    psd_factor,
)
from ocbounce.numerics.grid import fixed_grid_horizon
from ocbounce.numerics.qp.constraints import (
    affine_functions,
    affine_rows,
)
from ocbounce.results.solution import CycleSolution, Status
from ocbounce.statement import ball as ballmod
from ocbounce.statement.problem import CycleProblem


def _updatable(problem: CycleProblem) -> tuple[str, ...]:
    """The parameters :meth:`CycleQPSolver.update` changes: the ball state and the plant's
    initial state (``racket_position``, ``racket_velocity``, ``racket_force`` for the racket)."""
    return ("ball_position", "ball_velocity", *problem.plant.initial)


@dataclass(frozen=True)
class CycleQPResult:
    """One solve of a :class:`CycleQPSolver`.

    Attributes
    ----------
    status, message
        OSQP's outcome in the package's vocabulary, and its own words.
    impact_time
        ``N * dt`` (s).
    target
        The ``[r_des, r_dot_des]`` solved for.
    states, inputs
        ``(n_x, N + 1)`` plant states and ``(N,)`` inputs (NaN when not a success).
    cost
        The cost (Eq 7 on the grid) on the stable, factored form, as the backend reports it.
    iterations
        OSQP iterations of this solve.
    solve_time
        Wall time of :meth:`CycleQPSolver.solve` (s): prediction, update and OSQP.
    primal_residual
        ``max(l - Av, Av - u, 0)`` of the unscaled QP at the solution.
    predicted
        The solve started from the active-set prediction (see :class:`CycleQPSolver`).
    x, y
        OSQP's primal variables and the multipliers of the unscaled QP (OSQP's convention).
    """

    status: Status
    message: str
    impact_time: float
    target: NDArray
    states: NDArray
    inputs: NDArray
    cost: float
    iterations: int
    solve_time: float
    primal_residual: float
    predicted: bool
    x: NDArray = field(repr=False)
    y: NDArray = field(repr=False)

    @property
    def success(self) -> bool:
        """True when :attr:`status` is ``OPTIMAL`` or ``INACCURATE``."""
        return self.status.success


class CycleQPSolver:
    r"""The QP of one horizon, set up once in OSQP and re-solved for new targets, initial
    states or ball states (parametric re-solve).

    The matrices ``P`` and ``A`` of a horizon depend only on the plant, the cost weights and
    ``dt``; a new impact target ``c`` (Eq 6, or imposed), initial racket state ``x_0`` or ball
    state (which moves the target and the right-hand side of a no-early-contact constraint)
    changes only ``q = q_map c``, the constant and the bounds ``l, u``. :meth:`update` writes
    those into the *same* OSQP object (no new factorization) and :meth:`solve` re-solves it,
    warm-started from a prediction: the equality-constrained QP of the last solution's active
    set (the dynamics, the initial state and the constraint rows with a non-zero multiplier)
    solved directly with a sparse LU factorization of its KKT matrix, cached per active set.
    When the active set does not change, the prediction is the new optimum and OSQP confirms
    it in one iteration (termination is checked every iteration); otherwise OSQP iterates from
    there. The answer is OSQP's, at the backend's tolerances: it equals
    ``OSQPBackend().solve(problem, impact_time=T)`` of the updated statement to solver
    precision.

    Parameters
    ----------
    problem
        The statement (deterministic, or with ``ignore_noise=True`` in the options).
    impact_time
        The impact time (s), rounded to the grid as the backend's ``impact_time`` option.
    options
        :class:`OSQPOptions` (or a mapping); ``kwargs`` are merged in. ``search``,
        ``qp_solver`` and ``impact_time`` do not apply.
    predict
        Start each solve from the active-set prediction (default); False: from OSQP's own
        previous iterate (its warm start), for comparison.

    Raises
    ------
    UnsupportedProblem
        If the backend cannot solve the statement.
    ProblemError
        For an impact time the flight does not allow.

    Examples
    --------
    >>> qps = CycleQPSolver(problem, 0.7)                              # doctest: +SKIP
    >>> first = qps.solve()                                            # doctest: +SKIP
    >>> qps.update(ball_position=0.01, ball_velocity=3.3)              # doctest: +SKIP
    >>> again = qps.solve()           # same OSQP object, warm          # doctest: +SKIP
    """

    def __init__(self, problem: CycleProblem, impact_time: float, options: Any = None, *,
                 predict: bool = True, **kwargs: Any):
        backend = OSQPBackend()
        if not backend.is_available():
            raise BackendUnavailable("CycleQPSolver needs osqp and scipy (pip install osqp)")
        o = make_options(OSQPOptions, options, kwargs)
        reason = backend.refusal(problem, o)
        if reason:
            raise UnsupportedProblem(f"backend 'osqp' cannot solve {problem.name!r}: {reason}")
        self.predict = option_bool("predict", predict)
        t0 = _time.perf_counter()
        self.options, self._backend = o, backend
        self._base, self._problem = problem, problem
        self._params = dict(problem.parameters)
        self._changed: dict[str, float] = {}
        self._p = problem.p
        self._pidx = {n: i for i, n in enumerate(problem.symbols.names)}
        self.grid = cycle_grid(problem, o.dt, cost=o.cost_discretization, include_noise=False)
        dt = self.grid.dt
        N = fixed_grid_horizon(problem, impact_time, dt, self.grid.n_impact)
        self.impact_time = N * dt
        self.n_steps = N
        self._cfuns = affine_functions(problem)
        self.qp = build_cycle_qp(problem, self.grid, N, constraint_functions=self._cfuns)
        qp = self.qp
        self.scale, st = qp_settings(o, qp)
        st["check_termination"] = 1
        st["warm_starting"] = True
        self._m = new_osqp()
        self._m.setup(qp.P * self.scale, qp.q * self.scale, qp.A, qp.l.copy(), qp.u.copy(),
                      **st)
        self._Pfull = (qp.P + sp.triu(qp.P, 1, format="csc").T).tocsc() * self.scale
        self._Arows = qp.A.tocsr()
        self._eq = qp.l == qp.u
        self._imposed = False
        self._rows = self._moving_rows(problem)
        self._coef = {con.name: self._row_data(con, fn, ks, qp.c, problem.p)[0]
                      for con, fn, ks, _, _, _ in self._rows}
        self._F = [psd_factor(self.grid.impact.W), psd_factor(self.grid.free.W)]
        self._F_term = psd_factor(self.grid.model.terminal_total)
        self._x: NDArray | None = None
        self._y: NDArray | None = None  # OSQP's (scaled) multipliers of the last success
        self._eq_rows = np.flatnonzero(self._eq)
        self._n_eq = self._eq_rows.size
        self._K0: Any = None
        self._Z0: NDArray | None = None
        self._n_ineq = int(qp.l.size - self._n_eq)
        self._resp: dict[int, NDArray] = {}
        self.last: CycleQPResult | None = None
        self.setup_time = _time.perf_counter() - t0

    # ---------------------------------------------------------------- data
    def _moving_rows(self, problem: CycleProblem) -> list[tuple]:
        """The constraint blocks of the QP, each with whether its expression depends on the
        target and on the parameters :meth:`update` sets (their offsets follow them)."""
        s = problem.symbols
        changeable = ca.vertcat(*(s[k] for k in _updatable(problem) if k in s))
        rows = []
        for con, fn in self._cfuns:
            if con.name not in self.qp.rows:
                continue
            e = ca.SX(con.expr)
            rows.append((con, fn, self.qp.nodes[con.name], self.qp.rows[con.name],
                         bool(ca.depends_on(e, s.target)), bool(ca.depends_on(e, changeable))))
        return rows

    def _row_data(self, con: Any, fn: ca.Function, ks: NDArray, c: NDArray, p: NDArray
                  ) -> tuple[NDArray, NDArray]:
        dt, T = self.grid.dt, self.impact_time
        nt = c.size - 1
        if con.kind == "terminal":
            return affine_rows(fn, np.array([T]), np.array([T]), c[:nt, None], p)
        return affine_rows(fn, dt * ks, np.full(ks.size, T), np.repeat(c[:nt, None], ks.size, 1),
                            p)

    @property
    def target(self) -> NDArray:
        """The impact target (``[r_des, r_dot_des]``) the next solve uses."""
        return self.qp.c[:-1].copy()

    @property
    def problem(self) -> CycleProblem:
        """The statement with the current data (built and validated on first access after an
        :meth:`update`, which itself checks only the values it changes)."""
        if self._problem is None:
            self._problem = self._base.with_parameters(**self._changed)
        return self._problem

    def update(self, *, initial_state: Any = None, target: Any = None,
               ball_position: Any = None, ball_velocity: Any = None) -> None:
        """New data for the next :meth:`solve`, written into the same OSQP problem.

        Parameters
        ----------
        initial_state
            The plant's state at the cycle start (``[r, r_dot, f]`` for the racket).
        target
            Impose the impact target (``[r_des, r_dot_des]``) instead of Eq 6.
        ball_position, ball_velocity
            A new ball state after the last impact (either or both): the target becomes Eq 6
            at the same impact time for this ball (unless a target is imposed), and the
            offsets of the constraints that depend on the ball (e.g. no early contact) move.

        Raises
        ------
        ProblemError
            For a value that is not a finite number (or pair/triple of them), a racket above
            the ball, or a ball state whose flight does not allow this solver's impact time
            (Eqs 1 and 6).
        UnsupportedProblem
            If a constraint's coefficients on the state and input change with the ball state
            (only its offsets may; build a new solver instead).
        """
        plant = self._base.plant
        nx = len(plant.initial)
        changes, x0 = self._changes(initial_state, ball_position, ball_velocity)
        moved = ball_position is not None or ball_velocity is not None
        tg = (V.pair("target", target, self._base.n_target) if target is not None else None)
        par = dict(self._params)
        par.update(changes)
        self._check_state(par)
        qp = self.qp
        c = self._new_constants(par, tg, moved)
        c_changed = not np.array_equal(c, qp.c)
        l, u = qp.l, qp.u
        pv = self._p.copy()
        for k, v in changes.items():
            if k in self._pidx:
                pv[self._pidx[k]] = v
        if c_changed:
            qp.q = qp.q_map @ c
            qp.const = float(c @ qp.const_map @ c)
            a, b = qp.rows["dynamics"]
            l[a:b] = u[a:b] = qp.dyn_map @ c
        rows = self._moved_rows(c, pv, c_changed, bool(changes))
        # every check passed: commit
        qp.c = c
        if x0 is not None:
            l[0:nx] = u[0:nx] = np.array(x0)
        for a, b, lo_, hi_ in rows:
            l[a:b], u[a:b] = lo_, hi_
        self._params, self._p = par, pv
        if changes:
            self._changed.update(changes)
            self._problem = None
        self._m.update(q=qp.q * self.scale, l=l, u=u)

    def _changes(self, initial_state: Any, ball_position: Any, ball_velocity: Any
                 ) -> tuple[dict[str, float], Any]:
        """The parameters an :meth:`update` changes, checked, and the new initial state (or
        None)."""
        changes: dict[str, float] = {}
        plant = self._base.plant
        x0 = None
        if initial_state is not None:
            x0 = V.pair("initial_state", initial_state, len(plant.initial))
            changes.update(zip(plant.initial, x0, strict=True))
        if ball_position is not None:
            changes["ball_position"] = V.real("ball_position", ball_position)
        if ball_velocity is not None:
            changes["ball_velocity"] = V.real("ball_velocity", ball_velocity)
        return changes, x0

    def _check_state(self, par: Mapping[str, float]) -> None:
        """The racket below the ball and the target apex, the ball above the lowest impact
        height."""
        plant = self._base.plant
        pos = plant.initial[plant.position_index]
        if par[pos] > par["ball_position"] + 1e-9:
            raise ProblemError(pos, par[pos],
                               f"must not be above the ball (ball_position="
                               f"{par['ball_position']})")
        if not par["target_apex"] > par[pos]:
            raise ProblemError(pos, par[pos],
                               f"must be below target_apex={par['target_apex']}")
        if par["ball_position"] < par["lowest_impact_height"]:
            raise ProblemError("ball_position", par["ball_position"],
                               f"is below the lowest impact height (lowest_impact_height="
                               f"{par['lowest_impact_height']} m)")

    def _new_constants(self, par: Mapping[str, float], tg: Any, moved: bool) -> NDArray:
        """``c = [target, 1]`` of the next solve: imposed, Eq 6 for a moved ball, or kept."""
        T = self.impact_time
        if tg is not None:
            c = np.r_[tg, 1.0]
            self._imposed = True
        elif moved and not self._imposed:
            c = np.r_[self._target(par, T), 1.0]
        else:
            c = self.qp.c.copy()
        if moved and self._imposed:
            self._target(par, T)  # the flight must still allow T
        return c

    def _moved_rows(self, c: NDArray, pv: NDArray, c_changed: bool, changed: bool
                    ) -> list[tuple[int, int, NDArray, NDArray]]:
        """The new bounds of the constraint rows whose offsets follow the target or the
        changed parameters; refuses a change of their coefficients."""
        rows = []
        for con, fn, ks, (a, b), on_target, on_par in self._rows:
            if not ((on_target and c_changed) or (on_par and changed)):
                continue
            J, e0 = self._row_data(con, fn, ks, c, pv)
            if not np.array_equal(J, self._coef[con.name]):
                raise UnsupportedProblem(
                    f"the coefficients of constraint {con.name!r} on the racket state and "
                    "input change with this update; build a new CycleQPSolver")
            rows.append((a, b, con.lower - e0, con.upper - e0))
        return rows

    def _target(self, par: Mapping[str, float], T: float) -> NDArray:
        """The statement's target at ``T`` with the parameters ``par``."""
        if self._base.target_is_eq6:
            return self._eq6_target(par, T)
        return self._base.replace(parameters=dict(par)).target_at(T)

    @staticmethod
    def _eq6_target(par: Mapping[str, float], T: float) -> NDArray:
        """Eq 6 at ``T`` for the flight of ``par``, refusing a ``T`` the flight does not allow
        (after the ball falls below ``lowest_impact_height``, or with the ball above the
        target apex)."""
        bp, bv, g = par["ball_position"], par["ball_velocity"], par["gravity"]
        t_low = ballmod.time_at_height(bp, bv, g, par["lowest_impact_height"], "descending")
        state = (bp, bv)
        if not (np.isfinite(t_low) and T <= t_low + 1e-9 * max(1.0, t_low)):
            raise ProblemError("ball state", state, f"does not allow this solver's impact time "
                               f"{T:.6g} s: the ball is below lowest_impact_height then")
        try:
            tg = np.array(ballmod.impact_target(T, bp, bv, g, par["restitution"],
                                                par["target_apex"]), float)
        except ProblemError as e:
            raise ProblemError("ball state", state, f"does not allow this solver's impact "
                               f"time {T:.6g} s: {e.requirement}") from None
        if not np.all(np.isfinite(tg)):
            raise ProblemError("ball state", state, f"gives no finite target at {T:.6g} s")
        return tg

    # ---------------------------------------------------------------- solve
    def _side(self) -> NDArray:
        """The active set of the last solution: ``+1`` on an upper bound, ``-1`` on a lower
        bound (rows with a non-zero multiplier), ``2`` on the equality rows, 0 elsewhere."""
        side = np.where(self._eq, 2, 0).astype(np.int8)
        if self._y is not None:
            y = self._y
            ineq = ~self._eq
            big = float(np.abs(y[ineq]).max()) if ineq.any() else 0.0
            if big > 0:
                on = ineq & (np.abs(y) > 1e-9 * max(big, float(np.abs(y).max())))
                side[on & (y > 0)] = 1
                side[on & (y < 0)] = -1
        return side

    def _responses(self, rows: NDArray) -> NDArray:
        """Columns ``K0^{-1} [a_i; 0]`` of the equality-constrained KKT matrix ``K0`` for the
        inequality rows ``rows``, computed once per row."""
        new = [int(i) for i in rows if int(i) not in self._resp]
        if new:
            n = self.qp.q.size
            rhs = np.zeros((n + self._n_eq, len(new)))
            rhs[:n] = self._Arows[new].toarray().T
            cols = self._K0.solve(rhs)
            for k, i in enumerate(new):
                self._resp[i] = cols[:, k]
        return np.column_stack([self._resp[int(i)] for i in rows])

    def _factor_equalities(self) -> None:
        """The sparse LU factorization of the equality rows' KKT matrix ``K0`` (False when it
        is singular), and ``K0^{-1}`` of the right-hand sides of ``(c, x0)``."""
        qp = self.qp
        n, eq = qp.q.size, self._eq_rows
        E = self._Arows[eq]
        K = sp.bmat([[self._Pfull, E.T], [E, None]], format="csc")
        try:
            self._K0 = splu(K, permc_spec="COLAMD")
        except RuntimeError:  # exactly singular: dependent equality rows
            self._K0 = False
        else:
            # the equality-constrained optimum is linear in (c, x0) when the only
            # equality rows are the initial state and the dynamics: K0^{-1} of its
            # n_c + n_x right-hand sides, once
            a, b = qp.rows["dynamics"]
            nc, nx = qp.c.size, qp.n_state
            if self._n_eq == b:
                rhs = np.zeros((n + self._n_eq, nc + nx))
                rhs[:n, :nc] = -(qp.q_map * self.scale).toarray()
                rhs[n + a: n + b, :nc] = qp.dyn_map
                rhs[n: n + nx, nc:] = np.eye(nx)
                self._Z0 = self._K0.solve(rhs)

    def _predict(self, rounds: int = 50) -> tuple[NDArray, NDArray] | None:
        """The prediction of the optimum: the KKT solution of the QP with the last solution's
        active rows held at their bounds, corrected by primal-dual active-set steps (rows it
        violates are added at the violated bound, rows whose multiplier changed sign are freed)
        until it is consistent. The equality rows' KKT matrix ``K0`` is factorized once (sparse
        LU); active rows enter through their Schur complement, so a step that changes a few
        rows costs a few solves. None when a matrix is singular."""
        qp = self.qp
        n, eq = qp.q.size, self._eq_rows
        if self._K0 is None:
            self._factor_equalities()
        if self._K0 is False:
            return None
        if self._Z0 is not None:
            sol0 = self._Z0 @ np.r_[qp.c, qp.l[:qp.n_state]]
        else:
            sol0 = self._K0.solve(np.r_[-qp.q * self.scale, qp.l[eq]])
        x0, ye0 = sol0[:n], sol0[n:]
        if self._n_ineq == 0:
            y = np.zeros(qp.l.size)
            y[eq] = ye0
            return x0, y
        side = self._side()
        tol_u = 1e-9 * (1.0 + np.abs(np.where(np.isfinite(qp.u), qp.u, 0.0)))
        tol_l = 1e-9 * (1.0 + np.abs(np.where(np.isfinite(qp.l), qp.l, 0.0)))
        y = np.zeros(qp.l.size)
        x = x0
        for _ in range(rounds):
            act = np.flatnonzero((side == 1) | (side == -1))
            y[:] = 0.0
            if act.size:
                R = self._responses(act)
                G = self._Arows[act] @ R[:n]
                bnd = np.where(side[act] < 0, qp.l[act], qp.u[act])
                try:
                    yc = np.linalg.solve(G, self._Arows[act] @ x0 - bnd)
                except np.linalg.LinAlgError:  # dependent active rows
                    return None
                x = x0 - R[:n] @ yc
                y[eq] = ye0 - R[n:] @ yc
                y[act] = yc
            else:
                x = x0
                y[eq] = ye0
            if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
                return None
            Av = self._Arows @ x
            free = side == 0
            up = free & (Av > qp.u + tol_u)
            lo = free & (Av < qp.l - tol_l)
            ytol = 1e-12 * float(np.abs(y).max())
            wrong = ((side == 1) & (y < -ytol)) | ((side == -1) & (y > ytol))
            if not (up.any() or lo.any() or wrong.any()):
                break
            side = side.copy()
            side[up], side[lo], side[wrong] = 1, -1, 0
        return x, y

    def solve(self) -> CycleQPResult:
        """Re-solve the QP with the current data (see the class docstring)."""
        t0 = _time.perf_counter()
        pred = self._predict() if self.predict else None
        if pred is not None:
            self._m.warm_start(x=pred[0], y=pred[1])
        res = self._m.solve(raise_error=False)
        status = osqp_status(res.info.status_val, res.info.status)
        qp = self.qp
        N = self.n_steps
        if status.success:
            x = np.array(res.x, float)
            y = np.array(res.y, float)
            self._x, self._y = x, y
            X, U = qp.split(x)
            Av = qp.A @ x
            prim = float(np.max(np.maximum(np.maximum(qp.l - Av, Av - qp.u), 0.0)))
            cost = self._cost(X, U)
        else:
            x = np.full(qp.q.size, np.nan)
            y = np.full(qp.l.size, np.nan)
            X, U = np.full((qp.n_state, N + 1), np.nan), np.full(N, np.nan)
            prim, cost = float("nan"), float("nan")
        self.last = CycleQPResult(
            status=status, message=f"OSQP: {res.info.status} after {res.info.iter} iterations",
            impact_time=self.impact_time, target=qp.c[:-1].copy(), states=X, inputs=U,
            cost=cost, iterations=int(res.info.iter), solve_time=_time.perf_counter() - t0,
            primal_residual=prim, predicted=pred is not None, x=x, y=y / self.scale)
        return self.last

    def _cost(self, X: NDArray, U: NDArray) -> float:
        """Eq 7 on the grid through the factors of the stage and terminal weights."""
        N, n_imp = self.n_steps, min(self.grid.n_impact, self.n_steps)
        c = self.qp.c
        nx = self.qp.n_state
        nz = nx + c.size
        zu = np.empty((N, nz + 1))
        zu[:, :nx] = X[:, :N].T
        zu[:, nx:nz] = c
        zu[:, nz] = U
        total = float(np.sum((zu[:n_imp] @ self._F[0].T) ** 2)
                      + np.sum((zu[n_imp:] @ self._F[1].T) ** 2))
        return total + float(np.sum((self._F_term @ np.r_[X[:, N], c]) ** 2))

    def solution(self) -> CycleSolution:
        """The last solve as a :class:`~ocbounce.results.solution.CycleSolution` of the current
        statement, checked like the backend's (:meth:`Backend.certify`). With an imposed
        target the solution reports no Eq 6 target (its ``extras["target"]`` is the imposed
        one).

        Raises
        ------
        ProblemError
            If :meth:`solve` has not been called.
        """
        r = self.last
        if r is None:
            raise ProblemError("solution", None, "call solve() first")
        dt = self.grid.dt
        if not r.success:
            sol = self._backend.failure(self.problem, r.status, r.message, 0.0, r.solve_time)
            return sol
        s = SolvedQP(self.qp, r.x, r.y, r.status, r.message, r.iterations, r.cost,
                    r.solve_time)
        extras = {"impact_times": np.array([r.impact_time]), "cost_curve": np.array([r.cost]),
                  "n_qp": 1, "total_iterations": r.iterations, "certified": True,
                  "predicted": r.predicted}
        sol = grid_solution("osqp", self.problem, self.grid, s, r.status, r.message, 0.0,
                             r.solve_time, extras,
                             impact_time_range=(self.n_steps * dt, self.n_steps * dt),
                             report_target=not self._imposed)
        return self._backend.certify(self.problem, sol, self.options)
