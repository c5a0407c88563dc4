"""The public vocabulary: statuses that compare with the words printed, plain Python numbers,
one convention for a comparison's tables, unambiguous arguments, command-line choices and
switches, real signatures on the public names, reproducible default seeds, and errors that
name options that exist."""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import json
import logging
import pydoc
import re
import warnings

import click
import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.backends import base, get_backend, registered_backends
from ocbounce.backends.base import option_table
from ocbounce.backends.collocation.options import CollocationOptions
from ocbounce.backends.cvxpy_qp.options import _OWNED_SETTINGS, CvxpyOptions
from ocbounce.backends.lqg import LQGBackend
from ocbounce.backends.osqp.options import OSQPOptions
from ocbounce.cli import is_quiet, main, solve_json
from ocbounce.errors import ProblemError
from ocbounce.exitcodes import ExitCode
from ocbounce.outputs import read_manifest
from ocbounce.results import metrics as M
from ocbounce.results.control_interop import as_statespace, stage_weights
from ocbounce.results.status import Status
from ocbounce.results.trial import Trial
from ocbounce.statement.formulation import available_formulations

SNAKE = re.compile(r"^[a-z][a-z0-9]*(_[a-z0-9]+)*$")


@pytest.fixture(scope="module")
def g7():
    return R.build("g7", signal_noise=0.0)


@pytest.fixture(scope="module")
def solved(g7):
    return ocbounce.solve(g7, "lqg")


@pytest.fixture(autouse=True)
def _logger_restored():
    """The CLI sets the level of the package's logger: put it back after each test."""
    log = logging.getLogger("ocbounce")
    level, handlers, propagate = log.level, list(log.handlers), log.propagate
    yield
    log.setLevel(level)
    log.handlers[:] = handlers
    log.propagate = propagate


# --------------------------------------------------------------------------------------------
# Status
# --------------------------------------------------------------------------------------------


def test_a_status_equals_the_word_printed(solved, g7):
    assert solved.status == "optimal" and solved.status is Status.OPTIMAL
    assert solved.status == Status.OPTIMAL and solved.status != "OPTIMAL"
    assert solve_json(g7, solved, "g7")["status"] == "optimal"
    assert solved.summary()["status"] == "optimal"
    for s in Status:
        assert s == s.value == s.name.lower() == str(s) == f"{s}"
        assert Status[s.name] is s and Status(s.value) is s
        assert json.dumps(s) == json.dumps(s.value)
        assert s.description and s.description != s.value
    assert len({s.description for s in Status}) == len(Status)
    assert {s for s in Status if s.success} == {Status.OPTIMAL, Status.INACCURATE}
    # the message of a solve still says what the status means
    assert solved.message.startswith(Status.OPTIMAL.description)


def test_a_status_is_unchanged_in_a_saved_solution(solved, tmp_path):
    back = type(solved).load(solved.save(tmp_path / "s"))
    assert back.status is Status.OPTIMAL and back.status == "optimal"


# --------------------------------------------------------------------------------------------
# metrics(): plain Python numbers
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def trial():
    return ocbounce.simulate("ronsse2010", gravity="g7", impacts=20, seed=3, progress=False)


def test_metrics_are_python_floats_and_the_count_an_int(trial):
    m = trial.metrics()
    assert type(m["n_impacts"]) is int
    for k, v in m.items():
        if k != "n_impacts":
            assert type(v) is float, (k, type(v))
    # the values are those of the functions (only their type changed)
    d = M.TrialData.of(trial)
    assert m["sd_he_mm"] == 1e3 * d.height_errors.std(ddof=1)


def test_a_metric_returning_a_numpy_scalar_gives_a_float_and_one_returning_text_is_refused(
        trial):
    @M.register_metric("np_scalar_metric", "1", "a NumPy scalar")
    def _np(d):
        return np.float64(2.5)

    try:
        assert type(trial.metrics()["np_scalar_metric"]) is float
    finally:
        M.unregister_metric("np_scalar_metric")

    @M.register_metric("text_metric", "1", "not a number")
    def _text(d):
        return "high"

    try:
        with pytest.raises(ProblemError, match="text_metric") as e:
            trial.metrics()
        assert "real number" in str(e.value)
    finally:
        M.unregister_metric("text_metric")


# --------------------------------------------------------------------------------------------
# Comparison: table and pairs, both attributes, snake_case columns
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def comparison(g7):
    return ocbounce.compare(g7, ["lqg", "osqp"])


