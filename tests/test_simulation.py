"""The hybrid simulation: reproducibility, the impact event, the hooks, the controllers, and
the compiled loop against the stored trials and an independent numpy implementation."""

import math
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.backends.lqg import LQGController
from ocbounce.backends.lqg.controller import MAX_PLAN_STEPS
from ocbounce.results.trial import Trial
from ocbounce.simulation import driver as S
from ocbounce.simulation import kernels as K
from ocbounce.simulation.driver import simulate
from ocbounce.statement import ball

DATA = Path(__file__).parent / "data"
sys.path.insert(0, str(DATA))
sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
import make_simulation_reference as REF  # noqa: E402
import reference_loop as RL  # noqa: E402

QUIET = dict(signal_noise=0.0, n_pos=0.0, n_vel=0.0)


def test_same_seed_same_trial_and_generators_are_accepted():
    a = simulate(gravity="g7", impacts=30, seed=11)
    b = simulate(gravity="g7", impacts=30, seed=11)
    c = simulate(gravity="g7", impacts=30, seed=12)
    pd.testing.assert_frame_equal(a.impacts, b.impacts)
    assert not np.allclose(a.impacts["time"], c.impacts["time"])
    d = simulate(gravity="g7", impacts=30, seed=np.random.default_rng(11))
    pd.testing.assert_frame_equal(a.impacts, d.impacts)
    e = simulate(gravity="g7", impacts=5, seed=np.random.SeedSequence(4).spawn(2)[1])
    assert e.status == "completed"


