"""One QP with OSQP or Clarabel: statuses, settings, the solve, and the solution of a solved
horizon."""

from __future__ import annotations

import re
import time as _time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from ocbounce.backends.osqp.options import OSQPOptions
from ocbounce.backends.osqp.qp import (
    CycleQP,
    qp_terms,
)
from ocbounce.numerics.discretize import (
    CycleGrid,
)
from ocbounce.results.solution import CycleSolution, Status, ZOHInterpolant
from ocbounce.statement.problem import CycleProblem

CLARABEL_MAX_ITER = 500
"""Clarabel's iteration limit is ``min(max_iter, CLARABEL_MAX_ITER)`` (it needs 10-30)."""


def osqp_status(status_val: int, status: str) -> Status:
    """OSQP's status mapped to the package's vocabulary."""
    import osqp

    S = osqp.SolverStatus
    table = {
        S.OSQP_SOLVED: Status.OPTIMAL,
        S.OSQP_SOLVED_INACCURATE: Status.INACCURATE,
        S.OSQP_PRIMAL_INFEASIBLE: Status.INFEASIBLE,
        S.OSQP_PRIMAL_INFEASIBLE_INACCURATE: Status.INFEASIBLE,
        S.OSQP_MAX_ITER_REACHED: Status.MAX_ITER,
        S.OSQP_TIME_LIMIT_REACHED: Status.TIME_LIMIT,
    }
    try:
        return table.get(S(status_val), Status.FAILED)
    except ValueError:
        return Status.FAILED


_CLARABEL_STATUS = {
    "Solved": Status.OPTIMAL,
    "AlmostSolved": Status.INACCURATE,
    "PrimalInfeasible": Status.INFEASIBLE,
    "AlmostPrimalInfeasible": Status.INFEASIBLE,
    "MaxIterations": Status.MAX_ITER,
    "MaxTime": Status.TIME_LIMIT,
}


def clarabel_status(status: Any) -> Status:
    """Clarabel's status (its name, e.g. ``"Solved"``) in the package's vocabulary; a dual
    infeasibility (impossible for this bounded-below cost), a numerical error or a lack of
    progress is ``FAILED``."""
    return _CLARABEL_STATUS.get(str(status).split(".")[-1], Status.FAILED)


@dataclass
class SolvedQP:
    qp: CycleQP
    x: NDArray
    y: NDArray | None
    status: Status
    message: str
    iterations: int
    objective: float
    time: float
    solver: str = "osqp"
    terms: dict[str, float] | None = None  # the cost terms of x (qp_terms), when computed


_FOUND: dict[str, str] = {}
"""What :func:`clarabel_available` and :func:`new_osqp` found once (a failed look-up is
repeated: a package may be installed later)."""


def clarabel_available() -> bool:
    if "clarabel" in _FOUND:
        return True
    import importlib.util

    if importlib.util.find_spec("clarabel") is None:
        return False
    _FOUND["clarabel"] = "clarabel"
    return True


def new_osqp() -> Any:
    """An ``osqp.OSQP`` object with OSQP's default linear-algebra backend, looked up once per
    process (OSQP's own look-up tries to import its GPU and MKL backends on every call)."""
    import osqp

    if "osqp_algebra" not in _FOUND:
        _FOUND["osqp_algebra"] = osqp.default_algebra()
    return osqp.OSQP(algebra=_FOUND["osqp_algebra"])


def grid_solution(backend: str, problem: CycleProblem, grid: CycleGrid, r: SolvedQP,
                   status: Status, msg: str, setup: float, solve: float,
                   extras: Mapping[str, Any], *, on_bound: bool = False,
                   impact_time_range: tuple[float, float] | None = None,
                   search_range: tuple[float, float] | None = None,
                   report_target: bool = True) -> CycleSolution:
    """The :class:`CycleSolution` of a solved horizon (cost by term on the stable form)."""
    dt = grid.dt
    N = r.qp.n_steps
    X, U = r.qp.split(r.x)
    # the QP's terminal weights are the grid's (build_cycle_qp): the terms of the search hold
    terms = r.terms if r.terms is not None else qp_terms(r.qp, r.x)
    terms = {t.name: terms[t.name] for t in problem.cost_terms}
    cost = float(sum(terms.values()))
    T = N * dt
    duals = ({name: r.y[a:b] for name, (a, b) in r.qp.rows.items()
              if name not in ("initial", "dynamics", "mpc")} if r.y is not None else {})
    ex = {
        **extras,
        "n_steps": N,
        "iterations": r.iterations,
        "objective": r.objective,
        "target": r.qp.c[:-1].copy(),
        "constraint_duals": duals,
        "qp_x": r.x,
        "qp_solver": r.solver,
        "on_bound": on_bound,
    }
    if search_range is not None:
        ex.setdefault("admissible_impact_times", search_range)
    rng = impact_time_range if impact_time_range is not None else search_range
    return CycleSolution(
        backend=backend, status=status, message=msg, impact_time=T, cost=cost,
        cost_terms=terms, time=dt * np.arange(N + 1), states=X, inputs=U[None, :],
        setup_time=setup, solve_time=solve, extras=ex, problem_name=problem.name,
        dt=dt, grid_only=True, grid_impact_time=T,
        target=r.qp.c[:-1].copy() if report_target else None,
        landscape=(ex.get("impact_times", np.array([T])),
                   ex.get("cost_curve", np.array([r.objective]))),
        on_bound=on_bound, impact_time_range=rng, iterations=r.iterations,
        interpolant=ZOHInterpolant.on_grid(grid.model.A, grid.model.B, grid.n_impact, N,
                                           r.qp.c), problem=problem)


