"""Check that the backends agree, and compare their trajectories, costs and timings.

:func:`compare` runs every requested backend that is available and accepts the problem
(recording why the others refuse), aligns the trajectories on one time grid, and judges every
pair of successful backends against tolerances that reflect each discretization. Its
:attr:`Comparison.verdict` is one of

* ``"agree"``: at least two distinct backends succeeded, every pair of them agrees, and no
  backend that ran failed;
* ``"disagree"``: a pair of successful backends disagrees;
* ``"inconclusive"``: fewer than two distinct backends succeeded (none or one requested, or
  all but one refused or failed), so nothing was compared; or every pair agrees but a backend
  that ran failed (it was not compared).

:attr:`Comparison.reason` says why, in words. The tolerances
(:func:`~ocbounce.studies.tolerances.default_tolerance`) are derived from each backend's
declared :class:`~ocbounce.backends.base.Capabilities` (whether it solves its grid problem
exactly) and from what each solution states about its discretization
(:func:`~ocbounce.studies.tolerances.discretization`: the ZOH step ``dt``, whether its impact
time can only be a grid time, whether it was refined below the grid, its Q(T) landscape),
never from the backend's name:

* two grid-exact backends on the same ZOH grid (same ``dt``) solve the same LQ problem:

  - at the same horizon their costs, states and inputs must agree to solver precision
    (1e-6 relative); the backend whose T* is not a grid horizon is re-solved at the other's T*
    through the option its capabilities name (the strong check);
  - their T* may differ by up to one grid step;
  - each cost must be consistent with what the other claims
    (:func:`~ocbounce.studies.tolerances.cost_claims`): a grid-only backend's cost is the least cost
    over the grid horizons, G; a refined backend's cost is the least over every impact time, C <= G
    (its partial step makes Q(T) continuous), and the minimum of its landscape is G. So a grid-only
    backend's cost lies between the refined backend's cost and the refined backend's best cost on
    the grid, each to 1e-6 relative. (A plain relative tolerance cannot do this: at a refined T*
    half-way between two grid horizons the costs differ by about ``Q''(T) dt^2 / 8``, up to 5.1e-4
    of the cost on 120 random cycles, while both are right.)

* any other pair, e.g. a grid backend against collocation (which solves the continuous
  problem): the ZOH input
  costs O(dt^2) in the cost and shifts T* by O(dt^2) (measured at dt = 2 ms: |dT*| ~1.2 us,
  |dJ|/J ~2e-5, states off by <= 1.4e-4 of their peak; inputs at step midpoints by up to
  2 % of their peak, in the last steps before the impact, where the continuous optimum varies
  fastest, shrinking as O(dt)), so: |dT*| <= 1e-4 s (plus one grid step for a grid-only T*),
  |dJ|/J <= 5e-3, and states within 1e-3 (position), 5e-3 (velocity), 2e-3 (force), inputs
  within 5e-2, of their peak magnitude. On 120 random valid cycles
  (``python benchmarks/random_cycles.py --n 120``) the largest deviations of ``lqg`` from
  ``collocation`` were |dT*| 4.7 us, |dJ|/J 4.3e-5, states 4.3e-4 and inputs 6.0e-3 of
  their peaks: each at least 6 times within its tolerance.

By default the comparison is made on the deterministic problem (``signal_noise = 0``: not
every backend models the noise) with each backend's declared
:attr:`~ocbounce.backends.base.Capabilities.compare_options` (for the grid backends the running
cost integrated exactly on the grid, ``cost_discretization="exact"``), so that every backend
states the same continuous objective.
"""

from __future__ import annotations

import enum
import html
import itertools
import json
import logging
import math
import re
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ocbounce._tables import markdown_table
from ocbounce.backends import get_backend, registered_backends
from ocbounce.backends.base import Backend, make_options
from ocbounce.errors import OcbounceError, ProblemError
from ocbounce.outputs import OutputFolder, Stage, atomic_path, write_text
from ocbounce.results.solution import CycleSolution
from ocbounce.statement.problem import CycleProblem
from ocbounce.studies.comparison_plot import plot_comparison
from ocbounce.studies.tolerances import (
    SOLVER_PRECISION,
    CostClaims,
    Discretization,
    Tolerance,
    claims_gap,
    cost_claims,
    default_tolerance,
    discretization,
    state_tolerances,
)

