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


from ocbounce.backends.collocation.backend import CollocationBackend
from ocbounce.backends.collocation.options import (
    IPOPT_STATUS,
    WARM_LINEAR_ALGEBRA,
    CollocationOptions,
)
from ocbounce.numerics.nlp import collocation_coefficients, quadrature_weights

__all__ = ["CollocationOptions", "CollocationBackend", "collocation_coefficients",
           "quadrature_weights", "IPOPT_STATUS", "WARM_LINEAR_ALGEBRA"]
