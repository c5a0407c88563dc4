"""The ``ocbounce`` command line: thin commands over the public API.

Exit codes are those of :class:`ocbounce.exitcodes.ExitCode`; an input error prints one line
(``Error: invalid NAME=VALUE: ...``) and no traceback.
"""

from __future__ import annotations

import functools
import json
import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from ocbounce.backends import (
    DEFAULT_BACKEND,
    available_backends,
    get_backend,
    registered_backends,
    solve,
)
from ocbounce.errors import (
    BackendNotFound,
    BackendUnavailable,
    OcbounceError,
    OutputError,
    ProblemError,
    UnsupportedProblem,
)
from ocbounce.exitcodes import ExitCode

_INPUT_ERRORS = (ProblemError, BackendNotFound, BackendUnavailable, UnsupportedProblem,
                 TypeError)

log = logging.getLogger("ocbounce")
"""The package's logger; the CLI's ``--quiet``/``--verbose`` set its level."""

#: ``--quiet`` / default / ``-v`` / ``-vv``: the level of the ``ocbounce`` logger.
_LEVELS = {-1: logging.ERROR, 0: logging.WARNING, 1: logging.INFO, 2: logging.DEBUG}


class _ClickHandler(logging.Handler):
    """Log records as one line each on the standard error of the running command."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            click.echo(self.format(record), err=True)
        except Exception:  # pragma: no cover - logging must never break a command
            self.handleError(record)


def _configure_logging(verbosity: int) -> None:
    """Send the ``ocbounce`` loggers' records to stderr at the level of ``verbosity``
    (-1 quiet, 0 warnings, 1 info, 2 debug); idempotent across invocations."""
    for h in list(log.handlers):
        if isinstance(h, _ClickHandler):
            log.removeHandler(h)
    handler = _ClickHandler()
    handler.setFormatter(logging.Formatter("%(levelname)s: %(message)s"
                                           if verbosity < 2 else
                                           "%(levelname)s %(name)s: %(message)s"))
    log.addHandler(handler)
    log.setLevel(_LEVELS[max(-1, min(2, verbosity))])
    log.propagate = False


def is_quiet() -> bool:
    """True when the running command was given ``--quiet`` (no progress bars, errors only)."""
    ctx = click.get_current_context(silent=True)
    root = ctx.find_root() if ctx is not None else None
    return bool(root is not None and (root.obj or {}).get("verbosity", 0) < 0)


class CommandError(click.ClickException):
    """A one-line error with the exit code of its kind (see :class:`ExitCode`)."""

    def __init__(self, message: str, code: ExitCode):
        super().__init__(" ".join(message.split()))  # one line
        self.exit_code = int(code)


def _error(e: BaseException) -> CommandError:
    """The command-line error for a library exception: input errors exit with
    ``INVALID_INPUT``, output errors with ``OUTPUT``, anything else that the library raised
    while working (a solver that failed) with ``NOT_SUCCESSFUL``."""
    if isinstance(e, OutputError):
        return CommandError(str(e), ExitCode.OUTPUT)
    if isinstance(e, (*_INPUT_ERRORS, ValueError)):
        return CommandError(str(e), ExitCode.INVALID_INPUT)
    return CommandError(f"{type(e).__name__}: {e}", ExitCode.NOT_SUCCESSFUL)


def _library_errors(command: Callable[..., Any]) -> Callable[..., Any]:
    """Last resort at the command boundary: a library error raised anywhere in a command
    (``OcbounceError``, or an ``ArithmeticError`` from a numerical step) becomes one line and
    its exit code instead of a traceback."""

    @functools.wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return command(*args, **kwargs)
        except click.ClickException:
            raise
        except (OcbounceError, ArithmeticError) as e:
            raise _error(e) from e

    return wrapper


def _parse_value(text: str) -> Any:
    """A ``NAME=VALUE`` value: ``true``/``false`` (only these words) are booleans, ``none`` is
    None, a comma-separated list is a tuple, an integer or float literal is a number; any
    other text stays a string, for the library to accept or refuse by name."""
    if text in ("true", "false"):
        return text == "true"
    if text.lower() in ("none", "null"):
        return None
    if "," in text:
        return tuple(_parse_value(t.strip()) for t in text.split(",") if t.strip())
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def _gravity(text: str) -> float | str:
    """``--gravity``: a condition name stays a name; a number literal becomes a float; other
    text is passed on as it is (the formulation refuses it by name)."""
    try:
        return float(text)
    except ValueError:
        return text.strip()


def _key_values(pairs: tuple[str, ...], what: str) -> dict[str, Any]:
    out = {}
    for item in pairs:
        if "=" not in item:
            raise click.BadParameter(f"expected NAME=VALUE, got {item!r}", param_hint=what)
        k, v = item.split("=", 1)
        key = k.strip().replace("-", "_")
        if not key:
            raise click.BadParameter(f"expected NAME=VALUE, got {item!r}", param_hint=what)
        out[key] = _parse_value(v.strip())
    return out


_OVERWRITE = click.option(
    "--overwrite", is_flag=True,
    help="Replace an existing --out folder whole, even if it holds another run's files.")


def _formulation_name(ctx: click.Context, param: click.Parameter, value: str | None
                      ) -> str | None:
    """``--formulation``: a known formulation (an unknown name is refused with the closest
    known one) or None."""
    if value is None:
        return None
    from ocbounce.statement.formulation import get_formulation

    try:
        return get_formulation(value.strip()).name
    except ProblemError as e:
        raise _error(e) from e


def _formulation_option(default: str | None = "ronsse2010") -> Callable[..., Any]:
    return click.option(
        "--formulation", "-F", default=default, show_default=default is not None,
        callback=_formulation_name, metavar="NAME",
        help="Formulation (a module of the formulations package)"
             + ("" if default else "; default: the config's") + ".")


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="ocbounce")
@click.option("--quiet", "-q", is_flag=True,
              help="Print errors only: no progress bars, no warnings.")
@click.option("--verbose", "-v", count=True,
              help="Log what is being done (-v: steps and timings, -vv: debug).")
@click.pass_context
def main(ctx: click.Context, quiet: bool, verbose: int) -> None:
    """Optimal control of the ball-bouncing task (Ronsse, Wei & Sternad 2010).

    \b
    Solve one cycle:        ocbounce solve --backend lqg --gravity 9.81
    Deterministic cycle:    ocbounce solve --backend osqp --deterministic
    Compare the backends:   ocbounce compare --gravity g7 --out results/compare
    Simulate a trial:       ocbounce simulate --gravity g7 --impacts 846 --out trial/
    Reproduce the paper:    ocbounce reproduce --out results/
    List the backends:      ocbounce backends
    Each command has --help. Messages go through the standard logging module (logger
    "ocbounce") to stderr: --quiet shows errors only, -v and -vv more.
    """
    if quiet and verbose:
        raise click.UsageError("--quiet and --verbose exclude each other")
    verbosity = -1 if quiet else verbose
    ctx.ensure_object(dict)["verbosity"] = verbosity
    _configure_logging(verbosity)


@main.command("backends")
def backends_cmd() -> None:
    """List the registered solver backends: whether each can run here, what it handles
    (its declared capabilities) and its options (name, type, default, meaning).

    Pass an option to a backend with `ocbounce solve --backend NAME -o name=value`.
    """
    from ocbounce.backends.base import option_table

    avail = set(available_backends())
    for name in registered_backends():
        be = get_backend(name)
        state = "available" if name in avail else f"missing {', '.join(be.missing())}"
        click.echo(f"{name:12s} {state:12s} {be.description}")
        caps = be.capabilities.summary()
        click.echo("  capabilities: " + "; ".join(f"{k}: {v}" for k, v in caps.items()))
        click.echo("  options:")
        for opt, typ, default, doc in option_table(be):
            click.echo(f"    {opt} ({typ}, default {default})" + (f": {doc}" if doc else ""))


_DETERMINISTIC_HELP = ("Remove the signal-dependent noise (signal_noise = 0), so that every "
                       "backend solves the same deterministic cycle; collocation and osqp "
                       "need it (or -o ignore_noise=true).")

#: SI unit of every number of ``solve --json`` (the keys without a unit suffix).
SOLVE_JSON_UNITS: dict[str, str] = {
    "gravity": "m/s^2", "impact_time": "s", "cost": "1 (dimensionless)",
    "cost_terms": "1 (dimensionless)", "setup_time": "s", "solve_time": "s",
    "signal_noise": "1 (dimensionless)",
}


def _noise_text(msg: str) -> str:
    """A refusal of the signal-dependent noise, with the command-line switch that removes it
    (``--deterministic``) named in it; any other message as it is."""
    if "signal-dependent noise" not in msg or "--deterministic" in msg:
        return msg
    cli = "(CLI: -p signal_noise=0)"
    if cli in msg:
        return msg.replace(cli, "(CLI: --deterministic)")
    return f"{msg}; on the command line, --deterministic removes the noise"


def _noise_hint(e: BaseException) -> BaseException:
    """:func:`_noise_text` applied to a backend's refusal (other errors as they are)."""
    if isinstance(e, UnsupportedProblem) and _noise_text(str(e)) != str(e):
        return UnsupportedProblem(_noise_text(str(e)))
    return e


