"""Invalid and extreme inputs for the whole public API, and the rule every call must obey.

Used by ``tests/test_fuzz.py`` (the property test) and ``benchmarks/fuzz_report.py`` (the
table of counts). A *case* is one call: a target (``build``, ``ball.apex``, ``solve lqg``,
the CLI, ...), the keyword arguments with one or two values replaced by a drawn value, and
the names of the replaced parameters. Every call must end in exactly one of

* ``clear_error``: an :class:`~ocbounce.errors.OcbounceError` whose message names a replaced
  parameter (or a ``TypeError`` naming an unknown keyword; at the command line, exit code 3
  (2 for click's own usage errors) with one line naming it);
* ``failed_status``: a result whose status is not a success and that says why;
* ``finite_success``: a successful result all of whose numbers are finite;

and never in one of the faults ``wrong_name`` (a library error naming none of the replaced
parameters), ``indirect_blame`` (a library error whose ``parameter`` is one the call did not
set, though its message mentions a replaced one), ``leak`` (any other exception type, or a
traceback at the command line), ``nan_success`` (a success holding NaN/inf), ``no_message``
(a failure that does not say why) or ``hang`` (longer than the per-call deadline, measured
in wall time; a SIGALRM interrupts the call at the deadline where the running code lets
Python handle signals, and the calls of every family but the pure computations run in a
forked child that is killed 10 s after its deadline).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import pickle
import re
import select
import signal
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

import ocbounce
from formulations import ronsse2010 as R
from ocbounce.errors import OcbounceError
from ocbounce.statement import ball
from ocbounce.statement import problem as P

GOOD = ("clear_error", "failed_status", "finite_success")
FAULTS = ("wrong_name", "indirect_blame", "leak", "nan_success", "no_message", "hang")

# ------------------------------------------------------------------------------------------
# Values
# ------------------------------------------------------------------------------------------

NAN, INF = float("nan"), float("inf")

#: The values of the brief: non-finite, zero, negative, huge, tiny, and not numbers at all.
SPECIAL: tuple[Any, ...] = (
    NAN, INF, -INF, 0, 0.0, -0.0, -1, -1.0, 1e300, -1e300, 1e-300, 5e-324, 2**70,
    True, False, np.bool_(True), np.bool_(False), np.float64(NAN), np.float32(INF),
    "0.5", "abc", "", "nan", None, [0.5], [0.5, 0.5], (), {}, {"a": 1},
    np.array([1.0, 2.0]), np.array(0.5), 1j, object(),
)

#: Valid but extreme sizes, for parameters whose valid range is wide.
EXTREME: tuple[float, ...] = (1e-12, 1e-6, 1e-3, 0.05, 0.5, 2.0, 50.0, 1e3, 1e6, 1e12)


def values() -> st.SearchStrategy[Any]:
    """A value for any argument: mostly the special ones, sometimes a random float/int."""
    return st.one_of(
        st.sampled_from(SPECIAL),
        st.sampled_from(EXTREME),
        st.floats(allow_nan=True, allow_infinity=True, width=64),
        st.integers(min_value=-(10**6), max_value=10**6),
    )


# ------------------------------------------------------------------------------------------
# Outcomes
# ------------------------------------------------------------------------------------------


class Hang(BaseException):
    """Raised by the SIGALRM handler at the deadline (a BaseException: no ``except
    Exception`` in library code swallows it)."""


@contextlib.contextmanager
def deadline(seconds: float) -> Iterator[None]:
    """Interrupt the block with :class:`Hang` after ``seconds`` of wall time."""

    def handler(signum: int, frame: Any) -> None:
        raise Hang(f"over {seconds:g} s")

    old = signal.signal(signal.SIGALRM, handler)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


@dataclass
class Case:
    """One call: ``target`` is a label, ``names`` the replaced parameters, ``call`` runs it
    and returns the result, ``judge`` classifies a returned result."""

    target: str
    names: tuple[str, ...]
    call: Callable[[], Any]
    judge: Callable[[Any], tuple[str, str]]
    label: str
    unknown_keyword: bool = False
    passed: tuple[str, ...] = ()
    """Every argument the call sets (default: ``names``); an error blaming one of them is
    not an indirect blame."""


@dataclass
class Outcome:
    target: str
    kind: str
    label: str
    detail: str
    seconds: float


@dataclass
class Collector:
    """Counts of outcomes per target, and the faulty cases (with their messages)."""

    outcomes: list[Outcome] = field(default_factory=list)

    def add(self, o: Outcome) -> None:
        self.outcomes.append(o)

    @property
    def faults(self) -> list[Outcome]:
        return [o for o in self.outcomes if o.kind in FAULTS]

    def counts(self) -> Counter:
        return Counter(o.kind for o in self.outcomes)

    def table(self) -> str:
        """The counts per target (rows) and outcome (columns), with a total row."""
        kinds = GOOD + FAULTS
        targets = sorted({o.target for o in self.outcomes})
        per = {t: Counter(o.kind for o in self.outcomes if o.target == t) for t in targets}
        head = ["target", "tried", *kinds]
        rows = [[t, str(sum(per[t].values())), *(str(per[t][k]) for k in kinds)]
                for t in targets]
        total = self.counts()
        rows.append(["TOTAL", str(len(self.outcomes)), *(str(total[k]) for k in kinds)])
        widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
        fmt = "  ".join(f"{{:{'<' if i == 0 else '>'}{w}}}" for i, w in enumerate(widths))
        lines = [fmt.format(*head), *(fmt.format(*r) for r in rows)]
        return "\n".join(lines)

    def summary(self) -> str:
        c = self.counts()
        return (f"inputs tried {len(self.outcomes)}, clear errors {c['clear_error']}, "
                f"failed statuses {c['failed_status']}, finite successes "
                f"{c['finite_success']}, wrong names {c['wrong_name']}, indirect blames "
                f"{c['indirect_blame']}, leaks {c['leak']}, "
                f"NaN-as-success {c['nan_success']}, no message {c['no_message']}, "
                f"hangs {c['hang']}")

    def origins(self) -> str:
        """The faults grouped by kind, exception type and the library line they come from."""
        groups: Counter = Counter()
        for o in self.faults:
            exc = o.detail.split(":", 1)[0] if o.kind == "leak" else o.kind
            where = re.findall(r"\[([^\]]+:\d+)\]", o.detail)
            groups[(o.kind, exc, where[-1] if where else "-", o.target)] += 1
        lines = [f"  {n:4d}  {k:10s} {e:22s} {w:38s} {t}"
                 for (k, e, w, t), n in sorted(groups.items(), key=lambda kv: -kv[1])]
        return "\n".join(["faults by origin (count, kind, exception, from, target):", *lines])

    def report(self, limit: int = 60) -> str:
        out = [self.table(), "", self.summary(), self.origins()]
        seen: set[tuple[str, str]] = set()
        for o in self.faults:
            key = (o.target, o.detail[:80])
            if key in seen:
                continue
            seen.add(key)
            detail = " ".join(o.detail.split())[:300]
            out.append(f"  [{o.kind}] {o.target}: {o.label} -> {detail}")
            if len(seen) >= limit:
                out.append("  ...")
                break
        return "\n".join(out)


#: an error's ``parameter`` that stands for several arguments: it names each of them
GROUPS = {"ball state": ("ball", "ball_position", "ball_velocity")}


def _names_in(names: tuple[str, ...], text: str, exc: BaseException | None = None) -> bool:
    param = getattr(exc, "parameter", None)
    group = GROUPS.get(str(param), ()) + GROUPS.get(text, ())
    return any(n in text or n in group or (param is not None and n in str(param))
               for n in names)


def run_case(case: Case, seconds: float) -> Outcome:
    """Run one case under the deadline and classify it."""
    t0 = time.perf_counter()
    try:
        with deadline(seconds):
            result = case.call()
    except Hang as e:
        return Outcome(case.target, "hang", case.label, str(e), time.perf_counter() - t0)
    except OcbounceError as e:
        kind = "clear_error" if _names_in(case.names, str(e), e) else "wrong_name"
        param = getattr(e, "parameter", None)
        passed = case.passed or case.names
        if kind == "clear_error" and param is not None and not _names_in(passed, str(param)):
            kind = "indirect_blame"  # blames a parameter the call did not set
        return Outcome(case.target, kind, case.label, f"{type(e).__name__}: {e}",
                       time.perf_counter() - t0)
    except TypeError as e:
        ok = case.unknown_keyword and _names_in(case.names, str(e))
        return Outcome(case.target, "clear_error" if ok else "leak", case.label,
                       f"TypeError: {e} [{_origin(e)}]", time.perf_counter() - t0)
    except Exception as e:  # noqa: BLE001 - every other exception is the fault counted here
        if isinstance(e.__cause__ or e.__context__, Hang):  # the deadline, met in C code
            return Outcome(case.target, "hang", case.label, f"{type(e).__name__} at the "
                           "deadline", time.perf_counter() - t0)
        where = _origin(e)
        return Outcome(case.target, "leak", case.label, f"{type(e).__name__}: {e} [{where}]",
                       time.perf_counter() - t0)
    elapsed = time.perf_counter() - t0
    if elapsed > seconds:
        return Outcome(case.target, "hang", case.label, f"returned after {elapsed:.1f} s",
                       elapsed)
    try:
        kind, detail = case.judge(result)
    except Exception as e:  # noqa: BLE001 - a result that cannot be inspected is a fault
        kind, detail = "leak", f"inspecting the result: {type(e).__name__}: {e}"
    return Outcome(case.target, kind, case.label, detail, elapsed)


def run_case_isolated(case: Case, seconds: float, grace: float = 10.0) -> Outcome:
    """:func:`run_case` in a forked child process, killed if it has not answered
    ``grace`` seconds after its deadline: a call stuck in compiled code that never lets
    Python handle the SIGALRM is still bounded (and counted as a hang), and whatever state
    an interrupted call leaves behind dies with the child."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: run, send the outcome, leave without any clean-up
        os.close(r)
        try:
            data = pickle.dumps(run_case(case, seconds))
        except BaseException as e:  # noqa: BLE001 - anything at all is reported
            data = pickle.dumps(Outcome(case.target, "leak", case.label,
                                        f"child: {type(e).__name__}: {e}", 0.0))
        with os.fdopen(w, "wb") as f:
            f.write(data)
        os._exit(0)
    os.close(w)
    t0 = time.perf_counter()
    chunks: list[bytes] = []
    with os.fdopen(r, "rb", buffering=0) as f:
        while True:
            left = seconds + grace - (time.perf_counter() - t0)
            ready, _, _ = select.select([f], [], [], max(left, 0.0))
            if not ready:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                return Outcome(case.target, "hang", case.label,
                               f"killed: no answer {seconds + grace:g} s after the start",
                               time.perf_counter() - t0)
            chunk = f.read(1 << 16)
            if not chunk:
                break
            chunks.append(chunk)
    _, status = os.waitpid(pid, 0)
    if not chunks:
        return Outcome(case.target, "leak", case.label,
                       f"the call killed its process (wait status {status})",
                       time.perf_counter() - t0)
    return pickle.loads(b"".join(chunks))


