"""The hybrid simulation: reproducibility, the impact event, the hooks, the controllers."""

import numpy as np
import pandas as pd
import pytest

import ocbounce
from formulations import ronsse2010 as R
from ocbounce import ball
from ocbounce.simulation import Trial, simulate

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