NDArray = np.ndarray

log = logging.getLogger(__name__)

__all__ = ["Verdict", "Tolerance", "Discretization", "CostClaims", "Comparison", "compare",
           "default_tolerance", "discretization", "cost_claims", "SOLVER_PRECISION"]


class Verdict(str, enum.Enum):
    """The outcome of a comparison; the values are the plain strings."""

    AGREE = "agree"
    """At least two distinct backends succeeded and every pair agrees; none failed."""
    DISAGREE = "disagree"
    """A pair of successful backends disagrees."""
    INCONCLUSIVE = "inconclusive"
    """Fewer than two distinct backends succeeded: nothing was compared."""

    def __str__(self) -> str:
        return self.value


@dataclass
class Comparison:
    """The outcome of :func:`compare`.

    Attributes
    ----------
    problem
        The problem compared (deterministic if so requested).
    solutions
        ``backend -> CycleSolution`` for every backend that ran and returned a solution.
    refusals
        ``backend -> reason`` for backends that are unavailable or refuse the problem.
    pairs
        A DataFrame, one row per pair of successful backends: ``pair``, ``dT_s`` (s),
        ``dcost_rel``, the deviations ``d{r,r_dot,f,u}_rel`` relative to their peaks, the
        horizon they were compared at (``compared_at``),
        ``cost_check`` (``"equal"`` or ``"bounds"``) and ``cost_gap_rel`` (the quantity held
        to the cost tolerance), ``same_horizon_rel`` for two grid backends, and ``ok``,
        ``failed`` (the checks that failed) and ``tolerance``.
    failures
        ``backend -> message`` for backends that ran but did not succeed.
    """

    problem: CycleProblem
    solutions: dict[str, CycleSolution]
    refusals: dict[str, str]
    pairs: pd.DataFrame
    failures: dict[str, str] = field(default_factory=dict)

    def __repr__(self) -> str:
        parts = [f"{n} {s.status.name}" for n, s in self.solutions.items()]
        parts += [f"{n} refused" for n in self.refusals]
        return (f"Comparison({self.problem.name!r}: {self.verdict.value}, "
                f"{len(self.pairs)} pair(s); {', '.join(parts) or 'no backend'})")

    @property
    def succeeded(self) -> list[str]:
        """The backends whose solve succeeded (each name once)."""
        return [n for n, s in self.solutions.items() if s.success]

    @property
    def verdict(self) -> Verdict:
        """:attr:`Verdict.AGREE` only when two or more distinct backends succeeded, every pair
        agrees and no backend that ran failed; :attr:`Verdict.DISAGREE` when a pair disagrees;
        else :attr:`Verdict.INCONCLUSIVE` (fewer than two succeeded, or one that ran failed:
        it was not compared)."""
        if len(self.succeeded) < 2:
            return Verdict.INCONCLUSIVE
        if len(self.pairs) == 0 or not bool(self.pairs["ok"].all()):
            return Verdict.DISAGREE
        return Verdict.INCONCLUSIVE if self.failures else Verdict.AGREE

    @property
    def ok(self) -> bool:
        """True only when :attr:`verdict` is ``"agree"``."""
        return self.verdict is Verdict.AGREE

    @property
    def reason(self) -> str:
        """Why the verdict is what it is, in one sentence."""
        ok = self.succeeded
        notes = [f"{k} refused: {v}" for k, v in self.refusals.items()]
        notes += [f"{k} failed: {v}" for k, v in self.failures.items()]
        v = self.verdict
        if v is Verdict.INCONCLUSIVE and len(ok) >= 2:
            n = len(self.pairs)
            agree = "the pair agrees" if n == 1 else f"all {n} pairs agree"
            head = (f"{_names(ok)} succeeded and {agree}, but {_names(list(self.failures))} "
                    "failed and could not be compared")
            return "; ".join([head, *notes])
        if v is Verdict.INCONCLUSIVE:
            head = ("no backend was run" if not (ok or notes) else
                    "no backend succeeded" if not ok else
                    f"only {ok[0]} succeeded, nothing to compare it with")
            return "; ".join([head, *notes])
        if v is Verdict.DISAGREE:
            bad = self.pairs[~self.pairs["ok"].astype(bool)] if len(self.pairs) else self.pairs
            parts = [f"{r['pair']} disagree on {r['failed']}" for _, r in bad.iterrows()]
            parts += [f"{k} failed where {_names(ok)} succeeded: {m}"
                      for k, m in self.failures.items()]
            parts += [f"{k} refused: {m}" for k, m in self.refusals.items()]
            return "; ".join(parts)
        n = len(self.pairs)
        agree = "the pair agrees" if n == 1 else f"all {n} pairs agree"
        head = f"{_names(ok)} succeeded and {agree}"
        return "; ".join([head, *notes])

    @property
    def table(self) -> pd.DataFrame:
        """Per backend, one row each, snake_case columns: ``backend``, ``status`` (the
        :class:`~ocbounce.results.status.Status` word), ``discretization``, ``dt_s`` (s),
        ``impact_time_s`` (s), ``cost`` and ``cost_<term>`` for each term (Eq 7,
        dimensionless), ``setup_s`` and ``solve_s`` (s).

        A property, like :attr:`pairs`; ``comparison.table()`` (the former method) still
        returns the same frame, with a ``DeprecationWarning``."""
        rows = []
        for name, s in self.solutions.items():
            d = discretization(s)
            row = {"backend": name, "status": s.status.value,
                   "discretization": d.kind(), "dt_s": d.dt if d.dt is not None else np.nan,
                   "impact_time_s": s.impact_time, "cost": s.cost,
                   "setup_s": s.setup_time, "solve_s": s.solve_time}
            row.update({_term_column(k): v for k, v in s.cost_terms.items()})
            rows.append(row)
        return _CallableFrame(rows)

    def to_dict(self) -> dict[str, Any]:
        """The verdict, its reason, the agreement table and the per-backend results,
        JSON-serializable."""
        def clean(v):
            if isinstance(v, (np.floating, float)):
                return float(v) if np.isfinite(v) else None
            if isinstance(v, (np.bool_, bool)):
                return bool(v)
            if isinstance(v, np.integer):
                return int(v)
            return v

        return {"problem": self.problem.name, "verdict": self.verdict.value,
                "reason": self.reason, "ok": self.ok,
                "pairs": [{k: clean(v) for k, v in r.items()}
                          for r in self.pairs.to_dict(orient="records")],
                "backends": [{k: clean(v) for k, v in r.items()}
                             for r in self.table.to_dict(orient="records")],
                "refusals": dict(self.refusals), "failures": dict(self.failures)}

    def to_markdown(self, figure: str | None = None) -> str:
        """A Markdown report: the verdict and why, per-backend results, the agreement table,
        refusals and failures.

        Parameters
        ----------
        figure
            The file name (relative to the report) of the figure of :meth:`plot`, shown
            after the verdict; :func:`write_report` passes the one it writes.
        """
        lines = [f"# Backend comparison: {self.problem.name}", "",
                 f"Verdict: **{self.verdict.value}**: {self.reason}", ""]
        if figure is not None:
            lines += [f"![{self.problem.name}: trajectories, Q(T) and cost by term of each "
                      f"backend]({figure})", "",
                      f"Figure: [{figure}]({figure}): {_FIGURE_CAPTION}", ""]
        lines += [f"Units: {_UNITS_NOTE}", ""]
        if len(self.solutions):
            lines += ["## Results by backend", "", markdown_table(self.table), ""]
        if len(self.pairs):
            lines += ["## Agreement by pair", "", markdown_table(self.pairs), ""]
        if self.refusals:
            lines += ["## Not run", ""] + [f"- `{k}`: {v}" for k, v in self.refusals.items()]
            lines.append("")
        if self.failures:
            lines += ["## Failed", ""] + [f"- `{k}`: {v}" for k, v in self.failures.items()]
        return "\n".join(lines) + "\n"

    def to_html(self, figure: str | None = None) -> str:
        """The same report as standalone HTML (``figure``: as in :meth:`to_markdown`)."""
        parts = [f"<h1>Backend comparison: {html.escape(self.problem.name)}</h1>",
                 f"<p>Verdict: <b>{html.escape(self.verdict.value)}</b>: "
                 f"{html.escape(self.reason)}</p>"]
        if figure is not None:
            f = html.escape(figure, quote=True)
            parts.append(f"<figure><a href='{f}'><img src='{f}' style='max-width:100%' "
                         f"alt='{html.escape(self.problem.name)}: trajectories, Q(T) and "
                         f"cost by term of each backend'></a><figcaption>{html.escape(figure)}"
                         f": {html.escape(_FIGURE_CAPTION)}</figcaption></figure>")
        parts.append(f"<p>Units: {html.escape(_UNITS_NOTE)}</p>")
        if len(self.solutions):
            parts += ["<h2>Results by backend</h2>", self.table.to_html(index=False)]
        if len(self.pairs):
            parts += ["<h2>Agreement by pair</h2>", self.pairs.to_html(index=False)]
        if self.refusals:
            parts.append("<h2>Not run</h2><ul>" + "".join(
                f"<li><code>{html.escape(k)}</code>: {html.escape(v)}</li>"
                for k, v in self.refusals.items()) + "</ul>")
        if self.failures:
            parts.append("<h2>Failed</h2><ul>" + "".join(
                f"<li><code>{html.escape(k)}</code>: {html.escape(v)}</li>"
                for k, v in self.failures.items()) + "</ul>")
        return ("<!doctype html><html><head><meta charset='utf-8'><title>ocbounce comparison"
                "</title></head><body>" + "".join(parts) + "</body></html>\n")

    def plot(self, path: str | Path | None = None, *, fig: Any = None, axes: Any = None,
             reference: str | None = None):
        """Every state and input overlaid (r (m), r_dot (m/s), f (N), u (N) for the racket),
        the Q(T) landscape with each backend's T* (markers of their own, offset upwards), the
        cost by term of Eq 7 (dimensionless), and the differences against ``reference``
        (default: the first backend that succeeded): the trajectories over time, and T*, the
        cost and each term, on log scales.

        Grid-only backends are drawn as markers at their grid points (their curves would
        hide under an identical line otherwise), the others as lines of distinct styles.
        Draws into ``axes`` or lays out in ``fig`` when given; returns the matplotlib figure
        (made here: not registered with pyplot, so it neither changes the session's backend
        nor stays open in a script; in Jupyter, with ``%matplotlib inline``, a figure that is
        the value of a cell is shown); saves it when ``path`` is given. See
        :func:`ocbounce.studies.comparison_plot.plot_comparison`.
        """
        return plot_comparison(self, path, fig=fig, axes=axes, reference=reference)


