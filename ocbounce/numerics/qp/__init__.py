"""The pieces of the cycle QP shared by the QP backends (``osqp``, ``cvxpy``).

* :mod:`~ocbounce.numerics.qp.constraints`: the statement's affine constraints compiled once
  and evaluated as rows on ``[x_k; u_k]`` at the grid nodes of a horizon;
* :mod:`~ocbounce.numerics.qp.bounds`: lower bounds of the QPs of many horizons at once (the
  unconstrained Riccati optimum and the Lagrangian dual bound of a solved horizon's
  multipliers);
* :mod:`~ocbounce.numerics.qp.search`: the branch and bound over the grid horizons that these
  bounds certify.
"""
