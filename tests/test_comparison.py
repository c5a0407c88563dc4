"""`ocbounce.compare`: agreement of the backends, a deliberately wrong backend, the CLI."""

import json
from dataclasses import replace

import numpy as np
import pytest
from click.testing import CliRunner

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.backends.lqg import LQGBackend
from ocbounce.cli import main
from ocbounce.comparison import Tolerance, compare, write_report


class PerturbedLQG(LQGBackend):
    """A wrong backend: the lqg answer with the impact time, cost and trajectory perturbed."""

    name = "perturbed"

    def __init__(self, dT=0.0, cost=0.0, dr=0.0):
        self.dT, self.dcost, self.dr = dT, cost, dr

    def _solve(self, problem, o, warm_start):
        s = super()._solve(problem, o, warm_start)
        states = s.states.copy()
        states[0] += self.dr * np.sin(np.pi * s.time / s.time[-1])
        return replace(s, impact_time=s.impact_time + self.dT, cost=s.cost * (1 + self.dcost),
                       states=states, backend=self.name)


@pytest.fixture(scope="module")
def g4():
    return R.build("g4")


def test_all_backends_agree_and_the_report_is_complete(g4, tmp_path):
    comp = ocbounce.compare(g4)
    assert comp.ok, comp.pairs
    assert set(comp.solutions) == {"lqg", "collocation", "osqp"}
    assert comp.problem["signal_noise"] == 0.0  # deterministic by default
    pairs = comp.pairs.set_index("pair")
    assert pairs.loc["lqg vs osqp", "same_horizon_rel"] < 1e-6
    assert abs(pairs.loc["lqg vs collocation", "dT_s"]) < 1e-4
    md = comp.to_markdown()
    assert "all pairs agree" in md and "lqg vs collocation" in md
    assert "<table" in comp.to_html()
    paths = write_report(comp, tmp_path)
    assert all(p.is_file() for p in paths)
    assert json.loads(paths[2].read_text())["ok"] is True


@pytest.mark.parametrize("kw, failed", [(dict(dT=0.003), "T"), (dict(cost=0.02), "cost"),
                                        (dict(dr=0.002), "states|same_horizon")])
def test_a_wrong_backend_is_flagged(g4, kw, failed):
    comp = compare(g4, ["lqg", PerturbedLQG(**kw), "collocation"],
                   options={"perturbed": {"cost_discretization": "exact"}})
    assert not comp.ok
    bad = comp.pairs[comp.pairs.pair.str.contains("perturbed")]
    assert (~bad.ok).all() and bad.failed.str.contains(failed).all()
    good = comp.pairs[~comp.pairs.pair.str.contains("perturbed")]
    assert good.ok.all()


def test_refusals_are_recorded_not_raised(g4):
    from ocbounce.problem import CostTerm

    s = g4.symbols
    q = g4.with_cost_term(CostTerm("effort4", "running", s.u[0] ** 4, 1e-2))
    comp = compare(q)
    assert set(comp.refusals) == {"lqg", "osqp"}
    assert "effort4" in comp.refusals["lqg"]
    assert list(comp.solutions) == ["collocation"] and comp.ok


def test_user_tolerance_is_applied(g4):
    strict = Tolerance(impact_time=1e-9, cost=1e-9, states=(1e-9,) * 3, inputs=1e-9)
    comp = compare(g4, ["lqg", "collocation"], tolerance=strict)
    assert not comp.ok


def test_cli_compare(tmp_path):
    r = CliRunner().invoke(main, ["compare", "--gravity", "g7", "--backends", "lqg,osqp",
                                  "--out", str(tmp_path), "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.output)
    assert out["g7"]["ok"] and out["g7"]["pairs"][0]["pair"] == "lqg vs osqp"
    for f in ("report.md", "report.html", "report.png"):
        assert (tmp_path / f).is_file()
    r = CliRunner().invoke(main, ["compare", "--help"])
    assert r.exit_code == 0 and "--backends" in r.output


def test_cli_compare_exits_nonzero_on_disagreement():
    from ocbounce.backends import base

    class Shifted(PerturbedLQG):
        name = "shifted"

        def __init__(self):
            super().__init__(dT=0.003)

    base.register_backend(Shifted)
    try:
        r = CliRunner().invoke(main, ["compare", "-g", "g7", "-b", "lqg,shifted"])
        assert r.exit_code == 1 and "DISAGREEMENT" in r.output
    finally:
        base._REGISTRY.pop("shifted")


@pytest.mark.parametrize("backend", ["lqg", "collocation", "osqp"])
def test_a_common_scaling_of_the_weights_scales_the_cost_and_keeps_the_impact_time(backend):
    # Eq 7 is linear in its four weights (and the signal-dependent noise term of the
    # recursion scales with them), so multiplying all four by lam multiplies Q(T) by lam and
    # leaves T* and the trajectory unchanged: an exact property, checked to each backend's own
    # solver tolerance (lqg: refine_tol 1e-7 s; collocation: IPOPT tol 1e-10 on a
    # well-scaled NLP; osqp: eps 1e-10 and the same horizon search).
    lam = 3.7
    # the deterministic backends solve the noiseless statement; lqg keeps c = 1.3
    noise = {} if backend == "lqg" else {"signal_noise": 0.0}
    base = R.build("g7", **noise)
    scaled = R.build("g7", w_rest_coefficient=0.012 * lam, w_energy=2e-5 * lam,
                     w_position=lam, w_velocity=lam, **noise)
    a = ocbounce.solve(base, backend)
    b = ocbounce.solve(scaled, backend)
    assert a.success and b.success
    assert b.impact_time == pytest.approx(a.impact_time, abs=1e-6)
    assert b.cost == pytest.approx(lam * a.cost, rel=1e-5)
    t = np.linspace(0.0, a.impact_time, 50)
    (xa, _), (xb, _) = a.sample(t), b.sample(t)
    assert np.max(np.abs(xa - xb)) < 1e-5  # m, m/s, N