_FIGURE_CAPTION = ("r (m), r_dot (m/s), f (N) and u (N) against the time since the last "
                   "impact (s); Q(T), the cost of Eq 7 (dimensionless), against the impact "
                   "time T (s), with each backend's T*; the cost by term (dimensionless); "
                   "the differences from the first backend (relative, log scale).")
_UNITS_NOTE = ("times in seconds (columns ending in _s), costs of Eq 7 dimensionless (the "
               "weights carry the inverse units of their terms), r in m, r_dot in m/s, f and "
               "u in N; columns ending in _rel are relative.")


def _term_column(term: str) -> str:
    """The :attr:`Comparison.table` column of a cost term: ``cost_<term>``, snake_case."""
    return "cost_" + re.sub(r"\W+", "_", str(term)).strip("_").lower()


class _CallableFrame(pd.DataFrame):
    """A DataFrame that can also be called, returning itself: :attr:`Comparison.table` was
    once a method, so ``comparison.table()`` keeps working (with a ``DeprecationWarning``).
    Frames derived from it are plain DataFrames."""

    @property
    def _constructor(self) -> type[pd.DataFrame]:
        return pd.DataFrame

    def __call__(self) -> pd.DataFrame:
        warnings.warn("Comparison.table is a property (like Comparison.pairs): write "
                      "comparison.table, without the call", DeprecationWarning, stacklevel=2)
        return self


