"""What the compiled loop and the Python reference loop of a simulated trial share: the true
plant on the control grid and its noise (Eqs 10, 12), the racket pushes and the ball
perturbations checked once, the columns of the impacts table and of the series, the discrete
layer's call of a controller, the estimator of a sensory channel, and the diagnosis of a loss.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from ocbounce._validate import _is_real
from ocbounce.backends.base import Controller, Plan
from ocbounce.errors import OcbounceError, ProblemError, SolverFailed, UnsupportedProblem
from ocbounce.numerics.discretize import PlantSteps
from ocbounce.simulation.options import _is_int
from ocbounce.simulation.sensory_loop import sensory_loop
from ocbounce.statement import ball as ballmod
from ocbounce.statement.problem import CycleProblem

# Columns of the impact table, in the order of the compiled loop's rows: these, the plant
# state at impact (:func:`_state_columns`), then _AFTER_STATE_COLUMNS
_BEFORE_STATE_COLUMNS = ["impact", "time", "period", "ball_position", "ball_velocity_before",
                         "ball_velocity_after"]
_AFTER_STATE_COLUMNS = ["planned_time", "target_position", "target_velocity", "apex",
                        "height_error", "replans"]
_RACKET_COLUMNS = {"r": "racket_position", "r_dot": "racket_velocity", "f": "racket_force"}


def _state_columns(problem: CycleProblem) -> list[str]:
    """Impact-table columns of the plant state: ``racket_position``, ``racket_velocity`` for
    the racket outputs, ``racket_force`` for the racket's ``f``, ``racket_<name>`` otherwise."""
    plant = problem.plant
    out = []
    for name in problem.symbols.state_names:
        if name == plant.position:
            out.append("racket_position")
        elif name == plant.velocity:
            out.append("racket_velocity")
        else:
            out.append(_RACKET_COLUMNS.get(name, f"racket_{name}"))
    return out


def _impact_columns(problem: CycleProblem, estimate: bool = False) -> list[str]:
    """The impact table's columns; with a sensory channel (``estimate``) also the estimate of
    the plant state the impact's plan was made from (``plan_racket_position``, ...)."""
    plan = [f"plan_{c}" for c in _state_columns(problem)] if estimate else []
    return [*_BEFORE_STATE_COLUMNS, *_state_columns(problem), *_AFTER_STATE_COLUMNS, *plan]


def _series_columns(problem: CycleProblem, estimate: bool = False) -> list[str]:
    """The series' columns: time, the plant state, the input, the ball (and with a sensory
    channel the estimate of each state, ``<name>_hat``)."""
    names = problem.symbols.state_names
    return ["time", *names, "u", "ball", *([f"{n}_hat" for n in names] if estimate else [])]

@dataclass(frozen=True)
class _Pushes:
    """The racket pushes of a trial, per impact index, checked once (see :func:`simulate`)."""

    on: NDArray  # (impacts,) bool: a push in the cycle after impact i
    dv: NDArray  # (impacts,) velocity step (m/s)
    done: NDArray  # (impacts,) int8, set to 1 by the loops when the push was applied
    step: int  # the grid step of the cycle at whose start it is applied
    delay: float

    @property
    def requested(self) -> bool:
        return bool(self.on.any())

    @classmethod
    def none(cls, impacts: int) -> _Pushes:
        return cls(np.zeros(impacts, dtype=bool), np.zeros(impacts),
                   np.zeros(impacts, dtype=np.int8), -1, 0.0)

    @classmethod
    def of(cls, pushes: Mapping[Any, Any], delay: Any, impacts: int, dt: float) -> _Pushes:
        """Checked: whole-number keys ``0 <= k < impacts - 1``, finite steps (m/s), a finite
        ``delay >= 0`` (s) of at most 1000 s."""
        if not (_is_real(delay) and math.isfinite(delay) and 0.0 <= delay <= 1000.0):
            raise ProblemError("push_delay", delay,
                               "must be a finite time (s) between 0 and 1000")
        out = cls.none(impacts)
        for k, dv in pushes.items():
            if not _is_int(k):
                raise ProblemError("racket_pushes", {k: dv},
                                   f"keys must be whole impact indices, not {k!r}")
            if not 0 <= k < impacts - 1:
                raise ProblemError("racket_pushes", {k: dv},
                                   f"the key {k!r} must be an impact index in [0, "
                                   f"{impacts - 1}) (the push acts in the cycle that follows "
                                   "the impact)")
            if not (_is_real(dv) and math.isfinite(dv)):
                raise ProblemError(f"racket_pushes[{k!r}]", dv,
                                   "must be a finite velocity step (m/s)")
            out.on[int(k)], out.dv[int(k)] = True, float(dv)
        return dataclasses.replace(out, step=int(round(float(delay) / dt)), delay=float(delay))

    def as_dict(self) -> dict[int, float]:
        return {int(i): float(self.dv[i]) for i in np.flatnonzero(self.on)}

    def dropped(self) -> list[int]:
        """The impacts whose push was requested and not applied."""
        return [int(i) for i in np.flatnonzero(self.on & (self.done == 0))]


