"""Where a study's runs go: local worker processes (loky) or a dask.distributed cluster.

The workers are fresh interpreters: they know the registrations of ocbounce itself, of the
entry points (:mod:`ocbounce.registry`) and of the study's plug-in modules, which each
imports before its first run (:func:`prepare`); :func:`check_reach` refuses, in the parent and
before the first run, any other registration the study uses.
"""

from __future__ import annotations

import importlib.util
import sys
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, CancelledError, wait
from types import ModuleType
from typing import Any

import numpy as np

from ocbounce import registry
from ocbounce.backends.base import backend_origin
from ocbounce.errors import ProblemError
from ocbounce.results.metrics import metric_origins
from ocbounce.statement.formulation import formulation_origin, get_formulation

__all__ = ["check_reach", "prepare", "local_engine", "dask_engine", "connect",
           "check_scheduler", "check_jobs", "SCHEDULER_TIMEOUT_S"]

SCHEDULER_TIMEOUT_S = 10
"""Seconds a dask scheduler has to answer."""

Failed = Callable[[Mapping[str, Any], str, BaseException], dict[str, Any]]
"""``failed(run, status, exception) -> row``: the row of a run the engine lost."""

def _one_line(text: Any) -> str:
    return " ".join(str(text).split())


def prepare(plugins: Sequence[str], environment: Any = None) -> None:
    """In a worker, before a run: import the study's plug-in modules (once per process).
    ``environment``: what the pool was started in (see :func:`_environment`), unused here."""
    registry.import_plugins(plugins)


def _environment() -> tuple:
    """What a worker's registrations depend on besides the plug-ins: ``sys.path`` and the
    entry points known here."""
    return (tuple(sys.path), tuple((k, tuple(sorted(registry.entry_points(k))))
                                   for k in registry.GROUPS))


def missing_metrics(expected: Sequence[str]) -> list[str]:
    """The metrics of ``expected`` (the parent's) that this process has not registered."""
    known = metric_origins()
    return [m for m in expected if m not in known]


def check_reach(formulation: str, plugins: Sequence[str], backends: Sequence[str] = ()
                ) -> None:
    """Refuse, in the parent and before the first run, a registration the workers would not
    make: the formulation, the backends and every registered metric must come from ocbounce,
    an entry point or a module of ``plugins`` (see :func:`ocbounce.registry.reach`).

    Raises
    ------
    ProblemError
        Naming the registration (``metric='...'``, ``formulation='...'``, ``backend='...'``),
        the module it was made in, and the ways to make it reach the workers.
    """
    used = [("formulation", formulation, formulation_origin(formulation)),
            *(("backend", b, backend_origin(b)) for b in backends),
            *(("metric", m, o) for m, o in metric_origins().items())]
    # the workers import the formulation's module too, when they look the formulation up
    module = getattr(get_formulation(formulation), "module", None)
    imported = (module.__name__,) if isinstance(module, ModuleType) else ()
    registry.reach(used, (*plugins, *imported))


def check_scheduler(scheduler: Any) -> None:
    """Refuse, before any work, a scheduler without dask.distributed or of the wrong type."""
    if scheduler is None:
        return
    if importlib.util.find_spec("distributed") is None:
        raise ProblemError("scheduler", scheduler, "needs dask.distributed, which is not "
                           "installed", 'pip install "ocbounce[dist]", or run without a '
                           "scheduler (local processes)")
    from distributed import Client

    if not (isinstance(scheduler, Client) or (isinstance(scheduler, str)
                                              and scheduler.strip())):
        raise ProblemError("scheduler", scheduler, "must be an address such as "
                           "'tcp://host:8786' or a distributed.Client")