def test_impacts_obey_eq3_and_eq2_and_ball_meets_racket():
    tr = simulate(gravity="g4", impacts=40, seed=2)
    d = tr.impacts
    a = tr.parameters["restitution"]
    np.testing.assert_allclose(d.ball_velocity_after,
                               -a * d.ball_velocity_before + (1 + a) * d.racket_velocity,
                               rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(d.apex, ball.apex(d.ball_position, d.ball_velocity_after,
                                                 tr.gravity), rtol=1e-12)
    np.testing.assert_allclose(d.height_error, d.apex - tr.parameters["target_apex"])
    # the impact is located inside the step: the exact racket position there is the ball's
    # (Hermite interpolation error ~ dt^4 r'''' , measured < 1e-8 m)
    assert np.abs(d.racket_position - d.ball_position).max() < 1e-7
    assert np.all(d.ball_velocity_before < 0) and np.all(d.ball_velocity_after > 0)
    assert np.all(np.diff(d.time) > 0)
    np.testing.assert_allclose(d.period.iloc[1:], np.diff(d.time))


def test_without_noise_the_cycle_converges_to_a_period_one_fixed_point():
    tr = simulate(gravity="g7", impacts=30, seed=0, **QUIET)
    d = tr.impacts.iloc[10:]
    assert d.period.std() < 2e-6
    assert np.abs(d.height_error).max() < 1e-3  # the ball goes to the target (to 1 mm)
    # the period is near Table 3 (714 ms) and Eq 5 for the mean impact height
    T = d.period.mean()
    assert T == pytest.approx(0.714, rel=0.03)
    drop = tr.parameters["target_apex"] - d.ball_position.mean()
    assert T == pytest.approx(ball.steady_period(tr.gravity, drop), rel=2e-3)


def test_lqg_and_osqp_mpc_controllers_agree_without_noise():
    # the MPC plans re-plan when their horizon ends before contact: the same rule for both
    kw = dict(gravity="g7", impacts=6, seed=3, replan="horizon_end", **QUIET)
    a = simulate(**kw)
    b = simulate(controller="osqp", **kw)
    cols = ["time", "ball_velocity_after", "racket_velocity", "racket_force"]
    np.testing.assert_allclose(a.impacts[cols], b.impacts[cols], atol=1e-8)


def test_a_perturbation_is_corrected_within_one_cycle():
    base = simulate(gravity="g7", impacts=12, seed=0, **QUIET)
    tr = simulate(gravity="g7", impacts=12, seed=0, perturbations={6: 0.3}, **QUIET)
    he, he0 = tr.impacts.height_error.to_numpy(), base.impacts.height_error.to_numpy()
    np.testing.assert_allclose(he[:6], he0[:6])
    v = base.impacts.ball_velocity_after.iloc[6]
    expected = ((v + 0.3) ** 2 - v**2) / (2 * tr.gravity)  # Eq 2
    assert he[6] - he0[6] == pytest.approx(expected, rel=1e-9)
    assert abs(he[7]) < 5e-3  # the discrete layer re-plans: the next apex is back on target


def test_on_impact_hook_and_a_lost_ball_give_a_status_not_an_exception():
    def hook(k, b, v):
        return (b, -1.0) if k == 3 else (b, v)  # send the ball down after impact 3

    tr = simulate(gravity="g7", impacts=20, seed=0, on_impact=hook)
    assert tr.status == "ball_lost" and len(tr.impacts) == 4
    assert "after 4 impacts" in tr.message
    assert "trivial solution" not in tr.message  # a ball sent down is not a collapse


def test_open_loop_ablation_forces_the_vhe_gain_to_zero():
    full = simulate(gravity="g7", impacts=300, seed=5)
    abl = simulate(gravity="g7", impacts=300, seed=5, feedback="open_loop")
    mf, ma = full.metrics(), abl.metrics()
    assert abs(ma["vhe_gain"]) < 0.15 * abs(mf["vhe_gain_eq13"])
    assert ma["ac1"] > mf["ac1"] + 0.3
    assert ma["sd_he_mm"] > mf["sd_he_mm"]
    np.testing.assert_allclose(abl.impacts.target_velocity, abl.impacts.target_velocity[0])


def test_save_and_load_round_trip(tmp_path):
    tr = simulate(gravity="g6", impacts=10, seed=1)
    tr.save(tmp_path / "trial")
    back = Trial.load(tmp_path / "trial")
    pd.testing.assert_frame_equal(tr.impacts, back.impacts, check_dtype=False)
    pd.testing.assert_frame_equal(tr.series, back.series, check_dtype=False)
    assert back.gravity == tr.gravity and back.seed == 1
    assert back.metrics()["sd_he_mm"] == pytest.approx(tr.metrics()["sd_he_mm"])
    pytest.importorskip("pyarrow")
    tr.save(tmp_path / "pq", table="parquet")
    assert (tmp_path / "pq" / "impacts.parquet").is_file()
    pd.testing.assert_frame_equal(tr.impacts, Trial.load(tmp_path / "pq").impacts)
    with pytest.raises(ocbounce.ProblemError, match="table"):
        tr.save(tmp_path / "x", table="xlsx")


def test_a_trial_as_an_xarray_dataset():
    tr = simulate(gravity="g7", impacts=8, seed=2)
    ds = tr.to_xarray()
    assert dict(ds.sizes) == {"impact": 8, "time": len(tr.series)}
    np.testing.assert_array_equal(ds.impact_time.values, tr.impacts["time"].to_numpy())
    np.testing.assert_array_equal(ds.r.values, tr.series["r"].to_numpy())
    assert ds.height_error.attrs["units"] == "m" and ds.attrs["gravity"] == 9.81
    assert ds.attrs["param_restitution"] == 0.6 and ds.attrs["status"] == "completed"
    # without a recorded series there is only the impact dimension
    quick = simulate(gravity="g7", impacts=8, seed=2, record_series=False).to_xarray()
    assert dict(quick.sizes) == {"impact": 8}


def test_series_and_progress_bar():
    tr = simulate(gravity="g7", impacts=5, seed=1, progress=True)
    s = tr.series
    assert list(s.columns) == ["time", "r", "r_dot", "f", "u", "ball"]
    assert np.all(np.diff(s.time) > 0)
    assert np.all(s.ball >= s.r - 1e-9)  # the racket never passes through the ball
    assert tr.steps == len(s)
    assert simulate(gravity="g7", impacts=5, seed=1, record_series=False).series.empty


def test_bad_options_raise():
    with pytest.raises(ocbounce.ProblemError, match="impacts"):
        simulate(impacts=0)
    with pytest.raises(ocbounce.ProblemError, match="feedback"):
        simulate(impacts=3, feedback="none")
    with pytest.raises(ocbounce.BackendNotFound):
        simulate(impacts=3, controller="nope")
    with pytest.raises(ocbounce.UnsupportedProblem, match="closed-loop"):
        simulate(impacts=3, controller="collocation")
    with pytest.raises(ocbounce.ProblemError, match="seed"):
        simulate(impacts=3, seed="abc")
    with pytest.raises(ocbounce.ProblemError, match="drop_height.*rest_position"):
        simulate(impacts=3, drop_height=0.01)  # below the racket at rest (0.04 m)
    with pytest.raises(ocbounce.ProblemError, match="replan_window"):
        simulate(impacts=3, replan_window=-0.1)


def test_a_low_target_apex_is_simulated_though_the_default_cycle_state_does_not_fit():
    # the trial starts from the drop; build()'s default ball state (0.6 m below the target)
    # would lie below the ground for a 0.5 m target, which matters to solve() but not here
    with pytest.raises(ocbounce.ProblemError, match="default_drop"):
        R.build("g4", target_apex=0.5)
    tr = simulate(gravity="g4", target_apex=0.5, impacts=15, seed=3, record_series=False)
    assert tr.status == "completed"
    assert tr.parameters["target_apex"] == 0.5
    assert abs(tr.impacts["height_error"].iloc[6:].mean()) < 0.05  # apexes around 0.5 m


def test_the_collapse_to_the_trivial_solution_is_diagnosed():
    # METHODS: without enough rest cost "the optimization converges to the trivial solution
    # where the racket is raised until it contacts the ball at the target apex and sticks to
    # it". With the energy weight raised 2.7x at g7 the noiseless loop does exactly that: the
    # impacts creep up to the apex, then no contact can be planned. The trial must say so.
    tr = simulate(gravity="g7", impacts=40, seed=0, record_series=False, w_energy=5.4e-5,
                  signal_noise=0.0, n_pos=0.0, n_vel=0.0)
    assert tr.status == "ball_lost"
    assert "trivial solution" in tr.message
    assert tr.impacts["ball_position"].iloc[-1] > 0.95 * 0.8
    # the default weights do not collapse, and a loss for another reason is not misnamed
    ok = simulate(gravity="g7", impacts=15, seed=0, record_series=False)
    assert ok.status == "completed" and ok.message == ""


# --------------------------------------------------------------------------------------------
# The compiled loop: the same numbers as before, the same as an independent implementation
# --------------------------------------------------------------------------------------------


# Tolerance against the stored trials (s, m, m/s, N). The compiled loop computes the Riccati
# tables in another summation order than numpy's BLAS (they agree to ~1e-15 relative) and the
# state at contact by a Taylor series instead of scipy's Pade expm (to an ulp); the closed loop
# is stable, so these stay at round-off: the largest difference measured over 100 impacts is
# 3e-13. 1e-9 is far below any change of the model (a different grid horizon moves an impact
# by dt = 2e-3 s), and the discrete decisions (steps, re-plans) must be identical.
TOL = 1e-9
# The open-loop ablation has no feedback on the height error and amplifies round-off by ~2x
# per impact (a one-ulp change of its target reaches 1e-4 s within 50 impacts, in the code
# before compilation as well; see test_the_open_loop_ablation_is_chaotic): it is compared
# over its first impacts only.
ABLATION_IMPACTS = 15


@pytest.fixture(scope="module")
def reference():
    return np.load(DATA / "simulation_reference.npz")


@pytest.mark.parametrize("name", [n for n in REF.CASES if n != "g7_osqp"])
def test_trials_equal_the_stored_ones_to_round_off(reference, name):
    tr = REF.run(name)
    assert tr.status == "completed"
    n = ABLATION_IMPACTS if name == "g7_open_loop" else len(tr.impacts)
    if name != "g7_open_loop":
        assert tr.steps == int(reference[f"{name}/steps"])
    for c in tr.impacts.columns:
        ref = reference[f"{name}/impacts/{c}"]
        assert len(ref) == len(tr.impacts)
        if c in ("impact", "replans"):
            np.testing.assert_array_equal(tr.impacts[c].to_numpy()[:n], ref[:n], err_msg=c)
        else:
            np.testing.assert_allclose(tr.impacts[c].to_numpy()[:n], ref[:n], rtol=0,
                                       atol=TOL, err_msg=c)
    if name != "g7_open_loop":
        for c in tr.series.columns:
            np.testing.assert_allclose(tr.series[c].to_numpy()[::REF.SERIES_STRIDE],
                                       reference[f"{name}/series/{c}"], rtol=0, atol=TOL,
                                       err_msg=c)


def test_the_open_loop_ablation_is_chaotic():
    # the premise of ABLATION_IMPACTS: a one-ulp change of the constant target (the default
    # one, the noiseless steady state) grows far beyond TOL, so the later impacts of an
    # ablation are not defined to round-off (the measured growth is irregular, ~2x per impact
    # in bursts: 1e-11 s after 20 impacts, 1e-4 s after 50 for this seed)
    t = S.steady_impact_target(R.build("g7"))
    a = simulate(gravity="g7", impacts=100, seed=2, feedback="open_loop",
                 open_loop_target=tuple(t))
    b = simulate(gravity="g7", impacts=100, seed=2, feedback="open_loop",
                 open_loop_target=(np.nextafter(t[0], 1.0), t[1]))
    d = np.abs(a.impacts.time.to_numpy() - b.impacts.time.to_numpy())
    assert d[:ABLATION_IMPACTS].max() < TOL
    assert d.max() > 1e3 * TOL


def _python_loop(monkeypatch):
    """Run the lqg controller through the Python loop (the loop of the other controllers)."""
    def python(ctrl, plant, problem, opts, kicks, rng, fixed_target, on_impact, bar, show,
               pushes=None, estimator=None):
        return S._run_python(ctrl, plant, problem, opts, kicks, rng, fixed_target, on_impact,
                             bar, estimator, pushes)

    monkeypatch.setattr(S, "_run_compiled", python)


@pytest.mark.parametrize("kw", [
    dict(gravity="g7", impacts=25, seed=4, internal_noise_redraw="cycle"),
    dict(gravity="g3", impacts=12, seed=5, replan="hold", record_series=False),
    dict(gravity="g7", impacts=20, seed=6, perturbations={3: 0.2, 7.0: -0.1}),
    dict(gravity="g5", impacts=12, seed=7, feedback="open_loop",
         open_loop_target=(0.2, 0.9)),
    dict(gravity="g7", impacts=12, seed=8, replan_window=None, controller_options={"dt": 0.001}),
])
def test_the_compiled_loop_equals_the_python_loop(monkeypatch, kw):
    a = simulate(**kw)
    with monkeypatch.context() as m:
        _python_loop(m)
        b = simulate(**kw)
    assert (a.status, a.steps, len(a.impacts)) == (b.status, b.steps, len(b.impacts))
    np.testing.assert_allclose(a.impacts.to_numpy(float), b.impacts.to_numpy(float),
                               rtol=0, atol=TOL)
    if len(a.series):
        np.testing.assert_allclose(a.series.to_numpy(float), b.series.to_numpy(float),
                                   rtol=0, atol=TOL)


def test_the_hook_and_a_loss_are_the_same_in_both_loops(monkeypatch):
    def hook(k, b, v):
        return (b, -1.0) if k == 3 else (b + 0.001, v)

    a = simulate(gravity="g7", impacts=20, seed=0, on_impact=hook)
    with monkeypatch.context() as m:
        _python_loop(m)
        b = simulate(gravity="g7", impacts=20, seed=0, on_impact=hook)
    assert (a.status, a.message, a.steps) == (b.status, b.message, b.steps)
    np.testing.assert_allclose(a.impacts.to_numpy(float), b.impacts.to_numpy(float), atol=TOL)


@pytest.mark.slow
def test_the_impacts_equal_the_plain_numpy_reference_loop():
    # benchmarks/reference_loop.py: the model written from the paper without ocbounce (own
    # ZOH, Riccati sweep, grid scan, contact and impact), fed the same noise; the ablation
    # over 10 impacts only (it is chaotic: its round-off doubles about every impact)
    for g, n, kw, rkw in ((9.81, 30, {}, {}), (0.61, 8, {}, {}),
                          (2.45, 10, dict(feedback="open_loop", open_loop_target=(0.18, 0.87)),
                           dict(fixed=np.array([0.18, 0.87])))):
        ref = RL.simulate(g, n, seed=3, **rkw)
        tr = simulate(gravity=g, impacts=n, seed=3, **kw)
        assert len(ref["time"]) == n
        for c in ("time", "ball_position", "ball_velocity_after", "racket_position",
                  "racket_velocity", "racket_force", "planned_time", "target_position",
                  "target_velocity", "replans"):
            np.testing.assert_allclose(tr.impacts[c].to_numpy(), ref[c], rtol=0, atol=TOL,
                                       err_msg=f"g={g} {c}")
        np.testing.assert_allclose(tr.series.r.to_numpy(), ref["r"], rtol=0, atol=TOL)


@pytest.mark.parametrize("gravity", [0.61, 9.81])
def test_every_plan_equals_the_independent_grid_scan(gravity):
    # the discrete layer's choice of T over every grid horizon, and the gains of that horizon,
    # against the numpy scan of the reference loop, for random ball and racket states and for
    # each kind of plan the loop makes (after an impact, a re-plan in a window, a re-plan, a
    # fixed target at a fixed time, a fixed target at a free time)
    p = R.build(gravity)
    ctrl = LQGController(p)
    m = RL.Model(gravity)
    rng = np.random.default_rng(1)
    n_plans = 0
    for _ in range(60):
        b = rng.uniform(0.05, 0.5)
        v = rng.uniform(0.1, 1.1 * math.sqrt(2 * gravity * (0.8 - b)))
        x = np.array([b, rng.normal(0, 0.3), rng.normal(0, 0.5)])
        T_fix = RL.descending_time(b, v, gravity, 0.15)
        for kw, rkw in ((dict(after_impact=True), dict(after_impact=True)),
                        (dict(after_impact=False, impact_time_bounds=(0.0, 0.05)),
                         dict(after_impact=False, window=0.05)),
                        (dict(after_impact=False), dict(after_impact=False)),
                        (dict(after_impact=True, impact_time=T_fix, target=[0.15, 0.8]),
                         dict(after_impact=True, fixed=np.array([0.15, 0.8]))),
                        (dict(after_impact=True, target=[0.6, 0.8]),
                         dict(after_impact=True, fixed=np.array([0.6, 0.8])))):
            if "impact_time" in kw and not np.isfinite(T_fix):
                continue
            if "fixed" in rkw and "impact_time" not in kw:  # the reference's free-time branch
                rkw = dict(rkw, fixed=np.array(rkw["fixed"]))
                T_fix_kw = RL.descending_time(b, v, gravity, rkw["fixed"][0])
                if np.isfinite(T_fix_kw):
                    continue
            ref = RL.plan(m, b, v, x, **rkw)
            try:
                plan = ctrl.plan(b, v, x, **kw)
            except ocbounce.ProblemError:
                assert ref is None
                continue
            assert ref is not None
            N, target, gains = ref
            assert plan.n_steps == N
            np.testing.assert_allclose(plan.target, target, rtol=0, atol=1e-15)
            np.testing.assert_allclose(plan.gains, gains, rtol=1e-11,
                                       atol=1e-13 * np.abs(gains).max())
            n_plans += 1
    assert n_plans > 150


def test_a_plan_is_the_grid_solution_of_the_lqg_backend():
    # the controller's plan after an impact is solve(problem, "lqg", refine=False): the same
    # horizon and gains (to round-off of the two Riccati implementations)
    for g in (0.61, 2.45, 9.81):
        for b in (0.15, 0.25):
            steady = R.build(gravity=g, ball=(b, math.sqrt(2 * g * (0.8 - b))))
            sol = ocbounce.solve(steady, "lqg", refine=False)
            sp = steady.parameters
            plan = LQGController(steady).plan(sp["ball_position"], sp["ball_velocity"],
                                              np.asarray(steady.initial_state))
            assert plan.impact_time == pytest.approx(sol.impact_time, abs=1e-12)
            L = sol.extras["gains"]
            np.testing.assert_allclose(plan.gains, L, rtol=0, atol=1e-13 * np.abs(L).max())


def test_the_planning_horizon_is_capped_with_a_clear_error(monkeypatch):
    # a gravity of 1e-9 would need ~2e7 steps per cycle: refused before any table is built
    import time

    from ocbounce.backends.lqg import controller as lqg
    from ocbounce.numerics.grid import MAX_HORIZON_STEPS

    assert MAX_PLAN_STEPS == 2 * MAX_HORIZON_STEPS == 200_000
    t0 = time.perf_counter()
    with pytest.raises(ocbounce.ProblemError, match=r"gravity=1e-09.*MAX_HORIZON_STEPS") as e:
        simulate(gravity=1e-9, impacts=2)
    assert "dt=0.002" in str(e.value) and "target apex 0.8" in str(e.value)
    assert time.perf_counter() - t0 < 5.0
    # a trial whose plan needs a longer horizon than the cap ends with that reason: with a cap
    # of 1000 steps, a drop from 30 m at g7 (2.47 s to the floor, 1236 steps)
    monkeypatch.setattr(lqg, "MAX_PLAN_STEPS", 1000)
    tr = simulate(gravity="g7", impacts=3, seed=0, drop_height=30.0)
    assert tr.status == "ball_lost" and len(tr.impacts) == 0
    assert "needs a planning horizon of 1,237 steps" in tr.message
    assert "MAX_HORIZON_STEPS" in tr.message


def test_the_compiled_kernels_are_cached_on_disk():
    # a second process loads them instead of compiling (numba's cache=True)
    from numba.core.caching import NullCache

    from ocbounce.numerics.riccati import compiled_planner
    from ocbounce.simulation import cycle as C
    from ocbounce.simulation import loop as L
    from ocbounce.simulation import sensory_loop as SL

    for f in (L.trial_loop, K.state_at, K.locate_contact, C.cycle, *compiled_planner(),
              SL.observe_update, SL.push_partial):
        assert not isinstance(f._cache, NullCache), f


def test_the_contact_state_is_the_exact_zoh_state():
    # the Taylor series of state_at against scipy's expm of the same generator, for steps
    # from 0 to dt and for a generator scaled up 1e3x (so that the step is split)
    from ocbounce.numerics.discretize import zoh

    plant = S._Plant.of(R.build("g7"), S.plant_steps(R.build("g7"), 0.002))
    out = np.empty(3)
    rng = np.random.default_rng(0)
    for M in (plant.Mi, plant.Mf, 1e3 * plant.Mf):
        for s in (0.0, 1e-7, 0.0013, 0.002):
            x, w = rng.normal(size=3), rng.normal()
            K.state_at(M, x, w, s, out)
            A, B = zoh(M[:3, :3], M[:3, 3:], s)
            exact = A @ x + B @ np.array([w, 1.0])
            np.testing.assert_allclose(out, exact, rtol=1e-13, atol=1e-15 * np.abs(exact).max())


def test_more_bad_options_raise_problem_errors():
    for kw, name in ((dict(impacts=True), "impacts"), (dict(record_series=1), "record_series"),
                     (dict(perturbations={2: "x"}), "perturbations"),
                     (dict(perturbations={2: float("nan")}), "perturbations"),
                     (dict(on_impact=3), "on_impact"), (dict(progress="yes"), "progress"),
                     (dict(drop_height=True), "drop_height"),
                     (dict(feedback="open_loop", open_loop_target=(0.2,)), "open_loop_target"),
                     (dict(replan_window=float("inf")), "replan_window")):
        with pytest.raises(ocbounce.ProblemError, match=name):
            simulate(gravity="g7", **kw)
    ctrl = LQGController(R.build("g7"))
    with pytest.raises(ocbounce.ProblemError, match="racket_state"):
        ctrl.plan(0.2, 3.0, [0.2, 0.0])
    with pytest.raises(ocbounce.ProblemError, match="ball_position"):
        ctrl.plan(float("nan"), 3.0, [0.2, 0.0, 0.0])
    with pytest.raises(ocbounce.ProblemError, match="after_impact"):
        ctrl.plan(0.2, 3.0, [0.2, 0.0, 0.0], after_impact=1)


@pytest.mark.parametrize("dt", [1e-300, 1e-7])
def test_a_controller_grid_step_too_small_for_any_table_is_refused_by_name(dt):
    """A step that would need more than the cap's grid steps to reach the admissible impact
    times is refused before any table is sized (not a numpy dimension error)."""
    with pytest.raises(ocbounce.ProblemError) as e:
        ocbounce.simulate(gravity="g7", impacts=2, seed=0, progress=False,
                          controller_options={"dt": dt})
    assert e.value.parameter in ("dt", "gravity")