def _condition_name(gravity: str | float, formulation: str = "ronsse2010") -> str | None:
    """The formulation's named condition (ronsse2010: ``"g1"`` .. ``"g7"`` of Table 1) named
    by, or equal in value to, a ``--gravity`` argument; None for another value."""
    from ocbounce.statement.formulation import get_formulation

    conditions = get_formulation(formulation).conditions
    if isinstance(gravity, str):
        return gravity if gravity in conditions else None
    for name, g in conditions.items():
        if g == gravity:
            return name
    return None


def _gravity_text(g: float, condition: str | None) -> str:
    return f"{g:g} m/s^2" + (f" (condition {condition}, Table 1)" if condition else "")


def solve_json(problem: Any, sol: Any, condition: str | None) -> dict:
    """The ``solve --json`` object: every number in SI units (see :data:`SOLVE_JSON_UNITS`,
    also under the key ``units``), with the problem, the gravity, the status and the
    timings. ``impact_time`` is T*, in seconds from the last impact; ``deterministic`` is
    true when the cycle has no signal-dependent noise (``--deterministic`` or
    ``-p signal_noise=0``)."""
    s = sol.summary()
    return {
        "problem": problem.name, "condition": condition,
        "gravity": float(problem["gravity"]),
        "deterministic": float(problem["signal_noise"]) == 0.0,
        "signal_noise": float(problem["signal_noise"]),
        "backend": s["backend"], "status": s["status"], "success": s["success"],
        "message": s["message"], "impact_time": s["impact_time"], "cost": s["cost"],
        "cost_terms": s["cost_terms"], "setup_time": s["setup_time"],
        "solve_time": s["solve_time"], "units": dict(SOLVE_JSON_UNITS),
    }


