"""The one convention for compiled kernels, and the account of their compilation.

A kernel is a plain function decorated once, where it is defined, with :func:`kernel`
(``numba.njit`` with ``cache=True``, ``nogil=True`` and ``error_model="numpy"``: a division by
zero gives inf/NaN, which the callers check). Nothing rewrites module globals. numba compiles a
kernel on its first call and keeps the machine code on disk, in :func:`cache_dir`; a later
process loads it from there. ``NUMBA_CACHE_DIR`` moves that directory.

The first compilation in a process is announced once, on the ``ocbounce`` logger and on
standard error ("compiling numerical kernels once, cached in DIR"), and the time spent compiling
is counted (:func:`compile_seconds`), so that a caller can report its own time without it.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numba
from numba.core import event

__all__ = ["kernel", "cache_dir", "cache_place", "compile_seconds", "compile_breakdown", "announce"]

F = TypeVar("F", bound=Callable[..., Any])

_OPTIONS = dict(cache=True, nogil=True, error_model="numpy")
log = logging.getLogger("ocbounce")


def kernel(fn: F | None = None, *, inline: bool = False) -> Any:
    """Compile ``fn`` with numba on its first call (and cache it on disk).

    Parameters
    ----------
    fn
        The kernel, a function of numbers and arrays.
    inline
        Inline it into the compiled kernels that call it (``inline="always"``): for the small
        steps of a loop, where a call would cost more than its body. It is a trade, measured:
        inlining the steps of the simulation's cycle doubles the compilation of a first fully
        observed trial (15 -> 30 CPU seconds) and runs the trial with a sensory channel 1.6x
        faster (its compiled cycle calls them at every step); the lq kernels' inlining costs
        no measurable compilation.
    """
    opts = dict(_OPTIONS, **({"inline": "always"} if inline else {}))

    def wrap(f: F) -> Any:
        return numba.njit(**opts)(f)

    return wrap if fn is None else wrap(fn)


def cache_dir() -> Path | None:
    """Where numba keeps the compiled kernels: ``NUMBA_CACHE_DIR`` if set, else ``None``: the
    ``__pycache__`` folders beside the package's modules (:func:`cache_place` says it in
    words)."""
    configured = os.environ.get("NUMBA_CACHE_DIR") or numba.config.CACHE_DIR
    return Path(configured) if configured else None


def cache_place() -> str:
    """:func:`cache_dir` in words, for messages."""
    where = cache_dir()
    if where is not None:
        return str(where)
    return f"the __pycache__ folders of {Path(__file__).resolve().parent.parent}"


class _Account(event.Listener):
    """Counts the seconds numba spends compiling the package's kernels, kernel by kernel."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.depth = 0
        self.started = 0.0
        self.total = 0.0
        self.by_kernel: dict[str, float] = defaultdict(float)
        self.starts: dict[tuple[int, str], float] = {}
        self.announced = False

    @staticmethod
    def _ours(ev: event.Event) -> str | None:
        disp = ev.data.get("dispatcher") if isinstance(ev.data, dict) else None
        fn = getattr(disp, "py_func", None)
        mod = getattr(fn, "__module__", "") or ""
        if mod.startswith("ocbounce."):
            return f"{mod}.{fn.__name__}"
        return None

    def on_start(self, ev: event.Event) -> None:
        name = self._ours(ev)
        with self.lock:
            now = time.perf_counter()
            if self.depth == 0:
                self.started = now
            self.depth += 1
            if name is not None:
                self.starts[(id(ev.data["dispatcher"]), name)] = now
                if not self.announced:
                    self.announced = True
                    announce()

    def on_end(self, ev: event.Event) -> None:
        name = self._ours(ev)
        with self.lock:
            now = time.perf_counter()
            self.depth = max(self.depth - 1, 0)
            if self.depth == 0:
                self.total += now - self.started
            if name is not None:
                t0 = self.starts.pop((id(ev.data["dispatcher"]), name), now)
                self.by_kernel[name] += now - t0


_ACCOUNT = _Account()
event.register("numba:compile", _ACCOUNT)


def announce() -> None:
    """Say once that the kernels compile now (log record and a line on standard error)."""
    msg = f"compiling numerical kernels once, cached in {cache_place()}"
    log.info(msg)
    if os.environ.get("OCBOUNCE_QUIET_COMPILE", "") not in ("1", "true", "yes"):
        print(msg, file=sys.stderr, flush=True)


def compile_seconds() -> float:
    """Seconds this process has spent compiling kernels (outermost compilations only)."""
    with _ACCOUNT.lock:
        return _ACCOUNT.total


def compile_breakdown() -> dict[str, float]:
    """Seconds of compilation by kernel (inclusive of the kernels each one compiled first)."""
    with _ACCOUNT.lock:
        return dict(sorted(_ACCOUNT.by_kernel.items(), key=lambda kv: -kv[1]))
