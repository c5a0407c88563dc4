r"""The ``cvxpy`` backend: the cycle QP of the ``osqp`` backend, modeled in cvxpy.

The same problem as ``osqp`` (and on the same zero-order-hold grid as ``lqg``,
:func:`ocbounce.numerics.discretize.cycle_grid`): racket states :math:`x_0..x_N` and inputs
:math:`u_0..u_{N-1}` are the variables, the exactly discretized plant (Eqs 8-9) is an equality
constraint per phase, and the cost of Eq 7 on the grid is a sum of squares through a factor
:math:`F^\top F = W` of each stage and terminal weight,

.. math::
    \min_{x,u}\ \sum_{k<N} \|F_k [x_k; c; u_k]\|^2 + \|F_f [x_N; c]\|^2
    \quad\text{s.t.}\quad x_{k+1} = A_k [x_k; c] + B_k u_k,\ x_0 = \bar x_0,\
    l \le a_i^\top [x_k; u_k] \le u,

with :math:`c = [r_{des}, \dot r_{des}, 1]` (Eq 6 at :math:`T = N dt`). The model is written
independently of the osqp backend's hand-assembled matrices (its own dynamics blocks, its own
least-squares cost, its own constraint rows), so ``compare(problem, ["osqp", "cvxpy"])`` is a
real check of both.

**What cvxpy adds.** Any installed cvxpy solver (``solver="CLARABEL"`` by default, ``"OSQP"``,
``"SCS"``, ...), and convex constraints beyond the statement's affine ones:

* ``input_l1_bound``: :math:`\sum_k |u_k|\, dt \le` bound, the L1 norm of the held input
  (N s), an effort budget;
* ``input_max_bound``: :math:`\max_k |u_k| \le` bound (N);
* ``extra_constraints``: a callable ``f(x, u, info) -> list of cvxpy constraints`` on the
  state variable ``x`` (``(n_x, N + 1)``, rows ``r, r_dot, f``) and the input ``u``
  (``(n_u, N)``) of each horizon; ``info`` is a :class:`HorizonInfo` (grid times, ``dt``,
  ``N``, the impact-phase steps). The constraints must be DPP-compliant convex cvxpy
  constraints (a non-convex one is refused with cvxpy's reason). They are checked after the
  solve by cvxpy's own ``violation()`` (:data:`EXTRA_TOLERANCE`).

These extra constraints can only raise a horizon's cost, so the free-time bound below stays
valid with them.

**Parameters.** The target ``c`` and the initial state are cvxpy ``Parameter`` objects, and so
are the offsets of every constraint row (e.g. the ball's height in no early contact). A model
is compiled once per statement and horizon (cached by the statement's symbolic identity, the
horizon, the grid matrices, the constraint coefficients, the solver and the extra
constraints); a re-solve with new numbers (``problem.with_parameters(ball_position=...,
racket_position=...)``, ``impact_time=T``) only assigns the Parameters, and cvxpy reuses its
canonicalization. :func:`cycle_model` hands out that cvxpy model itself (variables,
Parameters and the solve options) for direct use; ``python benchmarks/bench_cvxpy.py`` times
both paths against the osqp backend's ``CycleQPSolver``.

**Free time.** ``search="bound"`` (default), exact over the grid: every grid horizon of the
admissible range has two kinds of lower bounds of its QP, the unconstrained optimum (one
Riccati sweep gives it for every horizon, :func:`ocbounce.numerics.riccati.horizon_costs`) and,
once a QP with active constraints is solved, the Lagrangian dual bound of its multipliers
carried to every other horizon (weak duality; computed for all horizons at once by
:class:`~ocbounce.numerics.qp.bounds.LagrangianBounds`, shared with the osqp backend, as is the
branch and bound, :func:`ocbounce.numerics.qp.search.branch_and_bound`). Horizons are solved in
increasing order of their best bound until the next bound is not below the best QP cost found
(relative slack :data:`BOUND_RTOL`): every horizon left out provably costs more, and the result is
``certified``. Without constraints one QP is solved; with the clearance "5 cm until 0.1 s
before the impact" one or two (``dual_bounds=False``: the unconstrained bounds rule out few
horizons and the search approaches a full scan). ``search="exhaustive"``: every horizon. The
status is ``OPTIMAL`` only when every horizon the bounds do not rule out was solved to
``optimal`` (or proved infeasible); otherwise it is ``INACCURATE`` (a usable answer, the grid
minimum not proven) and the message says why.

**Solver statuses** map to :class:`~ocbounce.results.solution.Status` (``optimal`` -> ``OPTIMAL``,
``optimal_inaccurate`` -> ``INACCURATE``, ``infeasible`` -> ``INFEASIBLE``, ``user_limit`` ->
``MAX_ITER``, a ``SolverError`` -> ``FAILED``), each with the solver's own words.
"""

from ocbounce.backends.cvxpy_qp.backend import CvxpyBackend, cycle_model
from ocbounce.backends.cvxpy_qp.model import CycleModel, clear_cache
from ocbounce.backends.cvxpy_qp.options import (
    EXTRA_TOLERANCE,
    QP_SOLVERS,
    CvxpyOptions,
    HorizonInfo,
    cvxpy_status,
    installed_solvers,
)
from ocbounce.numerics.qp.bounds import BOUND_RTOL

__all__ = ["CvxpyOptions", "CvxpyBackend", "HorizonInfo", "CycleModel", "cycle_model",
           "clear_cache", "installed_solvers", "cvxpy_status", "QP_SOLVERS", "BOUND_RTOL",
           "EXTRA_TOLERANCE"]
