"""Check that the backends agree, and compare their trajectories, costs and timings.

:func:`compare` runs every available backend that accepts the problem (recording why the
others refuse), aligns the trajectories on one time grid, and judges every pair against
tolerances that reflect each discretization:

* two grid backends (``lqg``, ``osqp``) solve the same LQ problem on the same ZOH grid: at the
  same horizon their costs, states and inputs must agree to solver precision (1e-6 relative);
  their optimal T* may differ by up to one grid step (``lqg`` refines below the grid);
* a grid backend against ``collocation`` (which solves the continuous problem): the ZOH input
  costs O(dt^2) in the cost and shifts T* by O(dt^2) (measured at dt = 2 ms: |dT*| ~1.2 us,
  |dJ|/J ~2e-5, states off by <= 1.4e-4 of their peak; inputs at step midpoints by up to
  2 % of their peak, in the last steps before the impact, where the continuous optimum varies
  fastest, shrinking as O(dt)), so: |dT*| <= 1e-4 s (plus one grid step for a grid-only T*),
  |dJ|/J <= 5e-3, and states within 1e-3 (position), 5e-3 (velocity), 2e-3 (force), inputs
  within 5e-2, of their peak magnitude.

By default the comparison is made on the deterministic problem (``signal_noise = 0``: the
collocation and QP backends are deterministic) with the running cost integrated exactly on the
grid (``cost_discretization="exact"``), so that every backend states the same continuous
objective.
"""

from __future__ import annotations

import html
import itertools
import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ._tables import markdown_table
from .backends import available_backends, get_backend, registered_backends
from .backends.base import Backend
from .errors import OcbounceError
from .problem import STATE_NAMES, CycleProblem
from .solution import CycleSolution

NDArray = np.ndarray

__all__ = ["Tolerance", "Comparison", "compare", "DEFAULT_OPTIONS"]

DEFAULT_OPTIONS: Mapping[str, Mapping[str, Any]] = {
    "lqg": {"cost_discretization": "exact"},
    "osqp": {"cost_discretization": "exact"},
    "collocation": {},
}


@dataclass(frozen=True)
class Tolerance:
    """Agreement tolerances of one pair of backends.

    Attributes
    ----------
    impact_time
        Absolute |dT*| (s).
    cost
        Relative |dJ|/J.
    states
        Per state (r, r_dot, f), relative to the state's peak magnitude.
    inputs
        Relative to the input's peak magnitude.
    same_horizon
        For two grid backends: relative tolerance of cost, states and inputs when both solve
        the same horizon.
    """

    impact_time: float
    cost: float
    states: tuple[float, float, float]
    inputs: float
    same_horizon: float | None = None


def default_tolerance(sa: CycleSolution, sb: CycleSolution) -> Tolerance:
    """The tolerance of a pair, from their discretizations (see the module docstring).

    A solution on a ZOH grid carries ``extras["dt"]``; one whose impact time can only be a
    grid time carries ``extras["grid_only"] = True``.
    """
    dt = float(sa.extras.get("dt", sb.extras.get("dt", 0.002)))
    grid_only = bool(sa.extras.get("grid_only") or sb.extras.get("grid_only"))
    if "dt" in sa.extras and "dt" in sb.extras:
        return Tolerance(impact_time=dt * (1 + 1e-9), cost=5e-4, states=(1e-3, 5e-3, 2e-3),
                         inputs=5e-2, same_horizon=1e-6)
    t = 1e-4 + (dt if grid_only else 0.0)
    return Tolerance(impact_time=t, cost=5e-3, states=(1e-3, 5e-3, 2e-3), inputs=5e-2)


