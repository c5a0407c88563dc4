r"""The ball-bouncing formulation of Ronsse, Wei & Sternad (2010), J Neurophysiol 103:2482-2493.

Contents
--------
PARAMETERS
    Table 2, with units and the paper's rationale.
GRAVITY_CONDITIONS, TABLE1_PERIODS
    Table 1: the seven gravities and their nominal steady-state periods.
HUMAN_DATA
    Table 3: mean and SD of the height error HE and of the period T per condition.
QUALITATIVE_RESULTS
    The results RESULTS states in words or single numbers (AP, RA, AC-1, V/HE, the ablation).
OPTIONS
    The paper's ambiguities (design notes section 6) as named options with their defaults.
build
    A :class:`~ocbounce.statement.problem.CycleProblem` for one cycle.
build_task, TaskPlant
    The builder of :func:`build` with the plant as an argument (the paper's task, another
    plant swapped in: :mod:`formulations.muscle2005`, :mod:`formulations.point_mass`).

The ambiguities and the defaults chosen
---------------------------------------
``energy_cost="per_step"``
    :math:`w_{energy} = 2\cdot10^{-5}` reproduces the paper's racket kinematics only as a weight
    per 2-ms step (a sum of :math:`u^2` over steps), i.e. a continuous-time weight of
    :math:`w_{energy}/\Delta t` with :math:`\Delta t` = ``paper_dt``. ``"integral"`` reads it as
    the continuous weight of Eq 7.
``rest_cost="integral"``
    :math:`w_{rest} = 0.012\sqrt{g}` multiplies :math:`\int (r-r_0)^2 dt` as Eq 7 writes it (the
    text: "integrated over the cycle with duration T"). ``"per_step"`` reads it per 2-ms step.
``default_drop=0.6``
    Table 1's periods imply an apex-to-impact drop of about 0.6 m (Eq 5), not the 0.8 m of the
    text; the default ball state of :func:`build` is the steady state for this drop.
``signal_noise_scaling="per_step"``, ``internal_noise_scale="std"``,
``internal_noise_redraw="step"``
    See :class:`~ocbounce.statement.problem.NoiseReadings`: Eq 10 as written (no sqrt(dt)); n_pos
    and n_vel
    as standard deviations; the Eq 12 noise redrawn every time step.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ocbounce import _validate as V
from ocbounce.errors import ProblemError, UnknownParameter
from ocbounce.statement import ball as ballmod
from ocbounce.statement.problem import (
    RACKET,
    REQUIRED_PARAMETERS,
    TASK_PARAMETERS,
    CycleProblem,
    NoiseReadings,
    Plant,
    Symbols,
    paper_cost_terms,
)
from ocbounce.statement.sensing import sensory_channel

__all__ = [
    "Parameter",
    "PARAMETERS",
    "GRAVITY_CONDITIONS",
    "TABLE1_PERIODS",
    "HUMAN_DATA",
    "QUALITATIVE_RESULTS",
    "OPTIONS",
    "FIDELITY_TARGETS",
    "FIGURE_ANNOTATIONS",
    "REFERENCE_COMPARISON",
    "REPORT",
    "TRIAL",
    "gravity_value",
    "w_rest",
    "steady_state",
    "build",
    "build_task",
    "BuildOptions",
    "TaskPlant",
    "TASK",
    "human_data",
]

REFERENCE = ("Ronsse R, Wei K, Sternad D (2010) Optimal control of a hybrid rhythmic-discrete "
             "task: the bouncing ball revisited. J Neurophysiol 103:2482-2493.")


@dataclass(frozen=True)
class Parameter:
    """A model parameter of Table 2."""

    value: float
    unit: str
    symbol: str
    rationale: str = ""


PARAMETERS: Mapping[str, Parameter] = {
    "restitution": Parameter(0.6, "1", "alpha", "coefficient of restitution"),
    "target_apex": Parameter(0.8, "m", "b*_apex", "target apex height"),
    "rest_position": Parameter(0.04, "m", "r0", "zero position of the racket"),
    "inertia": Parameter(0.05, "N m^-1 s^2", "I", "from de Rugy et al. (2003)"),
    "damping": Parameter(0.25, "N m^-1 s", "gamma", "from de Rugy et al. (2003)"),
    "impact_damping_factor": Parameter(10.0, "1", "", "gamma = 2.5 to match the brake at impact"),
    "impact_duration": Parameter(0.030, "s", "", "the brake pulse lasts 30 ms"),
    "time_constant": Parameter(0.050, "s", "tau", "from Liu and Todorov (2007)"),
    "w_rest_coefficient": Parameter(0.012, "s^-1/2 (per sqrt(m/s^2))", "",
                                    "w_rest = 0.012 sqrt(g_i), to reproduce Fig 7"),
    "w_energy": Parameter(2e-5, "N^-2 per step", "w_energy", "to reproduce Fig 7"),
    "w_position": Parameter(1.0, "m^-2", "", "Eq 7, term 1 (unit weight)"),
    "w_velocity": Parameter(1.0, "s^2 m^-2", "", "Eq 7, term 2 (unit weight)"),
    "signal_noise": Parameter(1.3, "1", "c", "to reproduce the racket velocity SD (Fig 10)"),
    "n_pos": Parameter(0.03, "m", "n_pos", "racket position variability at impact"),
    "n_vel": Parameter(0.08, "m/s", "n_vel", "racket velocity variability at impact (Fig 10)"),
    "paper_dt": Parameter(0.002, "s", "dt", "the 2-ms time step of the discretization"),
    "lowest_impact_height": Parameter(0.0, "m", "", "ground of the virtual workspace"),
}
"""Table 2 (plus the fixed quantities of METHODS), with units."""

GRAVITY_CONDITIONS: Mapping[str, float] = {
    "g1": 0.61, "g2": 0.80, "g3": 1.09, "g4": 1.57, "g5": 2.45, "g6": 4.36, "g7": 9.81,
}
"""Table 1: gravity acting on the ball (m/s^2)."""

TABLE1_PERIODS: Mapping[str, float] = {
    "g1": 2.800, "g2": 2.450, "g3": 2.100, "g4": 1.750, "g5": 1.400, "g6": 1.050, "g7": 0.700,
}
"""Table 1: approximate steady-state cycle periods (s)."""

HUMAN_DATA: Mapping[str, Mapping[str, float]] = {
    c: dict(gravity=GRAVITY_CONDITIONS[c], mean_he_mm=he, sd_he_mm=sdhe, mean_period_ms=t,
            sd_period_ms=sdt)
    for c, he, sdhe, t, sdt in [
        ("g1", 32, 141, 3094, 281), ("g2", 31, 123, 2647, 232), ("g3", 27, 100, 2254, 164),
        ("g4", 18, 84, 1856, 115), ("g5", 21, 75, 1467, 85), ("g6", 6, 55, 1067, 49),
        ("g7", 12, 43, 714, 24),
    ]
}
"""Table 3: human means and SDs of HE (mm) and T (ms) per gravity condition."""

QUALITATIVE_RESULTS: Mapping[str, Any] = {
    "vhe_gain_g7": -0.84,  # human V/HE slope at g7, 1/s (RESULTS)
    "vhe_gain_range_wei2008": (-0.85, -0.75),
    "vhe_gain_trend": "|V/HE| increases with g (model close to Eq 13)",
    "ac1": "close to zero at every gravity (not significant except g6, g7)",
    "ap_pct_g7_min": 90.0,  # activity period > 90 % of the cycle at g7
    "ap_pct_g1_approx": 50.0,  # drops to about 50 % at g1
    "ra_ratio_g7_g1_approx": 2.0,  # RA almost twice as high at g7 as at g1
    "cv_period_g7": 0.03,
    "cv_period_g1": 0.09,
    "ablation_sd_he_increase": 0.30,  # SDs of HE about 30 % higher without feedback
    "ablation_sd_he_mm": {"g1": 200.0, "g7": 50.0},
    "ablation_ac1_range": (0.60, 0.66),
}
"""Results stated in the text of RESULTS (no numbers are given for Figs 6-10 otherwise)."""

FIDELITY_TARGETS: Mapping[str, Mapping[str, Any]] = {
    "mean_period": dict(text="mean T within 3 % of Table 3 at every condition",
                        kind="reference", measure="mean_period_ms", tolerance=0.03),
    "sd_he": dict(text="SD HE within 25 % of the human SD at g1-g5, and rising as g falls",
                  kind="reference", measure="sd_he_mm", tolerance=0.25,
                  conditions=("g1", "g2", "g3", "g4", "g5"), falls_with_gravity=True),
    "vhe": dict(text="V/HE within 15 % of Eq 13", kind="relative", measure="vhe_gain",
                to="vhe_gain_eq13", tolerance=0.15),
    "ac1": dict(text="|AC-1| < 0.1 everywhere", kind="abs_below", measure="ac1", limit=0.1,
                label="AC-1"),
    "ap": dict(text="AP >= 90 % at g7 and <= 60 % at g1", kind="at_conditions",
               measure="ap_pct", bounds={"g7": (90.0, None), "g1": (None, 60.0)}, label="AP"),
    "ra": dict(text="RA(g7)/RA(g1) in [1.5, 2.5]", kind="ratio", measure="ra_cm",
               conditions=("g7", "g1"), range=(1.5, 2.5), label="RA"),
    "ablation_sd": dict(text="ablation: SD HE 15-45 % above the full model", kind="ablation",
                        measure="sd_he_increase_pct", range=(15.0, 45.0),
                        format="SD HE {min:+.0f} % to {max:+.0f} %"),
    "ablation_ac1": dict(text="ablation: AC-1 in [0.5, 0.75]", kind="ablation", measure="ac1",
                         range=(0.5, 0.75), format="AC-1 {min:.2f} to {max:.2f}"),
}
"""The reproduction's fidelity targets, as data (the kinds are those of
:func:`ocbounce.studies.reproduce.evaluate_targets`)."""

FIGURE_ANNOTATIONS: Mapping[str, Any] = {
    "vhe_gain": [dict(condition="g7", value=QUALITATIVE_RESULTS["vhe_gain_g7"], marker="ko",
                      label="human (g7)")],
    "ap_pct": [dict(condition="g7", value=QUALITATIVE_RESULTS["ap_pct_g7_min"], marker="k^",
                    label="human: > 90 % at g7", bound="lower"),
               dict(condition="g1", value=QUALITATIVE_RESULTS["ap_pct_g1_approx"], marker="ko",
                    label="human: ~50 % at g1")],
    "ra_cm": "human: RA(g7) ~ 2 x RA(g1)",
    "ac1": "human: not different from 0",
}
"""Reference points (or a note) the reproduction's figures draw for a measure."""

