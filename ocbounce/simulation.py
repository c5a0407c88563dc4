r"""Hybrid simulation of the two-layer controller over many impacts (Ronsse et al. 2010).

The loop, per cycle (METHODS, "In summary, the simulations were performed as follows"):

1. the discrete layer plans from the ball state after the last impact and the racket state:
   impact time and target (Eqs 1, 6, 7), via the controller of a backend (``lqg`` by default);
2. the continuous layer runs the racket on the control grid (Eqs 10-11) with the
   signal-dependent noise of Eq 10 and the internal target noise of Eq 12;
3. the ball flies exactly (Eq 1); an impact happens when the descending ball meets the racket,
   located inside the step (cubic Hermite interpolation of the racket position, then the exact
   ZOH state at that instant); Eq 3 with the actual racket velocity gives the new ball state;
   the damping is multiplied by ``impact_damping_factor`` for ``impact_duration`` after the
   *actual* impact (the next cycle's impact phase);
4. the next cycle starts at the impact. If a planned horizon ends before contact (the terminal
   cost trades a sub-millimetre shortfall against effort, so the contact often falls a step
   after the plan), the layer re-plans from the current state without an impact phase, the
   impact time restricted to ``replan_window`` (``replan="horizon_end"``, default; an
   unrestricted re-plan was seen to pick a far, low impact and lose the ball once in ~30
   trials), or keeps the last gain until contact (``replan="hold"``).

The inner loop over time steps is compiled with numba for linear policies (the ``lqg``
controller); other policies (the ``osqp`` MPC) run the same loop in Python.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time as _time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from . import ball as ballmod
from .backends import get_backend
from .backends.base import Controller, Plan
from .discretize import cycle_grid, zoh
from .errors import OcbounceError, ProblemError
from .formulation import trial_problem
from .problem import CycleProblem

try:  # pragma: no cover - exercised when numba is installed (a dependency)
    from numba import njit
except ImportError:  # pragma: no cover
    def njit(*args, **kwargs):
        def wrap(f):
            f.py_func = f
            return f
        return wrap(args[0]) if args and callable(args[0]) else wrap

__all__ = ["Trial", "simulate", "SimulationOptions", "steady_impact_target"]


# --------------------------------------------------------------------------------------------
# The compiled inner loop
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def _locate_contact(x, xn, b0, v0, g, t0, dt):  # pragma: no cover - compiled
    """Time in the step ``[t0, t0 + dt]`` at which the ball (exact, Eq 1) meets the racket
    (cubic Hermite in position from the states at the step ends); bisection."""
    lo, hi = 0.0, dt
    for _ in range(60):
        s = 0.5 * (lo + hi)
        th = s / dt
        r = ((2 * th**3 - 3 * th**2 + 1) * x[0] + (th**3 - 2 * th**2 + th) * dt * x[1]
             + (-2 * th**3 + 3 * th**2) * xn[0] + (th**3 - th**2) * dt * xn[1])
        ts = t0 + s
        if b0 + v0 * ts - 0.5 * g * ts * ts - r > 0.0:
            lo = s
        else:
            hi = s
    return 0.5 * (lo + hi)


@njit(cache=True)
def _step(A, B, x, w, out):  # pragma: no cover - compiled
    """One ZOH step of the racket (Eq 10) with the held, noisy input ``w``."""
    for i in range(3):
        out[i] = A[i, 0] * x[0] + A[i, 1] * x[1] + A[i, 2] * x[2] + A[i, 5] + B[i, 0] * w


@njit(cache=True)
def _contact(b0, v0, g, t1, xn, gap_old):  # pragma: no cover - compiled
    """Gap ball - racket at ``t1`` and whether the descending ball has met the racket."""
    gap = b0 + v0 * t1 - 0.5 * g * t1 * t1 - xn[0]
    return gap, gap <= 0.0 and gap_old > 0.0 and (v0 - g * t1) < xn[1]


@njit(cache=True)
def _run_cycle(Ai, Bi, Af, Bf, n_imp, gains, target, eta, eps, sqrt_kappa, x0, b0, v0, g,
               dt, out_x, out_u):  # pragma: no cover - compiled
    """Run one planned cycle with a linear policy (Eq 11) until contact or the plan's end.

    Returns ``(k, s, w)``: the impact lies in step ``k`` at ``s`` seconds after its start,
    with the held input ``w``; ``k = -1`` if the plan ended first. ``out_x[: k + 1]`` holds the
    racket states at the step starts, ``out_u`` the commands.
    """
    n = gains.shape[0]
    x = x0.copy()
    xn = np.empty(3)
    out_x[0, :] = x
    gap_old = b0 - x0[0]  # 0 right after an impact; > 0 for a re-plan during the flight
    for k in range(n):
        L = gains[k]
        u = -(L[0] * x[0] + L[1] * x[1] + L[2] * x[2] + L[3] * (target[0] + eta[k, 0])
              + L[4] * (target[1] + eta[k, 1]) + L[5])
        w = u * (1.0 + sqrt_kappa * eps[k])
        if k < n_imp:
            _step(Ai, Bi, x, w, xn)
        else:
            _step(Af, Bf, x, w, xn)
        out_u[k] = u
        gap, hit = _contact(b0, v0, g, (k + 1) * dt, xn, gap_old)
        if hit:
            return k, _locate_contact(x, xn, b0, v0, g, k * dt, dt), w
        gap_old = gap
        x[:] = xn
        out_x[k + 1, :] = x
    return -1, 0.0, 0.0


def steady_impact_target(problem: CycleProblem, controller: str = "lqg",
                         controller_options: Mapping[str, Any] | None = None,
                         impacts: int = 25) -> NDArray:
    """The impact state of the noiseless full model's period-1 pattern: ``[b*, r_dot*]``.

    ``b*`` is the impact height the deterministic closed loop settles at; ``r_dot*`` is Eq 6 at
    steady state for that height (the open-loop ablation's constant desired impact state).
    """
    quiet = problem.with_parameters(signal_noise=0.0, n_pos=0.0, n_vel=0.0)
    tr = simulate(quiet, impacts=impacts, seed=0, controller=controller, record_series=False,
                  controller_options=controller_options)
    if tr.status != "completed":
        raise ProblemError("steady state", tr.message, "the noiseless model did not settle")
    p = problem.parameters
    b_star = float(tr.impacts["ball_position"].iloc[-5:].mean())
    drop = p["target_apex"] - b_star
    rd = ballmod.desired_racket_velocity(b_star, -math.sqrt(2 * p["gravity"] * drop),
                                         p["gravity"], p["restitution"], p["target_apex"])
    return np.array([b_star, float(rd)])


def _run_cycle_policy(Ai, Bi, Af, Bf, n_imp, plan: Plan, eta, eps, sqrt_kappa, x0, b0, v0,
                      g, dt, out_x, out_u):
    """The same loop for a general (Python) policy, e.g. the OSQP MPC."""
    x = np.array(x0, float)
    xn = np.empty(3)
    out_x[0] = x
    gap_old = b0 - x0[0]
    for k in range(plan.n_steps):
        u = plan.control(k, x, plan.target + eta[k])
        w = u * (1.0 + sqrt_kappa * eps[k])
        _step(Ai if k < n_imp else Af, Bi if k < n_imp else Bf, x, w, xn)
        out_u[k] = u
        gap, hit = _contact(b0, v0, g, (k + 1) * dt, xn, gap_old)
        if hit:
            return k, _locate_contact(x, xn, b0, v0, g, k * dt, dt), w
        gap_old = gap
        x = xn.copy()
        out_x[k + 1] = x
    return -1, 0.0, 0.0


# --------------------------------------------------------------------------------------------
# Options and results
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SimulationOptions:
    """Options of :func:`simulate` (see there)."""

    impacts: int = 846
    controller: str = "lqg"
    feedback: Literal["full", "open_loop"] = "full"
    replan: Literal["horizon_end", "hold"] = "horizon_end"
    replan_window: float | None = 0.05
    drop_height: float = 0.8
    open_loop_target: tuple[float, float] | None = None
    perturbations: Mapping[int, float] = field(default_factory=dict)
    record_series: bool = True
    controller_options: Mapping[str, Any] = field(default_factory=dict)
    max_replans: int = 20

    def __post_init__(self) -> None:
        if not (isinstance(self.impacts, int) and self.impacts >= 1):
            raise ProblemError("impacts", self.impacts, "must be a positive integer")
        if self.feedback not in ("full", "open_loop"):
            raise ProblemError("feedback", self.feedback, "must be 'full' or 'open_loop'")
        if self.replan not in ("horizon_end", "hold"):
            raise ProblemError("replan", self.replan, "must be 'horizon_end' or 'hold'")
        if not (isinstance(self.drop_height, (int, float)) and math.isfinite(self.drop_height)):
            raise ProblemError("drop_height", self.drop_height, "must be a finite height (m)")
        if self.replan_window is not None and not (
                isinstance(self.replan_window, (int, float)) and self.replan_window > 0):
            raise ProblemError("replan_window", self.replan_window,
                               "must be a positive time (s) or None")


@dataclass
class Trial:
    """The outcome of one simulated trial.

    Attributes
    ----------
    impacts
        One row per impact: ``impact`` (index), ``time`` (s), ``period`` (s since the previous
        impact), ``ball_position``, ``ball_velocity_before``, ``ball_velocity_after``,
        ``racket_position``, ``racket_velocity``, ``racket_force``, ``planned_time``
        (planned impact time, s), ``target_position``, ``target_velocity`` (the plan's
        ``r_des``, ``r_dot_des``), ``apex`` (of the flight that follows, Eq 2),
        ``height_error`` (``apex - target_apex``, m), ``replans``.
    series
        Sampled time series on the control grid: ``time``, ``r``, ``r_dot``, ``f``, ``u``,
        ``ball`` (empty if not recorded).
    gravity, seed, options, parameters
        What produced it.
    status, message
        ``"completed"`` or ``"ball_lost"`` (and why).
    steps, wall_time
        Simulated grid steps and the wall-clock time of the loop.
    """

    impacts: pd.DataFrame
    series: pd.DataFrame
    gravity: float
    seed: Any
    options: Mapping[str, Any]
    parameters: Mapping[str, float]
    status: str = "completed"
    message: str = ""
    steps: int = 0
    wall_time: float = 0.0

    @property
    def steps_per_second(self) -> float:
        return self.steps / self.wall_time if self.wall_time > 0 else float("nan")

    @property
    def impacts_per_second(self) -> float:
        return len(self.impacts) / self.wall_time if self.wall_time > 0 else float("nan")

    def metrics(self, drop_first: int = 6) -> dict[str, float]:
        """The paper's measures of this trial (see :func:`ocbounce.metrics.summarize`)."""
        from .metrics import summarize

        return summarize(self, drop_first=drop_first)

    def save(self, directory: Any, table: Literal["csv", "parquet"] = "csv", *,
             overwrite: bool = False) -> Path:
        """Write the impact table (``impacts.csv`` or ``impacts.parquet``), ``series.npz``,
        ``trial.json`` (what produced it) and ``manifest.json`` into ``directory``.

        The folder is written whole or not at all (see :mod:`ocbounce.outputs`): the files go
        to a hidden sibling folder that replaces ``directory`` when complete. A folder holding
        another run's files is refused (:class:`~ocbounce.errors.OutputError`) unless
        ``overwrite=True``, which replaces it whole; the same trial saved again replaces it.
        ``directory`` may also be an :class:`ocbounce.outputs.Stage` of a larger run.
        Parquet needs ``pyarrow`` (``pip install "ocbounce[parquet]"``).
        """
        from .outputs import OutputFolder, Stage

        if table not in ("csv", "parquet"):
            raise ProblemError("table", table, "must be 'csv' or 'parquet'")
        needs = [_PARQUET_NEED] if table == "parquet" else []
        if isinstance(directory, Stage):
            if needs:
                from .outputs import require_module

                require_module(*_PARQUET_NEED)
            self._write(directory.path, table)
            return directory.final
        spec = {**{k: v for k, v in self._meta().items() if k not in _OUTCOME}, "table": table}
        folder = OutputFolder(directory, "trial", spec, seed=spec["seed"],
                              overwrite=overwrite, needs=needs)
        with folder.write() as stage:
            self._write(stage.path, table)
        return folder.path

    def _write(self, d: Path, table: str) -> None:
        from .outputs import atomic_path, write_csv, write_text

        if table == "parquet":
            with atomic_path(d / "impacts.parquet") as tmp:
                self.impacts.to_parquet(tmp, index=False)
        else:
            write_csv(d / "impacts.csv", self.impacts)
        with atomic_path(d / "series.npz") as tmp:
            np.savez_compressed(tmp, **{c: self.series[c].to_numpy()
                                        for c in self.series.columns})
        write_text(d / "trial.json", json.dumps(self._meta(), indent=2))

    def _meta(self) -> dict[str, Any]:
        return dict(gravity=self.gravity, seed=_jsonable(self.seed), status=self.status,
                    message=self.message, steps=self.steps, wall_time=self.wall_time,
                    options=_jsonable(dict(self.options)),
                    parameters=dict(self.parameters))

    @classmethod
    def load(cls, directory: str | Path) -> Trial:
        """Read a trial written by :meth:`save` (either table format).

        The files are those its ``manifest.json`` lists, checked against their SHA-256; a
        folder without a manifest (written by an older version) must hold one impact table.

        Raises
        ------
        ProblemError
            When a file is missing, changed since it was written, or the folder holds two
            impact tables and no manifest says which is this trial's.
        """
        from .outputs import read_manifest, verify_manifest

        d = Path(directory)
        doc = read_manifest(d)
        if doc is not None:
            problems = verify_manifest(d, complete=False)
            if problems:
                raise ProblemError("directory", str(d), "does not hold the trial its "
                                   f"manifest lists: {'; '.join(problems)}")
            tables = [n for n in ("impacts.parquet", "impacts.csv") if n in doc["files"]]
        else:
            tables = [n for n in ("impacts.parquet", "impacts.csv") if (d / n).is_file()]
        if len(tables) != 1 or not (d / "trial.json").is_file():
            raise ProblemError("directory", str(d), "must hold trial.json, series.npz and one "
                               f"impact table (found {tables or 'none'}): a folder written by "
                               "Trial.save", "a folder holding two tables mixes two runs")
        meta = json.loads((d / "trial.json").read_text())
        if tables[0] == "impacts.parquet":
            _need_parquet()
            impacts = pd.read_parquet(d / "impacts.parquet")
        else:
            impacts = pd.read_csv(d / "impacts.csv")
        with np.load(d / "series.npz") as z:
            series = pd.DataFrame({k: z[k] for k in z.files})
        return cls(impacts=impacts, series=series, gravity=meta["gravity"], seed=meta["seed"],
                   options=meta["options"], parameters=meta["parameters"],
                   status=meta["status"], message=meta["message"], steps=meta["steps"],
                   wall_time=meta["wall_time"])

    def to_xarray(self):
        """The trial as an :class:`xarray.Dataset`.

        Two dimensions: ``impact`` (the columns of :attr:`impacts`, with ``time`` renamed
        ``impact_time``) and ``time`` (the columns of :attr:`series`, if recorded). Every variable
        carries ``units`` and ``long_name``; the dataset's attributes hold the gravity, seed,
        status and message, the parameters (``param_<name>``) and the options (as JSON).
        """
        import xarray as xr

        imp = self.impacts.set_index("impact").rename(columns={"time": "impact_time"})
        data = {c: ("impact", imp[c].to_numpy(), _attrs(c)) for c in imp.columns}
        coords: dict[str, Any] = {"impact": ("impact", imp.index.to_numpy(),
                                             {"long_name": "impact index"})}
        if len(self.series):
            coords["time"] = ("time", self.series["time"].to_numpy(), _attrs("series_time"))
            for c in self.series.columns:
                if c != "time":
                    data[c] = ("time", self.series[c].to_numpy(), _attrs(f"series_{c}"))
        meta = self._meta()
        attrs = {"gravity": self.gravity, "seed": json.dumps(meta["seed"]),
                 "status": self.status, "message": self.message, "steps": self.steps,
                 "options": json.dumps(meta["options"]),
                 **{f"param_{k}": float(v) for k, v in self.parameters.items()}}
        return xr.Dataset(data, coords=coords, attrs=attrs)


_VARIABLES = {
    "impact_time": ("s", "impact time"),
    "period": ("s", "cycle period T (time since the previous impact)"),
    "ball_position": ("m", "ball height at impact"),
    "ball_velocity_before": ("m/s", "ball velocity just before impact"),
    "ball_velocity_after": ("m/s", "ball velocity just after impact (Eq 3)"),
    "racket_position": ("m", "racket position at impact"),
    "racket_velocity": ("m/s", "racket velocity at impact"),
    "racket_force": ("N", "racket force f at impact"),
    "planned_time": ("s", "impact time planned by the discrete layer"),
    "target_position": ("m", "desired racket position at impact r_des"),
    "target_velocity": ("m/s", "desired racket velocity at impact r_dot_des (Eq 6)"),
    "apex": ("m", "apex of the following flight (Eq 2)"),
    "height_error": ("m", "height error HE = apex - target apex"),
    "replans": ("1", "re-plans during the flight before this impact"),
    "series_time": ("s", "time"),
    "series_r": ("m", "racket position r"),
    "series_r_dot": ("m/s", "racket velocity r_dot"),
    "series_f": ("N", "racket force f"),
    "series_u": ("N", "control input u"),
    "series_ball": ("m", "ball height b"),
}


def _attrs(name: str) -> dict[str, str]:
    units, long_name = _VARIABLES.get(name, ("", name))
    return {"units": units, "long_name": long_name}


_PARQUET_NEED = ("pyarrow", "parquet tables", 'pip install pyarrow (or "ocbounce[parquet]"), '
                 'or use table="csv"')
_OUTCOME = ("status", "message", "steps", "wall_time")  # results, not what produced them


def _need_parquet() -> None:
    import importlib.util

    if importlib.util.find_spec("pyarrow") is None:
        raise ProblemError("table", "parquet", "needs pyarrow",
                           'pip install pyarrow (or "ocbounce[parquet]"), or use table="csv"')


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.integer, np.floating)):
        return x.item()
    if isinstance(x, (int, float, str, bool)) or x is None:
        return x
    return repr(x)


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------


