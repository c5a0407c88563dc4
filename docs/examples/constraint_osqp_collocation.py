"""A constraint that only osqp and collocation accept: a force bound and a clearance.

lqg (Riccati) cannot honour constraints and says so; osqp and collocation do, and agree.
"""

import numpy as np

import ocbounce
from formulations import ronsse2010
from ocbounce import UnsupportedProblem
from ocbounce.statement.problem import bound, no_early_contact

problem = ronsse2010.build(gravity="g7", signal_noise=0.0)
free = ocbounce.solve(problem, "osqp")
f_max = 0.8 * np.abs(free.states[2]).max()  # 80 % of the unconstrained peak force
bounded = problem.with_constraint(bound(problem.symbols, "f", -f_max, f_max))

try:
    ocbounce.solve(bounded, "lqg")
except UnsupportedProblem as e:
    print("lqg:", e)

for backend in ("osqp", "collocation"):
    sol = ocbounce.solve(bounded, backend)
    print(f"{backend:12s} T* = {sol.impact_time:.4f} s, cost +"
          f"{100 * (sol.cost / free.cost - 1):.1f} %, peak |f| = "
          f"{np.abs(sol.states[2]).max():.4f} N (bound {f_max:.4f})")

# the hybrid constraint: the racket stays 5 cm below the ball until 10 ms before impact
clear = problem.with_constraint(no_early_contact(problem.symbols, margin=0.05, end=0.01))
print(ocbounce.compare(clear, ["osqp", "collocation"]).pairs[["pair", "dT_s", "ok"]])