REFERENCE_COMPARISON: tuple[tuple[str, str | None], ...] = (
    ("mean_period_ms", "period_rel_diff"), ("sd_he_mm", "sd_he_rel_diff"),
    ("mean_he_mm", None), ("sd_period_ms", "sd_period_rel_diff"))
"""The measures of Table 3 compared with the model, and the names of their relative
differences in ``comparison.csv``."""

REPORT: Mapping[str, str] = {
    "title": "Reproduction of Ronsse, Wei & Sternad (2010)",
    "comparison": "Table 3: model beside the human data",
    "reference_label": "human (Table 3)",
    "ablation": "The paper: SDs of HE about 30 % higher (200 mm at g1 to 50 mm at g7), AC-1 "
                "0.60-0.66.",
}
"""Text of the reproduction report."""

OPTIONS: Mapping[str, tuple[Any, tuple[Any, ...], str]] = {
    "energy_cost": ("per_step", ("per_step", "integral"),
                    "w_energy is a weight per paper_dt step (sum of u^2) or of the integral"),
    "rest_cost": ("integral", ("integral", "per_step"),
                  "w_rest multiplies the integral of (r - r0)^2 or a per-step sum"),
    "signal_noise_scaling": ("per_step", ("per_step", "brownian"),
                             "Eq 10 noise per step as written, or as a Brownian increment"),
    "internal_noise_scale": ("std", ("std", "variance"),
                             "n_pos, n_vel of Eq 12 are standard deviations or variances"),
    "internal_noise_redraw": ("step", ("step", "cycle"),
                              "Eq 12 noise redrawn every time step or once per cycle"),
    "default_drop": (0.6, (), "apex-to-impact drop of the default ball state (m); Table 1 "
                              "implies 0.6, the text says 0.8"),
}
"""Named options: ``name -> (default, allowed values, meaning)``."""