def test_table_and_pairs_are_both_dataframe_attributes(comparison):
    table, pairs = comparison.table, comparison.pairs
    assert isinstance(table, pd.DataFrame) and isinstance(pairs, pd.DataFrame)
    assert isinstance(inspect.getattr_static(type(comparison), "table"), property)
    for c in table.columns:
        assert SNAKE.match(c), c
    for c in pairs.columns:
        assert c.isidentifier() and " " not in c, c
    assert {"backend", "status", "impact_time_s", "cost", "cost_terminal_position",
            "setup_s", "solve_s"} <= set(table.columns)
    assert list(table["status"]) == ["optimal", "optimal"]
    assert list(table["backend"]) == ["lqg", "osqp"]
    # derived frames are plain DataFrames
    assert type(table[["backend", "cost"]]) is pd.DataFrame


def test_the_former_table_call_still_works(comparison):
    with pytest.warns(DeprecationWarning, match="property"):
        old = comparison.table()
    pd.testing.assert_frame_equal(old, comparison.table)
    # the JSON rows are the table's
    assert comparison.to_dict()["backends"][0]["cost"] == comparison.table["cost"].iloc[0]


# --------------------------------------------------------------------------------------------
# as_statespace / stage_weights: no number where a phase name belongs
# --------------------------------------------------------------------------------------------


def test_a_number_given_as_the_phase_is_refused_by_name(g7):
    with pytest.raises(ProblemError, match="phase") as e:
        as_statespace(g7, 0.002)
    assert e.value.parameter == "phase" and "dt=0.002" in str(e.value)
    with pytest.raises(TypeError):
        as_statespace(g7, "free", 0.002)  # dt is keyword-only
    sd = as_statespace(g7, "free", dt=0.002)
    assert sd.dt == 0.002 and as_statespace(g7).dt == 0
    with pytest.raises(ProblemError) as e:
        stage_weights(g7, "impact")
    assert e.value.parameter == "dt" and "phase='impact'" in str(e.value)
    with pytest.raises(TypeError):
        stage_weights(g7, 0.002, "impact")  # phase is keyword-only
    Q, Rw, N = stage_weights(g7, 0.002, phase="impact")
    assert Q.shape == (3, 3)


# --------------------------------------------------------------------------------------------
# Command line: choices from the registries, -v/-q anywhere, one help per option
# --------------------------------------------------------------------------------------------


def test_backend_and_formulation_options_list_the_registered_names():
    for cmd in ("solve", "simulate", "compare"):  # --backend, --controller, --backends
        r = CliRunner().invoke(main, [cmd, "--help"])
        assert r.exit_code == 0, r.output
        line = " ".join(r.output.split())
        for name in registered_backends():
            assert name in line, (cmd, name)
    for cmd in ("solve", "simulate", "compare", "reproduce"):
        r = CliRunner().invoke(main, [cmd, "--help"])
        for name in available_formulations():
            assert name in " ".join(r.output.split()), (cmd, name)


def test_a_backend_registered_as_a_plugin_is_a_choice():
    class Renamed(LQGBackend):
        name = "renamed_lqg"

    before = dict(base._REGISTRY)
    base.register_backend(Renamed)
    try:
        r = CliRunner().invoke(main, ["solve", "--help"])
        assert "renamed_lqg" in r.output
        r = CliRunner().invoke(main, ["solve", "-b", "Renamed_LQG", "-g", "g7", "--json",
                                      "--deterministic"])
        assert r.exit_code == 0, r.output
        assert json.loads(r.stdout)["backend"] == "renamed_lqg"
    finally:
        base._REGISTRY.clear()
        base._REGISTRY.update(before)


