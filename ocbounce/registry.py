"""Plug-ins: the entry points of the registries and the modules a study's workers import.

Three registries take plug-ins: formulations (:mod:`ocbounce.statement.formulation`), backends
(:mod:`ocbounce.backends.base`) and metrics (:mod:`ocbounce.results.metrics`). A plug-in
reaches them in one of two ways, both of which reach the worker processes of a parallel
``sweep`` or ``reproduce`` too:

- an **entry point** of an installed distribution, in the group of its registry::

      [project.entry-points."ocbounce.formulations"]
      my_task = "my_package.my_task"            # a module with build(), or a Formulation
      [project.entry-points."ocbounce.backends"]
      dense = "my_package.dense:DenseBackend"   # a Backend class
      [project.entry-points."ocbounce.metrics"]
      sd_ratio = "my_package.metrics:sd_ratio"  # a function decorated with register_metric

  A registry loads the entry point of a name when that name is asked for (the metric
  registry loads all of its group when the metrics are listed); an entry point that cannot
  be loaded is a :class:`~ocbounce.errors.ProblemError` naming it, raised only then.
- a **plug-in module** named in a study's ``plugins = ["my_module", ...]``: every worker
  imports it before its first run (and so runs its ``register_*`` calls).

A registration made anywhere else (in the ``__main__`` script, or a module no worker imports)
is refused by a parallel study before its first run, naming it (:func:`reach`).
"""

from __future__ import annotations

import importlib
import importlib.metadata
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ocbounce.errors import ProblemError

__all__ = ["GROUPS", "entry_points", "load_entry_point", "import_plugins", "check_plugins",
           "caller_module", "reachable", "reach", "ENTRY_POINT"]

GROUPS = {"formulation": "ocbounce.formulations", "backend": "ocbounce.backends",
          "metric": "ocbounce.metrics"}
"""The entry-point group of each registry."""

ENTRY_POINT = "<entry point>"
"""The origin of a registration loaded from an entry point (every process finds it)."""

BUILTIN = ("ocbounce",)
"""The package whose registrations every worker makes (it imports it to run at all)."""


def _source_entry_points() -> dict[str, dict[str, str]]:
    """The entry points of the ``pyproject.toml`` beside the package (a source checkout whose
    installed metadata predates them: an editable install refreshed by ``pip install -e .``)."""
    path = Path(__file__).resolve().parents[1] / "pyproject.toml"
    try:
        import tomllib
    except ImportError:  # pragma: no cover - Python 3.10
        import tomli as tomllib
    try:
        with open(path, "rb") as f:
            project = tomllib.load(f).get("project", {})
    except (OSError, ValueError):
        return {}
    if project.get("name") != "ocbounce":
        return {}
    return dict(project.get("entry-points", {}))


def _own_groups() -> set[str]:
    try:
        eps = importlib.metadata.distribution("ocbounce").entry_points
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover - not installed
        return set()
    return {ep.group for ep in eps}


_CACHE: dict[str, dict[str, importlib.metadata.EntryPoint]] = {}


def entry_points(kind: str) -> dict[str, importlib.metadata.EntryPoint]:
    """``name -> EntryPoint`` of the group of the registry ``kind`` (see :data:`GROUPS`).

    The installed distributions' entry points; ocbounce's own come from its metadata, or from
    its ``pyproject.toml`` when the installed metadata lacks the group.
    """
    if not _CACHE:  # one scan of the installed distributions for the three groups
        everything = importlib.metadata.entry_points()
        own = _own_groups()
        source = None
        for k, group in GROUPS.items():
            found = {ep.name: ep for ep in everything.select(group=group)}
            if group not in own:
                source = _source_entry_points() if source is None else source
                for name, value in source.get(group, {}).items():
                    found.setdefault(name, importlib.metadata.EntryPoint(name, value, group))
            _CACHE[k] = found
    return dict(_CACHE[kind])


def clear_cache() -> None:
    """Forget the entry points read (after installing a distribution in this process)."""
    _CACHE.clear()


def load_entry_point(kind: str, name: str) -> Any:
    """The object of the entry point ``name`` of the registry ``kind``.

    Raises
    ------
    ProblemError
        Naming ``kind``, ``name`` and the entry point when it cannot be loaded (its module
        missing or failing, its attribute absent).
    """
    ep = entry_points(kind)[name]
    try:
        return ep.load()
    except Exception as e:  # a missing module, an error while importing it, no attribute
        raise ProblemError(kind, name, f"is declared by the entry point {ep.value!r} (group "
                           f"{ep.group}) but cannot be loaded: {type(e).__name__}: {e}",
                           "install the distribution that provides it, or remove the entry "
                           "point") from None


def check_plugins(plugins: Any) -> tuple[str, ...]:
    """``plugins`` as a tuple of module names (a list of dotted identifiers)."""
    if isinstance(plugins, str) or not isinstance(plugins, Sequence):
        raise ProblemError("plugins", plugins, "must be a list of module names",
                           'e.g. plugins = ["my_metrics"]')
    for p in plugins:
        if not (isinstance(p, str) and p and all(s.isidentifier() for s in p.split("."))):
            raise ProblemError("plugins", p, "must be a module name (dotted identifiers)")
    return tuple(plugins)


def import_plugins(plugins: Sequence[str]) -> None:
    """Import each plug-in module (once per process: later calls find it imported).

    Raises
    ------
    ProblemError
        Naming the module that cannot be imported and why.
    """
    for name in check_plugins(plugins):
        if name in sys.modules:
            continue
        try:
            importlib.import_module(name)
        except Exception as e:
            raise ProblemError("plugins", name, f"cannot be imported: {type(e).__name__}: {e}",
                               "a plug-in module must be importable in every worker (on its "
                               "sys.path, e.g. through PYTHONPATH or an installed package)"
                               ) from None


def caller_module(depth: int = 2) -> str:
    """``__name__`` of the module of the frame ``depth`` levels up (the one registering)."""
    frame = sys._getframe(depth)
    return str(frame.f_globals.get("__name__", "__main__"))


def reachable(origin: str, plugins: Sequence[str] = ()) -> bool:
    """Whether a fresh worker process makes a registration made by the module ``origin``:
    an entry point, ocbounce's own modules, or a plug-in module (or a submodule of one)."""
    if origin == ENTRY_POINT:
        return True
    return any(origin == p or origin.startswith(p + ".") for p in (*BUILTIN, *plugins))


def reach(registrations: Sequence[tuple[str, str, str]], plugins: Sequence[str]) -> None:
    """Refuse registrations ``(kind, name, origin)`` that a fresh worker would not make.

    Raises
    ------
    ProblemError
        Naming the first such registration, where it was made, and the two ways to fix it.
    """
    for kind, name, origin in registrations:
        if not reachable(origin, plugins):
            where = "the __main__ script" if origin == "__main__" else f"module {origin!r}"
            hint = (f"add {origin!r} to plugins" if origin != "__main__" else
                    "move the registration into a module and name it in plugins")
            raise ProblemError(kind, name, f"is registered in {where}, which the worker "
                               "processes do not import, so they would not know it",
                               f"{hint} (plugins=[...]), declare an entry point in the group "
                               f"{GROUPS[kind]}, or run with one job")