def _names(names: list[str]) -> str:
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]


def _fixed_horizon(be: Backend, problem: CycleProblem, T: float,
                   options: Any) -> tuple[CycleSolution | None, str]:
    """Re-solve with the impact time fixed to ``T`` (through the option the backend's
    capabilities name): the solution, or ``None`` and why not."""
    try:
        sol = be.solve(problem, be.options_at_impact_time(problem, options, T))
    except OcbounceError as e:
        return None, f"{be.name} at T = {T:.6g} s: {e}"
    if not sol.success:
        return None, f"{be.name} at T = {T:.6g} s: {sol.status.name.lower()}: {sol.message}"
    return sol, ""


def _rel(a: float, b: float) -> float:
    """``b / a - 1`` (infinite when ``a`` is 0 and ``b`` is not; NaN stays NaN)."""
    a, b = float(a), float(b)
    if a == 0.0:
        return 0.0 if b == 0.0 else math.inf
    return b / a - 1.0


def _deviation(sa: CycleSolution, sb: CycleSolution, dt: float) -> tuple[NDArray, float]:
    """Max state deviations (per state, relative to the peak) and input deviation (relative,
    at step midpoints, where a ZOH input equals the step mean + O(dt^2)); the two solutions
    are aligned on their normalized time t/T*."""
    Ta, Tb = sa.impact_time, sb.impact_time
    n = max(50, int(round(min(Ta, Tb) / dt)) + 1)
    s = np.linspace(0.0, 1.0, n)
    Xa, _ = sa.sample(s * Ta)
    Xb, _ = sb.sample(s * Tb)
    sm = (np.arange(n - 1) + 0.5) / (n - 1)
    _, Ua = sa.sample(sm * Ta)
    _, Ub = sb.sample(sm * Tb)
    scale = np.maximum(np.abs(np.hstack([Xa, Xb])).max(axis=1), 1e-12)
    dx = np.abs(Xa - Xb).max(axis=1) / scale
    du = float(np.abs(Ua - Ub).max() / max(np.abs(np.r_[Ua, Ub]).max(), 1e-12))
    return dx, du