def _perturbation_steps(perturbations: Mapping[Any, Any], impacts: int
                        ) -> tuple[NDArray, NDArray]:
    """``(on, dv)`` per impact index from ``{impact index: velocity step}`` (checked once)."""
    on = np.zeros(impacts, dtype=bool)
    dv = np.zeros(impacts)
    for k, step in perturbations.items():
        if not (_is_real(k) and math.isfinite(k) and float(k).is_integer()
                and 0 <= k < impacts):
            raise ProblemError("perturbations", {k: step},
                               f"keys must be impact indices 0 ... {impacts - 1} of the trial "
                               f"(impacts={impacts})")
        if not (_is_real(step) and math.isfinite(step)):
            raise ProblemError(f"perturbations[{k!r}]", step,
                               "must be a finite velocity step (m/s)")
    for idx in range(impacts):
        if idx in perturbations:  # the keys as a dict lookup sees them (6, 6.0, np.int64(6))
            on[idx], dv[idx] = True, float(perturbations[idx])
    return on, dv


@dataclass(frozen=True)
class _Plant:
    """The true plant on the control grid and its noise (Eqs 10, 12), from the dynamics alone
    (:func:`ocbounce.numerics.discretize.plant_steps`): whatever the controller and its cost."""

    Ai: NDArray  # (n_x, n_z) impact-phase ZOH step on [x, target, 1] (target columns unused)
    Bi: NDArray  # (n_x,)
    Af: NDArray
    Bf: NDArray
    Mi: NDArray  # (n_x + 2, n_x + 2) continuous generator [[A, B, a], 0] of the impact phase
    Mf: NDArray
    sqrt_kappa: float
    n_imp: int
    dt: float
    sd_pos: float
    sd_vel: float
    per_step_eta: bool
    ip: int  # the racket position in the state
    iv: int  # the racket velocity in the state

    @property
    def n_x(self) -> int:
        return int(self.Ai.shape[0])

    @classmethod
    def of(cls, problem: CycleProblem, steps: PlantSteps) -> _Plant:
        """The plant of ``steps`` with the noise of ``problem``."""
        lay = steps.plant.layout
        nx = lay.n_x

        def generator(phase: str) -> NDArray:
            A, B = steps.plant.A[phase], steps.plant.B[phase]
            M = np.zeros((nx + 2, nx + 2))
            M[:nx, :nx], M[:nx, nx], M[:nx, nx + 1] = A[:nx, :nx], B[:nx, 0], A[:nx, lay.one]
            return M

        if problem.n_target != 2:
            raise UnsupportedProblem(
                f"the simulation plans impacts on a target of the racket position and velocity "
                f"(2 entries, Eq 6); {problem.name!r} has the target "
                f"{problem.symbols.target_names}")
        sd_pos, sd_vel = problem.target_noise_std()
        return cls(Ai=np.ascontiguousarray(steps.A["impact"][:nx]),
                   Bi=np.ascontiguousarray(steps.B["impact"][:nx, 0]),
                   Af=np.ascontiguousarray(steps.A["free"][:nx]),
                   Bf=np.ascontiguousarray(steps.B["free"][:nx, 0]),
                   Mi=generator("impact"), Mf=generator("free"),
                   sqrt_kappa=math.sqrt(steps.kappa), n_imp=steps.n_impact, dt=steps.dt,
                   sd_pos=float(sd_pos), sd_vel=float(sd_vel),
                   per_step_eta=problem.noise.internal_noise_redraw == "step",
                   ip=problem.plant.position_index, iv=problem.plant.velocity_index)

    def rest_state(self, rest_position: float) -> NDArray:
        """The plant at rest at the rest position (zero velocity, force, input)."""
        x = np.zeros(self.n_x)
        x[self.ip] = rest_position
        return x


