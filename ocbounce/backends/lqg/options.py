"""The options of the ``lqg`` backend."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from ocbounce._validate import option_bool, option_choice, option_float, option_int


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
    estimation_tol
        Convergence tolerance of the iteration of the control law and the filter, per
        horizon: the relative change of the expected cost between two iterations.
    estimation_max_iter
        Iteration cap of the iteration of the control law and the filter, per horizon (an
        iteration that reaches it unconverged makes the solve ``MAX_ITER``).
    estimation_search
        ``"bound"`` (default): branch and bound over the grid horizons with the fully observed
        optimum as lower bound (the same T* as solving every horizon); ``"scan"``: solve every
        horizon. The search is exact over the grid horizons given the per-horizon costs.
    estimation_starts
        Initial laws of each horizon's iteration (default 1, the fully observed law; 2 adds
        the zero law, more add the fully observed law scaled between 1 and 0). The iteration
        can have several fixed points: when the starts reach costs more than 1e-6 apart
        (relative) the status is ``INACCURATE``, with a warning, the lowest cost is kept and
        ``extras["estimation_start_costs"]`` holds the starts' costs.
    max_time
        Wall-time limit (s) of the solve with a sensory channel (default ``None``: none); the
        iteration stops before a pass that would end past it (judged by the previous pass),
        with status ``TIME_LIMIT``.
    memory_limit
        Memory budget (GiB) of the estimator's arrays, checked before they are allocated
        (default ``None``: a quarter of the machine's physical memory); a sensory delay whose
        estimator needs more is refused with a ``ProblemError`` naming ``sensory_delay``.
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
    estimation_starts: int = 1
    max_time: float | None = None
    memory_limit: float | None = None

    def __post_init__(self) -> None:
        option_float("dt", self.dt, positive=True)
        option_choice("estimator", self.estimator, ("current", "predictor"))
        option_float("estimation_tol", self.estimation_tol, positive=True, maximum=1.0)
        option_int("estimation_max_iter", self.estimation_max_iter, minimum=1, maximum=10_000)
        option_choice("estimation_search", self.estimation_search, ("bound", "scan"))
        option_int("estimation_starts", self.estimation_starts, minimum=1, maximum=16)
        option_float("max_time", self.max_time, positive=True, allow_none=True)
        option_float("memory_limit", self.memory_limit, positive=True, allow_none=True)
        option_choice("cost_discretization", self.cost_discretization, ("per_step", "exact"))
        option_bool("signal_noise", self.signal_noise)
        option_bool("refine", self.refine)
        option_float("refine_tol", self.refine_tol, positive=True, maximum=1.0)
        option_float("impact_time", self.impact_time, positive=True, allow_none=True)