def _origin(e: BaseException) -> str:
    tb = e.__traceback__
    last = None
    while tb is not None:
        if "/ocbounce/" in tb.tb_frame.f_code.co_filename or \
                "/formulations/" in tb.tb_frame.f_code.co_filename:
            last = tb
        tb = tb.tb_next
    if last is None:
        return "?"
    f = last.tb_frame.f_code.co_filename
    f = f[f.rfind("/ocbounce/") + 1:] if "/ocbounce/" in f else f[f.rfind("/formulations/") + 1:]
    return f"{f}:{last.tb_lineno}"


# ------------------------------------------------------------------------------------------
# Judging results
# ------------------------------------------------------------------------------------------


def numbers(obj: Any, depth: int = 0) -> Iterator[float]:
    """Every number held in ``obj`` (scalars, arrays, containers, dataclasses, frames)."""
    if depth > 6 or obj is None or isinstance(obj, (str, bytes, bool, np.bool_)):
        return
    if isinstance(obj, (int, float, np.integer, np.floating)):
        yield float(obj)
    elif isinstance(obj, np.ndarray):
        if obj.dtype.kind in "fiu":
            yield from (float(v) for v in obj.ravel())
    elif isinstance(obj, Mapping):
        for v in obj.values():
            yield from numbers(v, depth + 1)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            yield from numbers(v, depth + 1)
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        for f in dataclasses.fields(obj):
            yield from numbers(getattr(obj, f.name), depth + 1)
    elif hasattr(obj, "select_dtypes"):  # a pandas DataFrame
        yield from numbers(obj.select_dtypes("number").to_numpy(dtype=float), depth + 1)