@dataclass
class _Run:
    """What a trial loop produced."""

    rows: NDArray  # (n_impacts, 12 + n_x), columns _impact_columns(problem)
    series: pd.DataFrame
    steps: int
    status: str = "completed"
    message: str = ""


def _plan(ctrl: Controller, b: float, v: float, x: NDArray, after_impact: bool, replans: int,
          fixed_target: NDArray | None, window: float | None, g: float) -> Plan:
    """The discrete layer's call for this cycle (the compiled loop makes the same choice)."""
    if fixed_target is not None:
        # the impact planned when the ball reaches the fixed height; if it is already below
        # it, the impact time is free
        T_arr = ballmod.time_at_height(b, v, g, fixed_target[0], "descending")
        return ctrl.plan(b, v, x, after_impact=after_impact,
                         impact_time=T_arr if np.isfinite(T_arr) else None, target=fixed_target)
    if replans == 0 or window is None:
        return ctrl.plan(b, v, x, after_impact=after_impact)
    # a re-plan during the flight: the contact is imminent
    return ctrl.plan(b, v, x, after_impact=False, impact_time_bounds=(0.0, window))


def _loss_status(e: BaseException) -> str:
    """``"solver_failed"`` when the planner's solver failed or refused (a numerical breakdown,
    an unsupported statement), ``"ball_lost"`` when no impact can be planned for the ball."""
    return "solver_failed" if isinstance(e, (SolverFailed, UnsupportedProblem)) else "ball_lost"


def _series_capacity(problem: CycleProblem, impacts: int, dt: float) -> int:
    """A first guess of the trial's grid steps: the admissible flight of the cycle, + 20 %."""
    try:
        hi = problem.admissible_impact_times()[1]
    except OcbounceError:
        hi = 512 * dt
    return int(1.2 * impacts * math.ceil(hi / dt)) + 4096

def hook_result(on_impact: Callable[[int, float, float], Any], idx: int, b: float, v: float
                ) -> tuple[float, float]:
    """``on_impact(idx, b, v)`` checked: two finite numbers, the ball's height (m) and its
    velocity after the impact (m/s)."""
    out = on_impact(idx, b, v)
    try:
        b_new, v_new = out
        ok = _is_real(b_new) and _is_real(v_new) and math.isfinite(b_new) \
            and math.isfinite(v_new)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ProblemError("on_impact", out, f"must return (b, v), two finite numbers (m, m/s); "
                           f"it returned {out!r} at impact {idx}")
    return float(b_new), float(v_new)


def _apply_hook(on_impact: Callable[[int, float, float], tuple[float, float]], idx: int,
                rows: NDArray, fs: NDArray, g: float, apex: float, ip: int) -> None:
    """``on_impact`` on the impact just recorded: its row and the loop's ball state
    (``fs = [t, b, v, last_impact, x...]``, ``ip`` the racket position in ``x``)."""
    row = rows[idx]
    b_imp, v_after = hook_result(on_impact, idx, float(row[3]), float(row[5]))
    ap = ballmod.apex(b_imp, v_after, g) if v_after > 0 else b_imp
    a = len(_BEFORE_STATE_COLUMNS) + fs.size - 4  # the apex's column
    row[3], row[5], row[a + 3], row[a + 4] = b_imp, v_after, ap, ap - apex
    fs[1], fs[2], fs[4 + ip] = b_imp, v_after, b_imp  # the racket is at the ball