@dataclass
class Comparison:
    """The outcome of :func:`compare`.

    Attributes
    ----------
    problem
        The problem compared (deterministic if so requested).
    solutions
        ``backend -> CycleSolution``.
    refusals
        ``backend -> reason`` for backends that are unavailable or refuse the problem.
    pairs
        One row per pair: differences and whether each is within tolerance.
    failures
        ``backend -> message`` for backends whose solve did not succeed.
    """

    problem: CycleProblem
    solutions: dict[str, CycleSolution]
    refusals: dict[str, str]
    pairs: pd.DataFrame
    failures: dict[str, str] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """True when every backend that ran succeeded and every pair agrees."""
        return not self.failures and bool(len(self.pairs) == 0 or self.pairs["ok"].all())

    def table(self) -> pd.DataFrame:
        """Per backend: status, T*, cost, cost by term, setup and solve times."""
        rows = []
        for name, s in self.solutions.items():
            row = {"backend": name, "status": s.status.name.lower(), "impact_time_s":
                   s.impact_time, "cost": s.cost, "setup_s": s.setup_time,
                   "solve_s": s.solve_time}
            row.update({f"cost[{k}]": v for k, v in s.cost_terms.items()})
            rows.append(row)
        return pd.DataFrame(rows)

    def to_dict(self) -> dict[str, Any]:
        """The agreement table and the per-backend results, JSON-serializable."""
        def clean(v):
            if isinstance(v, (np.floating, float)):
                return float(v) if np.isfinite(v) else None
            if isinstance(v, (np.bool_, bool)):
                return bool(v)
            return v

        return {"problem": self.problem.name, "ok": self.ok,
                "pairs": [{k: clean(v) for k, v in r.items()}
                          for r in self.pairs.to_dict(orient="records")],
                "backends": [{k: clean(v) for k, v in r.items()}
                             for r in self.table().to_dict(orient="records")],
                "refusals": self.refusals, "failures": self.failures}

    def to_markdown(self) -> str:
        """A Markdown report: per-backend results, the agreement table, refusals."""
        lines = [f"# Backend comparison: {self.problem.name}", "",
                 f"Agreement: **{'all pairs agree' if self.ok else 'DISAGREEMENT'}**", "",
                 "## Results by backend", "", markdown_table(self.table()), ""]
        if len(self.pairs):
            lines += ["## Agreement by pair", "", markdown_table(self.pairs), ""]
        if self.refusals:
            lines += ["## Not run", ""] + [f"- `{k}`: {v}" for k, v in self.refusals.items()]
            lines.append("")
        if self.failures:
            lines += ["## Failed", ""] + [f"- `{k}`: {v}" for k, v in self.failures.items()]
        return "\n".join(lines) + "\n"

    def to_html(self) -> str:
        """The same report as standalone HTML."""
        parts = [f"<h1>Backend comparison: {html.escape(self.problem.name)}</h1>",
                 f"<p>Agreement: <b>{'all pairs agree' if self.ok else 'DISAGREEMENT'}</b></p>",
                 "<h2>Results by backend</h2>", self.table().to_html(index=False)]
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

    def plot(self, path: str | Path | None = None):
        """Overlaid r, r_dot, f, u and the Q(T) landscape with each backend's T*.

        Returns the matplotlib figure; saves it when ``path`` is given.
        """
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(2, 3, figsize=(12, 6))
        ax = axes.ravel()
        labels = ["r (m)", "r_dot (m/s)", "f (N)", "u"]
        styles = itertools.cycle(["-", "--", ":", "-."])
        for name, s in self.solutions.items():
            if not s.success:
                continue
            st = next(styles)
            t = np.linspace(0, s.impact_time, 800)
            X, U = s.sample(t)
            for i in range(3):
                ax[i].plot(t, X[i], st, label=name)
            ax[3].plot(t, U, st, label=name)
        for i, lab in enumerate(labels):
            ax[i].set(xlabel="time since impact (s)", ylabel=lab)
        ax[0].legend()
        curves = [(n, s) for n, s in self.solutions.items() if "cost_curve" in s.extras
                  and np.size(s.extras["cost_curve"]) > 1]
        for n, s in curves:
            ax[4].plot(s.extras["impact_times"], s.extras["cost_curve"], label=f"Q(T), {n}")
        for n, s in self.solutions.items():
            if s.success:
                ax[4].axvline(s.impact_time, ls=next(styles), color="0.3", lw=1, label=f"T* {n}")
        ax[4].set(xlabel="impact time T (s)", ylabel="cost", yscale="log",
                  title="Q(T) landscape")
        ax[4].legend(fontsize=7)
        ax[5].axis("off")
        ax[5].text(0, 1, self.pairs[["pair", "ok"]].to_string(index=False)
                   if len(self.pairs) else "(one backend)", va="top", family="monospace",
                   fontsize=8)
        fig.suptitle(self.problem.name)
        fig.tight_layout()
        if path is not None:
            fig.savefig(path, dpi=130)
            plt.close(fig)
        return fig


def _fixed_horizon(be: Backend, problem: CycleProblem, T: float,
                   options: Mapping[str, Any]) -> CycleSolution | None:
    """Re-solve with the impact time fixed to ``T`` (None if the backend cannot fix it)."""
    import dataclasses

    fields = {f.name for f in dataclasses.fields(be.Options)}
    o = dict(options)
    if "impact_time" in fields:
        o["impact_time"] = T
    elif "impact_time_bounds" in fields:
        o.update(impact_time_bounds=(T - 1e-9, T + 1e-9))
        if "impact_time_guess" in fields:
            o["impact_time_guess"] = T
    else:
        return None
    sol = be.solve(problem, **o)
    return sol if sol.success else None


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


