"""The commands of studies: ``compare``, ``sweep``, ``fit``, ``reproduce``."""

from __future__ import annotations

import dataclasses
import html
import json
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from ocbounce.cli._common import (
    _INPUT_ERRORS,
    _OVERWRITE,
    CommandError,
    ExitCode,
    OcbounceError,
    OutputError,
    ProblemError,
    RegistryChoice,
    _error,
    _formulation_option,
    _gravity,
    _key_values,
    _library_errors,
    _noise_hint,
    _noise_text,
    api,
    is_quiet,
    log,
    main,
)

__all__ = ["compare_cmd", "sweep_cmd", "fit_cmd", "reproduce_cmd", "compare_json"]


_PLUGIN = click.option(
    "--plugin", "plugins", multiple=True, metavar="MODULE",
    help="A module that registers a formulation, backend or metric, imported here and by "
         "every worker (repeatable; see docs/extending.md).")


def compare_json(cname: str, gravity: float, deterministic: bool, comp: Any) -> dict:
    """One condition of ``compare --json``: the condition, its gravity (m/s^2), whether the
    cycle was deterministic, then :meth:`Comparison.to_dict` (the verdict, the per-backend
    status, T* and timings, the pairs), in SI units with the unit in each field name."""
    return {"condition": cname, "gravity": float(gravity), "deterministic": deterministic,
            **comp.to_dict()}


@main.command("compare")
@click.option("--gravity", "-g", default="9.81", show_default=True,
              help="all, or comma-separated conditions/values (g1..g7 or m/s^2).")
@click.option("--backends", "-b", default=None, type=RegistryChoice("backend", ","),
              help="Comma-separated backends, any case (default: every registered one).")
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
    names = [b.strip() for b in backends.split(",")] if backends else None
    form = api("get_formulation")(formulation)
    try:
        conds = api("select_conditions")(form, gravity)
    except ProblemError as e:
        raise _error(e) from e
    folder = None
    if out is not None:
        try:  # before the solves
            spec = {"gravity": gravity, "backends": backends, "formulation": form.name,
                    "deterministic": deterministic, "params": list(params)}
            folder = api("OutputFolder")(out, "compare", spec, overwrite=overwrite)
        except OcbounceError as e:
            raise _error(e) from e
    results = _compare_conditions(form, conds, names, deterministic, params, as_json)
    if folder is not None:
        try:
            with folder.write() as stage:
                for cname, _, comp in results:
                    stem = f"report_{cname}" if len(conds) > 1 else "report"
                    api("write_report")(comp, stage, stem=stem)
                if len(conds) > 1:
                    _write_index(stage, results, api("write_text"))
            log.info("wrote %s", out)
        except OcbounceError as e:
            raise _error(e) from e
    if as_json:
        click.echo(json.dumps({c: compare_json(c, g, deterministic, k)
                               for c, g, k in results}))
    else:
        _print_comparisons(results, out)
    verdicts = [_verdict(c) for _, _, c in results]
    if "disagree" in verdicts:
        sys.exit(ExitCode.DISAGREEMENT)
    if "inconclusive" in verdicts:
        sys.exit(ExitCode.INCONCLUSIVE)


def _compare_conditions(form: Any, conds: list, names: list[str] | None, deterministic: bool,
                        params: tuple[str, ...], as_json: bool) -> list:
    """``[(condition, gravity, Comparison), ...]``: the backends compared at each condition
    (a progress bar over several on a terminal)."""
    from tqdm.auto import tqdm

    results = []
    for cname, g in tqdm(conds, desc="compare",
                         disable=len(conds) < 2 or as_json or is_quiet()):
        try:
            comp = api("compare")(form.build(gravity=g, **_key_values(params, "--param")),
                                  names, deterministic=deterministic)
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
    return results


