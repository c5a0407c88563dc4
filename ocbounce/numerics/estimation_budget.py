"""The memory budget of the estimation layer: the bytes the arrays of
:mod:`ocbounce.numerics.estimation` hold at once, derived from its code, and the refusal of a
statement past a budget before anything is allocated."""

from __future__ import annotations

import os

import numpy as np
from numpy.typing import NDArray

from ocbounce.errors import ProblemError
from ocbounce.numerics.discretize import CycleGrid
from ocbounce.statement.sensing import ObservationModel, delay_steps

__all__ = ["MOMENT_ARRAYS", "SYSTEM_ARRAYS", "MEMORY_FRACTION", "estimation_memory",
           "physical_memory", "check_memory"]

MOMENT_ARRAYS = 4
"""``(N, n, n)``-sized arrays of the moments of one forward pass (``(N + 1, 2n, 2n)``)."""

SYSTEM_ARRAYS = 5
"""``(N, n, n)``-sized arrays of one horizon's system and pass data: ``A``, ``W`` and
``process_cov`` of the :class:`AugmentedSystem`, ``Fx`` and ``Wxx`` of ``_pass_data`` (the
factor ``Fs`` it slices them from is a sixth while it runs, freed before the moments are
allocated)."""


def estimation_memory(n: int, n_steps: int, m: int = 1, starts: int = 1) -> int:
    """Bytes of the ``(N, n, n)``-sized arrays the estimation of horizons up to ``n_steps``
    steps holds at once, on an augmented state of size ``n`` (``m`` inputs).

    Derived from the code: the system and pass data of the horizon being solved
    (:data:`SYSTEM_ARRAYS`, the stage weights and factors are ``(n + m)``-sized), the moments of
    its iterate (:data:`MOMENT_ARRAYS`, one buffer reused by every pass), those of the best
    result kept by the horizon search, and with ``starts > 1`` those of the best start. Small
    arrays (per-step vectors, the gains, ``n x n`` work matrices) are left out.
    """
    unit = 8 * (n_steps + 1) * n * n
    wide = 8 * (n_steps + 1) * (n + m) * (n + m)
    kept = 2 + (1 if starts > 1 else 0)
    return int(3 * unit + 2 * wide + kept * MOMENT_ARRAYS * unit)


def physical_memory() -> int | None:
    """The machine's physical memory (bytes) from ``os.sysconf``, ``None`` where unknown."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


MEMORY_FRACTION = 0.25
"""Default memory budget of an estimation: this fraction of :func:`physical_memory`."""


def check_memory(observation: ObservationModel, grid: CycleGrid, horizons: NDArray, *,
                 limit: float | None = None, starts: int = 1) -> int:
    """The bytes :func:`estimation_memory` predicts for ``horizons`` of ``grid`` with
    ``observation``, refused past ``limit`` bytes (default :data:`MEMORY_FRACTION` of
    :func:`physical_memory`; no check where that is unknown).

    Raises
    ------
    ProblemError
        Naming the delay parameter (e.g. ``sensory_delay``), the grid step and the GiB.
    """
    d = delay_steps(observation.delay, grid.dt, observation.delay_parameter)
    n_x = observation.n_plant
    n = grid.model.n_z + d * n_x
    need = estimation_memory(n, int(np.max(horizons)), 1, starts)
    if limit is None:
        phys = physical_memory()
        limit = None if phys is None else MEMORY_FRACTION * phys
    if limit is not None and need > limit:
        gib = 2.0 ** 30
        raise ProblemError(
            observation.delay_parameter, observation.delay,
            f"needs {need / gib:.3g} GiB for the estimator at dt={grid.dt:g} s ({d} delay "
            f"steps: an augmented state of {n}, horizons up to {int(np.max(horizons))} "
            f"steps), more than the budget of {limit / gib:.3g} GiB",
            "shorten the delay, use a coarser dt, or raise memory_limit (GiB)")
    return need
