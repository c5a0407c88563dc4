"""The racket push of the perturbation experiment: a velocity step of the true racket at a set
time after a chosen impact, in the compiled loops (fully observed and on estimates) and in the
Python loop of the other controllers."""

from __future__ import annotations

import math

import numpy as np
import pytest

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.simulation import driver as S
from ocbounce.statement.sensing import ObservationModel

K, DV, DELAY = 5, 0.3, 0.1  # the push: 0.3 m/s, 100 ms after impact 5
KW = dict(gravity="g7", impacts=12, seed=4)


def _python(monkeypatch):
    """The lqg trials through the Python loop (the loop of the other controllers)."""
    def python(ctrl, plant, problem, opts, kicks, rng, ft, oi, bar, show, pushes=None,
               estimator=None):
        return S._run_python(ctrl, plant, problem, opts, kicks, rng, ft, oi, bar, estimator,
                             pushes)

    monkeypatch.setattr(S, "_run_compiled", python)
    monkeypatch.setattr(S, "_ESTIMATED_LOOP", "python")


def _channel_problem():
    return R.build("g7").with_observation(ObservationModel(
        H=np.eye(3)[:2], outputs=("r", "r_dot"), noise_sd=(1e-3, 1e-2), delay=0.022))


@pytest.mark.parametrize("estimated", [False, True], ids=["fully observed", "on estimates"])
def test_a_push_changes_the_trial_from_its_cycle_on_and_not_before(estimated):
    """The impacts up to K and the series up to the push's step are bit for bit those of the
    trial without it; at the push's step the racket velocity is DV above it (the step enters
    before the command); the next impact moves."""
    problem = _channel_problem() if estimated else R.build("g7")
    kw = dict(KW, gravity=None) if estimated else KW
    args = (problem,) if estimated else ()
    base = ocbounce.simulate(*args, **kw)
    push = ocbounce.simulate(*args, **kw, racket_pushes={K: DV}, push_delay=DELAY)
    assert push.status == base.status == "completed"
    assert push.options["racket_pushes"] == {K: DV} and push.options["push_delay"] == DELAY
    assert push.options["racket_pushes_dropped"] == [] and push.message == ""
    a, b = base.impacts.to_numpy(float), push.impacts.to_numpy(float)
    np.testing.assert_array_equal(a[:K + 1], b[:K + 1])
    assert np.abs(a[K + 1] - b[K + 1]).max() > 1e-6  # far beyond rounding (the loop corrects)
    t_push = base.impacts.time[K] + round(DELAY / 0.002) * 0.002
    i = int(np.searchsorted(base.series.time.to_numpy(), t_push - 1e-9))
    assert base.series.time[i] == pytest.approx(t_push, abs=1e-9)
    sa, sb = base.series.to_numpy(float), push.series.to_numpy(float)
    np.testing.assert_array_equal(sa[:i], sb[:i])
    assert push.series.r_dot[i] - base.series.r_dot[i] == pytest.approx(DV, abs=1e-12)
    assert push.series.r[i] == base.series.r[i]
    # the command sees the push at once when the state is observed, and through the channel
    # 22 ms (11 samples) later on estimates: the observation at sample i + d is of x_i
    d = 11 if estimated else 0
    ua, ub = base.series.u.to_numpy(), push.series.u.to_numpy()
    np.testing.assert_array_equal(ua[i:i + d], ub[i:i + d])
    assert abs(ub[i + d] - ua[i + d]) > 1e-6


@pytest.mark.parametrize("estimated", [False, True], ids=["fully observed", "on estimates"])
def test_a_zero_push_changes_nothing_bit_for_bit(estimated):
    problem = _channel_problem() if estimated else R.build("g7")
    base = ocbounce.simulate(problem, impacts=10, seed=1)
    zero = ocbounce.simulate(problem, impacts=10, seed=1, racket_pushes={3: 0.0})
    np.testing.assert_array_equal(base.impacts.to_numpy(float), zero.impacts.to_numpy(float))
    np.testing.assert_array_equal(base.series.to_numpy(float), zero.series.to_numpy(float))