def _print_comparisons(results: list, out: Path | None) -> None:
    """The text report of ``compare``: per condition, the verdict, the backends, the pairs,
    and what was not run or failed."""
    for cname, g, comp in results:
        click.echo(f"{cname} (g = {g:g} m/s^2): "
                   f"{'all pairs agree' if comp.ok else 'DISAGREEMENT'}"
                   if comp.ok or len(comp.pairs) else
                   f"{cname} (g = {g:g} m/s^2): {comp.verdict}: {comp.reason}")
        if len(comp.solutions):
            click.echo(comp.table[["backend", "status", "impact_time_s", "solve_s"]]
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


def _write_index(stage: Any, results: list, write_text: Callable[..., Any]) -> None:
    """``report.md`` and ``report.html`` of a comparison over several conditions: one line
    per condition, linking its report and showing its figure."""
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
@_PLUGIN
@_formulation_option(None)
@_OVERWRITE
@_library_errors
def sweep_cmd(config: Path, out: Path, scheduler: str | None, jobs: int | None,
              plugins: tuple[str, ...], formulation: str | None, overwrite: bool) -> None:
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
    OutputWarning = api("OutputWarning")
    try:
        spec = api("load_spec")(config)
        if formulation is not None:
            spec = dataclasses.replace(spec, formulation=formulation)
        if plugins:
            spec = dataclasses.replace(spec, plugins=(*spec.plugins, *plugins))
    except (OcbounceError, TypeError, ValueError, AttributeError, KeyError) as e:
        # a config that does not describe a sweep (e.g. parameters = "n_vel", not a table)
        raise CommandError(f"invalid sweep config {config}: {e}", ExitCode.INVALID_INPUT) from e
    try:
        with warnings.catch_warnings(record=True) as notes:
            warnings.simplefilter("always", OutputWarning)
            df = api("sweep")(spec, out, scheduler=scheduler, n_jobs=jobs, overwrite=overwrite)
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
    _sweep_failures(df, n_ok)


def _sweep_failures(df: Any, n_ok: int) -> None:
    """Exit with ``NOT_SUCCESSFUL`` when no run completed or some run errored, naming the
    first such run."""
    retry = df[df.status.isin(api("RETRIED"))] if len(df) else df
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
@click.option("--data", type=click.Path(exists=True, path_type=Path),
              default=None, help="Fit to this per-impact table (CSV or Parquet, or a trial "
              "folder written by simulate --out) instead of Table 3.")
@click.option("--column", "columns", multiple=True, metavar="NAME=COLUMN[UNIT]",
              help="Map a data column, with its unit, e.g. --column impact_time=t_imp[ms] "
                   "(names: impact_time, apex, height_error, period, racket_velocity, "
                   "condition, gravity; units: s, ms, m, cm, mm, m/s, cm/s, mm/s; default "
                   "SI).")
@click.option("--units", "units", multiple=True, metavar="NAME=UNIT",
              help="--data fit: the unit of a column, e.g. --units apex=cm (as COLUMN[UNIT] "
                   "of --column).")
@click.option("--parameters", default="n_vel", show_default=True,
              help="Comma-separated parameters to fit: n_vel, n_pos, signal_noise (or c); "
                   "with --data also the cost weights (w_energy, w_rest_coefficient, ...).")
@click.option("--seed", "seed_text", default=None, metavar="SEED[,SEED...]",
              help="Table 3 fit: one fit per seed (default 0,1,2); --data fit: the root seed "
                   "(simulations, bootstrap, goodness of fit; default 0).")
@click.option("--seeds", "old_seeds", default=None, hidden=True,
              help="Deprecated spelling of --seed.")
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
@click.option("--gof-replicates", default=199, show_default=True, type=int,
              help="--data fit: data sets simulated at the estimate for the goodness of fit "
                   "(0: no check).")
@click.option("--alpha", default=0.01, show_default=True, type=float,
              help="--data fit: level of the goodness of fit; below it the fit is a misfit "
                   "(exit status 7).")
@click.option("--max-time", default=None, type=float,
              help="--data fit: wall-time limit (s); past it the fit stops (status "
                   "time_limit, exit status 1).")
@_formulation_option()
@_OVERWRITE
@_library_errors
def fit_cmd(out: Path, data: Path | None, columns: tuple[str, ...], units: tuple[str, ...],
            parameters: str, seed_text: str | None, old_seeds: str | None, bootstrap: int,
            refit: str, measures: str | None, weights: tuple[str, ...], impacts: int | None,
            gravity: str | None, params: tuple[str, ...], jobs: int | None,
            gof_replicates: int, alpha: float, max_time: float | None, formulation: str,
            overwrite: bool) -> None:
    """Fit model parameters: to the human SDs of HE and T (Table 3), or with --data to a
    per-impact recording (see docs/fitting.md), with bootstrap confidence intervals and a
    goodness-of-fit check.

    A progress bar shows on a terminal (stderr); elsewhere the command is quiet until the
    result table. --data exits with status 7 when the model does not describe the data
    (goodness-of-fit p-value below --alpha), 1 when the fit failed or ran out of --max-time.
    """
    seeds = _fit_seeds(seed_text, old_seeds, "0" if data is not None else "0,1,2")
    if data is not None:
        if len(seeds) != 1:
            raise _error(ProblemError("seed", ",".join(map(str, seeds)), "must be one seed "
                                      "for a --data fit"))
        _fit_data_cmd(out, data, _FitDataOptions(
            columns=columns, units=units, parameters=parameters, seed=seeds[0],
            bootstrap=bootstrap, refit=refit, measures=measures, weights=weights,
            impacts=impacts, gravity=gravity, params=params, jobs=jobs,
            gof_replicates=gof_replicates, alpha=alpha, max_time=max_time,
            formulation=formulation), overwrite)
        return
    reference = api("get_formulation")(formulation).reference or {}
    if not reference:
        raise _error(ProblemError("formulation", formulation, "has no reference data to fit",
                                  "fit a recording with --data"))
    gravities = tuple(g.strip() for g in gravity.split(",")) if gravity else tuple(reference)
    for g in gravities:  # the fit compares with the reference data, which has these only
        if g not in reference:
            raise _error(ProblemError("gravity", g, "must be a condition of the reference "
                                      f"data: {', '.join(reference)}"))
    n = 846 if impacts is None else impacts
    seed_key = ",".join(map(str, seeds))
    try:
        folder = api("OutputFolder")(out, "fit", {"parameters": parameters, "seeds": seed_key,
                                           "impacts": n, "gravity": ",".join(gravities),
                                           "formulation": formulation, "params": list(params)},
                              seed=seed_key, overwrite=overwrite)  # before the fits
        res = api("fit_noise")(tuple(p.strip() for p in parameters.split(",")),
                        gravities=gravities, seeds=seeds, impacts=n, n_jobs=jobs,
                        formulation=formulation,
                        build_options=_key_values(params, "--param"))
        write_csv = api("write_csv")
        with folder.write() as stage:
            write_csv(stage / "fit.csv", res.fits)
            write_csv(stage / "fit_summary.csv", res.table)
    except (*_INPUT_ERRORS, ValueError, OutputError) as e:
        raise _error(e) from e
    click.echo(res.table.to_string(index=False))


def _fit_seeds(text: str | None, old: str | None, default: str) -> tuple[int, ...]:
    """``--seed`` (one seed or several, comma-separated); ``--seeds``, its old spelling,
    still read, with a note."""
    if old is not None:
        click.echo("note: --seeds is deprecated; use --seed (one seed or several, "
                   "comma-separated)", err=True)
        if text is not None:
            raise _error(ProblemError("seeds", old, "is also given by --seed"))
        text = old
    text = default if text is None else text
    try:
        return tuple(int(s) for s in text.split(","))
    except ValueError:
        raise _error(ProblemError("seed", text, "must be an integer or comma-separated "
                                  "integers")) from None


@dataclasses.dataclass(frozen=True)
class _FitDataOptions:
    """The options of ``fit --data`` as the command line gives them."""

    columns: tuple[str, ...]
    units: tuple[str, ...]
    parameters: str
    seed: int
    bootstrap: int
    refit: str
    measures: str | None
    weights: tuple[str, ...]
    impacts: int | None
    gravity: str | None
    params: tuple[str, ...]
    jobs: int | None
    gof_replicates: int
    alpha: float
    max_time: float | None
    formulation: str


def _text_pairs(items: tuple[str, ...], what: str) -> dict[str, str]:
    """``NAME=TEXT`` pairs, the text as it is (a column name or a unit)."""
    out = {}
    for item in items:
        k, sep, v = item.partition("=")
        if not sep or not k.strip():
            raise click.BadParameter(f"expected NAME=VALUE, got {item!r}", param_hint=what)
        out[k.strip().replace("-", "_")] = v.strip()
    return out


def _fit_data_cmd(out: Path, data: Path, o: _FitDataOptions, overwrite: bool) -> None:
    """``fit --data``: :func:`ocbounce.studies.fitting.fit_data`, its tables written to ``out``."""
    write_csv, write_text = api("write_csv"), api("write_text")
    names = [p.strip() for p in o.parameters.split(",") if p.strip()]
    mapping, units = _text_pairs(o.columns, "--column"), _text_pairs(o.units, "--units")
    w = _key_values(o.weights, "--weight")
    spec = {"data": str(data), "columns": mapping, "parameters": names, "seed": o.seed,
            "bootstrap": o.bootstrap, "refit": o.refit, "measures": o.measures, "weights": w,
            "impacts": o.impacts, "gravity": o.gravity, "params": list(o.params),
            "formulation": o.formulation}
    if units or o.gof_replicates != 199 or o.alpha != 0.01 or o.max_time is not None:
        spec.update(units=units, gof_replicates=o.gof_replicates, alpha=o.alpha,
                    max_time=o.max_time)  # (absent at their defaults: older folders match)
    try:
        folder = api("OutputFolder")(out, "fit", spec, seed=o.seed, overwrite=overwrite)
        res = api("fit_data")(
            data, names, formulation=o.formulation, columns=mapping, units=units,
            gravity=None if o.gravity is None else _gravity(o.gravity),
            measures=[m.strip() for m in o.measures.split(",")] if o.measures else None,
            weights=w, impacts=o.impacts, bootstrap=o.bootstrap, refit=o.refit, seed=o.seed,
            n_jobs=o.jobs, build_options=_key_values(o.params, "--param"),
            gof_replicates=o.gof_replicates, alpha=o.alpha, max_time=o.max_time)
        gof = (res.gof.summary(list(res.settings["conditions"]), res.settings["measures"])
               if res.gof is not None else None)
        with folder.write() as stage:
            write_csv(stage / "fit.csv", res.table)
            write_csv(stage / "fit_measures.csv", res.measures)
            write_csv(stage / "fit_bootstrap.csv", res.bootstrap)
            write_text(stage / "fit.json", json.dumps(
                {"status": res.status, "message": res.message, "objective": res.objective,
                 "evaluations": res.evaluations, "goodness_of_fit": gof,
                 "settings": res.settings}, indent=2, default=str))
    except (*_INPUT_ERRORS, ValueError, OutputError) as e:
        raise _error(e) from e
    click.echo(res.table.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    click.echo(f"objective J = {res.objective:.4g} after {res.evaluations} evaluations; "
               f"status {res.status}{': ' + res.message if res.message else ''}")
    if res.gof is not None and res.status == "fitted":
        click.echo("goodness of fit: " + res.gof.verdict(list(res.settings["conditions"]),
                                                         res.settings["measures"]))
    if res.status == "misfit":
        sys.exit(ExitCode.POOR_FIT)
    if not res.success:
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
@_PLUGIN
@_formulation_option()
@_OVERWRITE
@_library_errors
def reproduce_cmd(out: Path, gravity: str, impacts: int, seed: int, jobs: int | None,
                  no_ablation: bool, params: tuple[str, ...], figure_formats: str,
                  plugins: tuple[str, ...], formulation: str, overwrite: bool) -> None:
    """Reproduce Table 3 and Figs 5-10 of Ronsse, Wei & Sternad (2010), beside the human data
    (or another formulation's conditions, beside its reference data if it has any).

    Runs every gravity condition in parallel processes and writes the tables, the figures and a
    Markdown report stating the options that produced the numbers and which fidelity targets
    are met (those needing reference data are skipped, with a note, without it).
    """
    try:
        rep = api("reproduce")(out, gravity=gravity, impacts=impacts, seed=seed, n_jobs=jobs,
                               ablation=not no_ablation, formulation=formulation,
                               plugins=plugins,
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
