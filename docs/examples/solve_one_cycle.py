"""Solve one cycle with each backend and compare them."""

import ocbounce
from formulations import ronsse2010

problem = ronsse2010.build(gravity="g4")  # Table 1 condition, Table 2 parameters
sol = ocbounce.solve(problem, "lqg")  # signal-dependent-noise LQG, exact free-time scan
print(f"T* = {sol.impact_time * 1e3:.2f} ms, expected cost {sol.cost:.4e}")
print({k: f"{v:.3e}" for k, v in sol.cost_terms.items()})

# The deterministic cycle, solved by every backend and checked for agreement
comparison = ocbounce.compare(problem)
print(comparison.pairs[["pair", "dT_s", "dcost_rel", "ok"]])
assert comparison.ok