_DEVIATION_STEP = 0.002
"""Spacing (s) of the samples at which two continuous-time solutions are compared."""


@dataclass(frozen=True)
class _Run:
    """A backend ready to run: the instance and its validated options."""

    backend: Backend
    options: Any


def _pair(problem: CycleProblem, a: str, sa: CycleSolution, b: str, sb: CycleSolution,
          tol: Tolerance, runs: Mapping[str, _Run]) -> dict[str, Any]:
    da, db = discretization(sa), discretization(sb)
    same_grid = da.same_grid(db)
    dt = da.dt or db.dt or _DEVIATION_STEP
    dT = sb.impact_time - sa.impact_time
    row: dict[str, Any] = {"pair": f"{a} vs {b}", "dT_s": dT, "dcost_rel": _rel(sa.cost, sb.cost)}
    # Trajectories are compared at a common horizon: when the T* differ (a grid-only T*
    # against a refined one), the other backend is re-solved at the grid-only T*, so the
    # deviation measures the solvers, not the different targets of different impact times.
    ra, rb, horizon, resolved = sa, sb, "own T*", True
    if abs(dT) > 1e-6 or (tol.same_horizon is not None and abs(dT) > 1e-12):
        anchor = b if db.grid_only and not da.grid_only else a
        other = b if anchor == a else a
        T = (sb if anchor == b else sa).impact_time
        re, why = _fixed_horizon(runs[other].backend, problem, T, runs[other].options)
        if re is not None:
            ra, rb = (re, sb) if other == a else (sa, re)
            horizon = f"T = {T:.6g} s"
        else:
            horizon, resolved = f"own T* (no re-solve: {why})", False
    dx, du = _deviation(ra, rb, dt)
    row.update({f"d{n}_rel": float(v)
                for n, v in zip(problem.symbols.state_names, dx, strict=True)})
    row["du_rel"] = du
    row["compared_at"] = horizon
    scale = max(abs(sa.cost), abs(sb.cost), 1e-300)
    gap = (claims_gap(cost_claims(sa, da), cost_claims(sb, db), scale) if same_grid
           else None)
    row["cost_check"] = "bounds" if gap is not None else "equal"
    row["cost_gap_rel"] = gap if gap is not None else abs(row["dcost_rel"])
    ok = {"T": abs(dT) <= tol.impact_time, "cost": row["cost_gap_rel"] <= tol.cost}
    if tol.same_horizon is not None:
        # two grid backends at the same horizon: the same LQ problem, to solver precision
        same = max(abs(_rel(ra.cost, rb.cost)), float(dx.max()), du)
        row["same_horizon_rel"] = same
        ok["same_horizon"] = resolved and same <= tol.same_horizon
    else:
        ok["states"] = bool(np.all(dx <= state_tolerances(problem, tol.states)))
        ok["inputs"] = du <= tol.inputs
    row["ok"] = bool(all(ok.values()))
    row["failed"] = ",".join(k for k, v in ok.items() if not v)
    row["tolerance"] = tol.describe(gap is not None)
    return row


