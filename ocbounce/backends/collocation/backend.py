"""The ``collocation`` backend class."""

from __future__ import annotations

import dataclasses
import math
import time as _time
from collections.abc import Mapping
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ocbounce.backends.base import (
    Backend,
    Capabilities,
    NoiseHandling,
    on_bound_note,
    register_backend,
)
from ocbounce.backends.collocation.options import (
    IPOPT_STATUS,
    MAX_INTERVALS,
    CollocationOptions,
    _impact_intervals,
)
from ocbounce.backends.collocation.scan import (
    _predicted_impact_time,
    _zoh_scan,
)
from ocbounce.backends.collocation.transcription import _hermite_guess, _Transcription
from ocbounce.errors import ProblemError
from ocbounce.numerics import nlp
from ocbounce.numerics.grid import check_impact_time_bounds
from ocbounce.results.solution import CheckTolerances, CollocationInterpolant, CycleSolution, Status
from ocbounce.statement import ball as ballmod
from ocbounce.statement.problem import CycleProblem


@register_backend
class CollocationBackend(Backend):
    """CasADi direct collocation, two phases, free impact time, IPOPT."""

    name = "collocation"
    requires = ("casadi",)
    Options = CollocationOptions
    description = "direct collocation with a free impact time (CasADi + IPOPT), any smooth cost"
    capabilities = Capabilities(
        noise=NoiseHandling.IGNORABLE, ignore_noise_option="ignore_noise",
        constraints=frozenset({"path", "terminal"}), nonlinear_constraints=True,
        nonquadratic_costs=True, impact_time_bounds="impact_time_bounds",
        interpolant="lagrange")

    def __init__(self) -> None:
        self._cache: dict[tuple, dict[int, tuple[_Transcription, tuple]]] = {}

    def _bounds(self, problem: CycleProblem, o: CollocationOptions) -> tuple[float, float]:
        if o.impact_time_bounds is None:
            return problem.admissible_impact_times()
        lo, hi = check_impact_time_bounds(problem, o.impact_time_bounds)
        return max(lo, problem.impact_duration + 1e-6), hi

    def _transcription(self, problem: CycleProblem, o: CollocationOptions,
                       T_guess: float) -> tuple[_Transcription, bool]:
        """The cached NLP for this statement, reusing a mesh whose free-phase step stays within
        [0.8, 1.25] x ``step`` at ``T_guess`` (so consecutive cycles do not rebuild)."""
        key = (nlp.statement_key(problem), nlp.constraints_key(problem),
               problem.impact_duration, _impact_intervals(problem, o), o.degree, o.scheme,
               o.control, o.tol, o.max_iter, o.max_time,
               tuple(sorted(dict(o.ipopt_options).items())))
        span = T_guess - problem.impact_duration
        if o.n_intervals is not None:
            wanted = [o.n_intervals]
        else:
            n0 = max(1, int(math.ceil(span / o.step - 1e-9)))
            if n0 > MAX_INTERVALS:
                raise ProblemError("step", o.step, f"would need {n0} intervals for a free phase "
                                   f"of {span:.6g} s; the limit is {MAX_INTERVALS}",
                                   "use a larger step, or set n_intervals")
            wanted = [n0]
        meshes = self._cache.setdefault(key, {})
        if o.n_intervals is None:
            fits = [n for n in meshes if 0.8 * o.step <= span / n <= 1.25 * o.step]
            if fits:
                n = min(fits, key=lambda n: abs(span / n - o.step))
                return meshes[n][0], False
        n = wanted[0]
        if n in meshes:
            return meshes[n][0], False
        if sum(len(m) for m in self._cache.values()) > 32:
            self._cache.clear()
            meshes = self._cache.setdefault(key, {})
        tr = _Transcription(problem, o, n)
        # keep the statement alive with the entry, so the ids in the key stay unique
        meshes[n] = (tr, (problem.cost_terms, problem.constraints))
        return tr, True

    def _solve(self, problem: CycleProblem, o: CollocationOptions,
               warm_start: CycleSolution | None) -> CycleSolution:
        t_setup = _time.perf_counter()
        lo, hi = self._bounds(problem, o)
        inner = 1e-6 * (hi - lo)
        mode, scan = self._scan(problem, o, lo, hi)
        coarse: tuple[NDArray, NDArray] | None = None
        guessed = warm_start is not None or o.impact_time_guess is not None
        T_mesh = self._mesh_time(problem, warm_start, scan, lo, hi)
        if mode == "coarse" and not guessed:
            coarse = self._coarse(problem, o, lo, hi)
            ok = np.isfinite(coarse[1])
            if np.any(ok):
                T_mesh = float(coarse[0][ok][np.argmin(coarse[1][ok])])
        T_mesh = float(np.clip(T_mesh, lo + inner, hi - inner))
        T0 = T_mesh if o.impact_time_guess is None else float(
            np.clip(o.impact_time_guess, lo + inner, hi - inner))
        sol = self._local(problem, o, warm_start, lo, hi, T0, T_mesh, t_setup)
        if not sol.success:
            return sol
        # global: the best impact time seen elsewhere must not beat the local solve
        if scan is not None:
            T_b, J_b = scan[0], scan[1]
            sol = dataclasses.replace(sol, extras={**sol.extras, "zoh_fit": scan[2]})
            rule, seen = 1e-4, "the exact cost of a zero-order-hold input on a 2-ms grid"
        elif coarse is not None and np.any(np.isfinite(coarse[1])):
            ok = np.isfinite(coarse[1])
            k = int(np.argmin(np.where(ok, coarse[1], np.inf)))
            T_b, J_b = float(coarse[0][k]), float(coarse[1][k])
            rule, seen = 1e-3, f"fixed-T solves at {len(coarse[0])} impact times"
        else:
            return sol
        return self._global_check(problem, o, sol, lo, hi, T_b, J_b, rule, seen,
                                  certified=scan is not None)

    @staticmethod
    def _scan(problem: CycleProblem, o: CollocationOptions, lo: float, hi: float
              ) -> tuple[str, tuple[float, float, float] | None]:
        """The global search mode that applies, and the ZOH scan when it is used."""
        mode = o.global_search
        if hi - lo <= 1e-6 * max(1.0, hi):
            mode = "none"  # a fixed impact time: nothing to search
        scan = None
        if mode in ("auto", "scan"):
            scan = _zoh_scan(problem, lo, hi)
            if scan is None and mode == "scan":
                raise ProblemError("global_search", "scan", "needs a linear-quadratic statement "
                                   "without constraints", "use global_search='coarse'")
            if scan is None:
                mode = "coarse"
        return mode, scan

    @staticmethod
    def _mesh_time(problem: CycleProblem, warm_start: CycleSolution | None,
                   scan: tuple[float, float, float] | None, lo: float, hi: float) -> float:
        """The impact time the mesh is built for: the warm start's (moved by the scan), the
        scan's, or the time the ball falls back to the racket's starting height."""
        if warm_start is not None and np.isfinite(warm_start.impact_time):
            if scan is not None:
                return _predicted_impact_time(warm_start, scan)
            return float(warm_start.impact_time)
        if scan is not None:
            return scan[0]
        T_mesh = ballmod.time_at_height(problem["ball_position"], problem["ball_velocity"],
                                        problem["gravity"],
                                        problem.initial_state[problem.plant.position_index],
                                        "descending")
        return T_mesh if np.isfinite(T_mesh) else 0.5 * (lo + hi)

    def _global_check(self, problem: CycleProblem, o: CollocationOptions, sol: CycleSolution,
                      lo: float, hi: float, T_b: float, J_b: float, rule: float, seen: str,
                      certified: bool) -> CycleSolution:
        """The local solve against the best impact time ``T_b`` (cost ``J_b``) seen by the
        scan or the coarse solves: re-solved from ``T_b`` when that is cheaper by more than
        ``rule``, and a ``LOCAL_OPTIMUM`` if it stays so."""
        inner = 1e-6 * (hi - lo)
        if sol.cost > J_b * (1 + rule):
            T_start = float(np.clip(T_b, lo + inner, hi - inner))
            retry = self._local(problem, o, None, lo, hi, T_start, T_start,
                                _time.perf_counter())
            first = sol
            if retry.success and retry.cost < first.cost:
                sol = dataclasses.replace(
                    retry, setup_time=first.setup_time + retry.setup_time,
                    solve_time=first.solve_time + retry.solve_time)
            if sol.cost > J_b * (1 + rule):
                return dataclasses.replace(
                    sol, status=Status.LOCAL_OPTIMUM,
                    message=f"{sol.message}; a local optimum: T = {T_b:.6g} s has cost "
                            f"{J_b:.6g} < {sol.cost:.6g} by {seen}")
        if not certified:
            return dataclasses.replace(sol, message=f"{sol.message}; T* checked against {seen} "
                                                    "(global over that scan)")
        return dataclasses.replace(sol, message=f"{sol.message}; T* certified global by "
                                                f"{seen}")

    def _local(self, problem: CycleProblem, o: CollocationOptions,
               warm_start: CycleSolution | None, lo: float, hi: float, T0: float,
               T_mesh: float, t_setup: float) -> CycleSolution:
        """One local free-time solve, re-meshed once if T* moved off the target step."""
        sol = self._solve_on_mesh(problem, o, warm_start, lo, hi, T0, T_mesh, t_setup)
        # honour the target step at the solution: one re-solve on a matching mesh if needed
        n = sol.extras.get("mesh", (0, 0))[1]
        if (sol.success and o.n_intervals is None and n
                and not 0.8 * o.step <= (sol.impact_time - problem.impact_duration) / n
                <= 1.25 * o.step):
            first = sol
            sol = self._solve_on_mesh(problem, o, first, lo, hi, first.impact_time,
                                      first.impact_time, _time.perf_counter())
            sol = dataclasses.replace(
                sol, setup_time=first.setup_time + sol.setup_time,
                solve_time=first.solve_time + sol.solve_time,
                iterations=(first.iterations or 0) + (sol.iterations or 0),
                extras={**sol.extras, "iterations": first.extras["iterations"]
                        + sol.extras["iterations"], "remeshed": True})
        return sol

    def _coarse(self, problem: CycleProblem, o: CollocationOptions, lo: float, hi: float
                ) -> tuple[NDArray, NDArray]:
        """Fixed-T optima at ``coarse_points`` impact times spread over ``[lo, hi]``, on one
        mesh (each warm-started from its neighbour)."""
        Ts = np.linspace(lo, hi, o.coarse_points + 2)[1:-1]
        span = float(np.median(Ts)) - problem.impact_duration
        n = o.n_intervals or max(1, int(math.ceil(span / o.step - 1e-9)))
        o2 = dataclasses.replace(o, n_intervals=min(n, MAX_INTERVALS), global_search="none")
        J = np.full(Ts.size, np.nan)
        prev = None
        for i, T in enumerate(Ts):
            s = self._solve_on_mesh(problem, o2, prev, float(T), float(T), float(T),
                                    float(T), _time.perf_counter())
            if s.success:
                J[i] = s.cost
                prev = s
        return Ts, J

    def _solve_on_mesh(self, problem: CycleProblem, o: CollocationOptions,
                       warm_start: CycleSolution | None, lo: float, hi: float, T0: float,
                       T_mesh: float, t_setup: float) -> CycleSolution:
        """One IPOPT solve on the mesh built for ``T_mesh`` from the guess at ``T0``."""
        tr, built = self._transcription(problem, o, T_mesh)
        same_mesh = (warm_start is not None and warm_start.backend == self.name
                     and warm_start.extras.get("mesh") == (tr.n_imp, tr.n_free, tr.d,
                                                           tr.control))
        if same_mesh:  # the previous cycle's primal point, from the impact time asked for
            T0 = float(np.clip(T0, lo, hi))
        x0 = self._initial_point(tr, problem, warm_start if same_mesh else None, warm_start,
                                 T0)
        lbx = np.full(tr.nw, -np.inf)
        ubx = np.full(tr.nw, np.inf)
        lbx[0], ubx[0] = lo, hi
        lbx[1:1 + tr.nx] = ubx[1:1 + tr.nx] = problem.initial_state
        x0[1:1 + tr.nx] = problem.initial_state
        # path constraints hold on [start, T - end]: rows outside are relaxed
        lbg, ubg = self._constraint_bounds(tr, problem, T0)
        pv = problem.p
        scale = self._objective_scale(tr, o, warm_start if same_mesh else None, x0, pv)
        args = dict(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, p=np.r_[pv, scale])
        warm = same_mesh and "nlp_lam_g" in warm_start.extras
        cold_args = dict(args)
        if warm:
            args["lam_x0"] = warm_start.extras["nlp_lam_x"]
            args["lam_g0"] = warm_start.extras["nlp_lam_g"]
        setup = _time.perf_counter() - t_setup
        t_solve = _time.perf_counter()
        sol = self._ipopt_solution(tr, problem, tr.warm_solver() if warm else tr.solver, args,
                                   pv, scale, built, lo, hi, setup, t_solve)
        if warm and sol.status not in (Status.OPTIMAL, Status.TIME_LIMIT):
            # the warm start's multipliers or its lighter linear algebra did not carry this
            # cycle: the cold solver from the same primal point decides
            first = sol
            sol = self._ipopt_solution(tr, problem, tr.solver, cold_args, pv, scale, built, lo,
                                       hi, setup, _time.perf_counter())
            n_first = int(first.extras.get("iterations", 0))
            sol = dataclasses.replace(
                sol, solve_time=first.solve_time + sol.solve_time,
                iterations=(sol.iterations or 0) + n_first,
                extras={**sol.extras, "iterations": sol.extras.get("iterations", 0) + n_first},
                message=f"{sol.message} (re-solved without the warm start, which ended "
                        f"{first.status.name}: {first.message})")
        return sol

    def _ipopt_solution(self, tr: _Transcription, problem: CycleProblem, solver: ca.Function,
                        args: dict[str, Any], pv: NDArray, scale: float, built: bool,
                        lo: float, hi: float, setup: float, t_solve: float) -> CycleSolution:
        """IPOPT (``solver``) on ``args`` and the :class:`CycleSolution` of its result."""
        try:
            res, stats, lbg, ubg = self._run_ipopt(tr, problem, solver, args)
        except RuntimeError as e:  # a hard failure inside IPOPT / CasADi
            return self._failed(problem, f"IPOPT raised: {e}", setup,
                                _time.perf_counter() - t_solve)
        solve = _time.perf_counter() - t_solve
        return self._solution(tr, problem, stats, res, lbg, ubg, pv, scale, built, lo, hi,
                              setup, solve)

    @staticmethod
    def _initial_point(tr: _Transcription, problem: CycleProblem,
                       same_mesh: CycleSolution | None, warm_start: CycleSolution | None,
                       T0: float) -> NDArray:
        """The NLP's initial point: the previous cycle's primal point on the same mesh, else
        the previous solution interpolated, else the Hermite guess (:func:`_hermite_guess`)."""
        if same_mesh is not None:  # the previous cycle's primal point, from T0
            x0 = np.array(same_mesh.extras["nlp_x"], float)
            x0[0] = T0
            return x0
        x0 = np.zeros(tr.nw)
        starts, colloc = tr.times(T0)
        if warm_start is not None and warm_start.time.size > 1:
            def guess(t):
                return warm_start.sample(t)
        else:
            def guess(t):
                return _hermite_guess(problem, T0, t)
        x0[0] = T0
        xs, _ = guess(starts)
        xc, uc = guess(colloc.ravel())
        xc = xc.reshape(tr.nx, *colloc.shape)
        uc = uc.reshape(colloc.shape)
        x0[tr.x_idx] = xs
        x0[tr.xc_idx] = xc.transpose(1, 2, 0).reshape(tr.xc_idx.shape)
        x0[tr.u_idx] = uc if tr.nu == tr.d else uc.mean(axis=1, keepdims=True)
        return x0

    @staticmethod
    def _objective_scale(tr: _Transcription, o: CollocationOptions,
                         same_mesh: CycleSolution | None, x0: NDArray, pv: NDArray) -> float:
        """The objective's scale: the option, the previous cycle's on the same mesh (its
        multipliers, the dual warm start, are in it), else one over the cost at ``x0``."""
        if o.objective_scale is not None:
            return float(o.objective_scale)
        if same_mesh is not None and np.isfinite(same_mesh.extras.get("objective_scale",
                                                                      np.nan)):
            return float(same_mesh.extras["objective_scale"])
        J0 = float(sum(tr.terms(x0, pv)))
        return 1.0 / J0 if np.isfinite(J0) and J0 > 1e-12 else 1.0

    def _run_ipopt(self, tr: _Transcription, problem: CycleProblem, solver: ca.Function,
                   args: dict[str, Any]
                   ) -> tuple[dict[str, NDArray], dict[str, Any], NDArray, NDArray]:
        """IPOPT, re-solved (at most 3 times) until the rows of the path constraints whose
        window moves with ``T`` match the solution's ``T``; ``(result, statistics, lbg,
        ubg)``."""
        res, stats = tr.run(solver, args)
        lbg, ubg = args["lbg"], args["ubg"]
        for _ in range(3):
            lbg2, ubg2 = self._constraint_bounds(tr, problem, float(res["x"][0]))
            if np.array_equal(np.isinf(lbg2), np.isinf(args["lbg"])) and \
                    np.array_equal(np.isinf(ubg2), np.isinf(args["ubg"])):
                break
            args.update(x0=res["x"], lbg=lbg2, ubg=ubg2, lam_x0=res["lam_x"],
                        lam_g0=res["lam_g"])
            lbg, ubg = lbg2, ubg2
            res, stats = tr.run(solver, args)
        return res, stats, lbg, ubg

    def _solution(self, tr: _Transcription, problem: CycleProblem, stats: Mapping[str, Any],
                  res: Mapping[str, NDArray], lbg: NDArray, ubg: NDArray, pv: NDArray,
                  scale: float, built: bool, lo: float, hi: float, setup: float,
                  solve: float) -> CycleSolution:
        """The :class:`CycleSolution` of an IPOPT result (``stats`` its statistics): status,
        cost by term, states at the interval bounds, the collocation polynomials and the
        warm-start data."""
        ret = str(stats.get("return_status", "unknown"))
        status = IPOPT_STATUS.get(ret, Status.FAILED)
        w = res["x"]
        T = float(w[0])
        vals = tr.terms(w, pv)
        terms = dict(zip(tr.running_names + tr.terminal_names, vals, strict=True))
        terms = {k: float(terms[k]) for k in tr.term_names}
        cost = float(sum(terms.values()))
        starts, colloc = tr.times(T)
        states = w[tr.x_idx]
        Uc = np.broadcast_to(w[tr.u_idx], (tr.u_idx.shape[0], tr.d))  # (n_int, d)
        u_mean = Uc @ tr.B[1:]
        Xc = w[tr.xc_idx].reshape(-1, tr.d, tr.nx).transpose(2, 0, 1)  # (n_x, n_int, d)
        g_val = res["g"]
        viol = float(np.max(np.r_[0.0, lbg - g_val, g_val - ubg]))
        if not (np.isfinite(cost) and np.all(np.isfinite(states))):
            status = Status.FAILED
        msg = f"IPOPT: {ret} after {stats.get('iter_count', '?')} iterations"
        on_bound = min(T - lo, hi - T) < 1e-7 * max(1.0, hi)
        if on_bound and status.success:
            msg += on_bound_note(lo, hi)
        tgt = problem.target_at(T) if np.isfinite(T) else None
        extras = {
            "iterations": int(stats.get("iter_count", -1)),
            "return_status": ret,
            "constraint_violation": viol,
            "mesh": (tr.n_imp, tr.n_free, tr.d, tr.control),
            "built": built,
            "impact_time_bounds": (lo, hi),
            "on_bound": on_bound,
            "target": tgt if tgt is not None else np.full(problem.n_target, np.nan),
            "collocation_tau": tr.tau.copy(),
            "collocation_time": colloc.ravel(),
            "collocation_states": Xc.reshape(tr.nx, -1),
            "collocation_inputs": Uc.reshape(1, -1),
            "objective_scale": scale,
            "nlp_x": w,
            "nlp_lam_x": res["lam_x"],
            "nlp_lam_g": res["lam_g"],
        }
        return CycleSolution(
            backend=self.name, status=status, message=msg, impact_time=T, cost=cost,
            cost_terms=terms, time=starts, states=states, inputs=u_mean[None, :],
            setup_time=setup, solve_time=solve, extras=extras, problem_name=problem.name,
            target=tgt.copy() if tgt is not None else np.full(2, np.nan),
            on_bound=on_bound, impact_time_range=(lo, hi), iterations=extras["iterations"],
            nodes=colloc.ravel(),
            interpolant=CollocationInterpolant(tau=tr.tau.copy(), points=Xc,
                                               input_points=np.array(Uc)), problem=problem)

    @staticmethod
    def _constraint_bounds(tr: _Transcription, problem: CycleProblem,
                           T: float) -> tuple[NDArray, NDArray]:
        lbg, ubg = tr.lbg.copy(), tr.ubg.copy()
        if not tr.path:
            return lbg, ubg
        starts, _ = tr.times(T)
        h = np.diff(starts)
        c_start = np.array([problem.constraint_start(c) for c in tr.path])
        c_end = np.array([c.end for c in tr.path])
        rows, k, frac, ci = tr.path_row_table
        t = starts[k] + frac * h[k]
        out = (t < c_start[ci] - 1e-12) | (t > T - c_end[ci] + 1e-12)
        lbg[rows[out]], ubg[rows[out]] = -np.inf, np.inf
        rows, k, ci = tr.end_row_table
        te = T - c_end[ci]
        out = ~((starts[k] <= te) & (te < starts[k] + h[k])) | (te < c_start[ci])
        lbg[rows[out]], ubg[rows[out]] = -np.inf, np.inf
        return lbg, ubg

    def _failed(self, problem: CycleProblem, msg: str, setup: float,
                solve: float) -> CycleSolution:
        return self.failure(problem, Status.FAILED, msg, setup, solve)

    def check_tolerances(self, options: Any) -> CheckTolerances:
        """Collocation's residuals: the plant between the nodes is the collocation
        polynomial's (error ~1e-9 relative on the default mesh, 2d-1 order), so the dynamics
        tolerance is 1e-5 of the state's peak; constraints at the nodes to IPOPT's
        feasibility, ~1e-8."""
        return CheckTolerances(dynamics=1e-5, constraints=1e-6, target=1e-9)