def all_finite(obj: Any) -> bool:
    return all(math.isfinite(v) for v in numbers(obj))


def judge_value(result: Any) -> tuple[str, str]:
    """A plain computation (no status): a success whose numbers must be finite."""
    if all_finite(result):
        return "finite_success", ""
    return "nan_success", f"returned {result!r}"[:300]


def judge_problem(problem: Any) -> tuple[str, str]:
    if not isinstance(problem, P.CycleProblem):
        return "leak", f"returned a {type(problem).__name__}, not a CycleProblem"
    lo, hi = problem.admissible_impact_times()
    target = problem.target_at(np.array([lo, hi]))
    if all_finite(problem.parameters) and all_finite((lo, hi, target)):
        return "finite_success", ""
    return "nan_success", f"{problem!r} parameters {dict(problem.parameters)}"[:300]


def judge_solution(sol: Any) -> tuple[str, str]:
    if not isinstance(sol, ocbounce.CycleSolution):
        return "leak", f"returned a {type(sol).__name__}, not a CycleSolution"
    if not sol.success:
        return ("failed_status", sol.status.name) if sol.message else \
            ("no_message", sol.status.name)
    held = (sol.impact_time, sol.cost, dict(sol.cost_terms), sol.time, sol.states, sol.inputs)
    if all_finite(held):
        return "finite_success", ""
    return "nan_success", (f"{sol.status.name} T={sol.impact_time} cost={sol.cost} "
                           f"finite states={bool(np.all(np.isfinite(sol.states)))}")


def judge_trial(tr: Any) -> tuple[str, str]:
    if tr.status != "completed":
        return ("failed_status", tr.status) if tr.message else ("no_message", tr.status)
    impacts = tr.impacts.copy()
    if len(impacts) and "period" in impacts:  # the first impact has no period: NaN by design
        impacts = impacts.iloc[1:]
    if all_finite(impacts):
        return "finite_success", ""
    return "nan_success", f"completed with non-finite impacts: {tr.impacts.head(3)}"


def judge_comparison(comp: Any) -> tuple[str, str]:
    verdict = getattr(comp, "verdict", None) or ("agree" if comp.ok else "disagree")
    if verdict != "agree":
        said = bool(comp.failures or comp.refusals or len(comp.pairs)
                    or getattr(comp, "reason", ""))  # e.g. "only lqg succeeded"
        return ("failed_status", verdict) if said else ("no_message", verdict)
    sols = [s for s in comp.solutions.values() if s.success]
    if all(judge_solution(s)[0] == "finite_success" for s in sols):
        return "finite_success", ""
    return "nan_success", "agree with a non-finite solution"


def judge_runs(runs: Any) -> tuple[str, str]:
    """The runs of a sweep design: every parameter value and gravity must be finite."""
    return judge_value([dict(r) for r in runs][:50])


def spec_runs(make_spec: Callable[[], Any]) -> Any:
    """A sweep design's runs: the spec is validated when made and when its runs are laid
    out (before any simulation)."""
    from ocbounce.studies.sweep import runs_of

    return runs_of(make_spec())