def _solve_text(problem: Any, sol: Any, condition: str | None) -> list[str]:
    """The text report of ``solve``: what T* is measured from, the gravity with its value,
    and the cost by term with what each term is."""
    described = {t.name: t.description for t in problem.cost_terms}
    lines = [
        f"problem      {problem.name}",
        f"gravity      {_gravity_text(float(problem['gravity']), condition)}",
        f"noise        signal_noise = {problem['signal_noise']:g}"
        + (" (deterministic)" if problem["signal_noise"] == 0 else ""),
        f"backend      {sol.backend}",
        f"status       {sol.status.name.lower()}: {sol.message}",
        f"T*           {sol.impact_time * 1e3:.3f} ms   time from the last impact to the next "
        "(the optimal impact time)",
        f"cost         {sol.cost:.6e}   expected cost of Eq 7 (dimensionless), the sum of:",
    ]
    for k, v in sol.cost_terms.items():
        lines.append(f"  {k:20s} {v:.6e}   {described.get(k, '')}".rstrip())
    lines.append(f"setup/solve  {sol.setup_time * 1e3:.1f} ms / {sol.solve_time * 1e3:.1f} ms")
    return lines


@main.command("solve")
@click.option("--backend", "-b", default=DEFAULT_BACKEND, show_default=True,
              help="Solver backend (see `ocbounce backends`).")
@click.option("--gravity", "-g", default="9.81", show_default=True,
              help="Gravity in m/s^2, or a condition name g1..g7 (Table 1).")
@click.option("--deterministic", is_flag=True, help=_DETERMINISTIC_HELP)
@click.option("--param", "-p", "params", multiple=True, metavar="NAME=VALUE",
              help="Override a formulation parameter, e.g. -p signal_noise=0 (repeatable).")
@click.option("--option", "-o", "options", multiple=True, metavar="NAME=VALUE",
              help="Backend option, e.g. -o dt=0.001 -o cost_discretization=exact.")
@click.option("--json", "as_json", is_flag=True,
              help="Print one JSON object in SI units: problem, condition, gravity (m/s^2), "
                   "backend, status, impact_time (s from the last impact), cost, cost_terms, "
                   "setup_time and solve_time (s), and the units of each.")
@click.option("--trajectory", type=click.Path(dir_okay=False, path_type=Path),
              help="Also write the optimal trajectory (time, r, r_dot, f, u) to this CSV.")
@_formulation_option()
@_library_errors
def solve_cmd(backend: str, gravity: str, deterministic: bool, params: tuple[str, ...],
              options: tuple[str, ...], as_json: bool, trajectory: Path | None,
              formulation: str) -> None:
    """Solve one cycle of the ball-bouncing problem and report T* and the cost.

    The cycle starts right after a steady-state impact of the paper's formulation
    (formulations.ronsse2010.build); the backend chooses the impact time T* (measured from
    that impact) that minimizes the cost of Eq 7. The paper's cycle has signal-dependent
    noise, which only lqg solves; --deterministic removes it, for every backend:

    \b
        ocbounce solve --backend lqg --gravity g7
        ocbounce solve --backend osqp --gravity g7 --deterministic
        ocbounce solve --backend collocation --gravity g7 --deterministic
    """
    from ocbounce.outputs import check_writable, make_folder, write_csv
    from ocbounce.statement.formulation import get_formulation

    g = _gravity(gravity)
    overrides = _key_values(params, "--param")
    if deterministic:
        if overrides.get("signal_noise", 0) != 0:
            raise _error(ProblemError("signal_noise", overrides["signal_noise"],
                                      "must be 0 with --deterministic"))
        overrides["signal_noise"] = 0.0
    try:
        if trajectory is not None:
            check_writable(trajectory.parent)  # before the solve
        problem = get_formulation(formulation).build(gravity=g, **overrides)
        log.info("solving %s with backend %s", problem.name, backend)
        sol = solve(problem, backend, **_key_values(options, "--option"))
        log.info("%s: %s in %.3f s (setup %.3f s)", backend, sol.status.name.lower(),
                 sol.solve_time, sol.setup_time)
        if trajectory is not None:
            write_csv(make_folder(trajectory.parent) / trajectory.name, sol.to_dataframe())
            log.info("wrote %s", trajectory)
    except (*_INPUT_ERRORS, OutputError) as e:
        raise _error(_noise_hint(e)) from e
    condition = _condition_name(g, formulation)
    if as_json:
        click.echo(json.dumps(solve_json(problem, sol, condition)))
    else:
        click.echo("\n".join(_solve_text(problem, sol, condition)))
    if not sol.success:
        sys.exit(ExitCode.NOT_SUCCESSFUL)


