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

With a controller that offers compiled plans (its Riccati tables, ``gain_tables()``; the
``lqg`` controller: :func:`ocbounce.simulation.common.offers_compiled_plans`) the whole trial
runs compiled (:mod:`ocbounce.simulation.loop`; numba, cached on disk): the grid planning of
step 1, the racket steps, the contact and the impact; Python only validates the inputs once,
grows buffers and builds the tables. Other controllers (the ``osqp`` MPC) run the same loop in
Python (:mod:`ocbounce.simulation.reference`), with the same random draws in the same order.

With a sensory channel (the statement's ``observation``, e.g. ``sensory_delay=...``,
``sensory_noise=...``) the trial runs on estimates: the discrete layer plans from the brain's
estimate of the racket state and the plan's gains act on it (certainty equivalence), the
estimator being the delay-compensated Kalman filter of :mod:`ocbounce.simulation.sensory_loop`;
the same compiled loop runs it (the fully observed trial is the one whose estimate is the
state). With ``subject="optimal"`` each cycle runs instead Todorov's (2005) jointly optimal law
and filter of its horizon, tabulated per statement (:mod:`ocbounce.simulation.joint`).

A racket push (``racket_pushes``) adds a velocity step to the true racket at a set time
into the cycle that follows an impact, in every loop.