def test_choices_are_case_insensitive_and_an_unknown_name_lists_the_known_ones():
    r = CliRunner().invoke(main, ["solve", "-b", "LQG", "-F", "RONSSE2010", "-g", "g7",
                                  "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["backend"] == "lqg" and out["problem"].startswith("ronsse2010")
    r = CliRunner().invoke(main, ["solve", "-b", "lqgg"])
    assert r.exit_code == ExitCode.INVALID_INPUT
    assert "no backend named 'lqgg'" in r.output
    assert all(n in r.output for n in registered_backends())
    r = CliRunner().invoke(main, ["compare", "-b", "lqg,nope"])
    assert r.exit_code == ExitCode.INVALID_INPUT and "'nope'" in r.output
    r = CliRunner().invoke(main, ["compare", "-b", ","])
    assert r.exit_code == ExitCode.INVALID_INPUT and "names no backend" in r.output
    r = CliRunner().invoke(main, ["simulate", "--controller", "nope", "-n", "3"])
    assert r.exit_code == ExitCode.INVALID_INPUT
    assert "invalid controller='nope'" in r.output and "lqg" in r.output


@pytest.mark.parametrize("name", sorted(main.commands))
def test_verbosity_switches_after_every_subcommand(name):
    for flag in ("-v", "-vv", "--verbose", "-q", "--quiet"):
        r = CliRunner().invoke(main, [name, flag, "--help"])
        assert r.exit_code == 0, (name, flag, r.output)
    r = CliRunner().invoke(main, ["-q", name, "-v", "--help"])
    assert r.exit_code == 0  # --help is eager: nothing else is processed


def test_verbosity_after_the_subcommand_sets_the_level():
    log = logging.getLogger("ocbounce")
    r = CliRunner().invoke(main, ["backends", "-v"])
    assert r.exit_code == 0 and log.level == logging.INFO
    r = CliRunner().invoke(main, ["-v", "backends", "-v"])
    assert r.exit_code == 0 and log.level == logging.DEBUG
    r = CliRunner().invoke(main, ["backends", "-q"])
    assert r.exit_code == 0 and log.level == logging.ERROR
    r = CliRunner().invoke(main, ["solve", "-b", "lqg", "-g", "g7", "-v"])
    assert r.exit_code == 0 and "INFO: solving ronsse2010 g7 with lqg" in r.output
    seen = []

    @main.command("_probe_quiet")
    def _probe() -> None:
        seen.append(is_quiet())

    try:
        assert CliRunner().invoke(main, ["_probe_quiet", "-q"]).exit_code == 0
        assert CliRunner().invoke(main, ["_probe_quiet"]).exit_code == 0
    finally:
        main.commands.pop("_probe_quiet")
    assert seen == [True, False]
    for args in (["-q", "backends", "-v"], ["backends", "-v", "-q"]):
        r = CliRunner().invoke(main, args)
        assert r.exit_code == ExitCode.USAGE and "exclude each other" in r.output


def _commands(group: click.Group):
    for name, cmd in group.commands.items():
        yield name, cmd
        if isinstance(cmd, click.Group):
            yield from _commands(cmd)


def test_every_command_line_option_has_its_own_help():
    for name, cmd in [("ocbounce", main), *_commands(main)]:
        helps = {}
        for p in cmd.params:
            if isinstance(p, click.Option) and "--version" not in p.opts:
                assert p.help and p.help.strip(), (name, p.opts)
                helps.setdefault(p.help, []).append(p.opts[0])
        shared = {h: o for h, o in helps.items() if len(o) > 1}
        assert not shared, (name, shared)


def test_every_backend_option_has_its_own_help():
    for name in registered_backends():
        rows = option_table(get_backend(name))
        docs = [d for *_, d in rows]
        for opt, _, _, doc in rows:
            assert doc, (name, opt)
            assert docs.count(doc) == 1, (name, opt, doc)


# --------------------------------------------------------------------------------------------
# The public names: their real signatures and docstrings
# --------------------------------------------------------------------------------------------


def _plain_exception(obj) -> bool:
    """An exception class with the built-in constructor (no Python signature to show)."""
    return (inspect.isclass(obj) and issubclass(obj, BaseException)
            and not inspect.isfunction(obj.__init__))


def test_every_public_callable_shows_its_real_signature_and_docstring():
    lazy = ocbounce._LAZY
    checked = 0
    for name in ocbounce.__all__:
        obj = getattr(ocbounce, name)
        if name in lazy:
            module, attr = lazy[name]
            real = importlib.import_module(module)
            assert obj is (real if attr is None else getattr(real, attr)), name
        if not callable(obj):
            continue
        assert inspect.getdoc(obj), name
        assert not hasattr(obj, "__wrapped__"), name
        if _plain_exception(obj):
            continue  # BaseException's constructor: (*args) by design
        sig = inspect.signature(obj)
        assert str(sig) not in ("(*args, **kwargs)", "(*args: Any, **kwargs: Any)"), name
        checked += 1
    assert checked >= 15
    assert "seed" in str(inspect.signature(ocbounce.simulate))
    assert "impacts: 'int' = 846" in pydoc.render_doc(ocbounce.simulate, renderer=pydoc.plaintext)


# --------------------------------------------------------------------------------------------
# Seeds: the default trial can be replayed; bools, floats, strings are not seeds
# --------------------------------------------------------------------------------------------


def _same_bits(a: Trial, b: Trial) -> bool:
    return all(x.columns.equals(y.columns)
               and all(x[c].to_numpy().tobytes() == y[c].to_numpy().tobytes() for c in x)
               for x, y in ((a.impacts, b.impacts), (a.series, b.series)))


def test_a_trial_without_a_seed_records_its_entropy_and_replays_bit_for_bit(tmp_path):
    first = ocbounce.simulate(impacts=12, progress=False)
    assert first.seed is None and isinstance(first.entropy, int) and first.entropy > 2 ** 32
    again = ocbounce.simulate(impacts=12, seed=first.entropy, progress=False)
    assert _same_bits(first, again) and again.entropy == first.entropy
    other = ocbounce.simulate(impacts=12, progress=False)
    assert other.entropy != first.entropy and not _same_bits(first, other)
    # saved: trial.json and the manifest's spec hold it, and loading gives it back
    d = first.save(tmp_path / "t")
    assert json.loads((d / "trial.json").read_text())["entropy"] == first.entropy
    assert read_manifest(d)["spec"]["entropy"] == first.entropy
    assert Trial.load(d).entropy == first.entropy


def test_the_entropy_of_each_kind_of_seed():
    assert ocbounce.simulate(impacts=3, seed=7, progress=False).entropy == 7
    assert ocbounce.simulate(impacts=3, seed=np.int64(7), progress=False).seed == 7
    ss = np.random.SeedSequence(11, spawn_key=(2,))
    tr = ocbounce.simulate(impacts=3, seed=ss, progress=False)
    assert tr.entropy == 11 and tr.seed["spawn_key"] == [2]
    gen = ocbounce.simulate(impacts=3, seed=np.random.default_rng(5), progress=False)
    assert gen.entropy is None


@pytest.mark.parametrize("seed", [True, False, np.bool_(True), 1.0, 2.5, "1", -1,
                                  np.int64(-3), [1, 2], b"1"])
def test_what_is_not_a_seed_is_refused_by_name(seed):
    with pytest.raises(ProblemError) as e:
        ocbounce.simulate(impacts=3, seed=seed, progress=False)
    assert e.value.parameter == "seed"


def test_a_seeded_trial_is_unchanged_by_the_check():
    a = ocbounce.simulate(impacts=8, seed=2010, progress=False)
    b = ocbounce.simulate(impacts=8, seed=np.random.SeedSequence(2010), progress=False)
    c = ocbounce.simulate(impacts=8, seed=np.random.default_rng(2010), progress=False)
    assert _same_bits(a, b) and _same_bits(a, c)


# --------------------------------------------------------------------------------------------
# Errors name options that exist
# --------------------------------------------------------------------------------------------


def _named_options(hint: str) -> list[str]:
    m = re.search(r"use the options? ([\w, ]+?) instead", hint)
    return [n.strip() for n in m.group(1).split(",")] if m else []


@pytest.mark.parametrize("options,field,owned", [
    (CvxpyOptions, "solver_options", list(_OWNED_SETTINGS)),
    (OSQPOptions, "settings", ["eps_abs", "eps_rel", "max_iter", "polishing", "time_limit",
                               "verbose"]),
    (CollocationOptions, "ipopt_options", ["tol", "max_iter", "max_wall_time"]),
])
def test_a_refused_setting_names_an_option_that_exists(options, field, owned):
    fields = {f.name for f in dataclasses.fields(options)}
    for key in owned:
        with pytest.raises(ProblemError) as e:
            options(**{field: {key: 1}})
        assert e.value.parameter == field
        named = _named_options(e.value.hint or "")
        assert named or "fixed by the backend" in (e.value.hint or ""), (key, e.value.hint)
        assert set(named) <= fields, (key, named)


def test_the_cvxpy_verbose_refusal_names_no_option():
    with pytest.raises(ProblemError) as e:
        CvxpyOptions(solver_options={"verbose": True})
    assert "use the options verbose" not in str(e.value)
    assert "verbose is fixed by the backend" in str(e.value)


def test_no_warning_when_the_table_is_read_as_a_property(comparison):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        comparison.table  # noqa: B018
