"""A smooth non-quadratic effort term: only collocation accepts it.

lqg and osqp need quadratic terms and refuse, naming the term; collocation takes any smooth
expression.
"""

import ocbounce
from formulations import ronsse2010
from ocbounce import CostTerm, UnsupportedProblem

problem = ronsse2010.build(gravity="g7", signal_noise=0.0)
s = problem.symbols
effort = problem.with_cost_term(CostTerm("effort4", "running", s.u[0] ** 4, "w_effort4"),
                                w_effort4=1e-2)

for backend in ("lqg", "osqp"):
    try:
        ocbounce.solve(effort, backend)
    except UnsupportedProblem as e:
        print(f"{backend}: refused -> {e}")
    else:
        raise AssertionError(f"{backend} should refuse a quartic term")

sol = ocbounce.solve(effort, "collocation")
print(f"collocation: {sol.message}; T* = {sol.impact_time:.5f} s, "
      f"effort4 = {sol.cost_terms['effort4']:.3e}")
assert sol.success

# ocbounce.compare records the refusals instead of raising
print(ocbounce.compare(effort).refusals)