# ------------------------------------------------------------------------------------------
# Targets: valid calls and the parameters one can replace
# ------------------------------------------------------------------------------------------

_PROBLEM: dict[str, P.CycleProblem] = {}


def base_problem(deterministic: bool = True) -> P.CycleProblem:
    key = "det" if deterministic else "noisy"
    if key not in _PROBLEM:
        _PROBLEM[key] = R.build("g7", **({"signal_noise": 0.0} if deterministic else {}))
    return _PROBLEM[key]


BUILD_ARGS: dict[str, Any] = {
    "gravity": 9.81, "ball": (0.2, 3.43), "racket": (0.2, 0.86, 0.0),
    "energy_cost": "per_step", "rest_cost": "integral", "signal_noise_scaling": "per_step",
    "internal_noise_scale": "std", "internal_noise_redraw": "step", "default_drop": 0.6,
    "impact_time_bounds": (0.4, 0.7),
    **{k: p.value for k, p in R.PARAMETERS.items()},
    "w_rest": 0.0376, "ball_position": 0.2, "ball_velocity": 3.43, "racket_position": 0.2,
    "racket_velocity": 0.86, "racket_force": 0.0,
}

#: ``function -> valid keyword arguments`` of ocbounce.statement.ball.
BALL_CALLS: dict[str, dict[str, Any]] = {
    "flight": dict(t=0.3, position=0.2, velocity=3.0, g=9.81),
    "apex": dict(position=0.2, velocity=3.0, g=9.81),
    "apex_time": dict(velocity=3.0, g=9.81),
    "impact": dict(velocity_before=-3.0, racket_velocity=0.8, restitution=0.6),
    "period_from_velocity": dict(velocity=3.0, g=9.81),
    "steady_period": dict(g=9.81, drop=0.6),
    "steady_drop": dict(g=9.81, period=0.7),
    "desired_racket_velocity": dict(position=0.2, velocity_before=-3.4, g=9.81,
                                    restitution=0.6, target_apex=0.8),
    "impact_target": dict(T=0.5, position=0.2, velocity=3.4, g=9.81, restitution=0.6,
                          target_apex=0.8),
    "vhe_gain_optimal": dict(g=9.81, restitution=0.6, drop=0.6),
    "time_at_height": dict(position=0.2, velocity=3.0, g=9.81, height=0.1,
                           branch="descending"),
    "impact_map": dict(phase=0.0, velocity=3.4, period=0.7, racket_velocity=0.86,
                       racket_acceleration=-5.0, g=9.81, restitution=0.6),
    "impact_map_jacobian": dict(racket_acceleration=-5.0, g=9.81, restitution=0.6),
    "passive_stability_bounds": dict(g=9.81, restitution=0.6),
    "period_one_fixed_point": dict(period=0.7, racket_acceleration=-5.0, g=9.81,
                                   restitution=0.6),
}


def _judge_time_at_height(kw: dict[str, Any]) -> Callable[[Any], tuple[str, str]]:
    def judge(t: Any) -> tuple[str, str]:
        if isinstance(t, float) and math.isnan(t):
            # documented: NaN when the flight never reaches the height on that branch
            v, g, b, h = kw["velocity"], kw["g"], kw["position"], kw["height"]
            disc = v * v + 2 * g * (b - h)
            root = (v - math.sqrt(disc)) / g if disc >= 0 else -1.0
            late = (v + math.sqrt(disc)) / g if disc >= 0 else -1.0
            never = disc < 0 or (kw["branch"] == "ascending" and root < 0) or late < 0
            return ("failed_status", "NaN: never reaches") if never else \
                ("nan_success", f"NaN though the flight reaches the height: {kw}")
        return judge_value(t)

    return judge


@st.composite
def replaced(draw: st.DrawFn, base: Mapping[str, Any], *, max_replaced: int = 2,
             allow_unknown: bool = True) -> tuple[dict[str, Any], tuple[str, ...], bool]:
    """``base`` with one or two values replaced (or an unknown keyword added)."""
    kw = dict(base)
    if allow_unknown and draw(st.integers(0, 19)) == 0:
        kw["no_such_option"] = draw(values())
        return kw, ("no_such_option",), True
    n = draw(st.integers(1, max_replaced))
    names = draw(st.lists(st.sampled_from(sorted(base)), min_size=n, max_size=n, unique=True))
    for name in names:
        kw[name] = draw(values())
    return kw, tuple(names), False


def _label(kw: Mapping[str, Any], names: tuple[str, ...]) -> str:
    return ", ".join(f"{n}={kw.get(n)!r}"[:80] for n in names)


@st.composite
def ball_case(draw: st.DrawFn) -> Case:
    fname = draw(st.sampled_from(sorted(BALL_CALLS)))
    kw, names, unknown = draw(replaced(BALL_CALLS[fname]))
    fn = getattr(ball, fname)
    judge = _judge_time_at_height(kw) if fname == "time_at_height" else judge_value
    if fname == "time_at_height" and not all(
            type(kw[k]) in (float, int) for k in ("position", "velocity", "g", "height")):
        judge = judge_value
    return Case(f"ball.{fname}", names, lambda: fn(**kw), judge, _label(kw, names), unknown,
                tuple(kw))