def _resolve_backends(backends: Any) -> list[Backend]:
    """Backend instances for ``backends``, each name once; raises before anything runs."""
    if backends is None:
        return [get_backend(n) for n in registered_backends()]
    single = isinstance(backends, (str, bytes, Backend)) or (
        isinstance(backends, type) and issubclass(backends, Backend))
    if single or not isinstance(backends, Iterable) or isinstance(backends, Mapping):
        hint = f"e.g. backends=[{backends!r}]" if single else None
        raise ProblemError("backends", backends, "must be a list of backend names, Backend "
                           "instances or Backend classes", hint)
    try:
        items = list(backends)
    except TypeError:  # e.g. a 0-d array
        raise ProblemError("backends", backends, "must be a list of backend names, Backend "
                           "instances or Backend classes") from None
    if not items:
        raise ProblemError("backends", items, "names no backend; give at least two to compare",
                           "or None for every registered backend")
    for b in items:
        if not (isinstance(b, (str, Backend)) or (isinstance(b, type)
                                                  and issubclass(b, Backend))):
            raise ProblemError("backends", b, "each entry must be a backend name, a Backend "
                               f"instance or a Backend class, not {type(b).__name__}")
    insts = [get_backend(b) for b in items]  # BackendNotFound names an unknown one
    names = [be.name for be in insts]
    dups = sorted({n for n in names if names.count(n) > 1})
    if dups:
        raise ProblemError("backends", names, f"names {', '.join(map(repr, dups))} more than "
                           "once", "a comparison needs distinct backends; list each once")
    return insts


def _check_tolerance(tolerance: Any, names: list[str]) -> None:
    if tolerance is None or isinstance(tolerance, Tolerance):
        return
    if not isinstance(tolerance, Mapping):
        raise ProblemError("tolerance", tolerance, "must be a Tolerance, a mapping "
                           "{(backend, backend): Tolerance} or None")
    for k, v in tolerance.items():
        if not (isinstance(k, tuple) and len(k) == 2 and all(isinstance(x, str) for x in k)):
            raise ProblemError("tolerance", k, "keys must be (backend, backend) name pairs")
        unknown = [x for x in k if x not in names]
        if unknown:
            raise ProblemError("tolerance", k, f"names {', '.join(map(repr, unknown))}, not "
                               f"among the backends compared ({', '.join(names) or 'none'})")
        if not isinstance(v, Tolerance):
            raise ProblemError(f"tolerance[{k!r}]", v, "must be a Tolerance")


