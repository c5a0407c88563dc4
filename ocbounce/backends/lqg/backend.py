"""The ``lqg`` backend class: the cycle on the grid by Riccati recursion (Eqs 8-11)."""

from __future__ import annotations

import dataclasses
import math
import time as _time
import warnings
from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ocbounce.backends.base import (
    Backend,
    Capabilities,
    NoiseHandling,
    make_options,
    on_bound_note,
    register_backend,
)
from ocbounce.backends.lqg.controller import LQGController
from ocbounce.backends.lqg.options import LQGOptions
from ocbounce.backends.lqg.refine import (
    _bounded_brent,
    _polish,
    _target_function,
)
from ocbounce.errors import UnsupportedProblem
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
from ocbounce.numerics.estimation import (
    EstimationBreakdown,
    EstimationTimeLimit,
    expected_cost_terms,
    solve_cycle,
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
    RiccatiBreakdown,
    backward_sweep,
    evaluate_policy,
    head_recursion,
    horizon_costs,
    horizon_forms,
)
from ocbounce.results.solution import CycleSolution, Status, ZOHInterpolant
from ocbounce.statement.problem import CycleProblem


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
        except EstimationBreakdown as e:
            return self._failed(problem, f"{e}; {_input_weights(problem)}", setup,
                                _time.perf_counter() - t1)
        except EstimationTimeLimit as e:
            return self.failure(problem, Status.TIME_LIMIT,
                                f"{Status.TIME_LIMIT.description}: {e} (max_time={o.max_time:g} s)",
                                setup, _time.perf_counter() - t1)
        solve = _time.perf_counter() - t1
        return _replace_times(sol, setup, solve)

    def _with_estimator(self, problem: CycleProblem, o: LQGOptions, grid: CycleGrid
                        ) -> CycleSolution:
        """The cycle with a sensory channel: the control law and the filter of each horizon
        iterated jointly (Todorov 2005, :func:`ocbounce.numerics.estimation.solve_cycle`), the free
        impact time by the exact search over the grid horizons (no sub-grid refinement)."""

        lo, hi = problem.admissible_impact_times()
        if o.impact_time is None:
            Ns = grid_horizons(problem, grid.dt, grid.n_impact, lo, hi)
        else:
            Ns = np.array([fixed_grid_horizon(problem, o.impact_time, grid.dt, grid.n_impact)])
        res = solve_cycle(problem, grid, problem.observation, pattern=o.estimator,
                          horizons=Ns, tol=o.estimation_tol, max_iter=o.estimation_max_iter,
                          search=o.estimation_search, starts=o.estimation_starts,
                          max_time=o.max_time, memory_limit=None if o.memory_limit is None
                          else o.memory_limit * 2.0 ** 30)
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
        status = _estimator_status(res.converged, res.settled, est.fixed_points_agree)
        msg = self._estimator_message(o, status, est.iterations, res.converged, len(Ns),
                                      int(solved.sum()), fixed)
        if status is Status.INACCURATE:
            msg += ("; the iteration stopped at the rounding floor of its passes at some "
                    "horizon" if res.settled and not res.converged else "")
            msg += f"; at T*: {est.message}"
            if not est.fixed_points_agree:
                warnings.warn(f"lqg: {est.message}", RuntimeWarning, stacklevel=4)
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
            "estimation_start_costs": est.start_costs or (est.cost,),
            "estimation_fixed_points_agree": est.fixed_points_agree,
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

    @staticmethod
    def _estimator_message(o: LQGOptions, status: Status, iterations: int, converged: bool,
                           n_horizons: int, n_solved: int, fixed: bool) -> str:
        """The message of a solve with a sensory channel."""
        msg = (f"{status.description}; estimator {o.estimator!r}, {iterations} iterations of "
               f"the law and the filter at T*")
        if not converged and status is Status.MAX_ITER:
            msg += (f"; the iteration did not reach estimation_tol={o.estimation_tol:g} within "
                    f"estimation_max_iter={o.estimation_max_iter} at some horizon")
        if not fixed:
            msg += (f"; T* minimal over the {n_horizons} grid horizons ({n_solved} solved, "
                    "the others bounded below by the fully observed optimum)"
                    if o.estimation_search == "bound" else
                    f"; T* minimal over the {n_horizons} grid horizons")
        return msg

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
        msg = status.description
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


def _estimator_status(converged: bool, settled: bool, agree: bool) -> Status:
    """``OPTIMAL`` for every horizon's iteration converged to its tolerance and the starts of
    T* agreeing; ``INACCURATE`` when some stopped at their rounding floor instead
    (``settled``) or the starts disagree; else ``MAX_ITER``."""
    if converged and agree:
        return Status.OPTIMAL
    if settled or not agree:
        return Status.INACCURATE
    return Status.MAX_ITER


def _input_weights(problem: CycleProblem) -> str:
    """The weights of the cost terms on the input, for a message about a singular recursion."""
    s = problem.symbols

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
    return dataclasses.replace(sol, setup_time=setup, solve_time=solve)