def qp_settings(o: OSQPOptions, qp: CycleQP) -> tuple[float, dict[str, Any]]:
    """Objective scale and OSQP settings for a QP."""
    scale = o.objective_scale
    if scale is None:
        m = float(np.abs(qp.P.data).max()) if qp.P.nnz else 1.0
        scale = 1.0 / m if m > 0 else 1.0
    # The cycle cost is a sum of PSD terms, bounded below, so the QP is never dual
    # infeasible; with the tiny curvature of the energy term, OSQP's default certificate
    # tolerance (1e-4) was seen to report a false dual infeasibility: it is disabled.
    # rho is re-estimated every 25 iterations (OSQP's automatic interval came out at 50
    # here): 1.4x fewer iterations on the QP at T* with an active clearance constraint at
    # g1 and g4 (see the module docstring).
    st = dict(eps_abs=o.eps_abs, eps_rel=o.eps_rel, max_iter=o.max_iter,
              polishing=o.polishing, verbose=False, check_termination=5,
              eps_dual_inf=1e-15, adaptive_rho_interval=25)
    st.update(dict(o.settings))
    return scale, st

def solve_osqp(qp: CycleQP, o: OSQPOptions, warm: NDArray | None = None,
              time_limit: float | None = None, max_iter: int | None = None,
              warm_y: NDArray | None = None, exact_start: bool = False) -> SolvedQP:
    """One QP with OSQP (``max_iter`` overrides the option's limit).

    ``warm`` and ``warm_y`` are a primal and dual start (``warm_y`` for the unscaled QP,
    OSQP's sign convention). With ``exact_start`` (the start is the QP's optimum:
    :func:`riccati_start` of a QP without constraint rows) termination is checked every
    iteration and the problem is not equilibrated, unless ``settings`` says otherwise, so
    that OSQP checks the start's residuals after its first iteration and stops.
    """

    scale, st = qp_settings(o, qp)
    if time_limit is not None:
        st["time_limit"] = max(float(time_limit), 1e-3)
    if max_iter is not None:
        st["max_iter"] = int(max_iter)
    if exact_start:
        # confirm the start at once; OSQP's equilibration (scaling) only speeds up
        # iterations, which a confirmed start does not need (setup 2 ms faster at g1)
        for k, val in (("check_termination", 1), ("scaling", 0)):
            if k not in o.settings:
                st[k] = val
    t0 = _time.perf_counter()
    m = new_osqp()
    m.setup(qp.P * scale, qp.q * scale, qp.A, qp.l, qp.u, **st)
    if warm is not None:
        m.warm_start(x=warm, y=None if warm_y is None else warm_y * scale)
    res = m.solve(raise_error=False)
    elapsed = _time.perf_counter() - t0
    status = osqp_status(res.info.status_val, res.info.status)
    x = np.array(res.x, float) if status.success else np.full(qp.q.size, np.nan)
    y = np.array(res.y, float) / scale if status.success else None
    terms = qp_terms(qp, x) if status.success else None
    obj = float(sum(terms.values())) if terms is not None else float("nan")
    return SolvedQP(qp, x, y, status, f"OSQP: {res.info.status} after {res.info.iter} "
                   "iterations", int(res.info.iter), obj, elapsed, "osqp", terms)

def solve_clarabel(qp: CycleQP, o: OSQPOptions,
                       time_limit: float | None = None) -> SolvedQP:
    """One QP with Clarabel: ``l = u`` rows as a zero cone, finite one-sided bounds as a
    non-negative cone; its multipliers returned in OSQP's convention."""
    import clarabel

    scale = qp_settings(o, qp)[0]
    t0 = _time.perf_counter()
    eq = qp.l == qp.u
    iu = np.flatnonzero(~eq & np.isfinite(qp.u))
    il = np.flatnonzero(~eq & np.isfinite(qp.l))
    ie = np.flatnonzero(eq)
    Ar = qp.A.tocsr()
    A = sp.vstack([Ar[ie], Ar[iu], -Ar[il]], format="csc")
    b = np.r_[qp.l[ie], qp.u[iu], -qp.l[il]]
    cones = [clarabel.ZeroConeT(ie.size)]
    if iu.size + il.size:
        cones.append(clarabel.NonnegativeConeT(iu.size + il.size))
    st = clarabel.DefaultSettings()
    st.verbose = False
    st.tol_gap_abs, st.tol_gap_rel, st.tol_feas = o.eps_abs, o.eps_rel, o.eps_abs
    st.max_iter = min(o.max_iter, CLARABEL_MAX_ITER)
    if time_limit is not None:
        st.time_limit = max(float(time_limit), 1e-3)
    res = clarabel.DefaultSolver((qp.P * scale).tocsc(), qp.q * scale, A, b, cones,
                                 st).solve()
    elapsed = _time.perf_counter() - t0
    status = clarabel_status(res.status)
    if status.success:
        x = np.array(res.x, float)
        z = np.array(res.z, float) / scale
        y = np.zeros(qp.l.size)
        y[ie] = z[: ie.size]
        np.add.at(y, iu, z[ie.size: ie.size + iu.size])
        np.add.at(y, il, -z[ie.size + iu.size:])
        terms = qp_terms(qp, x)
        obj = float(sum(terms.values()))
    else:
        x, y, obj, terms = np.full(qp.q.size, np.nan), None, float("nan"), None
    words = re.sub(r"(?<!^)([A-Z])", r" \1", str(res.status).split(".")[-1]).lower()
    return SolvedQP(qp, x, y, status, f"Clarabel: {words} after {res.iterations} "
                   "iterations", int(res.iterations), obj, elapsed, "clarabel", terms)