def _estimator(problem: CycleProblem, plant: _Plant, ctrl: Controller,
               rng: np.random.Generator) -> tuple[Any, np.random.Generator] | None:
    """The delay-compensated estimator of the statement's sensory channel and the generator of
    its observation noise (``None`` without a channel).

    The observation noise has its own stream, spawned from the trial's seed without drawing
    from it, so the motor and target noise of a trial are the same with and without a channel.
    """
    if problem.observation is None:
        return None
    if not offers_compiled_plans(ctrl):  # the compiled planner's linear plans
        raise UnsupportedProblem(
            f"simulate cannot run {problem.name!r} with this controller: the statement has a "
            "sensory channel (observation), and the estimator acts on linear plans (gains) "
            "only; use the default controller")
    spawn = getattr(rng, "spawn", None)
    obs_rng = spawn(1)[0] if spawn is not None else np.random.default_rng(
        rng.bit_generator._seed_seq.spawn(1)[0])
    loop = sensory_loop(problem.observation, plant.Af, plant.dt,
                        x0=plant.rest_state(problem.parameters["rest_position"]))
    return loop, obs_rng


def offers_compiled_plans(ctrl: Controller) -> bool:
    """Whether the controller plans on the grid with Riccati tables the compiled loop can use.

    The protocol, by duck typing: such a controller has ``gain_tables()``, returning ``(S_imp,
    S_free, L_imp, L_free)`` (the cost-to-go and gain tables of
    :func:`ocbounce.numerics.riccati.compiled_planner`'s ``plan_on_grid``, as
    :meth:`ocbounce.backends.lqg.LQGController.gain_tables` documents them), and
    ``extend_tables(J)``, which makes them cover ``J`` free steps or raises an
    :class:`~ocbounce.errors.OcbounceError`; its plans are those of ``plan_on_grid`` on these
    tables. Any other controller runs in the Python loop (:mod:`ocbounce.simulation.reference`).
    """
    return (callable(getattr(ctrl, "gain_tables", None))
            and callable(getattr(ctrl, "extend_tables", None)))


def _held_at_apex(heights: Any, apex: float, last: int = 2) -> str:
    """A diagnosis to append to a loss message when the impacts crept up to the target apex.

    The collapse METHODS warns of: with too little rest cost the racket rises to meet the ball
    ever higher until it holds it at the apex (the impacts come faster and faster, the ball
    barely leaves the racket): the last impacts all happen near the apex.
    """
    if len(heights) < last:
        return ""
    if min(heights[-last:]) > 0.95 * apex:
        return ("; the impacts rose to the target apex and the racket ended up holding the "
                "ball there (the trivial solution of METHODS): these parameters have no "
                "bouncing pattern below the apex (e.g. the rest weight is too small for the "
                "energy weight, or the gravity is far above the range w_rest = 0.012 sqrt(g) "
                "was tuned for)")
    return ""


def _series(chunks, problem: CycleProblem, estimate: bool = False) -> pd.DataFrame:
    if not chunks:
        return pd.DataFrame(columns=_series_columns(problem, estimate))
    t, X, U, B = (np.concatenate([c[i] for c in chunks]) for i in range(4))
    names = problem.symbols.state_names
    out = {"time": t, **{n: X[:, i] for i, n in enumerate(names)}, "u": U, "ball": B}
    if estimate:
        Xh = np.concatenate([c[4] for c in chunks])
        out.update({f"{n}_hat": Xh[:, i] for i, n in enumerate(names)})
    return pd.DataFrame(out)