def _pair(problem: CycleProblem, a: str, sa: CycleSolution, b: str, sb: CycleSolution,
          tol: Tolerance, backends: Mapping[str, Backend],
          options: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    dt = float(sa.extras.get("dt", sb.extras.get("dt", 0.002)))
    row: dict[str, Any] = {"pair": f"{a} vs {b}", "dT_s": sb.impact_time - sa.impact_time,
                           "dcost_rel": sb.cost / sa.cost - 1}
    # Trajectories are compared at a common horizon: when the T* differ (a grid-only T*
    # against a refined one), the other backend is re-solved at that T, so the deviation
    # measures the solvers, not the different targets of different impact times.
    ra, rb, horizon = sa, sb, "own T*"
    if abs(row["dT_s"]) > 1e-6 or tol.same_horizon is not None:
        grid_only = b if sb.extras.get("grid_only") else a
        T = (sb if grid_only == b else sa).impact_time
        other = a if grid_only == b else b
        re = _fixed_horizon(backends[other], problem, T, options.get(other, {}))
        if re is not None:
            ra, rb = (re, sb) if other == a else (sa, re)
            horizon = f"T = {T:.6g} s"
    dx, du = _deviation(ra, rb, dt)
    row.update({f"d{n}_rel": float(v) for n, v in zip(STATE_NAMES, dx, strict=True)})
    row["du_rel"] = du
    row["compared_at"] = horizon
    ok = {"T": abs(row["dT_s"]) <= tol.impact_time, "cost": abs(row["dcost_rel"]) <= tol.cost}
    if tol.same_horizon is not None:
        # two grid backends at the same horizon: the same LQ problem, to solver precision
        same = max(abs(rb.cost / ra.cost - 1), float(dx.max()), du)
        row["same_horizon_rel"] = same
        ok["same_horizon"] = same <= tol.same_horizon
    else:
        ok["states"] = bool(np.all(dx <= np.array(tol.states)))
        ok["inputs"] = du <= tol.inputs
    row["ok"] = all(ok.values())
    row["failed"] = ",".join(k for k, v in ok.items() if not v)
    row["tolerance"] = (f"T {tol.impact_time:.3g} s, J {tol.cost:.0e}, "
                        + (f"same horizon {tol.same_horizon:.0e}" if tol.same_horizon
                           else f"x {tol.states}, u {tol.inputs:.0e}"))
    return row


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
        Names or instances (default: every registered backend; unavailable ones are listed in
        ``refusals``).
    tolerance
        One :class:`Tolerance` for every pair, or ``{(a, b): Tolerance}``; default
        :func:`default_tolerance`.
    options
        ``backend -> options`` (default :data:`DEFAULT_OPTIONS`: exactly integrated cost on the
        grid).
    deterministic
        Compare the deterministic problem (``signal_noise = 0``, default).

    Returns
    -------
    Comparison
    """
    prob = problem.with_parameters(signal_noise=0.0) if deterministic else problem
    opts = {**{k: dict(v) for k, v in DEFAULT_OPTIONS.items()},
            **{k: dict(v) for k, v in (options or {}).items()}}
    names = list(backends) if backends is not None else registered_backends()
    avail = set(available_backends())
    insts: dict[str, Backend] = {}
    refusals: dict[str, str] = {}
    for b in names:
        be = get_backend(b)
        name = be.name
        if isinstance(b, str) and name not in avail:
            refusals[name] = f"not available: needs {', '.join(be.missing())}"
            continue
        o = opts.get(name, {})
        try:
            from .backends.base import make_options

            reason = be.unsupported_reason(prob, make_options(be.Options, o))
        except (OcbounceError, TypeError) as e:
            reason = str(e)
        if reason:
            refusals[name] = reason
            continue
        insts[name] = be
    sols: dict[str, CycleSolution] = {}
    failures: dict[str, str] = {}
    for name, be in insts.items():
        try:
            s = be.solve(prob, **opts.get(name, {}))
        except OcbounceError as e:
            failures[name] = str(e)
            continue
        sols[name] = s
        if not s.success:
            failures[name] = f"{s.status.name.lower()}: {s.message}"
    rows = []
    ok_names = [n for n in sols if sols[n].success]
    for a, b in itertools.combinations(ok_names, 2):
        if isinstance(tolerance, Tolerance):
            tol = tolerance
        elif isinstance(tolerance, Mapping) and ((a, b) in tolerance or (b, a) in tolerance):
            tol = tolerance.get((a, b)) or tolerance[(b, a)]
        else:
            tol = default_tolerance(sols[a], sols[b])
        rows.append(_pair(prob, a, sols[a], b, sols[b], tol, insts, opts))
    return Comparison(problem=prob, solutions=sols, refusals=refusals,
                      pairs=pd.DataFrame(rows), failures=failures)


def write_report(comp: Comparison, out: Any, stem: str = "report", *,
                 overwrite: bool = False) -> list[Path]:
    """Write ``{stem}.md``, ``{stem}.html``, ``{stem}.json`` and ``{stem}.png`` into ``out``.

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
    from .outputs import OutputFolder, Stage, atomic_path, write_text

    if not isinstance(out, Stage):
        spec = {"problem": comp.problem.name, "backends": [*comp.solutions, *comp.refusals],
                "stem": stem}
        with OutputFolder(out, "compare", spec, overwrite=overwrite).write() as stage:
            write_report(comp, stage, stem)
        return [Path(out) / f"{stem}.{ext}" for ext in ("md", "html", "json", "png")]
    d = out.path
    write_text(d / f"{stem}.md", comp.to_markdown())
    write_text(d / f"{stem}.html", comp.to_html())
    write_text(d / f"{stem}.json", json.dumps(comp.to_dict(), indent=2))
    with atomic_path(d / f"{stem}.png") as tmp:
        comp.plot(tmp)
    return [out.final / f"{stem}.{ext}" for ext in ("md", "html", "json", "png")]