TRIAL: Mapping[str, Any] = {"default_drop": OPTIONS["default_drop"][0]}
"""A trial starts from the drop: when the default ball state (``default_drop`` below the target
apex) does not fit the parameters, a trial moves it (see
:meth:`ocbounce.statement.formulation.ModuleFormulation.trial_problem`)."""

def gravity_value(gravity: float | str) -> float:
    """A gravity in m/s^2 from a number or a condition name (``"g1"`` .. ``"g7"``).

    Raises
    ------
    ProblemError
        Unless ``gravity`` is a condition name or a finite number > 0 (a string is never read
        as a number, and a bool is not a number).
    """
    if isinstance(gravity, str):
        if gravity in GRAVITY_CONDITIONS:
            return GRAVITY_CONDITIONS[gravity]
        raise ProblemError("gravity", gravity, "must be a number (m/s^2) or one of "
                           f"{', '.join(GRAVITY_CONDITIONS)}")
    g = V.real("gravity", gravity)
    V.gravity(g)
    return g


def w_rest(gravity: float, coefficient: float = 0.012) -> float:
    r"""Table 2's rest weight, :math:`w_{rest} = 0.012\sqrt{g_i}`."""
    g = gravity_value(gravity)
    c = V.real("coefficient", coefficient)
    V.nonnegative("coefficient", c)
    return V.finite_result(c * math.sqrt(g), {"gravity": g, "coefficient": c})