@st.composite
def build_case(draw: st.DrawFn) -> Case:
    # start from the defaults and set one to three arguments (valid ones too: a drawn value
    # replaces only the chosen names)
    chosen = draw(st.lists(st.sampled_from(sorted(BUILD_ARGS)), min_size=1, max_size=2,
                           unique=True))
    kw: dict[str, Any] = {}
    for n in chosen:
        kw[n] = draw(st.one_of(values(), st.just(BUILD_ARGS[n])))
    names = tuple(chosen)
    unknown = False
    if draw(st.integers(0, 19)) == 0:
        kw["n_vell"] = 0.1
        names, unknown = (*names, "n_vell"), True
    return Case("build", names, lambda: R.build(**kw), judge_problem, _label(kw, names),
                unknown)


@st.composite
def helper_case(draw: st.DrawFn) -> Case:
    sym = base_problem().symbols
    which = draw(st.sampled_from([
        "bound", "no_early_contact", "admissible_range", "CostTerm", "Constraint",
        "NoiseReadings", "steady_state", "gravity_value", "w_rest", "with_parameters",
        "with_weight", "with_impact_time_bounds", "ball_at", "target_at",
        "load_formulation", "trial_problem", "CycleProblem",
    ]))
    p = base_problem()
    if which == "bound":
        kw, names, u = draw(replaced(dict(sym=sym, variable="f", lower=-5.0, upper=5.0,
                                          name="fb")))
        return Case("bound", names, lambda: P.bound(**kw), judge_value_constraint,
                    _label(kw, names), u, tuple(kw))
    if which == "no_early_contact":
        kw, names, u = draw(replaced(dict(sym=sym, margin=0.01, start="impact_phase",
                                          end=0.03, name="nec")))
        return Case("no_early_contact", names, lambda: P.no_early_contact(**kw),
                    judge_value_constraint, _label(kw, names), u, tuple(kw))
    if which == "admissible_range":
        kw, names, u = draw(replaced(dict(ball_position=0.2, ball_velocity=3.43, gravity=9.81,
                                          target_apex=0.8, lowest_impact_height=0.0,
                                          min_time=0.03, bounds=(0.3, 0.7))))
        return Case("admissible_range", names, lambda: P.admissible_range(**kw),
                    judge_value, _label(kw, names), u, tuple(kw))
    if which == "CostTerm":
        kw, names, u = draw(replaced(dict(name="extra", kind="running", expr=sym.f ** 2,
                                          weight=0.1, description="d")))

        def call_term() -> Any:
            return p.with_cost_term(P.CostTerm(**kw))

        return Case("CostTerm", names, call_term, judge_problem, _label(kw, names), u, tuple(kw))
    if which == "Constraint":
        kw, names, u = draw(replaced(dict(name="c", expr=sym.f, lower=-50.0, upper=50.0,
                                          kind="path", start=0.0, end=0.0,
                                          description="d")))

        def call_constraint() -> Any:
            return p.with_constraint(P.Constraint(**kw))

        return Case("Constraint", names, call_constraint, judge_problem, _label(kw, names), u,
                    tuple(kw))
    if which == "NoiseReadings":
        kw, names, u = draw(replaced(dict(signal_noise_scaling="per_step",
                                          internal_noise_scale="std",
                                          internal_noise_redraw="step")))
        return Case("NoiseReadings", names, lambda: P.NoiseReadings(**kw),
                    lambda r: ("finite_success", ""), _label(kw, names), u, tuple(kw))
    if which == "steady_state":
        kw, names, u = draw(replaced(dict(gravity=9.81, drop=0.6, restitution=0.6,
                                          target_apex=0.8)))
        return Case("steady_state", names, lambda: R.steady_state(**kw), judge_value,
                    _label(kw, names), u, tuple(kw))
    if which == "gravity_value":
        v = draw(st.one_of(values(), st.sampled_from(["g1", "g7", "g9", "G7", " g7"])))
        return Case("gravity_value", ("gravity",), lambda: R.gravity_value(v), judge_value,
                    f"gravity={v!r}")
    if which == "w_rest":
        kw, names, u = draw(replaced(dict(gravity=9.81, coefficient=0.012)))
        return Case("w_rest", names, lambda: R.w_rest(**kw), judge_value, _label(kw, names),
                    u, tuple(kw))
    if which == "with_parameters":
        name = draw(st.sampled_from(sorted(p.parameters)))
        v = draw(values())
        return Case("with_parameters", (name,), lambda: p.with_parameters(**{name: v}),
                    judge_problem, f"{name}={v!r}")
    if which == "with_weight":
        term = draw(st.sampled_from([t.name for t in p.cost_terms] + ["nope"]))
        v = draw(values())
        names = ("weight", "nope", "cost term") if term == "nope" else ("weight", term)
        return Case("with_weight", names, lambda: p.with_weight(term, v), judge_problem,
                    f"{term} weight={v!r}")
    if which == "with_impact_time_bounds":
        lo, hi = draw(values()), draw(st.one_of(values(), st.just(0.7)))
        return Case("with_impact_time_bounds", ("impact_time_bounds",),
                    lambda: p.with_impact_time_bounds(lo, hi), judge_problem,
                    f"({lo!r}, {hi!r})")
    if which in ("ball_at", "target_at"):
        v = draw(values())
        name = "t" if which == "ball_at" else "T"
        return Case(which, (name,), lambda: getattr(p, which)(v), judge_value, f"{name}={v!r}")
    if which == "load_formulation":
        from ocbounce.statement.formulation import load_formulation

        v = draw(st.one_of(values(), st.sampled_from(["nope", "..", "ronsse2010.x", "os"])))
        return Case("load_formulation", ("formulation",), lambda: load_formulation(v),
                    lambda r: ("finite_success", ""), f"formulation={v!r}")
    if which == "trial_problem":
        from ocbounce.statement.formulation import trial_problem

        kw, names, u = draw(replaced(dict(gravity=9.81, target_apex=0.8, n_vel=0.08)))
        return Case("trial_problem", names, lambda: trial_problem("ronsse2010", kw),
                    judge_problem, _label(kw, names), u, tuple(kw))
    # CycleProblem itself, a field replaced
    fields = dict(symbols=p.symbols, parameters=dict(p.parameters), cost_terms=p.cost_terms,
                  constraints=(), noise=p.noise, impact_time_bounds=None, units={},
                  options={}, name="x", plant=P.racket_dynamics)
    kw, names, u = draw(replaced(fields, max_replaced=1))
    return Case("CycleProblem", names, lambda: P.CycleProblem(**kw), judge_problem,
                _label(kw, names), u, tuple(kw))


