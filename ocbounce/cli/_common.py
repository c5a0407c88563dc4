"""What the commands share: the group, the library's API looked up when a command runs,
errors as one line with their exit code, logging, and the parsing of ``NAME=VALUE``.

Nothing here imports the solvers: ``ocbounce --help`` and a command's ``--help`` load click
and the ground floor only; each command imports what it needs when it runs, through
:func:`api` (one table of the names the commands use, and their modules).
"""

from __future__ import annotations

import functools
import importlib
import logging
import sys
from collections.abc import Callable
from typing import Any

import click

from ocbounce import registry
from ocbounce.errors import (
    BackendNotFound,
    BackendUnavailable,
    OcbounceError,
    OutputError,
    ProblemError,
    UnsupportedProblem,
)
from ocbounce.exitcodes import ExitCode

API: dict[str, str] = {
    "DEFAULT_BACKEND": "ocbounce.backends.base", "available_backends": "ocbounce.backends",
    "get_backend": "ocbounce.backends", "registered_backends": "ocbounce.backends",
    "option_table": "ocbounce.backends.base", "solve": "ocbounce.backends",
    "get_formulation": "ocbounce.statement.formulation",
    "available_formulations": "ocbounce.statement.formulation",
    "select_conditions": "ocbounce.statement.formulation",
    "OutputFolder": "ocbounce.outputs", "OutputWarning": "ocbounce.outputs",
    "check_writable": "ocbounce.outputs", "make_folder": "ocbounce.outputs",
    "write_csv": "ocbounce.outputs", "write_text": "ocbounce.outputs",
    "simulate": "ocbounce.simulation.driver",
    "compare": "ocbounce.studies.comparison", "write_report": "ocbounce.studies.comparison",
    "sweep": "ocbounce.studies.sweep", "load_spec": "ocbounce.studies.sweep",
    "RETRIED": "ocbounce.studies.sweep", "fit_noise": "ocbounce.studies.sweep",
    "fit_data": "ocbounce.studies.fitting", "reproduce": "ocbounce.studies.reproduce",
    "compile_seconds": "ocbounce.numerics.jit",
}
"""The library names the commands use, and the module of each (imported on first use)."""


def api(name: str) -> Any:
    """The library object ``name`` of :data:`API`, its module imported now (looked up at each
    call, so that a test's replacement of it is seen)."""
    return getattr(importlib.import_module(API[name]), name)


def compile_seconds() -> float:
    """Seconds this process has spent compiling kernels
    (:func:`ocbounce.numerics.jit.compile_seconds`). The first call imports the account, which
    counts from then on: call it before the work whose compilation it is to measure."""
    return float(api("compile_seconds")())


_INPUT_ERRORS = (ProblemError, BackendNotFound, BackendUnavailable, UnsupportedProblem,
                 TypeError)


log = logging.getLogger("ocbounce")
"""The package's logger; the CLI's ``--quiet``/``--verbose`` set its level."""


#: ``--quiet`` / default / ``-v`` / ``-vv``: the level of the ``ocbounce`` logger.
_LEVELS = {-1: logging.ERROR, 0: logging.WARNING, 1: logging.INFO, 2: logging.DEBUG}