def compare_json(cname: str, gravity: float, deterministic: bool, comp: Any) -> dict:
    """One condition of ``compare --json``: the condition, its gravity (m/s^2), whether the
    cycle was deterministic, then :meth:`Comparison.to_dict` (the verdict, the per-backend
    status, T* and timings, the pairs), in SI units with the unit in each field name."""
    return {"condition": cname, "gravity": float(gravity), "deterministic": deterministic,
            **comp.to_dict()}


@main.command("compare")
@click.option("--gravity", "-g", default="9.81", show_default=True,
              help="all, or comma-separated conditions/values (g1..g7 or m/s^2).")
@click.option("--backends", "-b", default=None,
              help="Comma-separated backends (default: every registered one).")
@click.option("--deterministic/--with-noise", default=True, show_default=True,
              help="Compare the deterministic cycle (signal_noise = 0, which every backend "
                   "solves), or the cycle with the signal-dependent noise (only lqg solves "
                   "it; the others are listed as not run).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Write report.md, report.html (each showing report.png), report.json and "
                   "report.png here.")
@click.option("--param", "-p", "params", multiple=True, metavar="NAME=VALUE",
              help="Override a formulation parameter (repeatable).")
@click.option("--json", "as_json", is_flag=True,
              help="Print the comparison as JSON, per condition: gravity (m/s^2), verdict, "
                   "each backend's status, T* and timings (s), the pairs.")
@_OVERWRITE
@_formulation_option()
@_library_errors
def compare_cmd(gravity: str, backends: str | None, deterministic: bool, out: Path | None,
                params: tuple[str, ...], as_json: bool, overwrite: bool,
                formulation: str) -> None:
    """Solve the cycle with several backends and check that they agree.

    Every pair is judged against tolerances that reflect its discretizations (see
    ocbounce.studies.comparison). Exits with status 4 when a pair disagrees, 5 when fewer than two
    backends succeeded (nothing was compared). The comparison uses the deterministic cycle
    (signal_noise = 0) unless --with-noise is given.

    \b
        ocbounce compare --gravity g7 --backends lqg,collocation,osqp --out results/compare
    """
    from ocbounce.outputs import OutputFolder, write_text
    from ocbounce.statement.formulation import get_formulation, select_conditions
    from ocbounce.studies.comparison import compare, write_report

    names = [b.strip() for b in backends.split(",")] if backends else None
    form = get_formulation(formulation)
    try:
        conds = select_conditions(form, gravity)
    except ProblemError as e:
        raise _error(e) from e
    folder = None
    if out is not None:
        try:  # before the solves
            folder = OutputFolder(out, "compare", {"gravity": gravity, "backends": backends,
                                                   "formulation": form.name,
                                                   "deterministic": deterministic,
                                                   "params": list(params)},
                                  overwrite=overwrite)
        except OcbounceError as e:
            raise _error(e) from e
    results = []
    from tqdm.auto import tqdm

    for cname, g in tqdm(conds, desc="compare",
                         disable=len(conds) < 2 or as_json or is_quiet()):
        try:
            comp = compare(form.build(gravity=g, **_key_values(params, "--param")), names,
                           deterministic=deterministic)
        except _INPUT_ERRORS as e:
            raise _error(_noise_hint(e)) from e
        # compare takes no backend options: the refusal names the switch it has
        comp.refusals.update({k: _noise_text(v).replace(" (CLI: -o ignore_noise=true)", "")
                              for k, v in comp.refusals.items()})
        log.info("%s (g = %g m/s^2): %s", cname, g, comp.verdict)
        for name, sol in comp.solutions.items():
            log.info("  %s: %s, T* = %.6f s, setup %.3f s, solve %.3f s", name,
                     sol.status.name.lower(), sol.impact_time, sol.setup_time, sol.solve_time)
        results.append((cname, g, comp))
    if folder is not None:
        try:
            with folder.write() as stage:
                for cname, _, comp in results:
                    write_report(comp, stage, stem=f"report_{cname}" if len(conds) > 1
                                 else "report")
                if len(conds) > 1:
                    _write_index(stage, results, write_text)
            log.info("wrote %s", out)
        except OcbounceError as e:
            raise _error(e) from e
    if as_json:
        click.echo(json.dumps({c: compare_json(c, g, deterministic, k)
                               for c, g, k in results}))
    else:
        for cname, g, comp in results:
            click.echo(f"{cname} (g = {g:g} m/s^2): "
                       f"{'all pairs agree' if comp.ok else 'DISAGREEMENT'}"
                       if comp.ok or len(comp.pairs) else
                       f"{cname} (g = {g:g} m/s^2): {comp.verdict}: {comp.reason}")
            if len(comp.solutions):
                click.echo(comp.table()[["backend", "status", "impact_time_s", "solve_s"]]
                           .to_string(index=False))
            if len(comp.pairs):
                click.echo(comp.pairs[["pair", "dT_s", "dcost_rel", "ok", "failed"]]
                           .to_string(index=False))
            for k, v in comp.refusals.items():
                click.echo(f"  not run: {k}: {v}")
            for k, v in comp.failures.items():
                click.echo(f"  failed: {k}: {v}")
        if out is not None:
            click.echo(f"wrote {out / 'report.md'}")
    verdicts = [_verdict(c) for _, _, c in results]
    if "disagree" in verdicts:
        sys.exit(ExitCode.DISAGREEMENT)
    if "inconclusive" in verdicts:
        sys.exit(ExitCode.INCONCLUSIVE)