def steady_state(gravity: float, drop: float = 0.6, restitution: float = 0.6,
                 target_apex: float = 0.8) -> dict[str, float]:
    """Ball and racket state just after a steady-state impact (Eqs 2, 4-6).

    Returns
    -------
    dict
        ``ball_position = target_apex - drop``, ``ball_velocity = sqrt(2 g drop)`` (Eq 2),
        ``racket_velocity`` from Eq 6 at steady state, ``period`` from Eq 5.
    """
    gravity = gravity_value(gravity)
    drop = V.real("drop", drop)
    V.positive("drop", drop)
    restitution = V.real("restitution", restitution)
    V.restitution(restitution)
    target_apex = V.real("target_apex", target_apex)
    names = dict(gravity=gravity, drop=drop, target_apex=target_apex)
    b = V.finite_result(target_apex - drop, names)
    v = V.finite_result(math.sqrt(2.0 * gravity * drop), names)
    try:
        rv = ballmod.desired_racket_velocity(b, -v, gravity, restitution, target_apex)
        period = ballmod.steady_period(gravity, drop)
    except ProblemError:  # an overflow, reported under this function's names
        V.finite_result(math.inf, names)
    return dict(ball_position=b, ball_velocity=v, racket_position=b,
                racket_velocity=float(rv), period=float(period))


def _check_choices(**choices: Any) -> None:
    """Each named reading of :data:`OPTIONS` must be one of its allowed words."""
    for name, value in choices.items():
        allowed = OPTIONS[name][1]
        if not isinstance(value, str) or value not in allowed:
            raise ProblemError(name, value, f"must be one of {allowed}")


DERIVED = ("w_rest", "energy_weight_step", "rest_weight_step")
"""Parameters :func:`build_task` derives from others (each may still be given by name)."""