Modules, importing only downward: :mod:`~ocbounce.simulation.kernels` (contact, exact state,
impact) and :mod:`~ocbounce.simulation.sensory_loop` (the estimator's kernels) <
:mod:`~ocbounce.simulation.cycle` (one planned cycle) < :mod:`~ocbounce.simulation.options`,
:mod:`~ocbounce.simulation.common` (plant, pushes, tables, the controller protocol) <
:mod:`~ocbounce.simulation.loop` (the compiled trial) and
:mod:`~ocbounce.simulation.reference` (the Python loop) < this module (:func:`simulate`).
"""

from __future__ import annotations

import logging
import math
import time as _time
from collections.abc import Callable, Mapping
from typing import Any, Literal

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from ocbounce.backends import get_backend
from ocbounce.backends.base import DEFAULT_BACKEND, Backend, Controller, NoiseHandling
from ocbounce.errors import BackendNotFound, ProblemError
from ocbounce.numerics.discretize import one_blas_thread, plant_steps
from ocbounce.progress import progress_bar, should_show
from ocbounce.results.trial import Trial
from ocbounce.simulation import joint
from ocbounce.simulation.common import (
    _estimator,
    _impact_columns,
    _perturbation_steps,
    _Plant,
    _Pushes,
    _Run,
    offers_compiled_plans,
)
from ocbounce.simulation.loop import run_compiled as _run_compiled
from ocbounce.simulation.options import SimulationOptions, check_seed
from ocbounce.simulation.reference import run_python as _run_python
from ocbounce.statement import ball as ballmod
from ocbounce.statement.formulation import trial_problem
from ocbounce.statement.problem import CycleProblem

__all__ = ["Trial", "simulate", "SimulationOptions", "steady_impact_target", "one_blas_thread"]

log = logging.getLogger(__name__)


def steady_impact_target(problem: CycleProblem, controller: str = DEFAULT_BACKEND,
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
    controller: str = DEFAULT_BACKEND,
    feedback: Literal["full", "open_loop"] = "full",
    replan: Literal["horizon_end", "hold"] = "horizon_end",
    replan_window: float | None = 0.05,
    drop_height: float = 0.8,
    open_loop_target: tuple[float, float] | None = None,
    perturbations: Mapping[int, float] | None = None,
    racket_pushes: Mapping[int, float] | None = None,
    push_delay: float = 0.1,
    on_impact: Callable[[int, float, float], tuple[float, float]] | None = None,
    record_series: bool = True,
    progress: bool | None = None,
    controller_options: Mapping[str, Any] | None = None,
    subject: Literal["certainty_equivalent", "optimal"] = "certainty_equivalent",
    **build_options: Any,
) -> Trial:
    """Simulate the two-layer controller bouncing the ball for ``impacts`` impacts.

    Parameters
    ----------
    problem_or_formulation, gravity, **build_options
        A :class:`CycleProblem` (its parameters are used, not its ball and racket state), or a
        formulation (name or module) and what its ``build`` takes (gravity in m/s^2 or
        ``"g1"``..``"g7"``, parameters, ambiguous readings); default ``"ronsse2010"``.
    impacts
        Number of impacts to simulate (the paper: 846, of which the first 6 are discarded).
    seed
        A whole number ``>= 0``, a ``numpy.random.SeedSequence`` or a
        ``numpy.random.Generator``: the same seed gives the same trial. ``None`` (default):
        a fresh ``SeedSequence`` drawn from the operating system's entropy, recorded as
        :attr:`Trial.entropy`; ``simulate(..., seed=trial.entropy)`` replays the trial bit
        for bit (as does ``seed=trial.seed`` for a whole-number seed). A bool, a float, a
        string or a negative number is refused (:class:`~ocbounce.errors.ProblemError`
        naming ``seed``).
    controller
        Backend whose controller plans the cycles: any backend whose capabilities declare a
        controller (``ocbounce backends`` lists them); default ``DEFAULT_BACKEND`` (compiled
        loop). One that does not model the signal-dependent noise plans the deterministic
        cycle; the simulated plant keeps the noise.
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
        The ball is dropped from rest at this height (m; the paper: 0.8), the racket at rest.
    perturbations
        ``{impact index: velocity step (m/s)}`` added to the ball just after those impacts (the
        perturbation experiment the paper leaves for future work).
    racket_pushes
        ``{impact index k: velocity step (m/s)}``: a push of the racket, the step added to the
        racket velocity state of the true plant at the start of grid step
        ``round(push_delay / dt)`` of the cycle planned after impact ``k`` (before that step's
        command). If that cycle ends first (contact or re-plan), the push is not applied; the
        trial lists such pushes in ``options["racket_pushes_dropped"]`` and its message. The
        keys are whole numbers ``0 <= k < impacts - 1`` (a cycle follows the impact).
    push_delay
        Time (s, >= 0) from the impact to the racket push (default 0.1).
    on_impact
        ``on_impact(k, b, v) -> (b, v)``, called after each impact (after ``perturbations``)
        to modify the ball state.
    record_series
        Keep the sampled time series (racket, input, ball; with a sensory channel also the
        estimate of each state, ``<name>_hat``, at the step starts).
    progress
        Show a progress bar (default: when the run is long and stderr is a terminal).
    controller_options
        Options of the controller's backend (e.g. ``{"dt": 0.001}``).
    subject
        ``"certainty_equivalent"`` (default) or ``"optimal"``: :mod:`ocbounce.simulation.joint`.

    Returns
    -------
    Trial
    """
    _check_arguments(perturbations, racket_pushes, controller_options, controller, on_impact,
                     progress)
    opts = SimulationOptions(impacts=impacts, controller=controller, feedback=feedback,
                             replan=replan, replan_window=replan_window, drop_height=drop_height,
                             open_loop_target=open_loop_target, record_series=record_series,
                             perturbations=dict(perturbations or {}),
                             controller_options=dict(controller_options or {}), subject=subject)
    problem = _problem_from(problem_or_formulation, gravity, build_options)
    return _run_trial(problem, opts, seed, racket_pushes or {}, push_delay, on_impact, progress)


def _generator(seed: Any) -> tuple[np.random.Generator, int | None]:
    """The trial's random generator and the entropy of its root seed sequence (``None`` for
    a Generator given as the seed: its state is not a seed).

    Without a seed, a fresh :class:`numpy.random.SeedSequence` is drawn from the operating
    system's entropy; ``np.random.default_rng(entropy)`` is then the very same generator, so
    ``simulate(..., seed=trial.entropy)`` replays the trial bit for bit.
    """
    seed = check_seed(seed)
    if isinstance(seed, np.random.Generator):
        return seed, None
    if seed is None:
        seed = np.random.SeedSequence()
    if isinstance(seed, np.random.SeedSequence):
        return np.random.default_rng(seed), int(seed.entropy)
    return np.random.default_rng(seed), seed


def _run_trial(problem: CycleProblem, opts: SimulationOptions, seed: Any,
               racket_pushes: Mapping[int, float], push_delay: float,
               on_impact: Callable[[int, float, float], tuple[float, float]] | None,
               progress: bool | None) -> Trial:
    """The trial of :func:`simulate` once its arguments are checked: the controller, the
    plant, the estimator, and the compiled loop or (a controller without compiled plans, or
    the Python estimated loop) the reference loop."""
    rng, entropy = _generator(seed)
    p = problem.parameters
    if not opts.drop_height > p["rest_position"]:
        raise ProblemError("drop_height", opts.drop_height,
                           f"must be above the racket at rest (rest_position="
                           f"{p['rest_position']} m)", "the ball is dropped onto the racket")
    kicks = _perturbation_steps(opts.perturbations, opts.impacts)
    ctrl, plant, c_opts = _controller_and_plant(problem, opts)
    pushes = _Pushes.of(racket_pushes, push_delay, opts.impacts, plant.dt)
    fixed_target = _fixed_target(problem, opts, c_opts)
    show = should_show(progress, long_enough=opts.impacts >= 200)
    bar = progress_bar(opts.impacts, show, f"g={p['gravity']:g}", "impact", leave=False)
    t_wall = _time.perf_counter()
    estimator = _estimator(problem, plant, ctrl, rng)
    subject = _optimal_subject(problem, opts, pushes, fixed_target, ctrl, plant, c_opts,
                               estimator)
    if subject is not None and subject is not _EXACT:
        estimator = (subject, estimator[1])
    elif subject is _EXACT:
        estimator = None
    log.info("simulating %d impacts of %s with %s (feedback %s%s; seed %s)", opts.impacts,
             problem.name, opts.controller, opts.feedback,
             ", sensory channel" if estimator is not None else "",
             seed if seed is not None else f"drawn, entropy {entropy}")
    try:
        if isinstance(subject, joint._Subject):
            run = joint.run_joint(ctrl, plant, problem, opts, kicks, rng, subject, on_impact,
                                  bar)
        elif offers_compiled_plans(ctrl) and (estimator is None
                                            or _ESTIMATED_LOOP == "compiled"):
            extra = {} if estimator is None and not pushes.requested else dict(
                pushes=pushes, estimator=estimator)
            run = _run_compiled(ctrl, plant, problem, opts, kicks, rng, fixed_target,
                                on_impact, bar, show, **extra)
        else:
            run = _run_python(ctrl, plant, problem, opts, kicks, rng, fixed_target, on_impact,
                              bar, estimator, pushes=pushes)
    finally:
        bar.close()
    trial = _trial(run, problem, opts, plant, pushes, (seed, entropy), estimator is not None,
                   _time.perf_counter() - t_wall)
    log.info("trial %s: %d impacts in %.2f s", trial.status, len(trial.impacts),
             _time.perf_counter() - t_wall)
    return trial


_EXACT = object()
"""The optimal subject of a channel that gives the state exactly: the fully observed trial."""


def _optimal_subject(problem: CycleProblem, opts: SimulationOptions, pushes: _Pushes,
                     fixed_target: NDArray | None, ctrl: Controller, plant: _Plant,
                     c_opts: dict[str, Any], estimator: Any) -> Any:
    """The optimal subject of a trial with a sensory channel (``None`` for the
    certainty-equivalent one or without a channel; ``_EXACT`` for an exact channel)."""
    if opts.subject != "optimal" or estimator is None:
        return None
    if joint.exact_channel(problem.observation):
        return _EXACT
    if pushes.requested or fixed_target is not None or opts.replan == "hold":
        raise ProblemError("subject", opts.subject, "runs with feedback='full', "
                           "replan='horizon_end' and without racket_pushes",
                           "use subject='certainty_equivalent'")
    tables = joint.joint_tables(problem, plant.dt, pattern=c_opts.get("estimator", "current"))
    return joint._Subject.of(tables, problem.observation,
                             plant.rest_state(problem.parameters["rest_position"]),
                             plant.n_imp, estimator[1])


def _check_arguments(perturbations: Any, racket_pushes: Any, controller_options: Any,
                     controller: Any, on_impact: Any, progress: Any) -> None:
    """The checks of :func:`simulate`'s arguments that :class:`SimulationOptions` does not
    make."""
    for name, value in (("perturbations", perturbations), ("racket_pushes", racket_pushes),
                        ("controller_options", controller_options)):
        if value is not None and not isinstance(value, Mapping):
            raise ProblemError(name, value, "must be a mapping (or None)")
    if not (isinstance(controller, (str, Backend))
            or (isinstance(controller, type) and issubclass(controller, Backend))):
        raise ProblemError("controller", controller,
                           "must be a backend name (see `ocbounce backends`), a Backend or a "
                           "Backend class")
    if on_impact is not None and not callable(on_impact):
        raise ProblemError("on_impact", on_impact, "must be a function (k, b, v) -> (b, v)")
    if progress is not None and not isinstance(progress, (bool, np.bool_)):
        raise ProblemError("progress", progress, "must be True, False or None")


def _controller_and_plant(problem: CycleProblem, opts: SimulationOptions
                          ) -> tuple[Controller, _Plant, dict[str, Any]]:
    """The controller of the backend ``opts.controller`` (planning the deterministic cycle
    when it does not model the signal-dependent noise), the true plant on its grid, and the
    controller's options."""
    try:
        backend = get_backend(opts.controller)
    except BackendNotFound as e:  # the error names the argument it came through
        raise BackendNotFound(f"invalid controller={opts.controller!r}: {e}") from None
    c_opts = dict(opts.controller_options)
    planned = problem  # the statement the controller plans on (the plant keeps the noise)
    caps = backend.capabilities
    if caps.noise is not NoiseHandling.MODELLED:
        if caps.ignore_noise_option is not None:
            c_opts.setdefault(caps.ignore_noise_option, True)
        else:
            planned = problem.with_parameters(signal_noise=0.0)
    with one_blas_thread():  # the set-up's few LAPACK calls (expm, eigvalsh)
        ctrl: Controller = backend.controller(planned, **c_opts)
        plant = _Plant.of(problem, plant_steps(problem, ctrl.dt))  # the true plant
    return ctrl, plant, c_opts


