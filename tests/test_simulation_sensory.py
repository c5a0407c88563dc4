"""The trial on estimates: the compiled loop (ocbounce.simulation.loop) against the Python
loop of
the other controllers (ocbounce.simulation.reference.run_python), the estimate in the series, and
what a
saved trial keeps of it.

Both loops run the estimator's cycle of ``ocbounce.simulation.sensory_loop`` and draw the same
noise in
the same order (motor and target noise from the trial's generator, the channel's from its own
stream); what differs is the code around the cycles: planning on the estimate, the partial step
and the impact sample, the re-plans, the hook, the pushes. The agreement asked is 1e-12 (in
the table's units, s, m, m/s, N): the two evaluate the same floating-point operations, so any
difference beyond the last bits of a number means a different draw or a different step.
"""

from __future__ import annotations

import numpy as np
import pytest

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.simulation import driver as S
from ocbounce.statement.sensing import ObservationModel

TOL = 1e-12

ALL_NOISES = dict(noise_sd=(1e-3, 1e-2), state_noise=0.05, estimation_noise=(1e-5, 1e-4, 1e-4))


def _channel(delay: float, outputs: int = 2, **noise) -> ObservationModel:
    names = ("r", "r_dot", "f")[:outputs]
    kw = dict(ALL_NOISES) if not noise else noise
    if outputs != 2:
        kw["noise_sd"] = tuple([1e-3, 1e-2, 0.05][:outputs])
    return ObservationModel(H=np.eye(3)[:outputs], outputs=names, delay=delay, **kw)


def _both(problem, monkeypatch, **kw):
    a = ocbounce.simulate(problem, **kw)
    with monkeypatch.context() as m:
        m.setattr(S, "_ESTIMATED_LOOP", "python")
        b = ocbounce.simulate(problem, **kw)
    return a, b


def _assert_same(a, b):
    assert (a.status, a.message, a.steps, len(a.impacts)) == (b.status, b.message, b.steps,
                                                              len(b.impacts))
    assert list(a.impacts.columns) == list(b.impacts.columns)
    np.testing.assert_allclose(a.impacts.to_numpy(float), b.impacts.to_numpy(float), rtol=0,
                               atol=TOL)
    assert list(a.series.columns) == list(b.series.columns)
    if len(a.series):
        np.testing.assert_allclose(a.series.to_numpy(float), b.series.to_numpy(float), rtol=0,
                                   atol=TOL)


@pytest.mark.parametrize("delay", [0.0, 0.022], ids=["no delay", "22 ms"])
def test_the_compiled_estimated_loop_equals_the_python_loop(monkeypatch, delay):
    """Every noise of the channel on (additive, state-dependent, internal estimation noise),
    r and r_dot observed, 40 impacts at g7."""
    problem = R.build("g7").with_observation(_channel(delay))
    a, b = _both(problem, monkeypatch, impacts=40, seed=3)
    assert a.status == "completed"
    _assert_same(a, b)


@pytest.mark.parametrize("kw", [
    dict(outputs=1, delay=0.01, sim=dict(replan="hold", record_series=False)),
    dict(outputs=3, delay=0.0, sim=dict(internal_noise_redraw="cycle")),
    dict(outputs=2, delay=0.022, sim=dict(perturbations={3: 0.2}, racket_pushes={5: 0.3},
                                         replan_window=None)),
    dict(outputs=2, delay=0.0, sim=dict(feedback="open_loop", open_loop_target=(0.2, 0.9))),
], ids=["r only, hold", "r, r_dot, f", "kick and push", "open loop"])
def test_the_two_loops_agree_for_other_channels_and_options(monkeypatch, kw):
    """One output (the racket's literal one-output loop), three outputs (the general gain), the
    re-plan options, a ball kick and a racket push, the open-loop ablation; 15 impacts."""
    sim = dict(kw["sim"])
    build = {"internal_noise_redraw": sim.pop("internal_noise_redraw")} if (
        "internal_noise_redraw" in sim) else {}
    problem = R.build("g7", **build).with_observation(_channel(kw["delay"], kw["outputs"]))
    a, b = _both(problem, monkeypatch, impacts=15, seed=8, **sim)
    _assert_same(a, b)


