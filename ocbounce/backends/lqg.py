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

from __future__ import annotations

import math
import time as _time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ocbounce._validate import option_bool, option_choice, option_float, option_int
from ocbounce.backends.base import (
    Backend,
    Capabilities,
    Controller,
    NoiseHandling,
    Plan,
    make_options,
    on_bound_note,
    register_backend,
)
from ocbounce.errors import ProblemError, UnsupportedProblem
from ocbounce.numerics.discretize import (
    CycleGrid,
    DiscreteStep,
    LinearQuadraticModel,
    augmented_initial_state,
    augmented_layout,
    cycle_grid,
    linear_quadratic,
    split_horizon,
)
from ocbounce.numerics.grid import (
    check_horizon,
    check_impact_time,
    fixed_grid_horizon,
    grid_horizons,
)
from ocbounce.numerics.riccati import (
    HorizonCosts,
    PartialStepModel,
    PolicyEvaluation,
    RiccatiBreakdown,
    backward_sweep,
    compiled_planner,
    evaluate_policy,
    head_recursion,
    horizon_costs,
    horizon_forms,
    monte_carlo_cost,
    riccati_step,
)
from ocbounce.results.solution import CycleSolution, Status, ZOHInterpolant
from ocbounce.statement.problem import CycleProblem, admissible_range

_Singular = RiccatiBreakdown  # the controller's name for a breakdown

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


@dataclass(frozen=True)
class LQGOptions:
    """Options of the ``lqg`` backend.

    Parameters
    ----------
    dt
        Time step (s) of the zero-order-hold grid; must divide ``impact_duration``.
    cost_discretization
        ``"per_step"`` (default, the paper's method: each running term sampled at the step
        start, times dt) or ``"exact"`` (integrated exactly over each step, Van Loan).
    signal_noise
        Include the signal-dependent noise (``c`` of Eq 10) in the recursion (default True);
        False gives the deterministic finite-horizon LQR.
    refine
        Refine ``T*`` below the grid (default True).
    refine_tol
        Absolute tolerance (s) of the Brent stage of the refinement; the cubic fit that follows
        locates ``T*`` to ~1e-11 s on the paper's cycles.
    impact_time
        Solve for this fixed impact time (s) instead of searching; with ``refine=False`` it is
        rounded to the grid.
    estimator
        With a sensory channel (:attr:`CycleProblem.observation`): the information pattern of
        the estimator, ``"current"`` (default: the estimate of the current state given the
        observations up to now; tends to the fully observed law as the observation noise
        vanishes) or ``"predictor"`` (Todorov 2005's one-step predictor: the input uses the
        observations up to the previous step). See :mod:`ocbounce.numerics.estimation`.
    estimation_tol, estimation_max_iter
        Convergence of the iteration of the control law and the filter (relative change of
        the expected cost) and its iteration cap, per horizon.
    estimation_search
        ``"bound"`` (default): branch and bound over the grid horizons with the fully observed
        optimum as lower bound (the same T* as solving every horizon); ``"scan"``: solve every
        horizon.
    """

    dt: float = 0.002
    cost_discretization: Literal["per_step", "exact"] = "per_step"
    signal_noise: bool = True
    refine: bool = True
    refine_tol: float = 1e-7
    impact_time: float | None = None
    estimator: Literal["current", "predictor"] = "current"
    estimation_tol: float = 1e-12
    estimation_max_iter: int = 100
    estimation_search: Literal["bound", "scan"] = "bound"

    def __post_init__(self) -> None:
        option_float("dt", self.dt, positive=True)
        option_choice("estimator", self.estimator, ("current", "predictor"))
        option_float("estimation_tol", self.estimation_tol, positive=True, maximum=1.0)
        option_int("estimation_max_iter", self.estimation_max_iter, minimum=1, maximum=10_000)
        option_choice("estimation_search", self.estimation_search, ("bound", "scan"))
        option_choice("cost_discretization", self.cost_discretization, ("per_step", "exact"))
        option_bool("signal_noise", self.signal_noise)
        option_bool("refine", self.refine)
        option_float("refine_tol", self.refine_tol, positive=True, maximum=1.0)
        option_float("impact_time", self.impact_time, positive=True, allow_none=True)


# --------------------------------------------------------------------------------------------
# The cycle on the grid
# --------------------------------------------------------------------------------------------


