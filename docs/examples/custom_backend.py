"""Plug in a custom backend: dense least squares on the lqg grid, checked against the rest.

A backend declares its name, the modules it needs, a typed options dataclass and its
capabilities (what it handles, as data: the generic refusals, `compare`'s checks, the CLI's
`ocbounce backends` and the documentation tables follow from them); `register_backend` makes it
available to `solve` and `compare`. This file is the whole backend.
"""

from dataclasses import dataclass

import numpy as np

import ocbounce
from formulations import ronsse2010
from ocbounce.backends import Backend, register_backend
from ocbounce.backends.base import Capabilities
from ocbounce.numerics.discretize import augmented_initial_state, cycle_grid, trajectory_cost_terms
from ocbounce.results.solution import CycleSolution, Status, ZOHInterpolant


@dataclass(frozen=True)
class DenseOptions:
    dt: float = 0.002
    cost_discretization: str = "exact"
    impact_time: float | None = None


@register_backend
class DenseLeastSquares(Backend):
    """Fixed-horizon LQ problems solved by dense linear algebra, scanning every grid T."""

    name = "dense"
    requires = ("numpy",)
    Options = DenseOptions
    description = "dense least squares on the lqg grid (an example backend)"
    # deterministic, unconstrained, linear-quadratic (the defaults); exact on its grid, so
    # compare holds it to lqg and osqp at solver precision, re-solving at a common T* through
    # impact_time
    capabilities = Capabilities(fixed_impact_time="impact_time", grid_exact=True,
                                grid_step_option="dt", interpolant="zoh")

    def _solve_horizon(self, problem, grid, N):
        steps = grid.steps(N)
        z0 = augmented_initial_state(problem, N * grid.dt)[0]
        nz = z0.size
        # the prediction matrices: z_t = Phi_t z0 + G_t U (G_t's columns from t on are zero)
        Phi, G = np.empty((N + 1, nz, nz)), np.zeros((N + 1, nz, N))
        Phi[0] = np.eye(nz)
        for t, st in enumerate(steps):
            Phi[t + 1] = st.A @ Phi[t]
            G[t + 1, :, :t] = st.A @ G[t, :, :t]
            G[t + 1, :, t] = st.B[:, 0]
        # cost = sum_t [z_t; u_t]' W_t [z_t; u_t] + z_N' Wf z_N = U'HU + 2g'U + const,
        # with W_t = [[Wzz, wzu], [wzu', wuu]] and u_t = U[t]
        W = np.array([st.W for st in steps])
        Wzz, wzu, wuu = W[:, :nz, :nz], W[:, :nz, nz], W[:, nz, nz]
        X = Phi @ z0  # the free response, (N + 1, nz)
        WG = Wzz @ G[:N]
        Gs, WGs = G[:N].reshape(N * nz, N), WG.reshape(N * nz, N)  # stacked over t
        cross = (G[:N] * wzu[:, :, None]).sum(axis=1)  # row t: G_t' wzu_t
        H = Gs.T @ WGs + cross + cross.T + np.diag(wuu)
        g = WGs.T @ X[:N].ravel() + (wzu * X[:N]).sum(axis=1)
        Wf = grid.model.terminal_total
        H += G[N].T @ Wf @ G[N]
        g += G[N].T @ Wf @ X[N]
        U = np.linalg.solve(H, -g)
        Z = X + G @ U
        return U, Z, steps

    def _solve(self, problem, o, warm_start):
        grid = cycle_grid(problem, o.dt, cost=o.cost_discretization, include_noise=False)
        lo, hi = problem.admissible_impact_times()
        N_lo, N_hi = int(np.ceil(lo / o.dt)), int(hi / o.dt)
        results = {}

        def cost(N):
            if N not in results:
                U, Z, steps = self._solve_horizon(problem, grid, N)
                terms = trajectory_cost_terms(steps, Z, U, grid.model.terminal)
                results[N] = (sum(terms.values()), N, U, Z, terms)
            return results[N][0]

        if o.impact_time:
            cost(round(o.impact_time / o.dt))
        else:  # every 10th grid horizon, then every horizon around the best one
            best = min(range(N_lo, N_hi + 1, 10), key=cost)
            min(range(max(N_lo, best - 9), min(N_hi, best + 9) + 1), key=cost)
        J, N, U, Z, terms = min(results.values(), key=lambda r: r[0])
        m = grid.model
        return CycleSolution(backend=self.name, status=Status.OPTIMAL, message="solved",
                             impact_time=N * o.dt, cost=J, cost_terms=terms,
                             time=o.dt * np.arange(N + 1), states=Z[:, :3].T,
                             inputs=U[None, :], dt=o.dt, grid_only=True, target=Z[0, 3:5],
                             interpolant=ZOHInterpolant.on_grid(m.A, m.B, grid.n_impact, N,
                                                                Z[0, 3:]))


problem = ronsse2010.build(gravity="g7", signal_noise=0.0)
print(ocbounce.available_backends())
sol = ocbounce.solve(problem, "dense")
print(sol)
# same grid and horizon as lqg and osqp: the comparison checks them to solver precision
comparison = ocbounce.compare(problem, ["lqg", "osqp", "dense"])
print(comparison.pairs[["pair", "dT_s", "dcost_rel", "same_horizon_rel", "ok"]])
assert comparison.ok