def _pair_tolerance(tolerance: Any, a: str, sa: CycleSolution, b: str,
                    sb: CycleSolution, runs: Mapping[str, _Run]) -> Tolerance:
    if isinstance(tolerance, Tolerance):
        return tolerance
    if isinstance(tolerance, Mapping):
        for key in ((a, b), (b, a)):
            if key in tolerance:
                return tolerance[key]
    return default_tolerance(sa, sb, (runs[a].backend.capabilities,
                                      runs[b].backend.capabilities))


def _options(options: Any, insts: list[Backend]) -> dict[str, Any]:
    """Validated options per requested backend: its declared
    :attr:`~ocbounce.backends.base.Capabilities.compare_options` with the user's options
    merged in, as instances of each backend's options dataclass."""
    names = [be.name for be in insts]
    if options is None:
        options = {}
    if not isinstance(options, Mapping):
        raise ProblemError("options", options, "must be a mapping backend -> options or None")
    for k, v in options.items():
        if not isinstance(k, str) or (k not in names and k not in registered_backends()):
            raise ProblemError("options", k, "keys must name a backend (compared: "
                               f"{', '.join(names) or 'none'})")
        if not (v is None or isinstance(v, Mapping)):
            raise ProblemError(f"options[{k!r}]", v, "must be a mapping of option names to "
                               "values, or None")
    out = {}
    for be in insts:
        merged = {**be.capabilities.compare_options, **(options.get(be.name) or {})}
        try:
            out[be.name] = make_options(be.Options, merged)
        except ProblemError as e:
            raise ProblemError(f"options[{be.name!r}][{e.parameter!r}]", e.value,
                               e.requirement, e.hint) from None
        except (TypeError, ValueError) as e:
            raise ProblemError(f"options[{be.name!r}]", dict(options.get(be.name) or {}),
                               str(e)) from None
    return out


def _runs(insts: list[Backend], prob: CycleProblem, opts: Mapping[str, Any]
          ) -> tuple[dict[str, _Run], dict[str, str]]:
    """The backends that accept ``prob`` (with their options) and why the others refuse."""
    refusals: dict[str, str] = {}
    runs: dict[str, _Run] = {}
    for be in insts:
        if not be.is_available():
            refusals[be.name] = f"not available: needs {', '.join(be.missing())}"
            continue
        try:
            reason = be.refusal(prob, opts[be.name])
        except OcbounceError as e:
            reason = str(e)
        if reason:
            refusals[be.name] = reason
            continue
        runs[be.name] = _Run(be, opts[be.name])
    return runs, refusals


def _solve_all(runs: Mapping[str, _Run], prob: CycleProblem
               ) -> tuple[dict[str, CycleSolution], dict[str, str]]:
    """The solutions of the runs and, for those that did not succeed, why."""
    sols: dict[str, CycleSolution] = {}
    failures: dict[str, str] = {}
    for name, run in runs.items():
        try:
            s = run.backend.solve(prob, run.options)
        except OcbounceError as e:
            failures[name] = f"{type(e).__name__}: {e}"
            continue
        sols[name] = s
        if not s.success:
            failures[name] = f"{s.status.name.lower()}: {s.message}"
    return sols, failures