@register_backend
class LQGBackend(Backend):
    """Finite-horizon LQG with signal-dependent noise (Todorov 2005) and an exact scan of T."""

    name = "lqg"
    requires = ("numpy", "scipy", "casadi")
    Options = LQGOptions
    description = ("finite-horizon LQG, signal-dependent noise, one Riccati sweep for every "
                   "impact time on the grid")
    capabilities = Capabilities(
        noise=NoiseHandling.MODELLED, fixed_impact_time="impact_time", controller=True,
        grid_exact=True, grid_step_option="dt", interpolant="zoh",
        compare_options={"cost_discretization": "exact"}, observation=True)
    _lq: tuple[CycleProblem, LinearQuadraticModel] | None = None

    def unsupported_reason(self, problem: CycleProblem, options: Any = None) -> str | None:
        try:
            self._model(problem)
        except UnsupportedProblem as e:
            return str(e)
        return None

    def _model(self, problem: CycleProblem) -> LinearQuadraticModel:
        """The LQ data of ``problem``, derived once for a check followed by a solve."""
        hit = self._lq
        if hit is not None and hit[0] is problem:
            return hit[1]
        model = linear_quadratic(problem)
        self._lq = (problem, model)
        return model

    def controller(self, problem: CycleProblem, options: Any = None,
                   **kwargs: Any) -> LQGController:
        """The closed-loop LQG controller of repeated cycles (the paper's two-layer model).

        The Riccati sweep does not depend on the ball or racket state, so it is computed once
        here and every :meth:`LQGController.plan` only evaluates ``Q(T)`` for the new initial
        state (a quadratic form per candidate horizon) and slices the gains.
        """
        o = make_options(LQGOptions, options, kwargs)
        reason = self.refusal(problem, o)
        if reason:
            raise UnsupportedProblem(f"backend {self.name!r} cannot control {problem.name!r}: "
                                     f"{reason}")
        try:
            return LQGController(problem, o)
        except (RiccatiBreakdown, UnsupportedProblem) as e:
            raise type(e)(f"{e}; {_input_weights(problem)}") from None

    # ------------------------------------------------------------------ building blocks
    def grid(self, problem: CycleProblem, options: LQGOptions | None = None) -> CycleGrid:
        """Derive and discretize the problem on the backend's grid."""
        o = options or LQGOptions()
        return cycle_grid(problem, o.dt, cost=o.cost_discretization,
                          include_noise=o.signal_noise, model=self._model(problem))

    @staticmethod
    def initial_state(problem: CycleProblem, T: Any) -> NDArray:
        """Augmented initial states ``[x0, target(T), 1]`` for impact times ``T``."""
        return augmented_initial_state(problem, T)

    # ------------------------------------------------------------------ solve
    def _solve(self, problem: CycleProblem, o: LQGOptions, warm_start: Any) -> CycleSolution:
        t0 = _time.perf_counter()
        grid = self.grid(problem, o)
        setup = _time.perf_counter() - t0
        t1 = _time.perf_counter()
        try:
            if problem.observation is not None:
                sol = self._with_estimator(problem, o, grid)
            else:
                sol = self._scan_and_evaluate(problem, o, grid)
        except RiccatiBreakdown as e:
            return self._failed(problem, f"{e}; {_input_weights(problem)}", setup,
                                _time.perf_counter() - t1)
        solve = _time.perf_counter() - t1
        return _replace_times(sol, setup, solve)

    def _with_estimator(self, problem: CycleProblem, o: LQGOptions, grid: CycleGrid
                        ) -> CycleSolution:
        """The cycle with a sensory channel: the control law and the filter of each horizon
        iterated jointly (Todorov 2005, :func:`ocbounce.numerics.estimation.solve_cycle`), the free
        impact time by the exact search over the grid horizons (no sub-grid refinement)."""
        from ocbounce.numerics.estimation import expected_cost_terms, solve_cycle

        lo, hi = problem.admissible_impact_times()
        if o.impact_time is None:
            Ns = grid_horizons(problem, grid.dt, grid.n_impact, lo, hi)
        else:
            Ns = np.array([fixed_grid_horizon(problem, o.impact_time, grid.dt, grid.n_impact)])
        res = solve_cycle(problem, grid, problem.observation, pattern=o.estimator,
                          horizons=Ns, tol=o.estimation_tol, max_iter=o.estimation_max_iter,
                          search=o.estimation_search)
        est = res.estimate
        assert est is not None and res.system is not None
        lay = augmented_layout(problem)
        fwd = est.forward
        n = res.system.n
        mean = fwd.state_mean()
        inputs = -np.einsum("tmn,tn->tm", res.gains, fwd.mean[:-1, :n])[:, 0]
        N, dt = res.n_steps, grid.dt
        T = float(N * dt)
        fixed = o.impact_time is not None
        k = int(np.flatnonzero(res.horizons == N)[0])
        on_bound = not fixed and k in (0, len(res.horizons) - 1)
        solved = np.isfinite(res.costs)
        status = Status.OPTIMAL if res.converged else Status.MAX_ITER
        msg = (f"{status.value}; estimator {o.estimator!r}, {est.iterations} iterations of the "
               f"law and the filter at T*")
        if not res.converged:
            msg += (f"; the iteration did not reach estimation_tol={o.estimation_tol:g} within "
                    f"estimation_max_iter={o.estimation_max_iter} at some horizon")
        if not fixed:
            msg += (f"; T* minimal over the {len(Ns)} grid horizons ({int(solved.sum())} solved, "
                    "the others bounded below by the fully observed optimum)"
                    if o.estimation_search == "bound" else
                    f"; T* minimal over the {len(Ns)} grid horizons")
        if on_bound:
            msg += on_bound_note(lo, hi)
        terms = expected_cost_terms(grid, res)
        extras: dict[str, Any] = {
            "gains": res.gains, "filter_gains": res.filter_gains,
            "estimation_iterations": est.iterations, "estimation_converged": res.converged,
            "estimation_message": est.message, "estimator": o.estimator,
            "augmented_state_size": n, "delay_steps": res.system.d,
            "cost_history": np.asarray(est.cost_history),
            "cost_discretization": o.cost_discretization,
        }
        return CycleSolution(
            backend=self.name, status=status, message=msg, impact_time=T, cost=float(res.cost),
            cost_terms={t.name: float(terms[t.name]) for t in problem.cost_terms},
            time=dt * np.arange(N + 1), states=mean[:, lay.x].T.copy(), inputs=inputs[None, :],
            extras=extras, problem_name=problem.name, dt=dt, grid_only=True, refined=False,
            grid_impact_time=T, target=res.initial_state[lay.target].copy(),
            landscape=(res.horizons[solved] * dt, res.costs[solved]), on_bound=on_bound,
            impact_time_range=(T, T) if fixed else (lo, hi), iterations=est.iterations,
            interpolant=ZOHInterpolant.on_grid(grid.model.A, grid.model.B, grid.n_impact, N,
                                               res.initial_state[lay.n_x:lay.n_z]),
            problem=problem)

    def _failed(self, problem: CycleProblem, msg: str, setup: float,
                solve: float) -> CycleSolution:
        return self.failure(problem, Status.FAILED, msg, setup, solve)

    def _scan_and_evaluate(self, problem: CycleProblem, o: LQGOptions,
                           grid: CycleGrid) -> CycleSolution:
        """The decision (a fixed impact time, or the scan of every grid horizon and the
        sub-grid refinement), then the exact evaluation of the chosen policy."""
        lo, hi = problem.admissible_impact_times()
        T_fix, Ns = self._horizons(problem, o, grid, lo, hi)
        N_max = int(math.floor(check_horizon(problem, grid.dt, T_fix) + 1e-9)) if Ns is None \
            else int(Ns[-1])
        # one sweep of the free phase serves every horizon
        S_free, L_free = backward_sweep(grid.free, grid.model.terminal_total,
                                        N_max - grid.n_impact + 1)
        if Ns is None:
            T_star, scan, refined, on_bound = T_fix, None, False, False
        else:
            T_star, scan, refined, on_bound = self._decide(problem, o, grid, S_free, L_free,
                                                           Ns, lo, hi)
        return self._evaluate(problem, o, grid, S_free, L_free, T_star, scan, lo, hi,
                              Ns is None, refined, on_bound)

    @staticmethod
    def _horizons(problem: CycleProblem, o: LQGOptions, grid: CycleGrid, lo: float, hi: float
                  ) -> tuple[float, NDArray | None]:
        """``(T_fix, None)`` for a fixed impact time (on the grid without refinement), else
        ``(nan, the grid horizons of the admissible range)``."""
        dt, n_imp = grid.dt, grid.n_impact
        if o.impact_time is None:
            return math.nan, grid_horizons(problem, dt, n_imp, lo, hi)
        if o.refine:
            return check_impact_time(problem, o.impact_time), None
        return fixed_grid_horizon(problem, o.impact_time, dt, n_imp) * dt, None

    def _decide(self, problem: CycleProblem, o: LQGOptions, grid: CycleGrid, S_free: NDArray,
                L_free: NDArray, Ns: NDArray, lo: float, hi: float
                ) -> tuple[float, HorizonCosts, bool, bool]:
        """The global minimum of ``Q(T)`` over the grid horizons ``Ns`` and its sub-grid
        refinement: ``(T*, scan, refined, on_bound)``."""
        dt = grid.dt
        Z = self.initial_state(problem, Ns * dt)
        scan = horizon_costs(grid.impact, grid.free, grid.n_impact, S_free, L_free, Ns, Z,
                             grid.model.terminal_total)
        k = scan.best
        T_star = float(Ns[k] * dt)
        on_bound = k in (0, len(Ns) - 1)
        refined = False
        if o.refine:
            T_star, refined = self._refine(problem, o, grid, S_free, L_free, scan, lo, hi)
            if refined:
                on_bound = on_bound and min(T_star - lo, hi - T_star) < 2 * o.refine_tol
        return T_star, scan, refined, on_bound

    def _refine(self, problem: CycleProblem, o: LQGOptions, grid: CycleGrid, S_free: NDArray,
                L_free: NDArray, scan: HorizonCosts, lo: float, hi: float
                ) -> tuple[float, bool]:
        """The sub-grid impact time between the grid neighbours of the best grid horizon.

        Brent's method (to ``refine_tol``) then :func:`_polish` on the cost of sub-grid
        horizons: the quadratic form where its rounding bound is far below the cost differences
        there, else the forward (stable) cost. The refinement is kept only if it does not lose
        against the best grid horizon on the same cost.
        """
        dt = grid.dt
        Ns, k = scan.horizons, scan.best
        Ts = Ns * dt
        a = max(Ts[k] - dt if k > 0 else lo, lo)
        b = min(Ts[k] + dt if k < len(Ts) - 1 else hi, hi)
        if not b > a:
            return float(Ts[k]), False
        neighbours = [scan.landscape[j] for j in (k - 1, k + 1) if 0 <= j < len(Ts)]
        spread = max(min(neighbours) - scan.landscape[k], 0.0) if neighbours else 0.0
        forward = not (scan.form_error[k] <= 1e-3 * spread)
        if forward:
            cost = self._forward_costs(problem, grid, S_free, L_free)
            best_grid = float(scan.landscape[k])
        else:
            cost = self._form_costs(problem, grid, S_free, float(Ts[k]))
            best_grid = float(scan.form[k])
        x = _bounded_brent(lambda T: float(cost(np.array([T]))[0]), a, b, o.refine_tol)
        x = _polish(cost, x, a, b, float(Ts[k]))
        fx = float(cost(np.array([x]))[0])
        if np.isfinite(fx) and fx <= best_grid:
            return x, True
        return float(Ts[k]), False

    def _form_costs(self, problem: CycleProblem, grid: CycleGrid, S_free: NDArray,
                    T_check: float) -> Callable[[NDArray], NDArray]:
        """``T -> z_0(T)^T S_0(T) z_0(T)`` for sub-grid impact times (compiled kernels)."""
        dt, n_imp = grid.dt, grid.n_impact
        m = grid.model
        partial = PartialStepModel(
            A=m.A["free"], B=m.B["free"][:, 0], W=m.running_total,
            exact=grid.cost_discretization == "exact",
            c2=m.signal_noise_gain ** 2 if grid.include_noise else 0.0, dt=dt,
            brownian=grid.noise_scaling == "brownian")
        target = _target_function(problem, T_check)
        x0 = problem.initial_state
        lay = augmented_layout(problem)

        def cost(T: NDArray) -> NDArray:
            js = np.empty(T.size, dtype=np.int64)
            deltas = np.empty(T.size)
            Z = np.empty((T.size, lay.n_z))
            Z[:, lay.x] = x0
            Z[:, lay.one] = 1.0
            for i, Ti in enumerate(T.tolist()):
                N, deltas[i] = split_horizon(Ti, dt, n_imp)
                js[i] = N - n_imp
                Z[i, lay.target] = target(Ti)
            return horizon_forms(js, deltas, Z, S_free, partial, grid.impact, n_imp)

        return cost

    def _forward_costs(self, problem: CycleProblem, grid: CycleGrid, S_free: NDArray,
                       L_free: NDArray) -> Callable[[NDArray], NDArray]:
        """``T -> expected cost`` of sub-grid impact times by forward moment propagation (the
        stable cost, for when the quadratic form cannot resolve the cost differences)."""

        def cost(T: NDArray) -> NDArray:
            out = np.empty(T.size)
            for i, Ti in enumerate(T.tolist()):
                steps, gains, _ = self._policy(grid, S_free, L_free, Ti)
                z = self.initial_state(problem, Ti)[0]
                out[i] = evaluate_policy(steps, gains, z, grid.model.terminal).expected_cost
            return out

        return cost

    @staticmethod
    def _policy(grid: CycleGrid, S_free: NDArray, L_free: NDArray, T: float
                ) -> tuple[list[DiscreteStep], NDArray, NDArray]:
        """The steps, gains ``(n, 1, 6)`` and ``S_0`` of the horizon ending at ``T``: the
        sweep's gains for its free grid steps, a recursion for the impact and partial steps."""
        N, delta = split_horizon(T, grid.dt, grid.n_impact)
        n_free = N - grid.n_impact
        steps = grid.steps(N, delta)
        n_head = len(steps) - n_free
        S0, head = head_recursion(S_free[n_free], steps[:n_head])
        gains = np.empty((len(steps), 1, grid.model.n_z))
        gains[:n_head, 0] = head
        gains[n_head:] = L_free[:n_free][::-1]
        return steps, gains, S0

    def _evaluate(self, problem: CycleProblem, o: LQGOptions, grid: CycleGrid,
                  S_free: NDArray, L_free: NDArray, T_star: float, scan: HorizonCosts | None,
                  lo: float, hi: float, fixed: bool, refined: bool,
                  on_bound: bool) -> CycleSolution:
        """The policy of the chosen horizon, its exact moments and expected cost."""
        dt, n_imp = grid.dt, grid.n_impact
        steps, gains, S0 = self._policy(grid, S_free, L_free, T_star)
        z0 = self.initial_state(problem, T_star)[0]
        lay = augmented_layout(problem)
        q_form = float(z0 @ S0 @ z0)
        ev = evaluate_policy(steps, gains, z0, grid.model.terminal)
        if scan is not None and refined and ev.expected_cost > scan.landscape[scan.best]:
            # the refinement must not lose against the best grid horizon on the stable cost
            return self._evaluate(problem, o, grid, S_free, L_free,
                                  float(scan.horizons[scan.best] * dt), scan, lo, hi, fixed,
                                  False, scan.best in (0, len(scan.horizons) - 1))
        h = np.array([s.h for s in steps])
        time = np.concatenate([[0.0], np.cumsum(h)])
        cost = ev.expected_cost
        ok = np.isfinite(cost) and np.all(np.isfinite(ev.mean))
        status = Status.OPTIMAL if ok else Status.FAILED
        msg = status.value
        if on_bound:
            msg += on_bound_note(lo, hi)
        order = [t.name for t in problem.cost_terms]
        if scan is not None:
            Ts, curve = scan.horizons * dt, scan.landscape
            grid_T = float(scan.horizons[scan.best] * dt)
        else:
            Ts, curve, grid_T = np.array([T_star]), np.array([cost]), float("nan")
        extras: dict[str, Any] = {
            "gains": gains[:, 0, :],
            "gain_labels": lay.names,
            "target": z0[lay.target].copy(),
            "impact_times": Ts,
            "cost_curve": curve,
            "admissible_impact_times": (lo, hi),
            "on_bound": on_bound,
            "quadratic_form_cost": q_form,
            "nominal_cost": ev.nominal_cost,
            "nominal_cost_terms": {k: ev.nominal_terms[k] for k in order},
            "state_covariance": ev.cov[:, lay.x, lay.x],
            "step_durations": h,
            "n_impact_steps": n_imp,
            "cost_discretization": o.cost_discretization,
            "signal_noise_gain": grid.model.signal_noise_gain if o.signal_noise else 0.0,
        }
        return CycleSolution(
            backend=self.name, status=status, message=msg, impact_time=T_star, cost=cost,
            cost_terms={k: ev.expected_terms[k] for k in order}, time=time,
            states=ev.mean[:, lay.x].T.copy(),
            inputs=ev.inputs[None, :], extras=extras, problem_name=problem.name,
            dt=dt, grid_only=False, refined=refined, grid_impact_time=grid_T,
            target=z0[lay.target].copy(), landscape=(Ts, curve), on_bound=on_bound,
            impact_time_range=(lo, hi) if not fixed else (T_star, T_star),
            interpolant=ZOHInterpolant.on_grid(grid.model.A, grid.model.B, n_imp, len(steps),
                                               z0[lay.n_x:]), problem=problem)