def _problem_from(problem_or_formulation: Any, gravity: Any, build: Mapping[str, Any]
                  ) -> CycleProblem:
    if isinstance(problem_or_formulation, CycleProblem):
        if gravity is not None or build:
            raise TypeError("pass gravity and formulation options to the formulation's build(),"
                            " not with a CycleProblem")
        return problem_or_formulation
    kw = dict(build)
    if gravity is not None:
        kw["gravity"] = gravity
    return trial_problem(problem_or_formulation, kw)


def simulate(
    problem_or_formulation: Any = "ronsse2010",
    *,
    gravity: float | str | None = None,
    impacts: int = 846,
    seed: int | np.random.Generator | np.random.SeedSequence | None = None,
    controller: str = "lqg",
    feedback: Literal["full", "open_loop"] = "full",
    replan: Literal["horizon_end", "hold"] = "horizon_end",
    replan_window: float | None = 0.05,
    drop_height: float = 0.8,
    open_loop_target: tuple[float, float] | None = None,
    perturbations: Mapping[int, float] | None = None,
    on_impact: Callable[[int, float, float], tuple[float, float]] | None = None,
    record_series: bool = True,
    progress: bool | None = None,
    controller_options: Mapping[str, Any] | None = None,
    **build_options: Any,
) -> Trial:
    """Simulate the two-layer controller bouncing the ball for ``impacts`` impacts.

    Parameters
    ----------
    problem_or_formulation
        A :class:`CycleProblem` (its parameters are used; its ball and racket state are not), or
        a formulation name / module with ``build()`` (default ``"ronsse2010"``).
    gravity
        Passed to the formulation's ``build`` (m/s^2 or ``"g1"``..``"g7"``).
    impacts
        Number of impacts to simulate (the paper: 846, of which the first 6 are discarded).
    seed
        Seed, :class:`numpy.random.SeedSequence` or :class:`numpy.random.Generator`; the same
        seed gives the same trial.
    controller
        Backend whose controller plans the cycles: ``"lqg"`` (default, compiled loop) or
        ``"osqp"`` (shrinking-horizon MPC; deterministic planning, Python loop).
    feedback
        ``"full"``: the target follows the ball (Eq 6); ``"open_loop"``: the ablation of RESULTS
        — a constant desired impact position and velocity (``open_loop_target``, default
        :func:`steady_impact_target`: the noiseless full model's steady impact height and the
        steady-state velocity of Eq 6 there), the impact planned when the ball reaches that
        position, so the V/HE gain is forced to zero.
    replan
        What to do when a planned horizon ends before contact: ``"horizon_end"`` (default)
        re-plan from the current state, without an impact phase, with the impact time chosen
        within ``replan_window``; ``"hold"`` keep applying the last gain until contact
        (linear-policy plans; other policies re-plan).
    replan_window
        Upper bound (s) on the impact time of a re-plan during the flight (default 50 ms: the
        contact is imminent); ``None`` lets it range over the whole descending branch.
    drop_height
        The trial starts with the ball dropped from rest at this height (m; the paper: 0.8) and
        the racket at rest at its rest position.
    perturbations
        ``{impact index: velocity step (m/s)}`` added to the ball just after those impacts (the
        perturbation experiment the paper leaves for future work).
    on_impact
        ``on_impact(k, ball_position, ball_velocity) -> (ball_position, ball_velocity)``, called
        after each impact (after ``perturbations``) to modify the ball state.
    record_series
        Keep the sampled time series (racket, input, ball).
    progress
        Show a progress bar (default: when the run is long and stderr is a terminal).
    controller_options
        Options of the controller's backend (e.g. ``{"dt": 0.001}``).
    **build_options
        Further options of the formulation's ``build`` (parameters, ambiguous readings).

    Returns
    -------
    Trial
    """
    opts = SimulationOptions(impacts=impacts, controller=controller, feedback=feedback,
                             replan=replan, replan_window=replan_window,
                             drop_height=drop_height,
                             open_loop_target=open_loop_target,
                             perturbations=dict(perturbations or {}),
                             record_series=record_series,
                             controller_options=dict(controller_options or {}))
    problem = _problem_from(problem_or_formulation, gravity, build_options)
    try:
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    except (TypeError, ValueError):
        raise ProblemError("seed", seed, "must be None, a non-negative int, a "
                           "numpy.random.SeedSequence or a numpy.random.Generator") from None
    p = problem.parameters
    g, alpha, apex = p["gravity"], p["restitution"], p["target_apex"]
    if not opts.drop_height > p["rest_position"]:
        raise ProblemError("drop_height", opts.drop_height,
                           f"must be above the racket at rest (rest_position="
                           f"{p['rest_position']} m)", "the ball is dropped onto the racket")
    backend = get_backend(controller)
    c_opts = dict(opts.controller_options)
    if controller != "lqg":
        c_opts.setdefault("ignore_noise", True)
    ctrl: Controller = backend.controller(problem, **c_opts)
    dt = ctrl.dt
    grid = cycle_grid(problem, dt, include_noise=True)  # the true plant and its noise
    Ai = np.ascontiguousarray(grid.impact.A[:3])
    Bi = np.ascontiguousarray(grid.impact.B[:3])
    Af = np.ascontiguousarray(grid.free.A[:3])
    Bf = np.ascontiguousarray(grid.free.B[:3])
    sqrt_kappa = math.sqrt(grid.free.kappa)
    n_imp_steps = grid.n_impact
    sd_pos, sd_vel = problem.noise.internal_std(p["n_pos"], p["n_vel"])
    per_step_eta = problem.noise.internal_noise_redraw == "step"
    Ac = {ph: grid.model.A[ph][:3, :] for ph in ("impact", "free")}
    Bc = {ph: grid.model.B[ph][:3, :] for ph in ("impact", "free")}
    # open-loop ablation: a constant desired impact state
    fixed_target = None
    if opts.feedback == "open_loop":
        if opts.open_loop_target is not None:
            fixed_target = np.asarray(opts.open_loop_target, float)
        else:
            fixed_target = steady_impact_target(problem, controller, c_opts)
    # the start: ball dropped from rest, racket at rest at r0
    t_now = 0.0
    b, v = float(opts.drop_height), 0.0
    x = np.array([p["rest_position"], 0.0, 0.0])
    after_impact = False
    last_impact = float("nan")
    rows: list[dict[str, float]] = []
    series_chunks: list[tuple[NDArray, NDArray, NDArray, NDArray]] = []
    status, message = "completed", ""
    steps = 0
    show = progress if progress is not None else (opts.impacts >= 200 and _stderr_is_tty())
    bar = _progress(opts.impacts, show, f"g={g:g}")
    t_wall = _time.perf_counter()
    replans = 0
    cap = 4096
    out_x = np.empty((cap + 1, 3))
    out_u = np.empty(cap)
    try:
        while len(rows) < opts.impacts:
            # ---- discrete layer: plan the cycle
            try:
                if fixed_target is not None:
                    # the impact planned when the ball reaches the fixed height (at least one
                    # step ahead); if it is already below it, the impact time is free
                    T_arr = ballmod.time_at_height(b, v, g, fixed_target[0], "descending")
                    plan = ctrl.plan(b, v, x, after_impact=after_impact,
                                     impact_time=T_arr if np.isfinite(T_arr) else None,
                                     target=fixed_target)
                elif replans == 0 or opts.replan_window is None:
                    plan = ctrl.plan(b, v, x, after_impact=after_impact)
                else:  # a re-plan during the flight: the contact is imminent
                    plan = ctrl.plan(b, v, x, after_impact=False,
                                     impact_time_bounds=(0.0, opts.replan_window))
            except OcbounceError as e:
                status, message = ("ball_lost", f"after {len(rows)} impacts: {e}"
                                   + _held_at_apex(rows, apex))
                break
            N = plan.n_steps
            if opts.replan == "hold" and plan.gains is not None:
                t_floor = ballmod.time_at_height(b, v, g, p["lowest_impact_height"],
                                                 "descending")
                extra = max(0, int(math.ceil(t_floor / dt)) + 2 - N)
                if extra:
                    plan = dataclasses.replace(
                        plan, gains=np.vstack([plan.gains,
                                               np.repeat(plan.gains[-1:], extra, 0)]))
                    N += extra
            if N > cap:
                cap = 2 * N
                out_x = np.empty((cap + 1, 3))
                out_u = np.empty(cap)
            eps = rng.standard_normal(N)
            if per_step_eta:
                eta = rng.standard_normal((N, 2)) * (sd_pos, sd_vel)
            else:
                eta = np.repeat(rng.standard_normal((1, 2)) * (sd_pos, sd_vel), N, axis=0)
            n_imp = n_imp_steps if after_impact else 0
            if plan.gains is not None:
                k, s, w = _run_cycle(Ai, Bi, Af, Bf, n_imp, plan.gains, plan.target, eta, eps,
                                     sqrt_kappa, x, b, v, g, dt, out_x, out_u)
            else:
                k, s, w = _run_cycle_policy(Ai, Bi, Af, Bf, n_imp, plan, eta, eps,
                                            sqrt_kappa, x, b, v, g, dt, out_x, out_u)
            k = int(k)
            n_done = (k + 1) if k >= 0 else N
            steps += n_done
            if opts.record_series:
                tau_k = dt * np.arange(n_done)
                series_chunks.append((t_now + tau_k, out_x[:n_done].copy(),
                                      out_u[:n_done].copy(),
                                      ballmod.flight(tau_k, b, v, g)[0]))
            if k < 0:  # the plan ended before contact
                x = out_x[N].copy()
                t_now += N * dt
                b, v = ballmod.flight(N * dt, b, v, g)
                b, v = float(b), float(v)
                after_impact = False
                replans += 1
                if replans > opts.max_replans:
                    status, message = "ball_lost", (f"after {len(rows)} impacts: {replans} "
                                                    "re-plans without contact"
                                                    + _held_at_apex(rows, apex))
                    break
                continue
            # ---- the impact, inside step k at s seconds
            phase = "impact" if k < n_imp else "free"
            As, Bs = zoh(Ac[phase][:, :3], np.hstack([Bc[phase], Ac[phase][:, 5:6]]), s)
            x_imp = As @ out_x[k] + Bs @ np.array([w, 1.0])
            t_imp = t_now + k * dt + s
            tau = k * dt + s
            b_imp, v_before = ballmod.flight(tau, b, v, g)
            b_imp, v_before = float(b_imp), float(v_before)
            v_after = float(ballmod.impact(v_before, x_imp[1], alpha))
            idx = len(rows)
            if idx in opts.perturbations:
                v_after += float(opts.perturbations[idx])
            if on_impact is not None:
                b_imp, v_after = on_impact(idx, b_imp, v_after)
            ap = ballmod.apex(b_imp, v_after, g) if v_after > 0 else b_imp
            rows.append(dict(
                impact=idx, time=t_imp, period=t_imp - last_impact, ball_position=b_imp,
                ball_velocity_before=v_before, ball_velocity_after=v_after,
                racket_position=x_imp[0], racket_velocity=x_imp[1], racket_force=x_imp[2],
                planned_time=t_now + plan.impact_time, target_position=plan.target[0],
                target_velocity=plan.target[1], apex=ap, height_error=ap - apex,
                replans=replans))
            bar.update(1)
            last_impact = t_imp
            t_now = t_imp
            b, v = b_imp, v_after
            x = np.array([b_imp, x_imp[1], x_imp[2]])  # the racket is at the ball
            after_impact = True
            replans = 0
    finally:
        bar.close()
    wall = _time.perf_counter() - t_wall
    impacts_df = pd.DataFrame(rows, columns=[
        "impact", "time", "period", "ball_position", "ball_velocity_before",
        "ball_velocity_after", "racket_position", "racket_velocity", "racket_force",
        "planned_time", "target_position", "target_velocity", "apex", "height_error",
        "replans"])
    series = _series(series_chunks) if opts.record_series else pd.DataFrame()
    return Trial(impacts=impacts_df, series=series, gravity=g, seed=_seed_repr(seed),
                 options={**{k: getattr(opts, k) for k in (
                     "impacts", "controller", "feedback", "replan", "replan_window",
                     "drop_height")},
                          "perturbations": dict(opts.perturbations),
                          "controller_options": dict(opts.controller_options),
                          "formulation_options": dict(problem.options),
                          "dt": dt},
                 parameters=dict(p), status=status, message=message, steps=steps,
                 wall_time=wall)