@dataclass(frozen=True)
class TaskPlant:
    """A plant on the paper's task: what a formulation built by :func:`build_task` swaps in
    (the ball, the impact target of Eq 6, the cost of Eq 7 and the noise of Eqs 9-12 stay
    the paper's).

    Attributes
    ----------
    formulation
        The formulation's name (``"ronsse2010"``, ``"muscle2005"``, ...), for the problem's
        name, its options and the messages.
    plant
        The :class:`~ocbounce.statement.problem.Plant`; its ``initial`` parameters hold the
        state at the start of the cycle (``racket`` of :func:`build_task`).
    parameters
        The formulation's table of parameters (Table 2, with the plant's own in place of the
        racket's), with units.
    symbol_names
        The names of the parameter symbols, in order (default: the task's, the plant's, the
        weights of Eq 7 and :data:`DERIVED`).
    """

    formulation: str
    plant: Plant
    parameters: Mapping[str, Parameter]
    symbol_names: tuple[str, ...] | None = None

    @functools.cached_property
    def symbols(self) -> Symbols:
        """One set of symbols for every build, so that problems share their compiled
        statement."""
        names = self.symbol_names or (*TASK_PARAMETERS, *self.plant.required, "w_position",
                                      "w_velocity", "w_energy", *DERIVED)
        return Symbols(names, states=self.plant.states)

    def checked_overrides(self, overrides: Mapping[str, Any]) -> dict[str, float]:
        """Known parameter names, each value a real number, checked under its own name before
        any value is used (so ``target_apex=nan`` is reported as ``target_apex``)."""
        known = {*self.parameters, *TASK_PARAMETERS, *self.plant.required, *DERIVED} - {
            "gravity"}
        unknown = sorted(set(overrides) - known)
        if unknown:
            others = f" (nor are {', '.join(unknown[1:])})" if unknown[1:] else ""
            raise UnknownParameter(unknown[0], overrides[unknown[0]],
                                   f"is not a parameter of {self.formulation}{others}",
                                   f"known parameters: {', '.join(sorted(known))}")
        return {k: V.real(k, v) for k, v in overrides.items()}

    def units(self) -> dict[str, str]:
        """The unit of every parameter (the initial state's are those of the plant's
        states)."""
        units = {k: p.unit for k, p in self.parameters.items()}
        units.update(gravity="m/s^2", ball_position="m", ball_velocity="m/s")
        units.update(zip(self.plant.initial, self.plant.units, strict=True))
        units["w_rest"] = "m^-2 s^-1"
        return units


def _steady(values: Mapping[str, float], default_drop: float, derived_ball: bool
            ) -> dict[str, float]:
    """The steady state for ``default_drop``; when it gives the default ball state, that
    state must lie between the ground and the target apex."""
    try:
        ss = steady_state(values["gravity"], default_drop, values["restitution"],
                          values["target_apex"])
    except ProblemError as e:  # steady_state names its drop "drop"
        if e.parameter != "drop":
            raise
        raise ProblemError("default_drop", default_drop, e.requirement, e.hint) from None
    if not derived_ball:
        return ss
    if not values["target_apex"] > values["lowest_impact_height"]:
        raise ProblemError("target_apex", values["target_apex"],
                           f"must be above the lowest impact height (lowest_impact_height="
                           f"{values['lowest_impact_height']:g} m)",
                           "the ball is sent up from an impact above the ground")
    if ss["ball_position"] < values["lowest_impact_height"]:
        raise ProblemError("default_drop", default_drop,
                           f"puts the default ball state below the ground (b = target_apex - "
                           f"default_drop = {ss['ball_position']:g} m < lowest_impact_height="
                           f"{values['lowest_impact_height']:g} m)",
                           "pass ball=(position, velocity) or a default_drop below the "
                           "target apex")
    if not ss["ball_position"] < values["target_apex"]:
        raise ProblemError("default_drop", default_drop,
                           f"is too small for target_apex={values['target_apex']:g} m: the "
                           "default ball state would start at the apex")
    return ss


def _initial_state(task: TaskPlant, values: dict[str, float], ball: tuple[float, ...] | None,
                   racket: tuple[float, ...] | None, default_drop: float) -> None:
    """The ball and plant state at the start of the cycle into ``values``: the plant at the
    ball (its position state), with the steady-state impact velocity of Eq 6 (its velocity
    state) and its other states 0, unless ``racket`` gives them."""
    ss = _steady(values, default_drop, derived_ball=ball is None)
    ball = ball or (ss["ball_position"], ss["ball_velocity"])
    plant = task.plant
    if racket is None:
        default = {plant.position: ball[0], plant.velocity: ss["racket_velocity"]}
        racket = tuple(default.get(n, 0.0) for n in plant.states)
    values.update(ball_position=ball[0], ball_velocity=ball[1])
    values.update(zip(plant.initial, racket, strict=True))