# --------------------------------------------------------------------------------------------
# Sub-grid refinement
# --------------------------------------------------------------------------------------------

_GOLDEN = 0.5 * (3.0 - math.sqrt(5.0))

POLISH_HALF_WIDTH = 3e-5
"""Half-width (s) of the stencil of :func:`_polish`. The cost is far from parabolic on this
scale (the vertex of a least-squares parabola moves by 1e-8 s from a half-width of 1e-6 s to
3e-5 s on g1..g7), but the local minimum of a least-squares cubic agrees to 5e-12 s for
half-widths from 1e-6 to 1e-4 s; at 3e-5 s the rounding noise of the cost (4e-14 relative)
moves it by less than 1e-11 s."""

POLISH_POINTS = 9
"""Points of the stencil of :func:`_polish` (odd, symmetric about its centre)."""


def _bounded_brent(f: Callable[[float], float], a: float, b: float, xatol: float) -> float:
    """Brent's minimization (golden section with parabolic steps) of ``f`` on ``[a, b]``.

    The termination rule is that of Brent (1973) with ``tol = 1.5e-8 |x| + xatol / 3``, so the
    minimizer is located to about ``xatol``; the result is the best point evaluated.
    """
    sqrt_eps = math.sqrt(2.2e-16)
    v = w = x = a + _GOLDEN * (b - a)
    fv = fw = fx = f(x)
    d = e = 0.0
    for _ in range(500):
        xm = 0.5 * (a + b)
        tol1 = sqrt_eps * abs(x) + xatol / 3.0
        tol2 = 2.0 * tol1
        if abs(x - xm) <= tol2 - 0.5 * (b - a):
            break
        golden = True
        if abs(e) > tol1:  # try a parabola through x, w, v
            r = (x - w) * (fx - fv)
            q = (x - v) * (fx - fw)
            p = (x - v) * q - (x - w) * r
            q = 2.0 * (q - r)
            if q > 0.0:
                p = -p
            q = abs(q)
            e_prev, e = e, d
            if abs(p) < abs(0.5 * q * e_prev) and q * (a - x) < p < q * (b - x):
                d = p / q
                u = x + d
                if u - a < tol2 or b - u < tol2:
                    d = tol1 if xm >= x else -tol1
                golden = False
        if golden:
            e = (a - x) if x >= xm else (b - x)
            d = _GOLDEN * e
        u = x + (d if abs(d) >= tol1 else math.copysign(tol1, d if d != 0 else 1.0))
        fu = f(u)
        if fu <= fx:
            if u >= x:
                a = x
            else:
                b = x
            v, fv, w, fw, x, fx = w, fw, x, fx, u, fu
        else:
            if u < x:
                a = u
            else:
                b = u
            if fu <= fw or w == x:
                v, fv, w, fw = w, fw, u, fu
            elif fu <= fv or v == x or v == w:
                v, fv = u, fu
    return x


