r"""The ``lqg`` backend: finite-horizon LQG with signal-dependent noise and an exact free-time scan.

The plant and the quadratic cost are derived from the symbolic statement
(:func:`ocbounce.numerics.discretize.linear_quadratic`), discretized by zero-order hold on a grid of
``dt`` (2 ms by default, as in the paper), and solved by the Riccati recursion of Todorov (2005)
for control-multiplicative noise with a fully observed racket state (Eqs 10-11):

.. math::
    z_{t+1} = A z_t + B(u_t + c\,u_t\varepsilon_t),\quad
    H_t = R + (1 + c^2) B^\top S_{t+1} B,\quad
    L_t = H_t^{-1}(B^\top S_{t+1} A + N^\top),

    S_t = Q + A^\top S_{t+1} A - (B^\top S_{t+1} A + N^\top)^\top L_t,\qquad u_t = -L_t z_t.

**Free time.** The target enters as constant states and the plant is time-invariant after the
impact phase, so the cost-to-go with *j* free steps remaining, :math:`S^{(j)}`, is the same for
every horizon. One backward sweep gives :math:`S^{(j)}` for all *j*; the cost of the horizon
:math:`T_N = N\,dt` is then :math:`Q(T_N) = z_0(T_N)^\top S_0^{(N)} z_0(T_N)`, where
:math:`S_0^{(N)}` applies the ``impact_duration/dt`` impact-phase steps to
:math:`S^{(N - n_{imp})}` and :math:`z_0(T_N)` holds the target of Eqs 1 and 6 for that
impact time. Every grid horizon of the admissible range is evaluated and the global minimum
taken (the paper's outer loop, done exactly); optional sub-grid refinement inserts one partial
step of length :math:`\delta \in (0, dt)` right after the impact phase, which makes
:math:`Q(T)` continuous in ``T``, and minimizes it between the grid neighbours of the minimum:
Brent's method to ``refine_tol``, then the local minimum of a least-squares cubic through
:math:`Q` on a fixed stencil about Brent's point (:func:`_polish`). Near its minimum
:math:`Q(T)` is flat to within its rounding noise over ~1e-8 s, so Brent's answer depends on
the last bits of the arithmetic; the fit averages the noise out and makes ``T*`` reproducible
to ~1e-11 s by any implementation of the same mathematics (``benchmarks/bench_lqg.py`` checks
1e-9 s against two of them).

**Speed.** The loops over steps (the sweep, the impact phase of every candidate at once, the
sub-grid forms with their partial step, the forward moments) are compiled kernels of
:mod:`ocbounce.numerics.riccati`, and the small matrix exponentials of the grid run on one BLAS
thread.

**Expected cost.** With no additive noise, the expected cost of the optimal policy is
:math:`z_0^\top S_0 z_0`. Optimal costs are ~1e-4 to 1e-6 while the entries of
:math:`z_0 z_0^\top` are ~1e-2, so this quadratic form cancels digits; the reported
:attr:`CycleSolution.cost` is instead the sum of the expected stage costs along the trajectory
(exact policy evaluation, every term non-negative), and the quadratic form is kept in
``extras["quadratic_form_cost"]`` as a check.
"""


from ocbounce.backends.lqg.backend import LQGBackend
from ocbounce.backends.lqg.controller import LQGController
from ocbounce.backends.lqg.options import LQGOptions
from ocbounce.numerics.riccati import (
    PolicyEvaluation,
    backward_sweep,
    evaluate_policy,
    monte_carlo_cost,
    riccati_step,
)

__all__ = [
    "LQGOptions",
    "LQGBackend",
    "riccati_step",
    "backward_sweep",
    "PolicyEvaluation",
    "evaluate_policy",
    "monte_carlo_cost",
    "LQGController",
]