def _task_values(task: TaskPlant, g: float, ball: tuple[float, ...] | None,
                 racket: tuple[float, ...] | None, default_drop: float, energy_cost: str,
                 rest_cost: str, overrides: Mapping[str, float]) -> dict[str, float]:
    """Every parameter's value: the formulation's table, the initial state, the weights of
    Eq 7 as ``energy_cost`` and ``rest_cost`` read them, and the ``overrides``."""
    values: dict[str, float] = {k: p.value for k, p in task.parameters.items()}
    values["gravity"] = g
    values.update({k: v for k, v in overrides.items() if k in task.parameters})
    V.restitution(values["restitution"])
    _initial_state(task, values, ball, racket, default_drop)
    dt = values["paper_dt"]
    if not dt > 0:
        raise ProblemError("paper_dt", dt, "must be > 0 (s)")
    coefficient = values.pop("w_rest_coefficient")
    if coefficient < 0:
        raise ProblemError("w_rest_coefficient", coefficient, "must be >= 0")
    values["w_rest"] = w_rest(g, coefficient)
    values["energy_weight_step"] = dt if energy_cost == "per_step" else 1.0
    values["rest_weight_step"] = dt if rest_cost == "per_step" else 1.0
    values.update(overrides)
    values.pop("w_rest_coefficient", None)
    return values


@dataclass(frozen=True)
class BuildOptions:
    """The named options of :func:`build_task` (the paper's readings, :data:`OPTIONS`, the
    impact-time bounds and the sensory channel); see :func:`build`."""

    energy_cost: str = "per_step"
    rest_cost: str = "integral"
    signal_noise_scaling: str = "per_step"
    internal_noise_scale: str = "std"
    internal_noise_redraw: str = "step"
    default_drop: float = 0.6
    impact_time_bounds: tuple[float, float] | None = None
    sensory_delay: float | str = 0.0
    sensory_noise: float | Mapping[str, float] | None = None

    @classmethod
    def split(cls, keywords: Mapping[str, Any]) -> tuple[BuildOptions, dict[str, Any]]:
        """The options among ``keywords``, and the rest (parameter overrides)."""
        names = {f.name for f in dataclasses.fields(cls)}
        return (cls(**{k: v for k, v in keywords.items() if k in names}),
                {k: v for k, v in keywords.items() if k not in names})

    def recorded(self, formulation: str, observation: Any) -> dict[str, Any]:
        """The options a problem records (``CycleProblem.options``)."""
        out = dict(formulation=formulation, energy_cost=self.energy_cost,
                   rest_cost=self.rest_cost, signal_noise_scaling=self.signal_noise_scaling,
                   internal_noise_scale=self.internal_noise_scale,
                   internal_noise_redraw=self.internal_noise_redraw,
                   default_drop=self.default_drop)
        if observation is not None:
            noise = self.sensory_noise
            out.update(sensory_delay=observation.delay,
                       sensory_noise=dict(noise) if isinstance(noise, Mapping) else noise)
        return out


def build_task(task: TaskPlant, gravity: float | str = 9.81,
               ball: tuple[float, float] | None = None, racket: tuple[float, ...] | None = None,
               **options: Any) -> CycleProblem:
    """The cycle that starts right after an impact, with the paper's task and ``task``'s
    plant: the builder of :func:`build` (the racket of Eqs 8-9) and of the formulations that
    swap another plant in (:mod:`formulations.muscle2005`, :mod:`formulations.point_mass`).

    The arguments are those of :func:`build` (``options``: those of :class:`BuildOptions`
    and any parameter by name); ``racket`` gives the plant's whole state at the start of the
    cycle, one value per state (default: at the ball, with the steady-state impact velocity
    of Eq 6, every other state 0); the sensory channel observes the plant's position and
    velocity states.
    """
    opts, overrides = BuildOptions.split(options)
    _check_choices(energy_cost=opts.energy_cost, rest_cost=opts.rest_cost,
                   signal_noise_scaling=opts.signal_noise_scaling,
                   internal_noise_scale=opts.internal_noise_scale,
                   internal_noise_redraw=opts.internal_noise_redraw)
    overrides = task.checked_overrides(overrides)
    g = gravity_value(gravity)
    default_drop = V.real("default_drop", opts.default_drop)
    if not default_drop > 0:
        raise ProblemError("default_drop", default_drop, "must be > 0 (m below the target apex)")
    opts = dataclasses.replace(opts, default_drop=default_drop)
    given_ball = None if ball is None else V.pair("ball", ball, 2)
    if racket is not None:
        racket = V.pair("racket", racket, len(task.plant.states))
    values = _task_values(task, g, given_ball, racket, default_drop, opts.energy_cost,
                          opts.rest_cost, overrides)
    observation = _sensory_channel(opts.sensory_delay, opts.sensory_noise, task.plant)
    noise = NoiseReadings(opts.signal_noise_scaling, opts.internal_noise_scale,
                          opts.internal_noise_redraw)
    try:
        return _problem(task, values, noise, opts.impact_time_bounds,
                        opts.recorded(task.formulation, observation), observation)
    except ProblemError as e:
        derived = not ({"ball_position", "ball_velocity"} & set(overrides)) and given_ball is None
        if e.parameter != "ball state" or not derived or V.blamed(e, overrides) is not e:
            passed = {*options, *(["ball"] if ball is not None else []),
                      *(["racket"] if racket is not None else [])}
            raise V.blamed(e, overrides, passed) from None
        raise ProblemError(
            "gravity", gravity, f"gives a default ball state (the steady state for "
            f"default_drop={default_drop:g} m) that would {e.requirement}",
            "pass ball=(position, velocity), or values of physical size") from None


