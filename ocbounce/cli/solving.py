"""The commands of one cycle and one trial: ``backends``, ``solve``, ``simulate``."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import click

from ocbounce.cli._common import (
    _INPUT_ERRORS,
    _OVERWRITE,
    ExitCode,
    OcbounceError,
    OutputError,
    ProblemError,
    RegistryChoice,
    _condition_name,
    _error,
    _formulation_option,
    _gravity,
    _gravity_text,
    _key_values,
    _library_errors,
    _noise_hint,
    api,
    compile_seconds,
    log,
    main,
)

__all__ = ["backends_cmd", "solve_cmd", "simulate_cmd", "solve_json", "SOLVE_JSON_UNITS"]


@main.command("backends")
def backends_cmd() -> None:
    """List the registered solver backends: whether each can run here, what it handles
    (its declared capabilities) and its options (name, type, default, meaning).

    Pass an option to a backend with `ocbounce solve --backend NAME -o name=value`.
    """
    avail = set(api("available_backends")())
    option_table = api("option_table")
    for name in api("registered_backends")():
        try:
            be = api("get_backend")(name)
        except ProblemError as e:  # an entry point that cannot be loaded
            click.echo(f"{name:12s} {'unloadable':12s} {e}")
            continue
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
    "cost_terms": "1 (dimensionless)", "setup_time": "s", "solve_time": "s", "compile_time": "s",
    "signal_noise": "1 (dimensionless)",
}


def _timings(sol: Any, compiled: float) -> tuple[float, float]:
    """``(setup, solve)`` seconds of a solution without the ``compiled`` seconds of kernel
    compilation they include (taken from the solve first, where the kernels run)."""
    solve = max(sol.solve_time - compiled, 0.0)
    rest = compiled - (sol.solve_time - solve)
    return max(sol.setup_time - rest, 0.0), solve


def solve_json(problem: Any, sol: Any, condition: str | None, compiled: float = 0.0) -> dict:
    """The ``solve --json`` object: every number in SI units (see :data:`SOLVE_JSON_UNITS`,
    also under the key ``units``), with the problem, the gravity, the status and the
    timings. ``impact_time`` is T*, in seconds from the last impact; ``deterministic`` is
    true when the cycle has no signal-dependent noise (``--deterministic`` or
    ``-p signal_noise=0``). ``setup_time`` and ``solve_time`` leave out the ``compile_time``
    of the kernels compiled during the solve (the first run after installing)."""
    s = sol.summary()
    setup, solve = _timings(sol, compiled)
    return {
        "problem": problem.name, "condition": condition,
        "gravity": float(problem["gravity"]),
        "deterministic": float(problem["signal_noise"]) == 0.0,
        "signal_noise": float(problem["signal_noise"]),
        "backend": s["backend"], "status": s["status"], "success": s["success"],
        "message": s["message"], "impact_time": s["impact_time"], "cost": s["cost"],
        "cost_terms": s["cost_terms"], "setup_time": setup, "solve_time": solve,
        "compile_time": compiled, "units": dict(SOLVE_JSON_UNITS),
    }


def _solve_text(problem: Any, sol: Any, condition: str | None, compiled: float = 0.0
                ) -> list[str]:
    """The text report of ``solve``: what T* is measured from, the gravity with its value,
    the cost by term with what each term is, and the timings without the compilation of
    the kernels (given apart when there was one)."""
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
    setup, solve = _timings(sol, compiled)
    lines.append(f"setup/solve  {setup * 1e3:.1f} ms / {solve * 1e3:.1f} ms"
                 + (f" (+ {compiled:.1f} s compiling kernels once)" if compiled > 0 else ""))
    return lines


@main.command("solve")
@click.option("--backend", "-b", default=None, type=RegistryChoice("backend"),
              help="Solver backend, any case (see `ocbounce backends`; default: the first, "
                   "ocbounce.backends.base.DEFAULT_BACKEND).")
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
              help="Also write the optimal trajectory (time, the plant's states and inputs) to "
                   "this CSV (whole, and only when the solve succeeds; an existing file is "
                   "refused unless --overwrite).")
@click.option("--overwrite", is_flag=True, help="Replace an existing --trajectory file.")
@_formulation_option()
@_library_errors
def solve_cmd(backend: str, gravity: str, deterministic: bool, params: tuple[str, ...],
              options: tuple[str, ...], as_json: bool, trajectory: Path | None,
              overwrite: bool, formulation: str) -> None:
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
    backend = backend or api("DEFAULT_BACKEND")
    g = _gravity(gravity)
    overrides = _key_values(params, "--param")
    if deterministic:
        if overrides.get("signal_noise", 0) != 0:
            raise _error(ProblemError("signal_noise", overrides["signal_noise"],
                                      "must be 0 with --deterministic"))
        overrides["signal_noise"] = 0.0
    try:
        if trajectory is not None:  # before the solve
            if (trajectory.exists() or trajectory.is_symlink()) and not overwrite:
                raise OutputError(f"--trajectory {trajectory} exists; pass --overwrite to "
                                  "replace it, or choose another file")
            api("check_writable")(trajectory.parent)
        problem = api("get_formulation")(formulation).build(gravity=g, **overrides)
        compiled = compile_seconds()  # the library logs the solve (start, status, timing)
        sol = api("solve")(problem, backend, **_key_values(options, "--option"))
        compiled = compile_seconds() - compiled
        if trajectory is not None and sol.success:
            api("write_csv")(api("make_folder")(trajectory.parent) / trajectory.name,
                             sol.to_dataframe())
            log.info("wrote %s", trajectory)
        elif trajectory is not None:
            click.echo(f"no trajectory written to {trajectory}: the solve ended "
                       f"{sol.status.name.lower()}", err=True)
    except (*_INPUT_ERRORS, OutputError) as e:
        raise _error(_noise_hint(e)) from e
    condition = _condition_name(g, formulation)
    if as_json:
        click.echo(json.dumps(solve_json(problem, sol, condition, compiled)))
    else:
        click.echo("\n".join(_solve_text(problem, sol, condition, compiled)))
    if not sol.success:
        sys.exit(ExitCode.NOT_SUCCESSFUL)


@main.command("simulate")
@click.option("--gravity", "-g", default="9.81", show_default=True,
              help="Gravity in m/s^2, or a condition name g1..g7.")
@click.option("--impacts", "-n", default=846, show_default=True, type=int,
              help="Number of impacts to simulate.")
@click.option("--seed", default=0, show_default=True, type=int, help="Random seed.")
@click.option("--controller", default=None, type=RegistryChoice("backend"),
              help="Backend whose closed-loop controller plans the cycles (one that declares "
                   "a controller: see `ocbounce backends`; default: "
                   "ocbounce.backends.base.DEFAULT_BACKEND).")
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
    controller = controller or api("DEFAULT_BACKEND")
    try:
        folder = None if out is None else api("OutputFolder")(  # before the simulation
            out, "simulate", {"formulation": formulation, "gravity": gravity,
                              "impacts": impacts, "seed": seed,
                              "controller": controller, "feedback": feedback,
                              "params": list(params), "table": table}, seed=seed,
            overwrite=overwrite, needs=[("pyarrow", "parquet tables", "pip install pyarrow, "
                                         "or use --table csv")] if table == "parquet" else [])
        tr = api("simulate")(formulation, gravity=_gravity(gravity), impacts=impacts, seed=seed,
                      controller=controller, feedback=feedback,
                      **_key_values(params, "--param"))
    except _INPUT_ERRORS as e:
        raise _error(e) from e
    m = tr.metrics() if len(tr.impacts) > 9 else {}
    if folder is not None:
        try:
            with folder.write() as stage:
                tr.save(stage, table=table)
                api("write_text")(stage / "metrics.json", json.dumps(m, indent=2))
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