def _cubic_minimum(s: NDArray, f: NDArray) -> float | None:
    """The local minimum, in ``s`` units, of the least-squares cubic through ``(s, f)`` on a
    stencil symmetric about 0 (``None`` if the fit has none)."""
    s2 = s * s
    m0, m2, m4, m6 = float(s.size), float(s2.sum()), float((s2 * s2).sum()), float(
        (s2 * s2 * s2).sum())
    even0, even2 = float(f.sum()), float(s2 @ f)
    odd1, odd3 = float(s @ f), float((s2 * s) @ f)
    p2 = (m0 * even2 - m2 * even0) / (m0 * m4 - m2 * m2)
    det = m2 * m6 - m4 * m4
    p1 = (m6 * odd1 - m4 * odd3) / det
    p3 = (m2 * odd3 - m4 * odd1) / det
    D = p2 * p2 - 3.0 * p1 * p3  # f' = p1 + 2 p2 s + 3 p3 s^2 = 0
    if not (D >= 0.0 and p2 > 0.0):
        return None
    return -p1 / (p2 + math.sqrt(D))


def _polish(cost: Callable[[NDArray], NDArray], x: float, a: float, b: float,
            kink: float) -> float:
    """The local minimum of a least-squares cubic through the cost on a symmetric stencil
    about ``x`` (:data:`POLISH_POINTS` points over ``+- POLISH_HALF_WIDTH``), recentred once.

    Brent's method compares costs that differ by less than their rounding noise near the
    minimum (4e-14 relative), so its answer wanders by ~1e-8 s between implementations; the
    minimum of a fit over a stencil averages the noise out and is reproducible to ~1e-11 s.
    The stencil stays on one side of the grid time ``kink`` (where the cost, smooth in the
    partial step between grid times, may have a kink) and inside ``[a, b]``. Returns ``x`` when
    the fit has no minimum or it leaves the neighbourhood of ``x``.
    """
    lo, hi = (a, kink) if x < kink else (kink, b)
    if not lo < hi:
        lo, hi = a, b
    w = POLISH_HALF_WIDTH
    if hi - lo < 4 * w:
        return x
    K = POLISH_POINTS // 2
    s = np.arange(-K, K + 1) / K
    c = x
    for _ in range(2):
        c = min(max(c, lo + w), hi - w)
        f = cost(c + w * s)
        if not np.all(np.isfinite(f)):
            return x
        v = _cubic_minimum(s, f - f[K])
        if v is None:
            return x
        v = min(max(c + w * v, lo), hi)
        if abs(v - c) <= w:
            return v if abs(v - x) <= 4 * w else x
        c = v
    return x