def _problem(task: TaskPlant, values: dict[str, float], noise: NoiseReadings,
             impact_time_bounds: tuple[float, float] | None, options: dict[str, Any],
             observation: Any) -> CycleProblem:
    """The :class:`CycleProblem` of :func:`build_task` from its values."""
    sym = task.symbols
    terms = paper_cost_terms(sym, energy_weight=sym["w_energy"] / sym["energy_weight_step"],
                             rest_weight=sym["w_rest"] / sym["rest_weight_step"])
    g = values["gravity"]
    cond = next((c for c, v in GRAVITY_CONDITIONS.items() if np.isclose(v, g)), None)
    return CycleProblem(
        symbols=sym, parameters=values, cost_terms=terms, noise=noise, plant=task.plant,
        impact_time_bounds=impact_time_bounds, units=task.units(), options=options,
        observation=observation, name=f"{task.formulation} {cond or f'g={g:g}'}")


TASK = TaskPlant("ronsse2010", RACKET, PARAMETERS, (
    *REQUIRED_PARAMETERS, "w_position", "w_velocity", "w_rest", "w_energy",
    "energy_weight_step", "rest_weight_step", "paper_dt"))
"""The paper's task with its racket (Eqs 8-9): what :func:`build` builds. Its symbols name
every parameter a build sets (``paper_dt`` too, last, where a problem would add it), so that
every build shares them and the functions compiled for them."""


def build(
    gravity: float | str = 9.81,
    ball: tuple[float, float] | None = None,
    racket: tuple[float, float, float] | None = None,
    *,
    energy_cost: str = "per_step",
    rest_cost: str = "integral",
    signal_noise_scaling: str = "per_step",
    internal_noise_scale: str = "std",
    internal_noise_redraw: str = "step",
    default_drop: float = 0.6,
    impact_time_bounds: tuple[float, float] | None = None,
    sensory_delay: float | str = 0.0,
    sensory_noise: float | Mapping[str, float] | None = None,
    **overrides: float,
) -> CycleProblem:
    """The cycle that starts right after an impact, with the paper's parameters.

    Parameters
    ----------
    gravity
        m/s^2, or a condition name ``"g1"`` .. ``"g7"`` (Table 1).
    ball
        ``(b, b_dot)``: ball position and velocity just after the last impact. Default: the
        steady state for ``default_drop`` (``b = 0.8 - 0.6 = 0.2`` m, ``b_dot = sqrt(2 g 0.6)``).
    racket
        ``(r, r_dot, f)`` at the start of the cycle. Default: at the ball, with the steady-state
        impact velocity of Eq 6 and zero force.
    energy_cost, rest_cost, signal_noise_scaling, internal_noise_scale, internal_noise_redraw,
    default_drop
        The paper's ambiguities; see :data:`OPTIONS` and the module docstring.
    impact_time_bounds
        Optional bounds on the impact time (s).
    sensory_delay, sensory_noise
        A sensory channel beyond the paper (off by default: the paper's results bit for bit):
        the delay (s) with which the racket state reaches the controller, or ``"apparatus"``
        for the display's 22 ms (METHODS); and the observation noise SD per sample, a number
        (racket position, m) or ``{"position": m, "velocity": m/s}`` (velocity observed only
        when given; with a delay and no noise, both are seen without noise). See
        :func:`ocbounce.statement.sensing.sensory_channel`.
    **overrides
        Any parameter by name (those of :data:`PARAMETERS`, ``w_rest``, ...), e.g.
        ``signal_noise=0.0``.

    Returns
    -------
    CycleProblem
    """
    return build_task(TASK, gravity, ball, racket, energy_cost=energy_cost,
                      rest_cost=rest_cost, signal_noise_scaling=signal_noise_scaling,
                      internal_noise_scale=internal_noise_scale,
                      internal_noise_redraw=internal_noise_redraw, default_drop=default_drop,
                      impact_time_bounds=impact_time_bounds, sensory_delay=sensory_delay,
                      sensory_noise=sensory_noise, **overrides)


