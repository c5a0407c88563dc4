"""The lqg backend against its own pinned outputs (``tests/data/lqg_reference.npz``).

The file holds the outputs of the pure-numpy implementation (commit fc6a0ef) on the paper's
conditions g1..g7, both cost discretizations, with and without signal-dependent noise
(``tests/data/make_lqg_reference.py``). The compiled kernels do the same arithmetic in another
order, so:

* the grid decision is identical (the forms of the best and second-best horizons differ by
  far more than their rounding bounds on these cycles);
* every cost that is a sum of non-negative terms (the expected cost, the nominal cost)
  agrees to 1e-12 relative (measured: below 5e-14), and so does each cost term, or to 1e-12
  of the total where the term is tiny (a terminal term of 1e-10 at a cost of 1e-4 is the square
  of a difference of states of ~0.3 that agree to 1e-5, so it keeps only ~10 digits in any
  order of arithmetic; measured 2e-11 relative for such a term, 1e-17 of the total);
* a quadratic form cancels digits, so it agrees to its own rounding bound: the two
  implementations each lie within ``form_error`` of the exact value, hence within
  ``2 * form_error`` of each other;
* the refined impact time agrees to the old refinement's tolerance: that Brent search stopped
  within ``2 * (1.5e-8 T + refine_tol / 3)`` of the minimizer (its termination rule), and the
  expected cost there to 1e-12 relative (it is stationary: the measured shifts, below 1e-8 s,
  change it by ``Q''/2 dT^2 < 1e-14`` relative at ``Q''/Q <= 400 s^-2``); the nominal cost and
  the cost terms are not stationary, so they are compared at the pinned impact time.
"""

import numpy as np
import pytest

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.backends.lqg import LQGBackend, LQGOptions
from ocbounce.numerics.grid import grid_horizons
from ocbounce.numerics.riccati import backward_sweep, horizon_costs

REF = np.load(__import__("pathlib").Path(__file__).with_name("data") / "lqg_reference.npz")
CONDITIONS = ("g1", "g2", "g3", "g4", "g5", "g6", "g7")
REL = 1e-12


def _key(cond, cost, noise, refine):
    return f"{cond}_{cost}_{'noise' if noise else 'nonoise'}_{'refined' if refine else 'grid'}"


def _form_error(p, cost, noise):
    be = LQGBackend()
    o = LQGOptions(cost_discretization=cost, signal_noise=noise)
    grid = be.grid(p, o)
    lo, hi = p.admissible_impact_times()
    Ns = grid_horizons(p, grid.dt, grid.n_impact, lo, hi)
    S, L = backward_sweep(grid.free, grid.model.terminal_total, Ns[-1] - grid.n_impact + 1)
    Z = be.initial_state(p, Ns * grid.dt)
    hc = horizon_costs(grid.impact, grid.free, grid.n_impact, S, L, Ns, Z,
                       grid.model.terminal_total)
    return hc.form_error


@pytest.mark.parametrize("noise", [True, False], ids=["noise", "nonoise"])
@pytest.mark.parametrize("cost", ["per_step", "exact"])
@pytest.mark.parametrize("cond", CONDITIONS)
def test_outputs_equal_the_pinned_ones(cond, cost, noise):
    p = R.build(cond)
    names = [t.name for t in p.cost_terms]
    err = _form_error(p, cost, noise)
    for refine in (False, True):
        k = _key(cond, cost, noise, refine)
        ref = REF[k + "/scalars"]
        s = ocbounce.solve(p, "lqg", cost_discretization=cost, signal_noise=noise,
                           refine=refine)
        assert s.success, s.message
        assert s.grid_impact_time == ref[1]
        assert s.refined == bool(ref[5])
        np.testing.assert_array_equal(s.extras["impact_times"], REF[k + "/impact_times"])
        if refine:
            tol = 2 * (1.5e-8 * ref[0] + LQGOptions().refine_tol / 3)
            assert abs(s.impact_time - ref[0]) <= tol
        else:
            assert s.impact_time == ref[0]
            u_ref = REF[k + "/inputs"]
            # the mean inputs are a linear recursion of the gains: rounding-level agreement
            np.testing.assert_allclose(s.inputs[0], u_ref, rtol=0,
                                       atol=1e-10 * np.abs(u_ref).max())
        assert s.cost == pytest.approx(ref[2], rel=REL, abs=0)
        curve = REF[k + "/cost_curve"]
        assert np.all(np.abs(s.extras["cost_curve"] - curve) <= 2 * err)
        # the nominal cost and the terms are not stationary at T*: compare them at the pinned
        # impact time itself
        at = s if not refine else ocbounce.solve(p, "lqg", cost_discretization=cost,
                                                 signal_noise=noise, impact_time=ref[0])
        assert at.cost == pytest.approx(ref[2], rel=REL, abs=0)
        assert at.extras["nominal_cost"] == pytest.approx(ref[4], rel=REL, abs=0)
        for i, name in enumerate(names):  # a tiny term cancels digits: 1e-12 of the total
            assert at.cost_terms[name] == pytest.approx(ref[6 + i], rel=REL,
                                                        abs=REL * ref[2]), name
        if not refine:
            assert abs(s.extras["quadratic_form_cost"] - ref[3]) <= 2 * err[
                np.argmin(curve)]