def compare(problem: CycleProblem, backends: Iterable[str | Backend] | None = None, *,
            tolerance: Mapping[tuple[str, str], Tolerance] | Tolerance | None = None,
            options: Mapping[str, Mapping[str, Any]] | None = None,
            deterministic: bool = True) -> Comparison:
    """Solve ``problem`` with several backends and check that they agree.

    Parameters
    ----------
    problem
        The cycle.
    backends
        A list of names, instances or classes, each backend once (default: every registered
        backend; unavailable ones are listed in ``refusals``).
    tolerance
        One :class:`~ocbounce.studies.tolerances.Tolerance` for every pair, or
        ``{(a, b): Tolerance}``; default :func:`~ocbounce.studies.tolerances.default_tolerance`.
    options
        ``backend -> options``, merged over each backend's declared ``compare_options``
        (exactly integrated cost on the grid).
    deterministic
        Compare the deterministic problem (``signal_noise = 0``, default).

    Returns
    -------
    Comparison
        Its :attr:`~Comparison.verdict` is ``"agree"`` only when two or more distinct
        backends succeeded and agree.

    Raises
    ------
    BackendNotFound
        An unknown backend name (before anything is solved).
    ProblemError
        ``problem``, ``backends`` (not a list, an entry of the wrong type, a backend listed
        twice), ``tolerance``, ``options`` (an unknown backend or option, an invalid value)
        or ``deterministic`` is invalid; raised before anything is solved.
    """
    if not isinstance(problem, CycleProblem):
        raise ProblemError("problem", problem, "must be a CycleProblem")
    if not isinstance(deterministic, (bool, np.bool_)):
        raise ProblemError("deterministic", deterministic, "must be True or False")
    insts = _resolve_backends(backends)
    names = [be.name for be in insts]
    _check_tolerance(tolerance, names)
    opts = _options(options, insts)
    prob = problem.with_parameters(signal_noise=0.0) if deterministic else problem
    log.info("comparing %s on %s", ", ".join(names), prob.name)
    runs, refusals = _runs(insts, prob, opts)
    for name, why in refusals.items():
        log.info("%s refuses %s: %s", name, prob.name, why)
    sols, failures = _solve_all(runs, prob)
    rows = []
    ok_names = [n for n in sols if sols[n].success]
    for a, b in itertools.combinations(ok_names, 2):
        tol = _pair_tolerance(tolerance, a, sols[a], b, sols[b], runs)
        rows.append(_pair(prob, a, sols[a], b, sols[b], tol, runs))
    comp = Comparison(problem=prob, solutions=sols, refusals=refusals,
                      pairs=pd.DataFrame(rows), failures=failures)
    log.info("compare verdict: %s (%s)", comp.verdict.value, comp.reason)
    return comp


def write_report(comp: Comparison, out: Any, stem: str = "report", *,
                 overwrite: bool = False) -> list[Path]:
    """Write ``{stem}.md``, ``{stem}.html``, ``{stem}.json`` and ``{stem}.png`` into ``out``.

    The Markdown and HTML reports show the figure ``{stem}.png`` (:meth:`Comparison.plot`)
    and link it.

    ``out`` is written whole (see :mod:`ocbounce.outputs`): the four files and a
    ``manifest.json`` go to a hidden sibling folder that replaces ``out`` when complete. A
    folder holding another run's files is refused (:class:`~ocbounce.errors.OutputError`)
    unless ``overwrite=True``, which replaces it whole; the same report again replaces it.
    ``out`` may also be an :class:`ocbounce.outputs.Stage`, to write several reports into
    one run's folder.

    Returns
    -------
    list of Path
        The four files, at their final place.
    """
    if not isinstance(out, Stage):
        spec = {"problem": comp.problem.name, "backends": [*comp.solutions, *comp.refusals],
                "stem": stem}
        with OutputFolder(out, "compare", spec, overwrite=overwrite).write() as stage:
            write_report(comp, stage, stem)
        return [Path(out) / f"{stem}.{ext}" for ext in ("md", "html", "json", "png")]
    d = out.path
    log.info("writing the comparison report %s.{md,html,json,png}", stem)
    write_text(d / f"{stem}.md", comp.to_markdown(figure=f"{stem}.png"))
    write_text(d / f"{stem}.html", comp.to_html(figure=f"{stem}.png"))
    write_text(d / f"{stem}.json", json.dumps(comp.to_dict(), indent=2))
    with atomic_path(d / f"{stem}.png") as tmp:
        comp.plot(tmp)
    return [out.final / f"{stem}.{ext}" for ext in ("md", "html", "json", "png")]