def _held_at_apex(rows: list[dict[str, float]], apex: float, last: int = 2) -> str:
    """A diagnosis to append to a loss message when the impacts crept up to the target apex.

    The collapse METHODS warns of: with too little rest cost the racket rises to meet the ball
    ever higher until it holds it at the apex (the impacts come faster and faster, the ball
    barely leaves the racket): the last impacts all happen near the apex.
    """
    if len(rows) < last:
        return ""
    heights = [r["ball_position"] for r in rows[-last:]]
    if min(heights) > 0.95 * apex:
        return ("; the impacts rose to the target apex and the racket ended up holding the "
                "ball there (the trivial solution of METHODS): these parameters have no "
                "bouncing pattern below the apex (e.g. the rest weight is too small for the "
                "energy weight, or the gravity is far above the range w_rest = 0.012 sqrt(g) "
                "was tuned for)")
    return ""


def _series(chunks) -> pd.DataFrame:
    if not chunks:
        return pd.DataFrame(columns=["time", "r", "r_dot", "f", "u", "ball"])
    t, X, U, B = (np.concatenate([c[i] for c in chunks]) for i in range(4))
    return pd.DataFrame({"time": t, "r": X[:, 0], "r_dot": X[:, 1], "f": X[:, 2], "u": U,
                         "ball": B})


def _seed_repr(seed: Any) -> Any:
    if isinstance(seed, (int, np.integer)) or seed is None:
        return None if seed is None else int(seed)
    if isinstance(seed, np.random.SeedSequence):
        return {"entropy": seed.entropy, "spawn_key": list(seed.spawn_key)}
    return repr(seed)


def _stderr_is_tty() -> bool:
    import sys

    return bool(getattr(sys.stderr, "isatty", lambda: False)())


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def _progress(total: int, show: bool, desc: str):
    if not show:
        return _NoBar()
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="impact", leave=False)