def test_the_hook_and_a_loss_are_the_same_in_both_loops(monkeypatch):
    """The hook moves the ball (and with it the racket) before the impact sample is observed;
    the ball is lost at impact 3 (sent downwards)."""
    def hook(k, b, v):
        return (b, -1.0) if k == 3 else (b + 0.001, v)

    problem = R.build("g7").with_observation(_channel(0.022))
    a, b = _both(problem, monkeypatch, impacts=10, seed=0, on_impact=hook)
    assert a.status == "ball_lost" and len(a.impacts) == 4
    _assert_same(a, b)


def test_the_series_holds_the_estimate_and_without_channel_none():
    """``<state>_hat`` columns with a channel. A noise-free full channel without delay pins the
    estimate to the state, except for what the filter cannot see: at each impact the racket is
    put at the ball (``racket_position`` -> ``ball_position``, a jump of the size of the contact
    search's residual, ~1e-9 m) in a direction the prior gives no variance; the position's
    error that leaves persists (an integrator), so the bound is the sum of those jumps, plus
    rounding (1e-12 of the state's size)."""
    tr = ocbounce.simulate(gravity="g7", impacts=5, seed=1)
    assert not any(c.endswith("_hat") for c in tr.series.columns)
    exact = R.build("g7").with_observation(ObservationModel(H=np.eye(3)))
    tr = ocbounce.simulate(exact, impacts=5, seed=1)
    assert [c for c in tr.series.columns if c.endswith("_hat")] == ["r_hat", "r_dot_hat",
                                                                    "f_hat"]
    jumps = np.abs(tr.impacts.ball_position - tr.impacts.racket_position).sum()
    assert 0 < jumps < 1e-7
    for n in ("r", "r_dot", "f"):
        x, xh = tr.series[n].to_numpy(), tr.series[f"{n}_hat"].to_numpy()
        assert np.abs(xh - x).max() <= jumps + 1e-12 * np.abs(x).max(), n


def test_the_impact_table_holds_the_estimate_the_plan_was_made_from():
    """Without a channel, no such columns. With a noise-free full channel, no delay, the
    estimate at the planning instant (the impact's sample, or a re-plan's step) is the state
    there: for a cycle planned at the previous impact, the racket is at the ball there
    (``plan_racket_position`` = the previous ``ball_position``) and moves with the velocity of
    the contact (the previous ``racket_velocity``), to the contact's residual (1e-8)."""
    assert "plan_racket_position" not in ocbounce.simulate(gravity="g7", impacts=3,
                                                           seed=1).impacts
    exact = R.build("g7").with_observation(ObservationModel(H=np.eye(3)))
    imp = ocbounce.simulate(exact, impacts=12, seed=1).impacts
    after = imp.index[1:][imp.replans.to_numpy()[1:] == 0]  # planned at the previous impact
    assert len(after) >= 5
    prev = imp.loc[after - 1]
    np.testing.assert_allclose(imp.plan_racket_position[after], prev.ball_position, atol=1e-8)
    np.testing.assert_allclose(imp.plan_racket_velocity[after], prev.racket_velocity,
                               atol=1e-8)


def test_a_trial_with_its_estimate_round_trips(tmp_path):
    problem = R.build("g7").with_observation(_channel(0.022))
    tr = ocbounce.simulate(problem, impacts=12, seed=2)
    back = S.Trial.load(tr.save(tmp_path / "t"))
    assert list(back.series.columns) == list(tr.series.columns)
    np.testing.assert_array_equal(back.series.to_numpy(), tr.series.to_numpy())
    assert list(back.impacts.columns) == list(tr.impacts.columns)
    np.testing.assert_array_equal(back.impacts.to_numpy(float), tr.impacts.to_numpy(float))
    ds = tr.to_xarray()
    assert ds["plan_racket_velocity"].attrs["units"] == "m/s"
    assert "plan was made from" in ds["plan_racket_force"].attrs["long_name"]
    assert ds["r_dot_hat"].attrs["units"] == "m/s"
    assert "estimate" in ds["r_hat"].attrs["long_name"]
    assert ds["f_hat"].attrs["units"] == "N"