def judge_value_constraint(c: Any) -> tuple[str, str]:
    if not isinstance(c, P.Constraint):
        return "leak", f"returned a {type(c).__name__}"
    nums = [c.lower, c.upper, c.end] + ([] if isinstance(c.start, str) else [c.start])
    if any(math.isnan(v) for v in nums) or not (math.isfinite(c.end)):
        return "nan_success", repr(c)[:200]
    return "finite_success", ""


def _backend_options(name: str) -> dict[str, Any]:
    be = ocbounce.get_backend(name)
    out = {}
    for f in dataclasses.fields(be.Options):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            out[f.name] = f.default_factory()  # type: ignore[misc]
    return out


@st.composite
def solve_case(draw: st.DrawFn,
               backends: tuple[str, ...] = ("lqg", "osqp", "collocation", "cvxpy")
               ) -> Case:
    backend = draw(st.sampled_from(backends))
    opts = _backend_options(backend)
    deterministic = backend != "lqg" or draw(st.booleans())
    problem = base_problem(deterministic)
    mode = draw(st.integers(0, 9))
    if mode == 0:  # a valid but extreme problem, solved with default options
        name = draw(st.sampled_from(["w_energy", "w_position", "w_velocity", "w_rest",
                                     "inertia", "damping", "time_constant", "n_vel"]))
        v = draw(st.sampled_from([0.0, 1e-9, 1e-3, 1e3, 1e9]))
        return Case(f"solve {backend}", (name,),
                    lambda: ocbounce.solve(problem.with_parameters(**{name: v}), backend),
                    judge_solution, f"problem {name}={v!r}")
    if mode == 1 and backend in ("osqp", "collocation"):  # nested settings dicts
        key = "settings" if backend == "osqp" else "ipopt_options"
        sub = draw(st.sampled_from(["max_iter", "tol", "no_such_key", "eps_abs", "verbose"]))
        v = draw(values())
        return Case(f"solve {backend}", (key, sub),
                    lambda: ocbounce.solve(problem, backend, **{key: {sub: v}}),
                    judge_solution, f"{key}={{{sub!r}: {v!r}}}")
    name = draw(st.sampled_from(sorted(opts) + ["no_such_option"]))
    v = draw(st.one_of(values(), st.sampled_from(["exact", "grid", "radau", "legendre"])))
    return Case(f"solve {backend}", (name,), lambda: ocbounce.solve(problem, backend,
                                                                    **{name: v}),
                judge_solution, f"{name}={v!r}", name == "no_such_option")


SIMULATE_ARGS: dict[str, Any] = dict(
    gravity="g7", impacts=4, seed=0, controller="lqg", feedback="full", replan="horizon_end",
    replan_window=0.05, drop_height=0.8, open_loop_target=None, perturbations=None,
    record_series=False, progress=False, controller_options=None, n_vel=0.08,
    racket_pushes=None, push_delay=0.1, sensory_delay=0.0, sensory_noise=None,
)


@st.composite
def simulate_case(draw: st.DrawFn) -> Case:
    kw, names, u = draw(replaced(SIMULATE_ARGS, max_replaced=1))
    if "impacts" in names and isinstance(kw["impacts"], (int, float)) and \
            not isinstance(kw["impacts"], bool) and kw["impacts"] > 50:
        kw["impacts"] = 50  # a long valid trial is not a hang
    if "controller_options" in names and draw(st.booleans()):
        sub = draw(st.sampled_from(["dt", "signal_noise", "refine", "no_such_option"]))
        kw["controller_options"] = {sub: draw(values())}
        names = ("controller_options", sub)
    return Case("simulate", names, lambda: ocbounce.simulate("ronsse2010", **kw), judge_trial,
                _label(kw, names), u)


@st.composite
def compare_case(draw: st.DrawFn) -> Case:
    problem = base_problem()
    which = draw(st.sampled_from(["backends", "tolerance", "options", "deterministic"]))
    if which == "backends":
        v = draw(st.one_of(values(), st.sampled_from(
            [[], ["lqg"], ["lqg", "lqg"], ["lqg", "nope"], "lqg", ["lqg", 3]])))
    elif which == "options":
        v = draw(st.one_of(values(), st.just({"osqp": {"eps_abs": draw(values())}})))
    else:
        v = draw(values())
    return Case("compare", (which, "backend", "osqp", "eps_abs") if which != "deterministic"
                else (which,),
                lambda: ocbounce.compare(problem, **{which: v}) if which != "backends"
                else ocbounce.compare(problem, v), judge_comparison, f"{which}={v!r}")


