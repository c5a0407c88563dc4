r"""The ``osqp`` backend: the cycle as a sparse QP in OSQP, with constraints, free time and MPC.

On the same zero-order-hold grid as ``lqg`` (:func:`ocbounce.numerics.discretize.cycle_grid`), the
racket states :math:`x_0..x_N` and inputs :math:`u_0..u_{N-1}` are the variables, the dynamics
are equality rows, and the constant part of the augmented state (the target and the constant 1)
is folded into the linear term:

.. math::
    \min_v \tfrac12 v^\top P v + q^\top v + \text{const}\quad
    \text{s.t.}\quad l \le A v \le u,

assembled directly in ``scipy.sparse`` CSC form (no modeling layer in the hot path). ``q``, the
constant and the right-hand side of the dynamics rows are linear in ``c = [r_des, r_dot_des,
1]`` (:attr:`CycleQP.q_map`, :attr:`CycleQP.dyn_map`), so a new target or initial state is a new
``q``/``l``/``u`` of the same matrices: :class:`CycleQPSolver` re-solves the same OSQP problem.

**What the backend adds to lqg.** Constraints Riccati cannot handle: any constraint of the
statement that is affine in the racket state and input (bounds on the force, input or racket
position, and the hybrid no-early-contact constraint :math:`r(t) \le b(t) - margin` before the
impact, whose right-hand side moves with the ball of Eq 1).

**Free time.** A search over the grid horizons of the admissible range (the ball's descending
branch, as in ``lqg``). The default, ``search="bound"``, is a branch and bound that is exact
over the grid. Every horizon has two kinds of lower bounds of its constrained QP:

* the unconstrained optimum (one Riccati sweep gives it for every horizon, on a stable cost);
* the Lagrangian dual bound :math:`g_N(y) = \min_{v:\,\text{dynamics}} f_N(v) +
  y^+{}^\top(Cv - u) + y^-{}^\top(l - Cv) \le QP(N)` for *any* multipliers ``y`` (weak
  duality). Once a QP is solved, its constraint multipliers are carried to every other horizon
  (at the same grid times, and at the same times before the impact) and :math:`g_N` is
  computed for all of them at once by an affine Riccati recursion (the quadratic part is the
  unconstrained sweep's) and a forward pass that sums the non-negative stage costs, so nothing
  cancels (:class:`LagrangianBounds`). At the QP's own horizon the bound is its optimum
  (strong duality), and nearby it stays tight.

The horizons are solved in increasing order of their best bound until the next bound is not
below the best QP cost found: every horizon left out provably costs more. Without constraints
the first bound is the QP's own optimum and one to three QPs are solved. With the clearance "5
cm until 0.1 s before the impact" (``no_early_contact(sym, margin=0.05, end=0.1)``) the
unconstrained bounds rule out no horizon at g1 and g4 (the clearance multiplies the cost 150-
to 860-fold), while the dual bounds of the first QP rule out all but at most one other.
``"coarse_to_fine"`` (every ``stride``-th horizon, then around the best one) and
``"exhaustive"`` (every horizon) are kept for comparison; they are not certified.

**QP solvers.** ``qp_solver="auto"`` (default) solves a QP with inequality rows with the
interior-point solver Clarabel and one without with OSQP (ADMM), and hands a QP on which
OSQP has not converged after ``switch_iter`` iterations to Clarabel; ``"osqp"`` and
``"clarabel"`` force one. An active clearance is hard for ADMM and easy for an
interior-point method: ``python benchmarks/bench_osqp.py`` prints the iterations and seconds
per QP of both on the search above, and that they reach the same
T* and cost (to 3e-9): 31,000-54,000 OSQP iterations (5-13 s) per QP at g1 and g4 against
12-13 Clarabel iterations (0.13-0.14 s), on a loaded 2-core machine.

**Warm starts.** A QP with no constraint rows (the initial state and the dynamics only)
starts from its exact optimum, primal and dual (:func:`riccati_start`: the closed loop of the
search's Riccati gains, and the costates from the stationarity of the Lagrangian), and OSQP
accepts it after its first iteration: its termination test checks the primal and dual
residuals on the QP's own matrices (to ``eps_abs``, ``eps_rel``), so the sparse QP, built
independently of the sweep, still verifies the Riccati optimum (a wrong start would cost
iterations, not the answer). A QP with constraint rows starts from the nearest horizon OSQP
solved (cold for the first); the unconstrained optimum was not a reliably better start there
(see :meth:`FreeTimeSearch.solve_qp`).
``settings={"warm_starting": False}`` gives OSQP's cold start (~55 iterations on the paper's
cycles).

**Settings, measured.** With costs ~1e-4 to 1e-6, OSQP's default tolerances (1e-3) stop far
from the optimum; the defaults here are ``eps_abs = eps_rel = 1e-10`` (Clarabel: the same gap
and feasibility tolerances) with the objective scaled so that the largest entry of ``P`` is 1,
which on the paper's cycles converges in ~50-80 ADMM iterations to ~1e-12 relative cost of the
Riccati solution. Polishing is off by default: on this problem it was measured to *degrade*
the trajectory (racket states off by ~2e-5 m after polishing a 1e-8 solution, against ~1e-9
without). rho is re-estimated every 25 iterations (``adaptive_rho_interval = 25``): with an
active clearance the QP at T* needed 45,000-68,000 iterations at g1 and g4 with OSQP's own rho
interval and 31,000-49,000 with this one, with the same answer (``bench_osqp.py --slow``).

**Parametric re-solve.** :class:`CycleQPSolver` sets up the QP of one horizon once and
re-solves it for new targets, initial states or ball states by updating ``q``, ``l`` and
``u`` of the same OSQP object, warm-started from an active-set prediction (see the class).

**MPC.** :class:`ShrinkingHorizonMPC` is a closed-loop controller for the simulation: the
horizon shrinks to the planned impact and the QP is re-solved every ``resolve_every`` steps
from the measured state, by updating the constraint bounds of the *same* OSQP problem (no
rebuild) and warm-starting from the previous solution.
"""


from ocbounce.backends.osqp.backend import OSQPBackend
from ocbounce.backends.osqp.controller import OSQPController
from ocbounce.backends.osqp.mpc import ShrinkingHorizonMPC
from ocbounce.backends.osqp.options import OSQPOptions
from ocbounce.backends.osqp.parametric import CycleQPResult, CycleQPSolver
from ocbounce.backends.osqp.qp import CycleQP, build_cycle_qp, riccati_start
from ocbounce.backends.osqp.solvers import clarabel_status, osqp_status
from ocbounce.numerics.qp.bounds import BOUND_RTOL, LagrangianBounds

__all__ = ["OSQPOptions", "OSQPBackend", "CycleQP", "build_cycle_qp", "CycleQPSolver",
           "CycleQPResult", "LagrangianBounds", "ShrinkingHorizonMPC", "osqp_status",
           "clarabel_status", "OSQPController", "riccati_start", "BOUND_RTOL"]