class _ClickHandler(logging.Handler):
    """Log records as one line each on the standard error of the running command (above
    the progress bars, through ``tqdm.write``, while a bar may be shown)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            bars = sys.modules.get("tqdm")
            if bars is not None:
                bars.tqdm.write(self.format(record), file=sys.stderr)
            else:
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
        ctx = click.get_current_context(silent=True)
        own = {p.name: p for p in (ctx.command.params if ctx is not None else ())}
        if key in own and own[key].opts:  # a name with an option of its own
            flag = max(own[key].opts, key=len)
            raise click.BadParameter(f"{key} has its own option: use {flag} {v.strip()} "
                                     f"instead of {what} {item}", param_hint=what)
        out[key] = _parse_value(v.strip())
    return out


_OVERWRITE = click.option(
    "--overwrite", is_flag=True,
    help="Replace an existing --out folder whole, even if it holds another run's files.")


_REGISTRIES: dict[str, tuple[str, str, str]] = {
    "backend": ("registered_backends", "get_backend", "ocbounce.backends"),
    "formulation": ("available_formulations", "get_formulation",
                    "ocbounce.statement.formulation"),
}
"""Per registry kind: the :data:`API` names that list it and look a name up, and the module
that holds it."""


class RegistryChoice(click.Choice):
    """A ``click.Choice`` among the names of a registry (``"backend"`` or ``"formulation"``),
    case-insensitive, read when used, so that plug-ins appear.

    The help lists the names the entry points declare (the built-ins and installed plug-ins:
    reading them imports no solver) and those registered in this process; a value is matched
    against the full registry, and a name that is not in it gets the library's own refusal
    (:class:`~ocbounce.errors.BackendNotFound`, :class:`~ocbounce.errors.ProblemError`: the
    known names and the closest one) and the exit code of an input error.

    Parameters
    ----------
    kind
        The registry.
    separator
        With ``","``: a comma-separated list of names, each checked (returned joined by
        ``","``, each in its registered spelling).
    """

    def __init__(self, kind: str, separator: str | None = None) -> None:
        if kind not in _REGISTRIES:
            raise ValueError(f"no registry {kind!r}; known: {', '.join(_REGISTRIES)}")
        self.kind, self.separator = kind, separator
        super().__init__((), case_sensitive=False)

    @property  # type: ignore[override]
    def choices(self) -> tuple[str, ...]:
        """The names known without importing the solvers (see the class docstring)."""
        names = dict.fromkeys(registry.entry_points(self.kind))
        listing, _, module = _REGISTRIES[self.kind]
        if module in sys.modules:  # loaded already: its registrations are cheap
            names.update(dict.fromkeys(api(listing)()))
        return tuple(names)

    @choices.setter
    def choices(self, value: Any) -> None:  # click.Choice.__init__ sets it; it is computed
        pass

    def get_metavar(self, param: click.Parameter, ctx: click.Context) -> str | None:
        if self.separator is None:
            return super().get_metavar(param, ctx)
        return f"[{'|'.join(self.choices)}][{self.separator}...]"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None
                ) -> Any:
        if not isinstance(value, str):
            return value
        if self.separator is None:
            return self._one(value, param)
        names = [self._one(v.strip(), param) for v in value.split(self.separator) if v.strip()]
        if not names:
            raise CommandError(f"invalid {param.name if param else self.kind}={value!r}: names "
                               f"no {self.kind}", ExitCode.INVALID_INPUT)
        return self.separator.join(names)

    def _one(self, value: str, param: click.Parameter | None) -> str:
        listing, lookup, _ = _REGISTRIES[self.kind]
        known = [*dict.fromkeys([*registry.entry_points(self.kind), *api(listing)()])]
        for name in known:  # the registered spelling of a name given in any case
            if name.casefold() == value.strip().casefold():
                return name
        try:
            found = api(lookup)(value.strip())
        except (ProblemError, BackendNotFound, BackendUnavailable) as e:
            err = _error(e)
            name = param.name if param is not None else None
            if name and name not in err.message:  # the refusal names the option it came by
                err.message = f"invalid {name}={value!r}: {err.message}"
            raise err from e
        return str(found.name)


def _formulation_name(ctx: click.Context, param: click.Parameter, value: str | None
                      ) -> str | None:
    """``--formulation``: a known formulation (an unknown name is refused with the closest
    known one) or None."""
    if value is None:
        return None
    try:
        return api("get_formulation")(value.strip()).name
    except ProblemError as e:
        raise _error(e) from e


def _formulation_option(default: str | None = "ronsse2010") -> Callable[..., Any]:
    return click.option(
        "--formulation", "-F", default=default, show_default=default is not None,
        type=RegistryChoice("formulation"), callback=_formulation_name,
        help="Formulation (a module of the formulations package)"
             + ("" if default else "; default: the config's") + ".")


_QUIET_HELP = "Print errors only: no progress bars, no warnings."
_VERBOSE_HELP = "Log what is being done (-v: steps and timings, -vv: debug)."


def _set_verbosity(ctx: click.Context, quiet: bool, verbose: int) -> None:
    """Add ``--quiet``/``--verbose`` given at one level (before or after the subcommand) to
    those of the other, and set the level of the ``ocbounce`` logger."""
    obj = ctx.find_root().ensure_object(dict)
    obj["quiet"] = bool(obj.get("quiet")) or bool(quiet)
    obj["verbose"] = int(obj.get("verbose", 0)) + int(verbose)
    if obj["quiet"] and obj["verbose"]:
        raise click.UsageError("--quiet and --verbose exclude each other", ctx=ctx)
    obj["verbosity"] = -1 if obj["quiet"] else obj["verbose"]
    _configure_logging(obj["verbosity"])


def _verbosity_option(ctx: click.Context, param: click.Parameter, value: Any) -> None:
    """The callback of a subcommand's ``-q``/``-v`` (given after the subcommand's name)."""
    if value:
        _set_verbosity(ctx, param.name == "quiet" and bool(value),
                       int(value) if param.name == "verbose" else 0)


class _Group(click.Group):
    """The command group: every subcommand also takes ``-q/--quiet`` and ``-v/--verbose``,
    so that they work after the subcommand's name as before it."""

    def add_command(self, cmd: click.Command, name: str | None = None) -> None:
        have = {o for p in cmd.params for o in (*getattr(p, "opts", ()),
                                                *getattr(p, "secondary_opts", ()))}
        if not have & {"--quiet", "-q"}:
            cmd.params.append(click.Option(["--quiet", "-q"], is_flag=True, expose_value=False,
                                           callback=_verbosity_option, help=_QUIET_HELP))
        if not have & {"--verbose", "-v"}:
            cmd.params.append(click.Option(["--verbose", "-v"], count=True, expose_value=False,
                                           callback=_verbosity_option, help=_VERBOSE_HELP))
        super().add_command(cmd, name)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="ocbounce")
@click.option("--quiet", "-q", is_flag=True, help=_QUIET_HELP)
@click.option("--verbose", "-v", count=True, help=_VERBOSE_HELP)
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
    "ocbounce") to stderr: --quiet shows errors only, -v and -vv more (before or after the
    command's name).
    """
    ctx.ensure_object(dict).update(quiet=False, verbose=0)
    _set_verbosity(ctx, quiet, verbose)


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
    conditions = api("get_formulation")(formulation).conditions
    if isinstance(gravity, str):
        return gravity if gravity in conditions else None
    for name, g in conditions.items():
        if g == gravity:
            return name
    return None


def _gravity_text(g: float, condition: str | None) -> str:
    return f"{g:g} m/s^2" + (f" (condition {condition}, Table 1)" if condition else "")