def _write_index(stage: Any, results: list, write_text: Callable[..., Any]) -> None:
    """``report.md`` and ``report.html`` of a comparison over several conditions: one line
    per condition, linking its report and showing its figure."""
    import html

    lines = ["# Backend comparison, all conditions", ""]
    parts = ["<!doctype html><html><head><meta charset='utf-8'>"
             "<title>ocbounce comparison</title></head><body><h1>Backend comparison</h1>"]
    for c, g, k in results:
        word = "agree" if k.ok else str(k.verdict).upper()
        lines += [f"## {c} (g = {g:g} m/s^2): {word}", "",
                  f"[report_{c}.md](report_{c}.md): {k.reason}", "",
                  f"![{c}: backends compared](report_{c}.png)", ""]
        parts.append(f"<h2>{html.escape(c)} (g = {g:g} m/s<sup>2</sup>): {word}</h2>"
                     f"<p><a href='report_{c}.html'>report_{c}.html</a>: "
                     f"{html.escape(k.reason)}</p><img src='report_{c}.png' "
                     f"alt='{html.escape(c)}: backends compared' style='max-width:100%'>")
    write_text(stage / "report.md", "\n".join(lines))
    write_text(stage / "report.html", "".join(parts) + "</body></html>\n")


def _verdict(comp: Any) -> str:
    """``"agree"``, ``"disagree"`` or ``"inconclusive"`` for a Comparison (its ``verdict``,
    or, for a Comparison without one, ``ok`` and the number of successful backends)."""
    verdict = getattr(comp, "verdict", None)
    if verdict is not None:
        return str(verdict)
    solutions = getattr(comp, "solutions", None) or {}
    succeeded = {k for k, s in dict(solutions).items() if getattr(s, "success", False)}
    if comp.ok:
        return "agree" if len(succeeded) >= 2 or not solutions else "inconclusive"
    return "disagree"


