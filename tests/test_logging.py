"""The library logs its steps on the ``ocbounce`` loggers (``logging.getLogger("ocbounce")``):
a user who sets INFO sees a line per step of each main job, the CLI's ``-v`` shows them."""

from __future__ import annotations

import logging

import pytest

import ocbounce
from formulations import ronsse2010
from ocbounce.studies.fitting import fit_data
from ocbounce.studies.reproduce import reproduce


@pytest.fixture
def info(caplog):
    caplog.set_level(logging.INFO, logger="ocbounce")
    return caplog


def _lines(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name.startswith("ocbounce")]


def test_solve_logs_its_start_and_its_outcome(info):
    p = ronsse2010.build(gravity="g7")
    sol = ocbounce.solve(p, "lqg")
    lines = _lines(info)
    assert "solving ronsse2010 g7 with lqg" in lines
    assert any(ln.startswith("lqg: OPTIMAL, T* = ") and f"{sol.impact_time:.6g}" in ln
               for ln in lines)


def test_compare_logs_each_backend_and_its_verdict(info):
    comp = ocbounce.compare(ronsse2010.build(gravity="g7"), ["lqg", "osqp"])
    lines = _lines(info)
    assert "comparing lqg, osqp on ronsse2010 g7" in lines
    assert sum(ln.startswith(("solving ronsse2010 g7 with lqg",
                              "solving ronsse2010 g7 with osqp")) for ln in lines) >= 2
    assert any(ln.startswith(f"compare verdict: {comp.verdict.value}") for ln in lines)


def test_simulate_logs_the_trial_and_its_seed(info):
    tr = ocbounce.simulate(ronsse2010.build(gravity="g7"), impacts=5)
    lines = _lines(info)
    start = [ln for ln in lines if ln.startswith("simulating 5 impacts of ronsse2010 g7")]
    assert len(start) == 1 and f"entropy {tr.entropy}" in start[0]  # how to replay it
    assert any(ln.startswith(f"trial {tr.status}: 5 impacts in ") for ln in lines)


def test_nothing_is_printed_without_a_handler(capsys):
    # a library: records go to the loggers, never to the terminal unless configured
    ocbounce.solve(ronsse2010.build(gravity="g7"), "lqg")
    out = capsys.readouterr()
    assert "solving" not in out.out and "solving" not in out.err


def test_reproduce_logs_each_condition(info, tmp_path):
    reproduce(tmp_path / "rep", gravity="g7", impacts=20, drop_first=2, seed=1,
                       figures=False, progress=False, n_jobs=1)
    lines = _lines(info)
    assert any(ln.startswith("reproducing ronsse2010 at g7: 20 impacts per condition, seed 1")
               for ln in lines)
    assert any(ln.startswith("condition g = 9.81 m/s^2 (full feedback): completed")
               for ln in lines)
    assert any(ln.startswith("condition g = 9.81 m/s^2 (open-loop feedback): ")
               for ln in lines)
    assert any(ln.startswith("wrote ") and ln.endswith("rep") for ln in lines)


def test_fit_logs_what_it_fits_and_its_outcome(info):
    tr = ocbounce.simulate(ronsse2010.build(gravity="g7"), impacts=40, seed=3,
                           record_series=False, progress=False)
    res = fit_data(tr, ["n_vel"], gravity="g7", bootstrap=2, gof_replicates=0, maxiter=2,
                   impacts=40, seed=1, n_jobs=1, progress=False)
    lines = _lines(info)
    assert any(ln.startswith("fitting n_vel of ronsse2010 to 1 condition(s) (g7) on ")
               for ln in lines)
    assert any(ln.startswith("estimate after ") for ln in lines)
    assert any(ln.startswith(f"fit {res.status}") for ln in lines)
