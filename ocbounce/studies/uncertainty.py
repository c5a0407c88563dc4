"""How sure a reproduction's numbers are: bootstrap intervals of the model's measures, and the
impacts a fidelity verdict needs.

The model's SDs and means per condition come from a few hundred simulated impacts; they scatter
from seed to seed. :func:`bootstrap_intervals` gives their 95 % percentile-bootstrap intervals
(resampling the impacts of the trial, seeded, so a reproduction gives the same intervals), and
:func:`sampling_warnings` says which verdicts a run has too few impacts for.

The rule (:func:`impacts_needed`): a verdict "within a relative tolerance ``tol``" is only
meaningful when the 95 % sampling half-width of the measure is at most half the tolerance
(a measure in the middle of the band then cannot be pushed across its edge by sampling alone):

* an SD from ``n`` independent samples has a relative half-width ``1.96 / sqrt(2 (n - 1))``,
  so it needs ``n >= 1 + (2 x 1.96 / tol)^2 / 2`` (124 impacts for 25 %);
* a mean of samples whose coefficient of variation is ``CV`` has a relative half-width
  ``1.96 CV / sqrt(n)``, so it needs ``n >= (2 x 1.96 CV / tol)^2`` (207 impacts for 3 % at
  the CV of 11 % of the period at g1).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

__all__ = ["bootstrap_intervals", "impacts_needed", "sampling_warnings", "BOOTSTRAP_RESAMPLES",
           "INTERVAL_MEASURES", "Z95"]

Z95 = 1.959963984540054
"""The two-sided 95 % quantile of the standard normal distribution."""

BOOTSTRAP_RESAMPLES = 2000
"""Resamples of the impacts per interval."""

INTERVAL_MEASURES = ("sd_he_mm", "mean_he_mm", "mean_period_ms", "sd_period_ms")
"""The measures :func:`bootstrap_intervals` gives intervals for (as the metrics of
:mod:`ocbounce.results.metrics`: 1000 x the SD, ``ddof=1``, or the mean)."""


def _statistic(x: NDArray, measure: str) -> NDArray:
    """The measure of each row of resampled values (m or s in, mm or ms out)."""
    return 1e3 * (x.std(axis=-1, ddof=1) if measure.startswith("sd_") else x.mean(axis=-1))


def bootstrap_intervals(height_errors: Sequence[float], periods: Sequence[float],
                        seed: np.random.SeedSequence | int, *,
                        resamples: int = BOOTSTRAP_RESAMPLES, level: float = 0.95
                        ) -> dict[str, tuple[float, float]]:
    """95 % percentile-bootstrap intervals of the SD and mean of HE (mm) and of the period T
    (ms) of one trial.

    Parameters
    ----------
    height_errors
        HE of each impact the measures use (m, Eq 2).
    periods
        T between successive impacts (s).
    seed
        The resampling's seed (the same seed, the same intervals).
    resamples, level
        Bootstrap resamples and the interval's coverage.

    Returns
    -------
    dict
        ``measure -> (low, high)`` for :data:`INTERVAL_MEASURES`.
    """
    rng = np.random.default_rng(seed)
    out: dict[str, tuple[float, float]] = {}
    q = (100 * (1 - level) / 2, 100 * (1 + level) / 2)
    for measure in INTERVAL_MEASURES:
        x = np.asarray(height_errors if "_he_" in measure else periods, dtype=float)
        if x.size < 3:
            out[measure] = (math.nan, math.nan)
            continue
        idx = rng.integers(0, x.size, size=(resamples, x.size))
        lo, hi = np.percentile(_statistic(x[idx], measure), q)
        out[measure] = (float(lo), float(hi))
    return out


def impacts_needed(target: Mapping[str, Any], summary: pd.DataFrame) -> int | None:
    """Impacts per condition a verdict on ``target`` needs (the rule of the module), or
    ``None`` when the rule does not apply (a target that is not a relative tolerance on an SD
    or a mean of the summary)."""
    measure, tol = target.get("measure", ""), target.get("tolerance")
    if target.get("kind") != "reference" or not tol or tol <= 0:
        return None
    if measure.startswith("sd_"):
        return math.ceil(1 + (2 * Z95 / tol) ** 2 / 2)
    if measure.startswith("mean_"):
        sd = "sd_" + measure.removeprefix("mean_")
        if sd not in summary or measure not in summary:
            return None
        cv = (summary[sd] / summary[measure].abs()).max()
        return math.ceil((2 * Z95 * cv / tol) ** 2) if np.isfinite(cv) else None
    return None


def sampling_warnings(targets: Mapping[str, Mapping[str, Any]], summary: pd.DataFrame,
                      n_used: int) -> dict[str, str]:
    """``target -> warning`` for each fidelity target whose verdict needs more impacts per
    condition than the ``n_used`` the measures used (see :func:`impacts_needed`)."""
    out = {}
    for name, t in targets.items():
        need = impacts_needed(t, summary)
        if need is not None and n_used < need:
            out[name] = (f"{n_used} impacts per condition are too few for this verdict: it "
                         f"needs >= {need} (95 % sampling half-width <= half the "
                         f"{100 * t['tolerance']:g} % tolerance)")
    return out