def _sensory_channel(delay: Any, noise: Any, plant: Plant) -> Any:
    """The sensory channel of :func:`build_task` on ``plant``'s position and velocity
    (``None``: off)."""
    if noise is None:
        pos = vel = None
    elif isinstance(noise, Mapping):
        unknown = sorted(set(noise) - {"position", "velocity"})
        if unknown:
            raise ProblemError("sensory_noise", dict(noise),
                               "takes the keys 'position' (m) and 'velocity' (m/s)")
        pos, vel = noise.get("position", 0.0), noise.get("velocity")
    else:
        pos, vel = noise, None
    try:
        return sensory_channel(delay, pos, vel, plant=plant)
    except ProblemError as e:  # named as build takes it (the channel's own fields otherwise)
        field, _, index = str(e.parameter).partition("[")
        name = {"delay": "sensory_delay", "noise_sd": "sensory_noise"}.get(field)
        if name is None:
            raise
        value = delay if name == "sensory_delay" else noise
        if name == "sensory_noise" and index.rstrip("]").isdigit():  # one output's SD
            key = ("position", "velocity")[int(index.rstrip("]"))]
            name, value = f"sensory_noise[{key!r}]", pos if key == "position" else vel
        raise ProblemError(name, value, e.requirement, e.hint) from None


def task_builder(task: TaskPlant, racket: str) -> Callable[..., CycleProblem]:
    """The ``build(gravity, ball, racket, **options)`` of a formulation on the paper's task:
    :func:`build_task` with ``task``; ``racket`` describes the plant's initial state for the
    docstring."""

    def build(gravity: float | str = 9.81, ball: tuple[float, float] | None = None,
              racket: tuple[float, ...] | None = None, **options: Any) -> CycleProblem:
        return build_task(task, gravity, ball, racket, **options)

    build.__module__ = f"formulations.{task.formulation}"
    build.__doc__ = f"""The cycle that starts right after an impact, with the {task.plant.name}
    (:func:`formulations.ronsse2010.build_task`).

    Parameters
    ----------
    gravity, ball
        As in :func:`formulations.ronsse2010.build` (the default ball state the steady state
        for ``default_drop``).
    racket
        {racket}
    **options
        The options of :func:`formulations.ronsse2010.build` (the paper's readings, the
        impact-time bounds, the sensory channel on the racket position and velocity: see
        :class:`~formulations.ronsse2010.BuildOptions`) and any parameter by name (those of
        the formulation's ``PARAMETERS``, ``w_rest``, ...).

    Returns
    -------
    CycleProblem
    """
    return build


TASK_NAMES: tuple[str, ...] = (
    "Parameter", "GRAVITY_CONDITIONS", "TABLE1_PERIODS", "HUMAN_DATA", "QUALITATIVE_RESULTS",
    "OPTIONS", "gravity_value", "w_rest", "steady_state", "human_data", "TaskPlant",
    "BuildOptions", "build_task", "task_builder")
"""The names of the task a formulation on another plant shares with this one (its module
finds them here: :func:`task_attributes`)."""


def task_attributes(module: str) -> Callable[[str], Any]:
    """The module-level ``__getattr__`` (PEP 562) of a formulation ``module`` on the paper's
    task: the names of :data:`TASK_NAMES` from this module, an ``AttributeError`` for any
    other."""

    def __getattr__(name: str) -> Any:
        if name in TASK_NAMES:
            return globals()[name]
        raise AttributeError(f"module {module!r} has no attribute {name!r}")

    return __getattr__


def human_data():
    """Table 3 as a :class:`pandas.DataFrame` indexed by condition."""
    import pandas as pd

    return pd.DataFrame.from_dict(HUMAN_DATA, orient="index").rename_axis("condition")