@main.command("sweep")
@click.argument("config", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Folder for runs.csv (resumed if present), summary.csv, report.md, figures.")
@click.option("--scheduler", default=None, metavar="ADDRESS",
              help="Run on this dask.distributed scheduler (default: local processes).")
@click.option("--jobs", "-j", default=None, type=int, help="Local worker processes.")
@_formulation_option(None)
@_OVERWRITE
@_library_errors
def sweep_cmd(config: Path, out: Path, scheduler: str | None, jobs: int | None,
              formulation: str | None, overwrite: bool) -> None:
    """Run a parameter sweep described by CONFIG (TOML), streaming one row per run.

    \b
    Example CONFIG:
        design = "grid"
        gravities = ["g1", "g7"]
        replicates = 3
        impacts = 846
        [parameters]
        n_vel = [0.04, 0.08, 0.12]

    An interrupted sweep resumes with the same CONFIG and --out: finished runs (one file each
    in OUT/runs/) are not redone, errored ones are retried. A different CONFIG in the same
    --out is refused (--overwrite replaces the folder whole). Exits with status 1 when no run
    completed or some run errored (the first error is printed).
    """
    import warnings

    from ocbounce.outputs import OutputWarning
    from ocbounce.studies.sweep import RETRIED, load_spec, sweep

    try:
        spec = load_spec(config)
        if formulation is not None:
            import dataclasses

            spec = dataclasses.replace(spec, formulation=formulation)
    except (OcbounceError, TypeError, ValueError, AttributeError, KeyError) as e:
        # a config that does not describe a sweep (e.g. parameters = "n_vel", not a table)
        raise CommandError(f"invalid sweep config {config}: {e}", ExitCode.INVALID_INPUT) from e
    try:
        with warnings.catch_warnings(record=True) as notes:
            warnings.simplefilter("always", OutputWarning)
            df = sweep(spec, out, scheduler=scheduler, n_jobs=jobs, overwrite=overwrite)
    except (*_INPUT_ERRORS, ValueError) as e:  # ValueError: a spec value the sweep refuses
        raise _error(e) from e
    except ImportError as e:  # dask.distributed is an optional dependency
        raise CommandError(f"invalid --scheduler={scheduler!r}: needs dask.distributed "
                           f"({e}); install ocbounce[dist]", ExitCode.INVALID_INPUT) from e
    except OSError as e:
        if scheduler is None or isinstance(e, OutputError):
            raise
        raise CommandError(f"invalid --scheduler={scheduler!r}: cannot connect ({e})",
                           ExitCode.INVALID_INPUT) from e
    for w in notes:  # a damaged runs.csv or run file, rebuilt or redone: one line each
        if issubclass(w.category, OutputWarning):
            click.echo(f"note: {w.message}", err=True)
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    n_ok = int((df.status == "completed").sum()) if len(df) else 0
    click.echo(f"{len(df)} runs ({n_ok} completed); {df.attrs.get('ran', 0)} run now, "
               f"{df.attrs.get('resumed', 0)} already stored; wrote {out / 'runs.csv'} and "
               f"{out / 'report.md'}")
    retry = df[df.status.isin(RETRIED)] if len(df) else df
    if n_ok == 0 or len(retry):
        bad = retry if len(retry) else df[df.status != "completed"]
        first = bad.iloc[0] if len(bad) else None
        why = (f"; first: run {first.run_id} (g={first.gravity:g}): {first.status}: "
               f"{first.message}" if first is not None else "")
        click.echo(f"{'no run completed' if n_ok == 0 else f'{len(retry)} run(s) errored'}"
                   f"{why}" + ("; rerun the same command to retry them" if len(retry) else ""),
                   err=True)
        sys.exit(ExitCode.NOT_SUCCESSFUL)


@main.command("fit")
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Folder for the fit's tables (fit.csv, ...).")
@click.option("--data", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              default=None, help="Fit to this per-impact table (CSV or Parquet) instead of "
              "Table 3.")
@click.option("--column", "columns", multiple=True, metavar="NAME=COLUMN",
              help="Map a data column, e.g. --column impact_time=t_imp (names: impact_time, "
                   "apex, height_error, period, racket_velocity, condition, gravity).")
@click.option("--parameters", default="n_vel", show_default=True,
              help="Comma-separated parameters to fit: n_vel, n_pos, signal_noise (or c); "
                   "with --data also the cost weights (w_energy, w_rest_coefficient, ...).")
@click.option("--seeds", default="0,1,2", show_default=True,
              help="Table 3 fit: one fit per seed.")
@click.option("--seed", default=0, show_default=True, type=int,
              help="--data fit: root seed (simulations and bootstrap).")
@click.option("--bootstrap", "-B", default=200, show_default=True, type=int,
              help="--data fit: bootstrap replicates for the confidence intervals.")
@click.option("--refit", type=click.Choice(["linear", "full"]), default="linear",
              show_default=True, help="--data fit: how each bootstrap replicate is refitted.")
@click.option("--measures", default=None,
              help="--data fit: comma-separated measures of the objective (default: sd_he_mm, "
                   "mean_period_ms, sd_period_ms, vhe_gain when the data have a racket "
                   "velocity, ac1).")
@click.option("--weight", "weights", multiple=True, metavar="MEASURE=W",
              help="--data fit: weight of a measure in the objective (default 1).")
@click.option("--impacts", "-n", default=None, type=int,
              help="Simulated impacts per condition (Table 3 fit: 846; --data: twice the "
                   "data's cycles, at least 200).")
@click.option("--gravity", "-g", default=None,
              help="Table 3 fit: conditions (default all); --data: the recording's gravity "
                   "(a name or m/s^2) when the table has no condition/gravity column.")
@click.option("--param", "-p", "params", multiple=True, metavar="NAME=VALUE",
              help="Fixed formulation parameter or option (repeatable).")
@click.option("--jobs", "-j", default=None, type=int,
              help="Processes (default: Table 3 fit: up to 2 seeds at once; --data: 2).")
@_formulation_option()
@_OVERWRITE
@_library_errors
def fit_cmd(out: Path, data: Path | None, columns: tuple[str, ...], parameters: str, seeds: str,
            seed: int, bootstrap: int, refit: str, measures: str | None,
            weights: tuple[str, ...], impacts: int | None, gravity: str | None,
            params: tuple[str, ...], jobs: int | None, formulation: str,
            overwrite: bool) -> None:
    """Fit model parameters: to the human SDs of HE and T (Table 3), or with --data to a
    per-impact recording (see docs/fitting.md), with bootstrap confidence intervals.

    A progress bar shows on a terminal (stderr); elsewhere the command is quiet until the
    result table.
    """
    if data is not None:
        _fit_data_cmd(out, data, columns, parameters, seed, bootstrap, refit, measures,
                      weights, impacts, gravity, params, jobs, formulation, overwrite)
        return
    from ocbounce.outputs import OutputFolder, write_csv
    from ocbounce.statement.formulation import get_formulation
    from ocbounce.studies.sweep import fit_noise

    reference = get_formulation(formulation).reference or {}
    if not reference:
        raise _error(ProblemError("formulation", formulation, "has no reference data to fit",
                                  "fit a recording with --data"))
    gravities = tuple(g.strip() for g in gravity.split(",")) if gravity else tuple(reference)
    for g in gravities:  # the fit compares with the reference data, which has these only
        if g not in reference:
            raise _error(ProblemError("gravity", g, "must be a condition of the reference "
                                      f"data: {', '.join(reference)}"))
    try:
        seed_list = tuple(int(s) for s in seeds.split(","))
    except ValueError:
        raise _error(ProblemError("seeds", seeds, "must be comma-separated integers")) from None
    n = 846 if impacts is None else impacts
    try:
        folder = OutputFolder(out, "fit", {"parameters": parameters, "seeds": seeds,
                                           "impacts": n, "gravity": ",".join(gravities),
                                           "formulation": formulation, "params": list(params)},
                              seed=seeds, overwrite=overwrite)  # before the fits
        res = fit_noise(tuple(p.strip() for p in parameters.split(",")),
                        gravities=gravities, seeds=seed_list, impacts=n, n_jobs=jobs,
                        formulation=formulation,
                        build_options=_key_values(params, "--param"))
        with folder.write() as stage:
            write_csv(stage / "fit.csv", res.fits)
            write_csv(stage / "fit_summary.csv", res.table)
    except (*_INPUT_ERRORS, ValueError, OutputError) as e:
        raise _error(e) from e
    click.echo(res.table.to_string(index=False))


def _fit_data_cmd(out: Path, data: Path, columns: tuple[str, ...], parameters: str, seed: int,
                  bootstrap: int, refit: str, measures: str | None, weights: tuple[str, ...],
                  impacts: int | None, gravity: str | None, params: tuple[str, ...],
                  jobs: int | None, formulation: str, overwrite: bool) -> None:
    """``fit --data``: :func:`ocbounce.studies.fitting.fit_data`, its tables written to ``out``."""
    from ocbounce.outputs import OutputFolder, write_csv, write_text
    from ocbounce.studies.fitting import fit_data

    names = [p.strip() for p in parameters.split(",") if p.strip()]
    mapping = {k: str(v) for k, v in _key_values(columns, "--column").items()}
    w = _key_values(weights, "--weight")
    spec = {"data": str(data), "columns": mapping, "parameters": names, "seed": seed,
            "bootstrap": bootstrap, "refit": refit, "measures": measures, "weights": w,
            "impacts": impacts, "gravity": gravity, "params": list(params),
            "formulation": formulation}
    try:
        folder = OutputFolder(out, "fit", spec, seed=seed, overwrite=overwrite)
        res = fit_data(data, names, formulation=formulation, columns=mapping,
                       gravity=None if gravity is None else _gravity(gravity),
                       measures=[m.strip() for m in measures.split(",")] if measures else None,
                       weights=w, impacts=impacts, bootstrap=bootstrap, refit=refit,
                       seed=seed, n_jobs=jobs, build_options=_key_values(params, "--param"))
        with folder.write() as stage:
            write_csv(stage / "fit.csv", res.table)
            write_csv(stage / "fit_measures.csv", res.measures)
            write_csv(stage / "fit_bootstrap.csv", res.bootstrap)
            write_text(stage / "fit.json", json.dumps(
                {"status": res.status, "message": res.message, "objective": res.objective,
                 "evaluations": res.evaluations, "settings": res.settings}, indent=2,
                default=str))
    except (*_INPUT_ERRORS, ValueError, OutputError) as e:
        raise _error(e) from e
    click.echo(res.table.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    click.echo(f"objective J = {res.objective:.4g} after {res.evaluations} evaluations; "
               f"status {res.status}{': ' + res.message if res.message else ''}")
    if not res.success:
        sys.exit(ExitCode.NOT_SUCCESSFUL)


@main.command("simulate")
@click.option("--gravity", "-g", default="9.81", show_default=True,
              help="Gravity in m/s^2, or a condition name g1..g7.")
@click.option("--impacts", "-n", default=846, show_default=True, type=int,
              help="Number of impacts to simulate.")
@click.option("--seed", default=0, show_default=True, type=int, help="Random seed.")
@click.option("--controller", default=DEFAULT_BACKEND, show_default=True,
              help="Backend whose closed-loop controller plans the cycles (one that declares "
                   "a controller: see `ocbounce backends`).")
@click.option("--feedback", type=click.Choice(["full", "open_loop"]), default="full",
              show_default=True, help="open_loop: the paper's ablation (V/HE forced to 0).")
@click.option("--param", "-p", "params", multiple=True, metavar="NAME=VALUE",
              help="Override a formulation parameter (repeatable).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Write impacts.csv, series.npz, trial.json and metrics.json here.")
@click.option("--table", type=click.Choice(["csv", "parquet"]), default="csv",
              show_default=True, help="Format of the impact table written to --out.")
@click.option("--json", "as_json", is_flag=True, help="Print the metrics as JSON.")
@_OVERWRITE
@_formulation_option()
@_library_errors
def simulate_cmd(gravity: str, impacts: int, seed: int, controller: str, feedback: str,
                 params: tuple[str, ...], out: Path | None, table: str, as_json: bool,
                 overwrite: bool, formulation: str) -> None:
    """Simulate the two-layer controller bouncing the ball and report the paper's measures.

    The trial starts with the ball dropped from 0.8 m and the racket at rest; the first 6
    impacts are left out of the measures, as in the paper.
    """
    from ocbounce.outputs import OutputFolder, write_text
    from ocbounce.simulation.driver import simulate

    try:
        folder = None if out is None else OutputFolder(  # before the simulation
            out, "simulate", {"formulation": formulation, "gravity": gravity,
                              "impacts": impacts, "seed": seed,
                              "controller": controller, "feedback": feedback,
                              "params": list(params), "table": table}, seed=seed,
            overwrite=overwrite, needs=[("pyarrow", "parquet tables", "pip install pyarrow, "
                                         "or use --table csv")] if table == "parquet" else [])
        tr = simulate(formulation, gravity=_gravity(gravity), impacts=impacts, seed=seed,
                      controller=controller, feedback=feedback,
                      **_key_values(params, "--param"))
    except _INPUT_ERRORS as e:
        raise _error(e) from e
    m = tr.metrics() if len(tr.impacts) > 9 else {}
    if folder is not None:
        try:
            with folder.write() as stage:
                tr.save(stage, table=table)
                write_text(stage / "metrics.json", json.dumps(m, indent=2))
        except OcbounceError as e:
            raise _error(e) from e
    if as_json:
        click.echo(json.dumps({"status": tr.status, "message": tr.message, **m}))
    else:
        click.echo(f"status        {tr.status} {tr.message}")
        click.echo(f"impacts       {len(tr.impacts)}   steps {tr.steps:,}   "
                   f"{tr.steps_per_second:,.0f} steps/s")
        for k, v in m.items():
            click.echo(f"  {k:20s} {v:.4g}")
    if tr.status != "completed":
        sys.exit(ExitCode.NOT_SUCCESSFUL)


@main.command("reproduce")
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Folder for summary.csv, ablation.csv, comparison.csv, figures, report.md.")
@click.option("--gravity", "-g", default="all", show_default=True,
              help="all, or comma-separated conditions/values, e.g. g1,g7.")
@click.option("--impacts", "-n", default=846, show_default=True, type=int,
              help="Impacts per condition (the paper: 846; the first 6 are dropped).")
@click.option("--seed", default=2010, show_default=True, type=int, help="Root random seed.")
@click.option("--jobs", "-j", default=None, type=int,
              help="Worker processes (default: the number of cores).")
@click.option("--no-ablation", is_flag=True, help="Skip the open-loop ablation.")
@click.option("--param", "-p", "params", multiple=True, metavar="NAME=VALUE",
              help="Override a formulation parameter or option (repeatable).")
@click.option("--figure-format", "figure_formats", default="png", show_default=True,
              help="Comma-separated figure formats: png, svg, pdf, eps (e.g. png,pdf).")
@_formulation_option()
@_OVERWRITE
@_library_errors
def reproduce_cmd(out: Path, gravity: str, impacts: int, seed: int, jobs: int | None,
                  no_ablation: bool, params: tuple[str, ...], figure_formats: str,
                  formulation: str, overwrite: bool) -> None:
    """Reproduce Table 3 and Figs 5-10 of Ronsse, Wei & Sternad (2010), beside the human data
    (or another formulation's conditions, beside its reference data if it has any).

    Runs every gravity condition in parallel processes and writes the tables, the figures and a
    Markdown report stating the options that produced the numbers and which fidelity targets
    are met (those needing reference data are skipped, with a note, without it).
    """
    from ocbounce.studies.reproduce import reproduce

    try:
        rep = reproduce(out, gravity=gravity, impacts=impacts, seed=seed, n_jobs=jobs,
                        ablation=not no_ablation, formulation=formulation,
                        figure_formats=[f for f in figure_formats.split(",") if f],
                        overwrite=overwrite, **_key_values(params, "--param"))
    except (*_INPUT_ERRORS, ValueError) as e:
        raise _error(e) from e
    click.echo(rep.summary.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    click.echo("")
    for k, (ok, msg) in rep.checks.items():
        click.echo(f"[{'ok' if ok else '--'}] {k:13s} {msg}")
    for k, why in rep.skipped.items():
        click.echo(f"[  ] {k:13s} skipped: {why}")
    click.echo(f"\nwrote {out / 'report.md'} ({rep.wall_time:.1f} s)")


if __name__ == "__main__":  # pragma: no cover
    main()