def _target_function(problem: CycleProblem, T_check: float
                     ) -> Callable[[float], tuple[float, float]]:
    """``T -> (r_des, r_dot_des)`` of Eqs 1 and 6 in scalar arithmetic (the operations of
    :func:`ocbounce.statement.ball.impact_target`, without its array checks), checked against
    :meth:`CycleProblem.target_at` at ``T_check``; that method itself if they differ."""
    p = problem.parameters
    b0, v0, g = p["ball_position"], p["ball_velocity"], p["gravity"]
    alpha, apex = p["restitution"], p["target_apex"]

    def fast(T: float) -> tuple[float, float]:
        b = b0 + v0 * T - 0.5 * g * T * T
        r_dot = (alpha * (v0 - g * T) + math.sqrt(2.0 * g * (apex - min(b, apex)))) / (
            1.0 + alpha)
        return b, r_dot

    def slow(T: float) -> tuple[float, float]:
        tg = problem.target_at(T)
        return float(tg[0]), float(tg[1])

    ref = slow(T_check)
    got = fast(T_check)
    same = all(abs(x - y) <= 4e-16 * max(abs(y), 1.0) for x, y in zip(got, ref, strict=True))
    return fast if same else slow


def _input_weights(problem: CycleProblem) -> str:
    """The weights of the cost terms on the input, for a message about a singular recursion."""
    s = problem.symbols
    import casadi as ca

    parts = []
    for t in problem.terms("running"):
        if not ca.depends_on(ca.SX(t.expr), s.u):
            continue
        w = t.weight_expr(s)
        names = ", ".join(f"{v.name()}={problem[v.name()]:g}" for v in ca.symvar(ca.SX(w))
                          if v.name() in problem.parameters)
        parts.append(f"{t.name} (weight {problem.evaluate(w):g}" + (f"; {names})" if names
                                                                   else ")"))
    return ("the input must have a positive cost: cost terms on u are "
            + (", ".join(parts) if parts else "none"))