SPEC_ARGS: dict[str, Any] = dict(
    parameters={"n_vel": [0.04, 0.08]}, design="grid", samples=3, gravities=("g1", "g7"),
    replicates=1, impacts=20, drop_first=6, seed=0, formulation="ronsse2010",
    build_options={}, feedback="full",
)


@st.composite
def spec_case(draw: st.DrawFn) -> Case:
    from ocbounce.studies.sweep import SweepSpec, load_spec

    kw, names, u = draw(replaced(SPEC_ARGS, max_replaced=1))
    if "parameters" in names and draw(st.booleans()):
        pname = draw(st.sampled_from(["n_vel", "n_vell", "gravity", "restitution"]))
        kw["parameters"] = {pname: draw(st.one_of(values(), st.lists(values(), max_size=3)))}
        names = ("parameters", pname)
    if draw(st.booleans()):
        toml = _toml(kw)
        if toml is not None:
            def call_toml() -> Any:
                with tempfile.TemporaryDirectory() as d:
                    f = Path(d) / "spec.toml"
                    f.write_text(toml)
                    return spec_runs(lambda: load_spec(f))

            return Case("load_spec", names, call_toml, judge_runs, _label(kw, names), u)
    return Case("SweepSpec", names, lambda: spec_runs(lambda: SweepSpec(**kw)), judge_runs,
                _label(kw, names), u)


def _toml(kw: Mapping[str, Any]) -> str | None:
    """The spec as TOML text, or None if a value has no TOML form."""
    def lit(v: Any) -> str | None:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)) and not isinstance(v, np.generic):
            if isinstance(v, float) and math.isnan(v):
                return "nan"
            if isinstance(v, float) and math.isinf(v):
                return "inf" if v > 0 else "-inf"
            return repr(v) if not isinstance(v, int) or abs(v) < 2**63 else None
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple)):
            items = [lit(x) for x in v]
            return None if None in items else "[" + ", ".join(items) + "]"  # type: ignore
        return None

    top, tables = [], []
    for k, v in kw.items():
        if isinstance(v, Mapping):
            body = []
            for kk, vv in v.items():
                lv = lit(vv)
                if lv is None:
                    return None
                body.append(f"{kk} = {lv}")
            tables.append(f"[{k}]\n" + "\n".join(body))
        else:
            lv = lit(v)
            if lv is None:
                return None
            top.append(f"{k} = {lv}")
    return "\n".join(top) + "\n" + "\n".join(tables) + "\n"


# ------------------------------------------------------------------------------------------
# The command line
# ------------------------------------------------------------------------------------------

CLI_TEXT = ("nan", "inf", "-inf", "0", "-1", "1e300", "1e-300", "abc", "", "True", "true",
            "false", "none", "0.5", "1,2", ",", "g9", "0x10", "1_0", "=", "--")


def _cli_judge(names: tuple[str, ...], usage_ok: bool) -> Callable[[Any], tuple[str, str]]:
    from ocbounce.exitcodes import ExitCode

    def judge(res: Any) -> tuple[str, str]:
        out = res.output
        if res.exception is not None and not isinstance(res.exception, SystemExit):
            e = res.exception
            return "leak", f"traceback {type(e).__name__}: {e} [{_origin(e)}]"
        code = res.exit_code
        lines = [ln for ln in out.strip().splitlines() if ln.strip()]
        if code == ExitCode.OK:
            if re.search(r"\b(nan|inf)\b", out, re.IGNORECASE) and "cost" in out:
                return "nan_success", out[-300:]
            return "finite_success", ""
        if code in (ExitCode.NOT_SUCCESSFUL, ExitCode.DISAGREEMENT, ExitCode.INCONCLUSIVE):
            return ("failed_status", f"exit {code}") if out.strip() else ("no_message", "")
        if code == ExitCode.USAGE:
            if usage_ok and "Error" in out:
                return "clear_error", ""
            return "wrong_name", f"exit 2 (usage) for a value: {out[-200:]}"
        if code in (ExitCode.INVALID_INPUT, ExitCode.OUTPUT):
            one = len(lines) == 1 and lines[0].startswith("Error:")
            named = any(n in out for n in names)
            if one and named:
                return "clear_error", ""
            return "wrong_name", f"exit {code}: {out[-300:]}"
        return "leak", f"exit code {code}: {out[-300:]}"

    return judge