def connect(scheduler: Any) -> tuple[Any, bool]:
    """The dask client for ``scheduler`` (and whether this call opened it), or ``None``."""
    if scheduler is None:
        return None, False
    check_scheduler(scheduler)
    from distributed import Client

    if isinstance(scheduler, Client):
        return scheduler, False
    try:
        return Client(scheduler, timeout=f"{SCHEDULER_TIMEOUT_S}s"), True
    except (ValueError, TypeError) as e:
        raise ProblemError("scheduler", scheduler, f"is not a dask scheduler address "
                           f"({_one_line(e)[:160]})", "e.g. tcp://host:8786") from None
    except (OSError, TimeoutError) as e:
        raise ProblemError("scheduler", scheduler, f"no dask scheduler answered there within "
                           f"{SCHEDULER_TIMEOUT_S} s ({type(e).__name__}: "
                           f"{_one_line(e)[:160]})", "start one with `dask scheduler`, or run "
                           "without a scheduler (local processes)") from None


def check_jobs(n_jobs: Any) -> None:
    """Refuse an ``n_jobs`` that is not an integer >= 1 or None."""
    if n_jobs is not None and not (isinstance(n_jobs, (int, np.integer))
                                   and not isinstance(n_jobs, bool) and n_jobs >= 1):
        raise ProblemError("n_jobs", n_jobs, "must be an integer >= 1 or None (every core)")


def local_engine(todo: Sequence[dict[str, Any]], spec_data: Mapping[str, Any], jobs: int,
                 fn: Callable[..., dict[str, Any]], failed: Failed) -> Iterator[dict[str, Any]]:
    """Rows of ``fn(spec_data, run)`` for the runs ``todo`` in local processes, at most
    ``jobs`` in flight, as they finish: when a worker dies, the runs in flight are
    ``failed(run, "worker_died", e)`` and the rest go on in a fresh pool."""
    from joblib.externals.loky import get_reusable_executor
    from joblib.externals.loky.process_executor import BrokenProcessPool

    queue = deque(todo)
    inflight: dict[Any, dict[str, Any]] = {}
    # a pool started in another environment (sys.path, entry points, plug-ins) is not reused
    start = {"initializer": prepare, "initargs": (tuple(spec_data.get("plugins", ())),
                                                  _environment())}
    ex = get_reusable_executor(max_workers=jobs, **start)
    try:
        while queue or inflight:
            while queue and len(inflight) < jobs:
                r = queue.popleft()
                try:
                    fut = ex.submit(fn, spec_data, r)
                except (BrokenProcessPool, RuntimeError):
                    ex = get_reusable_executor(max_workers=jobs, **start)
                    fut = ex.submit(fn, spec_data, r)
                inflight[fut] = r
            done, _ = wait(list(inflight), return_when=FIRST_COMPLETED)
            broken = False
            for fut in done:
                r = inflight.pop(fut)
                try:
                    row = fut.result()
                except BrokenProcessPool as e:
                    broken = True
                    row = failed(r, "worker_died", e)
                except Exception as e:
                    row = failed(r, "error", e)
                yield row
            if broken:
                ex = get_reusable_executor(max_workers=jobs, **start)
    except BaseException:  # interrupted (or the consumer stopped): stop the workers too
        for fut in inflight:
            fut.cancel()
        ex.shutdown(wait=False, kill_workers=True)
        raise


def dask_engine(todo: Sequence[dict[str, Any]], spec_data: Mapping[str, Any], client: Any,
                fn: Callable[..., dict[str, Any]], failed: Failed) -> Iterator[dict[str, Any]]:
    """Rows of ``fn(spec_data, run)`` for the runs ``todo`` on a dask cluster, as they
    finish (a lost worker's runs are ``failed(run, "worker_died", e)``)."""
    from distributed import as_completed
    from distributed.scheduler import KilledWorker

    futures = client.map(fn, [spec_data] * len(todo), todo, pure=False)
    by_key = {f.key: r for f, r in zip(futures, todo, strict=True)}
    try:
        for fut in as_completed(futures):
            r = by_key[fut.key]
            try:
                row = fut.result()
            except KilledWorker as e:
                row = failed(r, "worker_died", e)
            except (Exception, CancelledError) as e:
                row = failed(r, "worker_died" if isinstance(e, (OSError, CancelledError))
                              else "error", e)
            yield row
    except BaseException:
        client.cancel(futures)
        raise