def _replace_times(sol: CycleSolution, setup: float, solve: float) -> CycleSolution:
    import dataclasses

    return dataclasses.replace(sol, setup_time=setup, solve_time=solve)


#: The longest planning horizon, in grid steps, that :class:`LQGController` builds gain tables
#: for (200,000 steps: 400 s of flight on the 2-ms grid, ~0.3 GB of tables). A horizon longer
#: than this (e.g. a gravity of 1e-9 m/s^2 would need billions of steps) is refused with a
#: :class:`~ocbounce.errors.ProblemError` before any memory is taken.
MAX_HORIZON_STEPS = 200_000


class LQGController(Controller):
    """The paper's two-layer controller with the LQG continuous layer, for repeated cycles.

    The discrete layer chooses the impact time as the global minimum of ``Q(T)`` over the grid
    horizons of the admissible range (Eqs 1, 6, 7) and the continuous layer applies the gains
    ``L_t`` of that horizon (Eq 11). The Riccati sweep (free phase) and the impact-phase steps
    of every horizon are computed once, at construction, and extended when a longer horizon is
    needed; each plan then evaluates one quadratic form per candidate horizon, in compiled code
    (the same kernel serves :meth:`plan` and the compiled loop of
    :func:`ocbounce.simulation.driver.simulate`).

    Parameters
    ----------
    problem
        The cycle statement (its ball and racket state are only a starting point; each plan
        passes the current ones).
    options
        :class:`LQGOptions` (``refine`` and ``impact_time`` are not used: plans are on the grid).

    Raises
    ------
    ProblemError
        If the problem's admissible impact times need a horizon above
        :data:`MAX_HORIZON_STEPS` grid steps.
    UnsupportedProblem
        If the Riccati curvature is not positive (e.g. a zero energy weight).
    """

    def __init__(self, problem: CycleProblem, options: LQGOptions | None = None):
        o = options or LQGOptions()
        self.problem, self.options = problem, o
        if not problem.target_is_eq6:
            raise UnsupportedProblem(
                "the lqg controller plans with the impact target of Eq 6 ([r_des, r_dot_des]); "
                f"{problem.name!r} states another target")
        n_impact = problem.parameters["impact_duration"] / o.dt
        if not n_impact <= MAX_HORIZON_STEPS:  # before the grid or any table is sized
            raise ProblemError(
                "dt", o.dt, f"would need {n_impact:.3g} steps for the impact phase alone "
                f"(impact_duration={problem.parameters['impact_duration']:g} s), above the cap "
                f"of {MAX_HORIZON_STEPS:,} steps (MAX_HORIZON_STEPS)", "use a larger dt")
        self.grid = cycle_grid(problem, o.dt, cost=o.cost_discretization,
                               include_noise=o.signal_noise)
        self.dt = o.dt
        nz = self.grid.model.n_z
        p = problem.parameters
        self._phys = (p["gravity"], p["restitution"], p["target_apex"],
                      p["lowest_impact_height"], p["impact_duration"])
        g = self.grid
        self._steps = tuple(np.ascontiguousarray(a, dtype=float) for a in (
            g.free.A, g.free.B[:, 0], g.free.W, g.impact.A, g.impact.B[:, 0], g.impact.W,
            g.model.terminal_total))
        self._kappa = (float(g.free.kappa), float(g.impact.kappa))
        self._J = -1
        self._S_free = np.empty((0, nz, nz))
        self._L_free = np.empty((0, nz))
        self._S_imp = np.empty((0, nz, nz))
        self._L_imp = np.empty((0, g.n_impact, nz))
        lo, hi = problem.admissible_impact_times()
        need = int(math.ceil(hi / o.dt)) + 1
        self.extend_tables(min(max(need, int(math.ceil(1.5 * hi / o.dt)) + 1),
                         max(need, MAX_HORIZON_STEPS)))

    # ------------------------------------------------------------------ tables
    def extend_tables(self, J: int) -> None:
        """Make the tables cover horizons of up to ``J`` free steps (grown by >= 25 %)."""
        if J <= self._J:
            return
        if J > MAX_HORIZON_STEPS:
            g, _, apex, _, _ = self._phys
            raise ProblemError(
                "gravity", g, f"needs a planning horizon of {J:,} steps of dt={self.dt:g} s "
                f"({J * self.dt:.4g} s of flight below the target apex {apex:g} m), above the "
                f"cap of {MAX_HORIZON_STEPS:,} steps (MAX_HORIZON_STEPS)",
                "use a larger gravity, a lower target_apex or a coarser dt")
        if self._J >= 0:
            J = min(max(J, int(1.25 * self._J)), MAX_HORIZON_STEPS)
        J0 = self._J + 1  # rows already computed
        n = self.grid.n_impact
        nz = self.grid.model.n_z
        S_free = np.empty((J + 1, nz, nz))
        L_free = np.empty((J, nz))
        S_imp = np.empty((J + 1, nz, nz))
        L_imp = np.empty((J + 1, n, nz))
        S_free[:J0], L_free[:max(J0 - 1, 0)] = self._S_free, self._L_free
        S_imp[:J0], L_imp[:J0] = self._S_imp, self._L_imp
        bad = compiled_planner()[0](*self._steps, *self._kappa, n, J0, S_free, L_free,
                                        S_imp, L_imp)
        if bad:
            where = (f"{bad} steps before the impact" if bad > 0
                     else f"in the impact phase ({-bad - 1} free steps before the impact)")
            raise UnsupportedProblem(
                f"the Riccati curvature H is not positive {where}: the cost has no unique "
                "optimal input (is the energy weight zero?)")
        self._S_free, self._L_free, self._S_imp, self._L_imp = S_free, L_free, S_imp, L_imp
        self._J = J

    def gain_tables(self) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """``(S_imp, S_free, L_imp, L_free)`` for the compiled simulation loop.

        ``S_free[j]``: cost-to-go with ``j`` free steps remaining; ``S_imp[j]``: the same with
        the impact phase before them; ``L_free[j]``: the gain with ``j + 1`` free steps
        remaining; ``L_imp[j, i]``: the gain of impact-phase step ``i`` when ``j`` free steps
        follow it.
        """
        return self._S_imp, self._S_free, self._L_imp, self._L_free

    # ------------------------------------------------------------------ planning
    def plan(self, ball_position: float, ball_velocity: float, racket_state: NDArray, *,
             after_impact: bool = True, impact_time: float | None = None,
             target: NDArray | None = None,
             impact_time_bounds: tuple[float, float] | None = None) -> Plan:
        b, v, x, T, tgt, bnd = _plan_arguments(ball_position, ball_velocity, racket_state,
                                               after_impact, impact_time, target,
                                               impact_time_bounds, self.problem.n_x)
        g, a, apex, floor, t_imp = self._phys
        n_imp = self.grid.n_impact
        plan_on_grid = compiled_planner()[1]
        while True:
            status, N, r_des, rd_des = plan_on_grid(
                self._S_imp, self._S_free, b, v, x, g, a, apex, floor, t_imp,
                self.dt, n_imp, after_impact, T, tgt is not None,
                *(tgt if tgt is not None else (0.0, 0.0)), bnd is not None,
                *(bnd if bnd is not None else (0.0, 0.0)), np.empty(x.size + 3))
            if status != _NEEDS_TABLES:
                break
            self.extend_tables(N)
        if status != _PLANNED:
            self._refuse(status, b, v, after_impact, bnd)
        return self._grid_plan(N, after_impact, np.array([r_des, rd_des]))

    def _grid_plan(self, n_steps: int, after_impact: bool, target: NDArray) -> Plan:
        """The plan of the grid horizon ``n_steps`` towards ``target``: its gains (Eq 11)."""
        n0 = self.grid.n_impact if after_impact else 0
        j = n_steps - n0
        self.extend_tables(j)
        free = self._L_free[:j][::-1]
        gains = np.concatenate([self._L_imp[j], free]) if after_impact else free
        return Plan(n_steps=n_steps, impact_time=n_steps * self.dt, target=target, dt=self.dt,
                    gains=np.ascontiguousarray(gains))

    def _refuse(self, status: int, b: float, v: float, after_impact: bool,
                bounds: tuple[float, float] | None) -> None:
        """Raise the error a failed plan stands for (the kernel only returns a code)."""
        g, a, apex, floor, t_imp = self._phys
        if status == _EMPTY_RANGE:  # admissible_range raises the error that names the reason
            admissible_range(b, v, g, apex, floor, t_imp if after_impact else self.dt, bounds)
        if status == _TARGET_ABOVE_APEX:
            raise ProblemError("T", "a planned impact", "gives an impact above the target apex",
                               "use the admissible impact times (descending branch)")
        raise ProblemError("ball state", (b, v), "leaves no grid horizon to plan an impact")