@pytest.mark.parametrize("estimated", [False, True], ids=["fully observed", "on estimates"])
def test_the_compiled_and_python_loops_agree_with_pushes(monkeypatch, estimated):
    """Two pushes (one in each direction), a ball kick, the hook; to 1e-9 as the loops' other
    agreement tests (the fully observed loops evaluate the command and the step in another
    order; the loops on estimates share the cycle and agree to rounding)."""
    problem = _channel_problem() if estimated else R.build("g7")
    kw = dict(impacts=14, seed=6, racket_pushes={2: -0.2, 7: 0.25}, push_delay=0.05,
              perturbations={4: 0.1}, on_impact=lambda k, b, v: (b, v))
    a = ocbounce.simulate(problem, **kw)
    with monkeypatch.context() as m:
        _python(m)
        b = ocbounce.simulate(problem, **kw)
    assert (a.status, a.steps, a.message) == (b.status, b.steps, b.message)
    np.testing.assert_allclose(a.impacts.to_numpy(float), b.impacts.to_numpy(float), rtol=0,
                               atol=1e-9)
    np.testing.assert_allclose(a.series.to_numpy(float), b.series.to_numpy(float), rtol=0,
                               atol=1e-9)


def test_a_push_after_its_cycle_ended_is_dropped_and_said():
    """push_delay of 3 s: the cycle (~0.7 s at g7) ends first; the trial is the one without the
    push, and its options and message name the dropped push."""
    base = ocbounce.simulate(**KW)
    late = ocbounce.simulate(**KW, racket_pushes={K: DV, 2: -DV}, push_delay=3.0)
    assert late.status == "completed"
    assert late.options["racket_pushes_dropped"] == [2, K]
    assert "racket pushes after impacts [2, 5] not applied" in late.message
    np.testing.assert_array_equal(base.impacts.to_numpy(float), late.impacts.to_numpy(float))


def test_a_push_in_the_osqp_controllers_loop():
    """The Python loop with a general policy (the osqp MPC): the step appears at its sample."""
    kw = dict(gravity="g7", impacts=4, seed=0, controller="osqp")
    base = ocbounce.simulate(**kw)
    push = ocbounce.simulate(**kw, racket_pushes={1: DV}, push_delay=DELAY)
    t_push = base.impacts.time[1] + round(DELAY / 0.002) * 0.002
    i = int(np.searchsorted(base.series.time.to_numpy(), t_push - 1e-9))
    np.testing.assert_array_equal(base.series.to_numpy(float)[:i],
                                  push.series.to_numpy(float)[:i])
    assert push.series.r_dot[i] - base.series.r_dot[i] == pytest.approx(DV, abs=1e-12)


@pytest.mark.parametrize("kw, name", [
    (dict(push_delay=math.nan), "push_delay"),
    (dict(push_delay=math.inf), "push_delay"),
    (dict(push_delay=-0.01), "push_delay"),
    (dict(push_delay=True), "push_delay"),
    (dict(push_delay="0.1"), "push_delay"),
    (dict(racket_pushes={1.0: 0.1}), "racket_pushes"),
    (dict(racket_pushes={"1": 0.1}), "racket_pushes"),
    (dict(racket_pushes={True: 0.1}), "racket_pushes"),
    (dict(racket_pushes={-1: 0.1}), "racket_pushes"),
    (dict(racket_pushes={9: 0.1}), "racket_pushes"),
    (dict(racket_pushes={2: math.nan}), "racket_pushes"),
    (dict(racket_pushes={2: "x"}), "racket_pushes"),
    (dict(racket_pushes={2: False}), "racket_pushes"),
    (dict(racket_pushes=[(2, 0.1)]), "racket_pushes"),
])
def test_bad_pushes_are_refused_by_name(kw, name):
    with pytest.raises(ocbounce.ProblemError, match=name):
        ocbounce.simulate(gravity="g7", impacts=10, seed=0, **kw)
