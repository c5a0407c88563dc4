"""The options of a simulated trial (:func:`ocbounce.simulation.driver.simulate`), checked once."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from ocbounce._validate import _is_real
from ocbounce.backends.base import DEFAULT_BACKEND
from ocbounce.errors import ProblemError

__all__ = ["SimulationOptions", "Seed", "check_seed"]


@dataclass(frozen=True)
class SimulationOptions:
    """Options of :func:`simulate` (see there)."""

    impacts: int = 846
    controller: str = DEFAULT_BACKEND
    feedback: Literal["full", "open_loop"] = "full"
    replan: Literal["horizon_end", "hold"] = "horizon_end"
    replan_window: float | None = 0.05
    drop_height: float = 0.8
    open_loop_target: tuple[float, float] | None = None
    perturbations: Mapping[int, float] = field(default_factory=dict)
    record_series: bool = True
    controller_options: Mapping[str, Any] = field(default_factory=dict)
    max_replans: int = 20
    subject: Literal["certainty_equivalent", "optimal"] = "certainty_equivalent"

    def __post_init__(self) -> None:
        if not (_is_int(self.impacts) and self.impacts >= 1):
            raise ProblemError("impacts", self.impacts, "must be a positive integer")
        if self.feedback not in ("full", "open_loop"):
            raise ProblemError("feedback", self.feedback, "must be 'full' or 'open_loop'")
        if self.replan not in ("horizon_end", "hold"):
            raise ProblemError("replan", self.replan, "must be 'horizon_end' or 'hold'")
        if not (_is_real(self.drop_height) and math.isfinite(self.drop_height)):
            raise ProblemError("drop_height", self.drop_height, "must be a finite height (m)")
        if self.replan_window is not None and not (
                _is_real(self.replan_window) and math.isfinite(self.replan_window)
                and self.replan_window > 0):
            raise ProblemError("replan_window", self.replan_window,
                               "must be a positive time (s) or None")
        if self.open_loop_target is not None:
            t = self.open_loop_target
            if not (isinstance(t, (tuple, list, np.ndarray)) and len(t) == 2
                    and all(_is_real(x) and math.isfinite(x) for x in t)):
                raise ProblemError("open_loop_target", t,
                                   "must be (position, velocity), two finite numbers (m, m/s)")
            if self.feedback != "open_loop":
                raise ProblemError("open_loop_target", t, "is used only with "
                                   "feedback='open_loop' (the full feedback plans each target)")
        if not isinstance(self.record_series, (bool, np.bool_)):
            raise ProblemError("record_series", self.record_series, "must be True or False")
        if self.subject not in ("certainty_equivalent", "optimal"):
            raise ProblemError("subject", self.subject,
                               "must be 'certainty_equivalent' or 'optimal'")
        if not (_is_int(self.max_replans) and self.max_replans >= 0):
            raise ProblemError("max_replans", self.max_replans, "must be a whole number >= 0")


Seed = int | np.random.SeedSequence | np.random.Generator | None
"""What :func:`simulate` takes as ``seed``."""


def check_seed(seed: Any) -> Seed:
    """``seed`` if it is a seed of :func:`simulate`: ``None``, a whole number ``>= 0`` (a
    Python or NumPy integer, returned as an ``int``), a :class:`numpy.random.SeedSequence` or
    a :class:`numpy.random.Generator`.

    Raises
    ------
    ProblemError
        Naming ``seed`` for anything else: a bool (``True`` is not a seed), a float, a string,
        a negative number, a sequence.
    """
    if seed is None or isinstance(seed, (np.random.SeedSequence, np.random.Generator)):
        return seed
    if _is_int(seed) and seed >= 0:
        return int(seed)
    what = ("a bool is not a seed" if isinstance(seed, (bool, np.bool_)) else
            "a negative number is not a seed" if _is_int(seed) else
            f"a {type(seed).__name__} is not a seed")
    raise ProblemError("seed", seed, "must be None, a whole number >= 0, a "
                       "numpy.random.SeedSequence or a numpy.random.Generator", what)


# --------------------------------------------------------------------------------------------


def _is_int(x: Any) -> bool:
    """A whole number, not a bool."""
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))

