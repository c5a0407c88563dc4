r"""LQG with an optimal estimator: the control law and the filter computed jointly (Todorov 2005).

The plant, the channel and the estimator (on the delay-augmented state of
:func:`ocbounce.statement.sensing.delay_augmented_system`) are those of Todorov's (2005) problem
statement:
his dynamics with control-dependent noise, his observation with state-dependent noise, his
control law on the estimate and his quadratic cost (here with a cross weight and a terminal
weight :math:`W_f`). The page ``docs/estimation.md`` writes each of his equations in this
notation, labelled (T1)-(T8) there, with the function that implements it.

.. math::
    x_{t+1} = A x_t + B u_t + \xi_t + \textstyle\sum_i \varepsilon^i_t C_i u_t,\qquad
    y_t = H x_t + \omega_t + \textstyle\sum_j \epsilon^j_t D_j x_t,

    u_t = -L_t \hat x_t,\qquad \text{cost } \textstyle\sum_t [x_t; u_t]^\top W_t [x_t; u_t]
    + x_N^\top W_f x_N .

**Information pattern** (``pattern``):

* ``"current"`` — a linear estimator of the current state from ``y_0..y_t``, its gains fixed
  in advance (non-adaptive; not the conditional mean with control-dependent noise):
  prior :math:`\bar x_{t} = A\hat x_{t-1} + B u_{t-1}`, update
  :math:`\hat x_t = \bar x_t + K_t (y_t - H\bar x_t) + \eta_t`. As the observation noise goes
  to zero with every plant state observed it tends to the fully observed law of the ``lqg``
  backend (Eqs 10-11 of the paper). It departs from Todorov's estimator in this only: ``y_t``
  corrects the prediction before ``u_t`` is computed, with his gain without its leading
  :math:`A`.
* ``"predictor"`` — Todorov's one-step predictor (his estimator with internal noise, as
  stated in his problem statement and in his ``kalman_lqg``),
  :math:`\hat x_{t+1} = A\hat x_t + B u_t + K_t(y_t - H\hat x_t) + \eta_t`: ``u_t`` uses
  ``y`` up to ``t - 1``. Its noise-free limit is a different law, in which the control-noise
  term of the recursion is :math:`C^\top (Q_{t+1} + A^\top S_{t+2} A) C` instead of
  :math:`C^\top S_{t+1} C` (the controller sees its own motor noise one step late).

**The iteration** (Todorov's 2005 coordinate descent: alternate the control law given the
filter and the filter given the control law until the expected cost converges). Both are
computed here on the *joint* state :math:`w = [\hat x; e]`, :math:`e = x - \hat x`, whose
closed loop is linear with multiplicative noise for fixed gains, so that

* the **filter given the law** (forward pass) is the minimum error-variance gain of each step
  from the exact moments of :math:`w` (Todorov 2005, his filter given the controller: his
  gain, with :math:`E[xx^\top] = \Sigma^e + \Sigma^{\hat x} + \Sigma^{\hat x e} +
  \Sigma^{e \hat x}` in the state-dependent noise term),
  :math:`K_t = \Sigma^e H^\top (H\Sigma^e H^\top + \Omega^\omega + \sum_j D_j E[xx^\top]
  D_j^\top)^{-1}` (``current``; times :math:`A` for the predictor);
* the **law given the filter** (backward pass) is the minimizer of the exact cost-to-go
  :math:`w^\top P_{t+1} w + s_{t+1}` of the closed loop (no restriction of its form, cross
  terms between :math:`\hat x` and :math:`e` kept), over :math:`u_t` as a function of
  :math:`\hat x_t` with :math:`E[e_t | \hat x_t] = 0` — exact when the estimate and its error
  are uncorrelated (no internal noise), as for Todorov's restricted cost-to-go
  :math:`x^\top S^x x + e^\top S^e e + s` (Todorov 2005, his controller given the filter:
  the :math:`S^x, S^e` recursion and its gain
  :math:`L_t = (R + B^\top S^x B + \sum_i C_i^\top (S^x + S^e) C_i)^{-1} B^\top S^x A`);
* the **expected cost** of every iterate is exact: the mean and covariance of :math:`w` are
  propagated forward (the state-dependent noise from the second moments), and the cost is the
  sum of the expected stage costs (non-negative terms through a factor of each weight, as in
  :func:`ocbounce.numerics.riccati.evaluate_policy`); Todorov's expected cost
  :math:`\hat x_0^\top S^x_0 \hat x_0 + \mathrm{tr}((S^x_0 + S^e_0)\Sigma^e_0) + s_0` is
  its backward counterpart (``quadratic_form_cost`` here).

With additive noise only the forward pass is the standard Kalman filter and the backward pass
the certainty-equivalent LQR (separation): one iteration is then exact.

**Free time** (:func:`scan_horizons`): the filter pass depends on the horizon (its moments
start at the cycle start) and the law on the steps remaining, so no single sweep serves every
horizon; each horizon is solved to the tolerance, warm-started from the neighbouring
horizon's gains (laws by steps remaining, filters by time). The warm start changes the path
and can change the fixed point reached (the iteration can have several; ``starts`` of
:func:`solve_estimation` tries several initial laws and reports when they disagree);
``benchmarks/bench_estimation.py`` prints the difference against cold re-solves.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ocbounce.errors import ProblemError, SolverFailed
from ocbounce.numerics import estimation_kernels as ek
from ocbounce.numerics.discretize import CycleGrid, augmented_initial_state, psd_factor
from ocbounce.numerics.estimation_budget import (
    MEMORY_FRACTION,
    MOMENT_ARRAYS,
    SYSTEM_ARRAYS,
    check_memory,
    estimation_memory,
    physical_memory,
)
from ocbounce.numerics.grid import grid_horizons
from ocbounce.numerics.riccati import backward_sweep, evaluate_policy, head_recursion, horizon_costs
from ocbounce.statement.sensing import AugmentedSystem, ObservationModel, delay_augmented_system

__all__ = [
    "PATTERNS",
    "EstimationResult",
    "ForwardPass",
    "fully_observed_gains",
    "forward_pass",
    "backward_pass",
    "solve_estimation",
    "cycle_system",
    "solve_horizon",
    "HorizonScan",
    "scan_horizons",
    "bound_horizons",
    "fully_observed_lower_bounds",
    "CycleEstimate",
    "solve_cycle",
    "expected_cost_terms",
    "EstimationBreakdown",
    "EstimationTimeLimit",
    "estimation_memory",
    "physical_memory",
    "check_memory",
    "MEMORY_FRACTION",
    "MOMENT_ARRAYS",
    "SYSTEM_ARRAYS",
]

PATTERNS = ("current", "predictor")
Pattern = Literal["current", "predictor"]


class EstimationBreakdown(SolverFailed, ArithmeticError):
    """The control-law recursion broke down (its curvature is not positive definite)."""


class EstimationTimeLimit(SolverFailed):
    """The iteration stopped at its wall-time deadline (``deadline`` of
    :func:`solve_estimation`)."""


EPS = float(np.finfo(float).eps)

START_AGREEMENT = 1e-6
"""Relative difference of the costs of several starts (``starts`` of :func:`solve_estimation`)
above which they are reported as different fixed points."""

# --------------------------------------------------------------------------------------------
# Small pieces
# --------------------------------------------------------------------------------------------


def _sym(X: NDArray) -> NDArray:
    return 0.5 * (X + X.T)


def _check_pattern(pattern: Any) -> str:
    if not isinstance(pattern, str) or pattern not in PATTERNS:
        raise ProblemError("pattern", pattern, "must be 'current' or 'predictor'")
    return pattern


def fully_observed_gains(sys: AugmentedSystem) -> tuple[NDArray, NDArray]:
    """The fully observed law of the augmented system (the ``lqg`` recursion, Eqs 10-11):
    ``H = R + B'SB + sum_i C_i'SC_i``, ``L = H^{-1}(B'SA + N')``; returns ``(L (N, m, n),
    S_0)``."""
    n, m, N = sys.n, sys.m, sys.N
    S = sys.Wf.copy()
    L = np.empty((N, m, n))
    for t in range(N - 1, -1, -1):
        A, B, W = sys.A[t], sys.B[t], sys.W[t]
        Hc = W[n:, n:] + B.T @ S @ B + sum(C.T @ S @ C for C in sys.C[t])
        G = B.T @ S @ A + W[n:, :n]
        L[t] = np.linalg.solve(Hc, G)
        S = _sym(W[:n, :n] + A.T @ S @ A - G.T @ L[t])
    return L, S


# --------------------------------------------------------------------------------------------
# Forward pass: the filter given the law, and the exact moments and cost
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ForwardPass:
    """Moments of the closed loop with the estimator and its exact expected cost.

    Attributes
    ----------
    K
        ``(N, n, k)`` filter gains (``K[t]`` uses ``y_t``).
    mean
        ``(N + 1, 2n)`` mean of ``w = [x_hat; e]`` (after the update of each time with the
        ``current`` pattern; ``e`` has zero mean).
    cov
        ``(N + 1, 2n, 2n)`` covariance of ``w``.
    stage_costs
        ``(N + 1,)`` expected cost of each stage (the last is the terminal cost).
    """

    K: NDArray
    mean: NDArray
    cov: NDArray
    stage_costs: NDArray

    @property
    def cost(self) -> float:
        return float(np.sum(self.stage_costs))

    def state_mean(self) -> NDArray:
        """``(N + 1, n)`` mean of the true state (equal to that of the estimate)."""
        n = self.mean.shape[1] // 2
        return self.mean[:, :n] + self.mean[:, n:]

    def state_cov(self) -> NDArray:
        """``(N + 1, n, n)`` covariance of the true state ``x = x_hat + e``."""
        n = self.mean.shape[1] // 2
        c = self.cov
        return c[:, :n, :n] + c[:, :n, n:] + c[:, n:, :n] + c[:, n:, n:]

    def error_cov(self) -> NDArray:
        """``(N + 1, n, n)`` covariance of the estimation error ``e``."""
        n = self.mean.shape[1] // 2
        return self.cov[:, n:, n:]


def _pass_data(sys: AugmentedSystem) -> dict[str, Any]:
    """The contiguous arrays the compiled passes take (factors of the weights computed once
    per distinct weight)."""
    c = np.ascontiguousarray
    n, m, N = sys.n, sys.m, sys.N
    Fs = np.zeros((N, n + m, n + m))
    seen: dict[bytes, NDArray] = {}
    for t in range(N):
        key = sys.W[t].tobytes()
        F = seen.get(key)
        if F is None:
            F = seen[key] = psd_factor(sys.W[t])
        Fs[t, : F.shape[0]] = F
    Ff = psd_factor(sys.Wf)
    return dict(A=c(sys.A), B=c(sys.B), C=c(sys.C), Pc=c(sys.process_cov), H=c(sys.H),
                D=c(sys.D), R=c(sys.obs_cov, dtype=float), E=c(sys.est_cov),
                Fx=c(Fs[:, :, :n]), Fu=c(Fs[:, :, n:]), Ffx=c(Ff),
                Wxx=c(sys.W[:, :n, :n]), Wxu=c(sys.W[:, :n, n:]), Wuu=c(sys.W[:, n:, n:]),
                Wf=c(sys.Wf))


def forward_pass(sys: AugmentedSystem, L: NDArray, X0: NDArray, pattern: Pattern = "current",
                 initial_error_cov: NDArray | None = None,
                 data: dict[str, Any] | None = None,
                 out: ForwardPass | None = None) -> ForwardPass:
    r"""The minimum error-variance filter of each step given the law ``L`` ``(N, m, n)``, the
    exact moments of ``w = [x_hat; e]`` and the expected cost (compiled).

    Todorov (2005), his filter given the controller: the gain of each step is his,
    :math:`A\Sigma^e H^\top(H\Sigma^e H^\top + \Omega^\omega + \sum_j D_j E[xx^\top]
    D_j^\top)^{-1}` for ``"predictor"`` and the same without the leading :math:`A` (a
    correction of the prior) for ``"current"``; the moments are propagated exactly for any
    gains (his error-covariance update is written for the optimal gain).

    ``initial_error_cov`` (``(n, n)``, default 0) is the covariance of the error of the
    estimate ``X0`` of the initial state (before any observation); ``data`` is
    ``_pass_data(sys)`` when the caller reuses it; ``out``, a pass of the same system whose
    arrays are overwritten (every entry is written), saves allocating the moments again.
    """
    n, N = sys.n, sys.N
    k = sys.H.shape[0]
    d = data if data is not None else _pass_data(sys)
    S0 = np.zeros((n, n)) if initial_error_cov is None else np.array(initial_error_cov, float)
    if out is not None and out.cov.shape == (N + 1, 2 * n, 2 * n) and out.K.shape == (N, n, k):
        Ks, means, covs, costs = out.K, out.mean, out.cov, out.stage_costs
    else:
        Ks = np.zeros((N, n, k))
        means = np.empty((N + 1, 2 * n))
        covs = np.empty((N + 1, 2 * n, 2 * n))
        costs = np.empty(N + 1)
    ek._k_forward(d["A"], d["B"], d["C"], d["Pc"], d["H"], d["D"], d["R"], d["E"],
                  np.ascontiguousarray(L, dtype=float), d["Fx"], d["Fu"], d["Ffx"],
                  np.ascontiguousarray(X0, dtype=float), S0, pattern == "current", Ks, means,
                  covs, costs)
    return ForwardPass(K=Ks, mean=means, cov=covs, stage_costs=costs)


# --------------------------------------------------------------------------------------------
# Backward pass: the law given the filter, on the exact cost-to-go of the joint state
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BackwardPass:
    """The law given the filter and the exact cost-to-go of the closed loop.

    Attributes
    ----------
    L
        ``(N, m, n)`` gains, ``u_t = -L_t x_hat_t``.
    P0, s0
        Cost-to-go ``w' P0 w + s0`` at the cycle start (before the first update with the
        ``current`` pattern).
    """

    L: NDArray
    P0: NDArray
    s0: float


def backward_pass(sys: AugmentedSystem, K: NDArray, pattern: Pattern = "current",
                  data: dict[str, Any] | None = None) -> BackwardPass:
    r"""The control law given the filter gains ``K`` ``(N, n, k)`` (see the module notes;
    compiled).

    Todorov (2005), his controller given the filter, on the exact cost-to-go
    :math:`w^\top P_t w + s_t` of ``w = [x_hat; e]`` (cross terms kept) instead of his
    :math:`x^\top S^x_t x + e^\top S^e_t e + s_t`; the law is linear in the estimate,
    ``u_t = -L_t x_hat_t``, as his is.

    Raises
    ------
    EstimationBreakdown
        If the curvature of a step is not positive definite.
    """
    n, m, N = sys.n, sys.m, sys.N
    d = data if data is not None else _pass_data(sys)
    L = np.empty((N, m, n))
    P0 = np.empty((2 * n, 2 * n))
    s0 = ek._k_backward(d["A"], d["B"], d["C"], d["Pc"], d["H"], d["D"], d["R"], d["E"],
                        np.ascontiguousarray(K, dtype=float), d["Wxx"], d["Wxu"], d["Wuu"],
                        d["Wf"], pattern == "current", L, P0)
    if not math.isfinite(s0):
        t = int(L[0, 0, 0])
        raise EstimationBreakdown(
            f"the control-law curvature is not positive definite {N - t} steps before the "
            "end (is the energy weight zero, or an output observed without any noise, so that "
            "the filter divides rounding errors?)")
    return BackwardPass(L=L, P0=P0, s0=float(s0))


# --------------------------------------------------------------------------------------------
# The iteration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EstimationResult:
    r"""The law and the filter of one horizon, iterated to convergence.

    Attributes
    ----------
    L
        ``(N, m, n)`` control gains on the estimate of the augmented state.
    K
        ``(N, n, k)`` filter gains.
    cost
        Exact expected cost of the closed loop with the estimator (Todorov's 2005 expected
        cost of the law and filter pair, summed here over the stages).
    quadratic_form_cost
        ``E[w' P0 w] + s0`` from the backward pass of the last law (a check: equal to ``cost``
        when the last iterate's filter is the one the law was computed for); the counterpart
        of Todorov's :math:`\hat x_0^\top S^x_0 \hat x_0 + \mathrm{tr}((S^x_0 +
        S^e_0)\Sigma^e_0) + s_0`.
    iterations
        Law/filter iterations done.
    converged
        The relative change of the cost fell to ``tol``.
    cost_history
        Expected cost after each filter pass.
    forward
        The moments of the last iterate.
    pattern
        ``"current"`` or ``"predictor"``.
    """

    L: NDArray
    K: NDArray
    cost: float
    quadratic_form_cost: float
    iterations: int
    converged: bool
    cost_history: tuple[float, ...]
    forward: ForwardPass = field(repr=False)
    pattern: str = "current"
    stalled: bool = False
    rounding_floor: float = 0.0
    start_costs: tuple[float, ...] = ()

    @property
    def fixed_points_agree(self) -> bool:
        """Every start (``starts`` of :func:`solve_estimation`) reached the same cost within
        :data:`START_AGREEMENT` (relative); True with one start."""
        c = np.asarray(self.start_costs, float)
        if c.size < 2:
            return True
        return bool(np.all(np.isfinite(c))
                    and c.max() - c.min() <= START_AGREEMENT * abs(c.min()))

    @property
    def message(self) -> str:
        if self.converged:
            msg = f"converged in {self.iterations} iterations"
        elif self.stalled:
            msg = (f"stopped after {self.iterations} iterations at the rounding floor of the "
                   f"passes (the cost rose by {self.last_change:.3g} relative, within "
                   f"{self.rounding_floor:.3g} = n eps (1 + max|K H|)^2)")
        else:
            msg = (f"not converged after {self.iterations} iterations (last relative change "
                   f"{self.last_change:.3g})")
        if not self.fixed_points_agree:
            costs = ", ".join(f"{c:.10g}" for c in self.start_costs)
            msg += f"; the starts reached different fixed points (costs {costs})"
        return msg

    @property
    def last_change(self) -> float:
        h = self.cost_history
        if len(h) < 2:
            return math.inf
        return abs(h[-1] - h[-2]) / max(abs(h[-1]), 1e-300)


def solve_estimation(sys: AugmentedSystem, X0: NDArray, *, pattern: Pattern = "current",
                     tol: float = 1e-12, max_iter: int = 100,
                     initial_error_cov: NDArray | None = None,
                     L_init: NDArray | None = None, starts: int = 1,
                     deadline: float | None = None) -> EstimationResult:
    """Alternate the filter given the law and the law given the filter (Todorov 2005).

    Todorov's coordinate descent: :func:`forward_pass` (his filter given the controller) and
    :func:`backward_pass` (his controller given the filter) in turn, from the fully observed
    law, until the relative change of the exact expected cost is at most ``tol``. The
    iteration also stops (``stalled``) when the cost rises by less than the rounding floor of
    the passes, ``n eps (1 + max|K H|)^2`` relative: each pass minimizes exactly, so a rise is
    rounding (it happens with outputs observed without noise, whose gains are large).

    Parameters
    ----------
    sys
        The delay-augmented system of the horizon.
    X0
        Initial augmented state (its estimate is ``X0``, exact unless ``initial_error_cov``).
    pattern
        ``"current"`` or ``"predictor"`` (module notes).
    tol
        Stop when the relative change of the expected cost between two iterates is ``<= tol``.
    max_iter
        Iteration cap (the result then says ``converged=False``).
    initial_error_cov
        ``(n, n)`` covariance of the initial estimate's error.
    L_init
        Initial law (default: the fully observed law, :func:`fully_observed_gains`).
    starts
        Number of initial laws: ``L_init`` (or the fully observed law) then ``a L_fo`` for
        ``a`` in ``linspace(1, 0, starts)[1:]`` (``starts=2``: the zero law). The iteration can
        have several fixed points; the lowest cost is returned, every start's cost in
        ``start_costs`` (NaN for a start that broke down) and ``fixed_points_agree`` says
        whether they agree within :data:`START_AGREEMENT`.
    deadline
        A :func:`time.perf_counter` value: the iteration stops before a pass that would end
        after it (judged by the previous pass's duration).

    Raises
    ------
    ProblemError
        For a bad ``pattern``, ``tol``, ``max_iter`` or ``starts``.
    EstimationBreakdown
        If the law's curvature is not positive definite (from every start).
    EstimationTimeLimit
        At the ``deadline``.
    """
    pattern, X0, L = _check_estimation_args(sys, X0, pattern, tol, max_iter, L_init)
    if isinstance(starts, bool) or not isinstance(starts, (int, np.integer)) \
            or not 1 <= starts <= 16:
        raise ProblemError("starts", starts, "must be an integer in [1, 16]")
    if starts == 1:
        return _iterate(sys, X0, L, pattern, tol, max_iter, initial_error_cov, deadline)
    L_fo = fully_observed_gains(sys)[0]
    laws = [L] + [a * L_fo for a in np.linspace(1.0, 0.0, int(starts))[1:].tolist()]
    best: EstimationResult | None = None
    costs: list[float] = []
    failure: EstimationBreakdown | None = None
    for L0 in laws:
        try:
            res = _iterate(sys, X0, L0, pattern, tol, max_iter, initial_error_cov, deadline)
        except EstimationBreakdown as e:
            failure = failure or e
            costs.append(math.nan)
            continue
        costs.append(res.cost)
        if best is None or res.cost < best.cost:
            best = res
        del res
    if best is None:
        assert failure is not None
        raise failure
    return dataclasses.replace(best, start_costs=tuple(costs))


def _rounding_floor(sys: AugmentedSystem, K: NDArray) -> float:
    """``n eps (1 + max|K H|)^2``: the relative rounding of the passes' products with the
    gain matrix ``G = K H`` (a bound: ``max|K| k max|H|`` for ``max|K H|``)."""
    k = sys.H.shape[0]
    g = float(np.max(np.abs(K))) * k * float(np.max(np.abs(sys.H))) if K.size else 0.0
    return sys.n * EPS * (1.0 + g) ** 2


def _iterate(sys: AugmentedSystem, X0: NDArray, L: NDArray, pattern: Pattern, tol: float,
             max_iter: int, initial_error_cov: NDArray | None,
             deadline: float | None) -> EstimationResult:
    """The coordinate descent of :func:`solve_estimation` from the law ``L``."""
    history: list[float] = []
    converged = stalled = False
    data = _pass_data(sys)
    t0 = time.perf_counter()
    if deadline is not None and t0 > deadline:
        raise EstimationTimeLimit(
            f"the search stopped at the time limit before the horizon of {sys.N} steps")
    fw = forward_pass(sys, L, X0, pattern, initial_error_cov, data)
    step = 2.0 * (time.perf_counter() - t0)  # a backward and a forward pass
    history.append(fw.cost)
    bw = None
    it = 0
    floor = 0.0
    while it < max_iter:
        if deadline is not None and time.perf_counter() + step > deadline:
            raise EstimationTimeLimit(
                f"the iteration of the law and the filter stopped at the time limit after "
                f"{it} iterations (one takes {step:.3g} s on an augmented state of {sys.n} over "
                f"{sys.N} steps)")
        t0 = time.perf_counter()
        it += 1
        bw = backward_pass(sys, fw.K, pattern, data)
        fw_new = forward_pass(sys, bw.L, X0, pattern, initial_error_cov, data, out=fw)
        step = time.perf_counter() - t0
        history.append(fw_new.cost)
        L, fw = bw.L, fw_new
        if not math.isfinite(fw.cost):
            break
        change = history[-1] - history[-2]
        if abs(change) <= tol * abs(history[-1]):
            converged = True
            break
        if change > 0:
            floor = _rounding_floor(sys, fw.K)
            if change <= floor * abs(history[-1]):
                stalled = True
                break
    assert bw is not None
    # the cost-to-go of the last law with the filter it was computed for (one pass earlier)
    return EstimationResult(L=L, K=fw.K, cost=fw.cost,
                            quadratic_form_cost=_form(bw, X0, sys.n, pattern, sys,
                                                      initial_error_cov),
                            iterations=it, converged=converged, cost_history=tuple(history),
                            forward=fw, pattern=pattern, stalled=stalled, rounding_floor=floor)


def _check_estimation_args(sys: AugmentedSystem, X0: NDArray, pattern: Any, tol: Any,
                           max_iter: Any, L_init: NDArray | None
                           ) -> tuple[Pattern, NDArray, NDArray]:
    """The checked ``pattern`` and ``X0`` of :func:`solve_estimation` and its initial law."""
    pattern = _check_pattern(pattern)
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not 0 < tol < 1:
        raise ProblemError("tol", tol, "must be a number in (0, 1)")
    if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 1:
        raise ProblemError("max_iter", max_iter, "must be an integer >= 1")
    X0 = np.asarray(X0, float)
    if X0.shape != (sys.n,) or not np.all(np.isfinite(X0)):
        raise ProblemError("X0", X0, f"must be {sys.n} finite numbers")
    L = fully_observed_gains(sys)[0] if L_init is None else np.array(L_init, float)
    if L.shape != (sys.N, sys.m, sys.n):
        raise ProblemError("L_init", L.shape, f"must be ({sys.N}, {sys.m}, {sys.n})")
    return pattern, X0, L


def _form(bw: BackwardPass, X0: NDArray, n: int, pattern: str, sys: AugmentedSystem,
          initial_error_cov: NDArray | None) -> float:
    w = np.concatenate([X0, np.zeros(n)])
    val = float(w @ bw.P0 @ w) + bw.s0
    if initial_error_cov is not None:
        val += float(np.sum(bw.P0[n:, n:] * initial_error_cov))
    return val


# --------------------------------------------------------------------------------------------
# The cycle on the grid
# --------------------------------------------------------------------------------------------


def cycle_system(grid: CycleGrid, n_steps: int, observation: ObservationModel, *,
                 process_cov: NDArray | None = None) -> AugmentedSystem:
    """The delay-augmented system of the horizon of ``n_steps`` grid steps of ``grid``."""
    steps = grid.steps(int(n_steps))
    return delay_augmented_system(
        [s.A for s in steps], [s.B for s in steps], [s.W for s in steps],
        grid.model.terminal_total, observation, grid.dt,
        kappa=[s.kappa for s in steps], process_cov=process_cov)


def solve_horizon(problem: Any, grid: CycleGrid, n_steps: int,
                  observation: ObservationModel, *, pattern: Pattern = "current",
                  tol: float = 1e-12, max_iter: int = 100,
                  process_cov: NDArray | None = None,
                  L_init: NDArray | None = None,
                  initial_error_cov: NDArray | None = None, starts: int = 1,
                  deadline: float | None = None) -> EstimationResult:
    """:func:`solve_estimation` on the cycle horizon ``T = n_steps * dt`` of ``problem``."""
    sys = cycle_system(grid, n_steps, observation, process_cov=process_cov)
    z0 = augmented_initial_state(problem, n_steps * grid.dt)[0]
    return solve_estimation(sys, sys.initial_state(z0), pattern=pattern, tol=tol,
                            max_iter=max_iter, L_init=L_init,
                            initial_error_cov=initial_error_cov, starts=starts,
                            deadline=deadline)


def _shift_law(L: NDArray, N_new: int) -> NDArray:
    """A law of ``N_new`` steps from one of ``len(L)`` steps, matched by steps remaining
    (the steps before the oldest repeat its first gain)."""
    N = L.shape[0]
    out = np.empty((N_new,) + L.shape[1:])
    for t in range(N_new):
        j = N - (N_new - t)
        out[t] = L[max(j, 0)]
    return out


@dataclass(frozen=True)
class HorizonScan:
    """The expected cost with the estimator of every candidate horizon.

    Attributes
    ----------
    horizons
        ``(C,)`` grid horizons (steps).
    cost
        ``(C,)`` expected costs.
    iterations
        ``(C,)`` iterations each horizon took.
    converged
        ``(C,)`` convergence of each horizon.
    stalled
        ``(C,)`` the horizons whose iteration stopped at its rounding floor.
    best
        Index of the minimum.
    results
        The per-horizon :class:`EstimationResult` (only the best is kept unless
        ``keep_all``).
    """

    horizons: NDArray
    cost: NDArray
    iterations: NDArray
    converged: NDArray
    best: int
    results: dict[int, EstimationResult]
    stalled: NDArray | None = None

    @property
    def settled(self) -> bool:
        """Every horizon solved converged or stopped at its rounding floor (``stalled``)."""
        st = np.zeros_like(self.converged) if self.stalled is None else self.stalled
        return bool(np.all(self.converged | st))

    @property
    def best_horizon(self) -> int:
        return int(self.horizons[self.best])


def scan_horizons(problem: Any, grid: CycleGrid, observation: ObservationModel,
                  horizons: Sequence[int] | NDArray, *, pattern: Pattern = "current",
                  tol: float = 1e-12, max_iter: int = 100, warm_start: bool = True,
                  process_cov: NDArray | None = None,
                  keep_all: bool = False,
                  initial_error_cov: NDArray | None = None, starts: int = 1,
                  deadline: float | None = None) -> HorizonScan:
    """The free impact time: the converged expected cost of every horizon of ``horizons``.

    Each horizon is solved to ``tol``; with ``warm_start`` the iteration starts from the law of
    the previous horizon (matched by steps remaining) instead of the fully observed law.
    ``starts`` and ``deadline`` are those of :func:`solve_estimation`.
    """
    if not isinstance(warm_start, (bool, np.bool_)):
        raise ProblemError("warm_start", warm_start, "must be True or False")
    Ns = np.asarray(horizons, dtype=int)
    if Ns.ndim != 1 or Ns.size == 0:
        raise ProblemError("horizons", horizons, "must be a non-empty sequence of step counts")
    cost = np.empty(Ns.size)
    iters = np.empty(Ns.size, dtype=int)
    conv = np.empty(Ns.size, dtype=bool)
    stalled = np.zeros(Ns.size, dtype=bool)
    results: dict[int, EstimationResult] = {}
    prev: EstimationResult | None = None
    for i, N in enumerate(Ns.tolist()):
        init = _shift_law(prev.L, N) if (warm_start and prev is not None) else None
        res = solve_horizon(problem, grid, N, observation, pattern=pattern, tol=tol,
                            max_iter=max_iter, process_cov=process_cov, L_init=init,
                            initial_error_cov=initial_error_cov, starts=starts,
                            deadline=deadline)
        cost[i], iters[i], conv[i] = res.cost, res.iterations, res.converged
        stalled[i] = res.stalled
        if keep_all:
            results[N] = res
        prev = res
        del res
    best = int(np.argmin(cost))
    if not keep_all:
        prev = None
        results[int(Ns[best])] = solve_horizon(
            problem, grid, int(Ns[best]), observation, pattern=pattern, tol=tol,
            max_iter=max_iter, process_cov=process_cov, initial_error_cov=initial_error_cov,
            starts=starts, deadline=deadline)
    return HorizonScan(horizons=Ns, cost=cost, iterations=iters, converged=conv, best=best,
                       results=results, stalled=stalled)


# --------------------------------------------------------------------------------------------
# The free-time cycle
# --------------------------------------------------------------------------------------------


def fully_observed_lower_bounds(problem: Any, grid: CycleGrid, horizons: NDArray) -> NDArray:
    """A lower bound of the expected cost of every horizon with any sensory channel: the fully
    observed optimum of the same grid (one Riccati sweep,
    :func:`ocbounce.numerics.riccati.horizon_costs`).

    Every law on estimates is a causal policy of the fully observed problem too (the
    observations, their noise and the internal noise only remove information or add
    randomness), so its exact expected cost is at least the fully observed optimum; where only
    the quadratic form was computed, the form minus its rounding bound is used.
    """
    Ns = np.asarray(horizons, dtype=int)
    Wf = grid.model.terminal_total
    S_free, L_free = backward_sweep(grid.free, Wf, int(Ns.max()) - grid.n_impact + 1)
    hc = horizon_costs(grid.impact, grid.free, grid.n_impact, S_free, L_free, Ns,
                       augmented_initial_state(problem, Ns * grid.dt), Wf, evaluate_all=False)
    lb = np.where(hc.evaluated, hc.cost, hc.form - hc.form_error)
    # the bound must not exceed the true value by rounding: leave a relative margin
    return lb - 1e-9 * np.abs(lb)


def bound_horizons(problem: Any, grid: CycleGrid, observation: ObservationModel,
                   horizons: Sequence[int] | NDArray, *, pattern: Pattern = "current",
                   tol: float = 1e-12, max_iter: int = 100,
                   process_cov: NDArray | None = None,
                   initial_error_cov: NDArray | None = None, starts: int = 1,
                   deadline: float | None = None) -> HorizonScan:
    """The free impact time by branch and bound over the grid horizons: the same minimum as
    :func:`scan_horizons`, solving only the horizons whose lower bound
    (:func:`fully_observed_lower_bounds`) is below the best cost found. The search is exact
    given the per-horizon costs (the fixed points the iteration reaches): a horizon left out
    cannot beat them; it does not make those costs global optima (see ``starts`` of
    :func:`solve_estimation`, with ``deadline``).

    Horizons are solved in increasing order of their bound, each warm-started from the law of
    the nearest horizon solved so far (matched by steps remaining); the search stops when the
    next bound is not below the best expected cost. A horizon left out has ``cost`` NaN and
    ``iterations`` 0 in the returned scan: its cost is proven not lower than the minimum.
    """
    Ns = np.asarray(horizons, dtype=int)
    if Ns.ndim != 1 or Ns.size == 0:
        raise ProblemError("horizons", horizons, "must be a non-empty sequence of step counts")
    lb = fully_observed_lower_bounds(problem, grid, Ns)
    cost = np.full(Ns.size, np.nan)
    iters = np.zeros(Ns.size, dtype=int)
    conv = np.ones(Ns.size, dtype=bool)
    stalled = np.zeros(Ns.size, dtype=bool)
    laws: dict[int, NDArray] = {}  # the law of every horizon solved (for the warm starts)
    kept: EstimationResult | None = None  # the best so far (its moments are large)
    best_cost, best = math.inf, -1
    for i in np.argsort(lb, kind="stable").tolist():
        if not lb[i] < best_cost:
            break
        N = int(Ns[i])
        init = None
        if laws:
            near = min(laws, key=lambda M: abs(M - N))
            init = _shift_law(laws[near], N)
        res = solve_horizon(problem, grid, N, observation, pattern=pattern, tol=tol,
                            max_iter=max_iter, process_cov=process_cov, L_init=init,
                            initial_error_cov=initial_error_cov, starts=starts,
                            deadline=deadline)
        laws[N] = res.L
        cost[i], iters[i], conv[i] = res.cost, res.iterations, res.converged
        stalled[i] = res.stalled
        if res.cost < best_cost:
            best_cost, best, kept = res.cost, i, res
        del res
    assert kept is not None
    return HorizonScan(horizons=Ns, cost=cost, iterations=iters, converged=conv, best=best,
                       results={int(Ns[best]): kept}, stalled=stalled)


@dataclass(frozen=True)
class CycleEstimate:
    """The cycle solved with (or, with the channel off, without) the estimator.

    Attributes
    ----------
    impact_time
        The chosen impact time ``N* dt`` (s), the minimum over the grid horizons.
    n_steps
        ``N*``.
    cost
        The expected cost of the chosen horizon (with the estimator when the channel is on).
    gains
        The law of the chosen horizon: ``(N*, m, n)`` on the estimate of the augmented state
        (``(N*, 1, 6)`` on the state itself, the ``lqg`` backend's gains, when the channel is
        off).
    horizons, costs
        Every candidate horizon and its expected cost (the landscape).
    estimate
        The :class:`EstimationResult` of ``N*`` (``None`` when the channel is off).
    scan
        The :class:`HorizonScan` (``None`` when the channel is off).
    system
        The delay-augmented system of ``N*`` (``None`` when the channel is off).
    initial_state
        The initial augmented state of ``N*``.
    """

    impact_time: float
    n_steps: int
    cost: float
    gains: NDArray
    horizons: NDArray
    costs: NDArray
    estimate: EstimationResult | None
    scan: HorizonScan | None
    system: AugmentedSystem | None
    initial_state: NDArray

    @property
    def filter_gains(self) -> NDArray | None:
        return None if self.estimate is None else self.estimate.K

    @property
    def iterations(self) -> int:
        return 0 if self.estimate is None else self.estimate.iterations

    @property
    def converged(self) -> bool:
        return True if self.scan is None else bool(np.all(self.scan.converged))

    @property
    def settled(self) -> bool:
        """Every horizon converged or stopped at its rounding floor."""
        return True if self.scan is None else self.scan.settled


def _fully_observed_cycle(problem: Any, grid: CycleGrid, Ns: NDArray) -> CycleEstimate:
    """The ``lqg`` backend's grid scan and policy evaluation (refine off), by the same calls of
    :mod:`ocbounce.numerics.riccati` in the same order, so the numbers are the same bits."""
    dt, n_imp = grid.dt, grid.n_impact
    Wf = grid.model.terminal_total
    S_free, L_free = backward_sweep(grid.free, Wf, int(Ns[-1]) - n_imp + 1)
    Z = augmented_initial_state(problem, Ns * dt)
    scan = horizon_costs(grid.impact, grid.free, n_imp, S_free, L_free, Ns, Z, Wf)
    N = int(Ns[scan.best])
    T = float(N * dt)
    steps = grid.steps(N, 0.0)
    n_free = N - n_imp
    _, head = head_recursion(S_free[n_free], steps[:n_imp])
    gains = np.empty((N, 1, head.shape[1]))
    gains[:n_imp, 0] = head
    gains[n_imp:] = L_free[:n_free][::-1]
    z0 = augmented_initial_state(problem, T)[0]
    ev = evaluate_policy(steps, gains, z0, grid.model.terminal)
    return CycleEstimate(impact_time=T, n_steps=N, cost=ev.expected_cost, gains=gains,
                         horizons=Ns, costs=scan.landscape, estimate=None, scan=None,
                         system=None, initial_state=z0)


def solve_cycle(problem: Any, grid: CycleGrid, observation: ObservationModel | None = None,
                *, pattern: Pattern = "current", horizons: Sequence[int] | NDArray | None = None,
                tol: float = 1e-12, max_iter: int = 100, warm_start: bool = True,
                process_cov: NDArray | None = None,
                initial_error_cov: NDArray | None = None,
                search: Literal["bound", "scan"] = "bound", starts: int = 1,
                max_time: float | None = None,
                memory_limit: float | None = None) -> CycleEstimate:
    """The free-time cycle with the sensory channel ``observation`` (``None``: fully observed).

    Parameters
    ----------
    problem
        The :class:`~ocbounce.statement.problem.CycleProblem` (its admissible impact times and
        targets).
    grid
        Its :func:`~ocbounce.numerics.discretize.cycle_grid`.
    observation
        The sensory channel; ``None`` gives the ``lqg`` backend's grid solution (``refine``
        off) bit for bit.
    pattern, tol, max_iter, process_cov, initial_error_cov
        As in :func:`solve_estimation` (``initial_error_cov`` on the delay-augmented state, e.g.
        the error covariance the previous cycle's filter ended with).
    horizons
        Candidate horizons (steps); default every grid horizon of the admissible impact times.
    warm_start
        Start each horizon's iteration from the previous horizon's law (:func:`scan_horizons`).
    search
        ``"bound"`` (default): :func:`bound_horizons`, the same minimum solving only the
        horizons whose fully observed lower bound is below the best cost found (the others'
        ``costs`` are NaN); ``"scan"``: solve every horizon (:func:`scan_horizons`).
    starts
        Initial laws of each horizon's iteration (:func:`solve_estimation`).
    max_time
        Wall-time limit (s) of the search (:class:`EstimationTimeLimit` past it).
    memory_limit
        Budget (bytes) of :func:`check_memory`, checked before anything is allocated
        (default: :data:`MEMORY_FRACTION` of the physical memory).

    Raises
    ------
    ProblemError
        Bad arguments, or an estimation needing more memory than ``memory_limit``.
    EstimationBreakdown, EstimationTimeLimit
        From :func:`solve_estimation`.
    """
    t_start = time.perf_counter()
    if horizons is None:
        lo, hi = problem.admissible_impact_times()
        Ns = grid_horizons(problem, grid.dt, grid.n_impact, lo, hi)
    else:
        Ns = np.asarray(horizons, dtype=int)
        if Ns.ndim != 1 or Ns.size == 0 or np.any(Ns <= grid.n_impact):
            raise ProblemError("horizons", horizons, "must be step counts longer than the "
                               f"impact phase ({grid.n_impact} steps)")
    if observation is None:
        return _fully_observed_cycle(problem, grid, Ns)
    if not isinstance(observation, ObservationModel):
        raise ProblemError("observation", observation, "must be an ObservationModel or None")
    check_memory(observation, grid, Ns, limit=memory_limit, starts=starts)
    deadline = None if max_time is None else t_start + float(max_time)
    if search == "bound":
        scan = bound_horizons(problem, grid, observation, Ns, pattern=pattern, tol=tol,
                              max_iter=max_iter, process_cov=process_cov,
                              initial_error_cov=initial_error_cov, starts=starts,
                              deadline=deadline)
    elif search == "scan":
        scan = scan_horizons(problem, grid, observation, Ns, pattern=pattern, tol=tol,
                             max_iter=max_iter, warm_start=warm_start, process_cov=process_cov,
                             initial_error_cov=initial_error_cov, starts=starts,
                             deadline=deadline)
    else:
        raise ProblemError("search", search, "must be 'bound' or 'scan'")
    N = scan.best_horizon
    res = scan.results[N]
    sys = cycle_system(grid, N, observation, process_cov=process_cov)
    z0 = augmented_initial_state(problem, N * grid.dt)[0]
    return CycleEstimate(impact_time=float(N * grid.dt), n_steps=N, cost=res.cost, gains=res.L,
                         horizons=Ns, costs=scan.cost, estimate=res, scan=scan, system=sys,
                         initial_state=sys.initial_state(z0))


def expected_cost_terms(grid: CycleGrid, estimate: CycleEstimate) -> dict[str, float]:
    """The expected cost of the chosen horizon by term (the running terms of the grid's steps
    and the terminal terms of its model), from the moments of the closed loop with the
    estimator; their sum is ``estimate.cost`` to rounding.

    Raises
    ------
    ProblemError
        With the channel off (the ``lqg`` backend's policy evaluation gives the terms then).
    """
    if estimate.estimate is None or estimate.system is None:
        raise ProblemError("estimate", "channel off", "has no estimator moments",
                           "use ocbounce.numerics.riccati.evaluate_policy for the fully "
                           "observed law")
    fw, sys = estimate.estimate.forward, estimate.system
    n, N, nz = sys.n, sys.N, sys.n_z
    steps = grid.steps(estimate.n_steps)
    mu, cov, L = fw.mean, fw.cov, estimate.gains
    out: dict[str, float] = {}
    for name in steps[0].W_terms:
        total = 0.0
        for t in range(N):
            Wt = steps[t].W_terms[name]
            F = psd_factor(Wt)  # on [z; u], (r, nz + m)
            Fx = np.zeros((F.shape[0], n))
            Fx[:, :nz] = F[:, :nz]
            G = np.hstack([Fx - F[:, nz:] @ L[t], Fx])  # F [x_hat + e; -L x_hat]
            total += float(np.sum((G @ mu[t]) ** 2) + np.sum((G @ cov[t]) * G))
        out[name] = total
    for name, Wf in grid.model.terminal.items():
        F = psd_factor(Wf)
        Fx = np.zeros((F.shape[0], n))
        Fx[:, :nz] = F
        G = np.hstack([Fx, Fx])
        out[name] = float(np.sum((G @ mu[N]) ** 2) + np.sum((G @ cov[N]) * G))
    return out