# Status codes of the compiled planner (``plan_on_grid``)
_PLANNED, _EMPTY_RANGE, _NO_GRID_HORIZON, _NEEDS_TABLES, _TARGET_ABOVE_APEX = range(5)


def _plan_arguments(ball_position: Any, ball_velocity: Any, racket_state: Any,
                    after_impact: Any, impact_time: Any, target: Any, bounds: Any,
                    n_x: int = 3):
    """The arguments of :meth:`LQGController.plan`, checked once (the kernel checks nothing)."""
    from ocbounce import _validate as V

    b = V.as_float("ball_position", ball_position)
    v = V.as_float("ball_velocity", ball_velocity)
    if not isinstance(after_impact, (bool, np.bool_)):
        raise ProblemError("after_impact", after_impact, "must be True or False")
    x = np.asarray(racket_state, dtype=float)
    if x.shape != (n_x,) or not np.all(np.isfinite(x)):
        raise ProblemError("racket_state", racket_state,
                           f"must be {n_x} finite numbers (the plant's state)")
    T = math.nan
    if impact_time is not None:
        T = V.as_float("impact_time", impact_time)
        if not T >= 0:
            raise ProblemError("impact_time", impact_time, "must be a time >= 0 (s)")
    tgt = None
    if target is not None:
        tgt = tuple(float(t) for t in np.asarray(target, dtype=float).ravel())
        if len(tgt) != 2 or not all(math.isfinite(t) for t in tgt):
            raise ProblemError("target", target, "must be [r_des, r_dot_des], finite")
    bnd = None
    if bounds is not None:
        lo_hi = np.asarray(bounds, dtype=float).ravel()
        if lo_hi.shape != (2,) or np.isnan(lo_hi).any():
            raise ProblemError("impact_time_bounds", bounds, "must be (lower, upper) in s")
        bnd = (float(lo_hi[0]), float(lo_hi[1]))
    return b, v, x, T, tgt, bnd