def _fixed_target(problem: CycleProblem, opts: SimulationOptions, c_opts: dict[str, Any]
                  ) -> NDArray | None:
    """The open-loop ablation's constant desired impact state (``None`` with feedback)."""
    if opts.feedback != "open_loop":
        return None
    if opts.open_loop_target is None:
        return steady_impact_target(problem, opts.controller, c_opts)
    fixed_target = np.asarray(opts.open_loop_target, float)
    if fixed_target.shape != (2,) or not np.all(np.isfinite(fixed_target)):
        raise ProblemError("open_loop_target", opts.open_loop_target,
                           "must be (position, velocity), finite")
    return fixed_target


def _trial(run: _Run, problem: CycleProblem, opts: SimulationOptions, plant: _Plant,
           pushes: _Pushes, seeds: tuple[Any, int | None], estimate: bool, wall: float
           ) -> Trial:
    """The :class:`Trial` of a loop's run (``seeds``: the seed given and the entropy of the
    root seed sequence)."""
    seed, entropy = seeds
    impacts_df = pd.DataFrame(run.rows, columns=_impact_columns(problem, estimate))
    impacts_df["impact"] = impacts_df["impact"].astype(np.int64)
    impacts_df["replans"] = impacts_df["replans"].astype(np.int64)
    series = run.series if opts.record_series else pd.DataFrame()
    dropped = pushes.dropped()
    message = run.message
    if dropped:
        note = (f"racket pushes after impacts {dropped} not applied: the cycle ended before "
                f"step {pushes.step} (push_delay={pushes.delay:g} s)")
        message = f"{message}; {note}" if message else note
    return Trial(impacts=impacts_df, series=series, gravity=problem.parameters["gravity"],
                 seed=_seed_repr(seed), entropy=entropy, signal_units=dict(problem.signal_units),
                 options={**{k: getattr(opts, k) for k in (
                     "impacts", "controller", "feedback", "replan", "replan_window",
                     "drop_height", "subject")},
                          "perturbations": dict(opts.perturbations),
                          "racket_pushes": pushes.as_dict(), "push_delay": pushes.delay,
                          "racket_pushes_dropped": dropped,
                          "controller_options": dict(opts.controller_options),
                          "formulation_options": dict(problem.options),
                          "dt": plant.dt},
                 parameters=dict(problem.parameters), status=run.status, message=message,
                 steps=run.steps, wall_time=wall)


_ESTIMATED_LOOP: Literal["compiled", "python"] = "compiled"
"""The loop of a trial with a sensory channel and a controller of compiled plans: the compiled
:func:`ocbounce.simulation.loop.trial_loop`, or ``"python"``
(:func:`ocbounce.simulation.reference.run_python`, the loop of the other controllers; the tests
compare the two)."""


def _seed_repr(seed: Any) -> Any:
    if isinstance(seed, (int, np.integer)) or seed is None:
        return None if seed is None else int(seed)
    if isinstance(seed, np.random.SeedSequence):
        return {"entropy": seed.entropy, "spawn_key": list(seed.spawn_key)}
    return repr(seed)