@st.composite
def cli_case(draw: st.DrawFn) -> Case:
    from click.testing import CliRunner

    from ocbounce.cli import main

    command = draw(st.sampled_from(["solve", "solve", "simulate", "compare", "sweep"]))
    text = draw(st.one_of(st.sampled_from(CLI_TEXT), st.text(max_size=6).filter(
        lambda s: "\x00" not in s)))
    usage_ok = False
    if command == "solve":
        backend = draw(st.sampled_from(["lqg", "osqp", "collocation", "cvxpy"]))
        args = ["solve", "-b", backend, "--json"]
        where = draw(st.sampled_from(["-g", "-p", "-o", "-b"]))
        if where == "-g":
            args += ["-g", text]
            names: tuple[str, ...] = ("gravity",)
        elif where == "-b":
            args[2] = text
            names = ("backend", text)
        else:
            key = draw(st.sampled_from(
                sorted(BUILD_ARGS) if where == "-p" else sorted(_backend_options(backend))))
            args += [where, f"{key}={text}"]
            names = (key,)
        if backend != "lqg":
            args += ["-o", "ignore_noise=true"]
    elif command == "simulate":
        where = draw(st.sampled_from(["-g", "-n", "--seed", "--controller", "-p"]))
        args = ["simulate", "-n", "4", "--json"]
        if where == "-p":
            key = draw(st.sampled_from(sorted(BUILD_ARGS)))
            args += ["-p", f"{key}={text}"]
            names = (key,)
        else:
            if where == "-n" and text.strip().isdigit() and int(text) > 50:
                text = "50"
            args += [where, text]
            names = {"-g": ("gravity",), "-n": ("impacts", "-n"), "--seed": ("seed",),
                     "--controller": ("controller", text)}[where]
            usage_ok = where in ("-n", "--seed")  # click's int options
    elif command == "compare":
        where = draw(st.sampled_from(["-g", "-b", "-p"]))
        args = ["compare"]
        if where == "-p":
            key = draw(st.sampled_from(sorted(BUILD_ARGS)))
            args += ["-p", f"{key}={text}"]
            names = (key,)
        else:
            args += [where, text]
            names = ("gravity",) if where == "-g" else ("backend", text)
    else:
        field_ = draw(st.sampled_from(sorted(SPEC_ARGS)))
        body = {**SPEC_ARGS, "impacts": 12, "gravities": ["g7"],
                "parameters": {"n_vel": [0.08]}}
        raw = text if re.fullmatch(r"-?[0-9.e+-]+|nan|inf|-inf|true|false", text) \
            else json.dumps(text)
        names = (field_, "sweep config")

        def run_sweep() -> Any:
            with tempfile.TemporaryDirectory() as d:
                cfg = Path(d) / "spec.toml"
                toml = _toml({k: v for k, v in body.items() if k != field_}) or ""
                cfg.write_text(f"{field_} = {raw}\n" + toml)
                return CliRunner().invoke(main, ["sweep", str(cfg), "--out",
                                                 str(Path(d) / "out"), "-j", "1"])

        return Case("cli sweep", names, run_sweep, _cli_judge(names, False),
                    f"{field_} = {raw}")
    if "-p" in args and names == ("gravity",):  # click refuses it: use -g (exit 2)
        usage_ok = True
    return Case(f"cli {command}", names, lambda: CliRunner().invoke(main, args),
                _cli_judge(names, usage_ok), " ".join(args))


# ------------------------------------------------------------------------------------------
# Running
# ------------------------------------------------------------------------------------------

#: target family -> (strategy, relative weight, per-call deadline in s)
FAMILIES: dict[str, tuple[Callable[[], st.SearchStrategy[Case]], int, float]] = {
    "ball": (ball_case, 3, 5.0),
    "build": (build_case, 3, 5.0),
    "helpers": (helper_case, 3, 5.0),
    "specs": (spec_case, 1, 10.0),
    "solve": (solve_case, 4, 30.0),
    "simulate": (simulate_case, 1, 30.0),
    "compare": (compare_case, 1, 60.0),
    "cli": (cli_case, 2, 60.0),
}

import fuzz_files  # noqa: E402 - the loader, estimation and fit families (they use the above)

FAMILIES.update(fuzz_files.MORE_FAMILIES)

FAST_FAMILIES = ("ball", "build", "helpers")
"""Pure computations, run in the test process; the other families run each call in a
forked child (:func:`run_case_isolated`)."""


def warm_up() -> None:
    """Compile what the first call would otherwise compile under the deadline."""
    p = base_problem()
    for b in ("lqg", "osqp", "collocation", "cvxpy"):
        ocbounce.solve(p, b)
    ocbounce.simulate("ronsse2010", gravity="g7", impacts=3, seed=0, progress=False)
    fuzz_files.warm_up()


def run_fuzz(n_examples: int, families: tuple[str, ...] = tuple(FAMILIES),
             collector: Collector | None = None, scale: float = 1.0) -> Collector:
    """Draw ``n_examples`` cases from ``families`` (derandomized: the same cases each run),
    run each under its deadline (times ``scale``) and collect the outcomes."""
    collector = collector if collector is not None else Collector()
    weighted = [(FAMILIES[f][0], (FAMILIES[f][2], f not in FAST_FAMILIES)) for f in families
                for _ in range(FAMILIES[f][1])]
    strategy = st.sampled_from(range(len(weighted))).flatmap(
        lambda i: st.tuples(weighted[i][0](), st.just(weighted[i][1])))

    @settings(max_examples=n_examples, deadline=None, derandomize=True, database=None,
              phases=[Phase.generate], suppress_health_check=list(HealthCheck))
    @given(strategy)
    def one(case_and_deadline: tuple[Case, tuple[float, bool]]) -> None:
        case, (seconds, isolated) = case_and_deadline
        run = run_case_isolated if isolated else run_case
        collector.add(run(case, seconds * scale))

    one()
    return collector
