r"""The goodness of fit of :func:`~ocbounce.studies.fitting.fit_data`: the fit's objective
against its null distribution, from the model's own data sets at the estimate.

At the estimate :math:`\hat\theta`, ``R`` data sets are simulated (each with its own seed, the
same number of impacts per condition as the data, ``drop_first`` dropped). The data's
measures :math:`d` and the replicates' :math:`d^{(1)}, \dots, d^{(R)}` are then scored alike,
each by the objective of the fit against the mean of the *other* ``R`` data sets:

.. math:: Q^{(k)} = \frac{1}{n}\sum_{c}\sum_{m} w_m
    \left(\frac{d^{(k)}_{cm} - \bar d^{(-k)}_{cm}}{\sigma_{cm}}\right)^2

(:math:`d^{(0)} = d`; the fit's weights and scales, fixed, so that they need not be exact
for the test to hold its level). Were :math:`\hat\theta` not fitted to the data, the data
and the replicates would be exchangeable, and :math:`p = (1 + \#\{Q^{(r)} \ge Q^{(0)}\}) /
(R + 1)` exact; fitted, the test is conservative by the parameters adjusted. A fit with
:math:`p < \alpha` is a misfit.

The model's measures are the replicates' mean, not the fit's own simulation
:math:`s(\hat\theta)`: with common random numbers the objective :math:`J(\theta)` is rough
(a new :math:`\theta` re-times the cycles, so the same draws land elsewhere), and its minimum
matches the data by chance as well as by :math:`\theta`; :math:`J` itself would stand far
below its null and the test would lose its power.

Per condition and measure, the data's standardized residual is
:math:`z_{cm} = (d_{cm} - \bar d_{cm}) / SD(d_{cm})` over the replicates. Data sets of more
than ``cap`` impacts are represented by replicates of ``cap`` impacts, their deviations from
the replicates' mean scaled by :math:`\sqrt{cap/n}` (each measure's sampling error falls as
:math:`1/\sqrt{n}`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ocbounce.errors import ProblemError

__all__ = ["GoodnessOfFit", "goodness_of_fit", "check_gof_options"]


@dataclass(frozen=True)
class GoodnessOfFit:
    """The fit's objective against the model's own data sets at the estimate.

    Attributes
    ----------
    objective
        The data's :math:`Q^{(0)}`: the fit's objective against the replicates' mean.
    null
        :math:`Q^{(r)}` of each replicate that completed.
    p_value
        :math:`(1 + \\#\\{Q^{(r)} \\ge Q^{(0)}\\}) / (R + 1)` over those replicates.
    alpha
        The level: ``p_value < alpha`` is a misfit.
    replicates
        Replicates simulated (some may have lost the ball; ``len(null)`` completed).
    z, null_mean, null_sd
        Per condition and measure (conditions x measures): the data's standardized residual
        against the replicates' mean and SD of that measure.
    """

    objective: float
    null: NDArray
    p_value: float
    alpha: float
    replicates: int
    z: NDArray
    null_mean: NDArray
    null_sd: NDArray

    @property
    def passed(self) -> bool:
        """True unless the p-value is below ``alpha``."""
        return not self.p_value < self.alpha

    def summary(self, conditions: Sequence[str], measures: Sequence[str]) -> dict:
        """JSON-serializable: the objective, p-value, level, replicates, the null's quantiles
        and the largest standardized residual."""
        i, j = np.unravel_index(int(np.nanargmax(np.abs(self.z))), self.z.shape) \
            if np.isfinite(self.z).any() else (0, 0)
        q = np.quantile(self.null, [0.5, 0.95, 0.99]) if self.null.size else [np.nan] * 3
        return {"objective": self.objective, "p_value": self.p_value, "alpha": self.alpha,
                "passed": self.passed, "replicates": self.replicates,
                "completed": int(self.null.size),
                "null_quantiles": {"0.5": float(q[0]), "0.95": float(q[1]),
                                   "0.99": float(q[2])},
                "largest_z": {"condition": conditions[i], "measure": measures[j],
                              "z": float(self.z[i, j])}}

    def verdict(self, conditions: Sequence[str], measures: Sequence[str]) -> str:
        """One line: the objective against its null, and the worst measure."""
        s = self.summary(conditions, measures)
        worst = s["largest_z"]
        return (f"Q = {self.objective:.4g} against {s['completed']} of the model's own data sets "
                f"at the estimate (median {s['null_quantiles']['0.5']:.3g}, 99 % "
                f"{s['null_quantiles']['0.99']:.3g}): p = {self.p_value:.3g} "
                f"{'<' if not self.passed else '>='} alpha {self.alpha:g}; largest residual "
                f"{worst['measure']} at {worst['condition']}, z = {worst['z']:.2f}")


def check_gof_options(replicates: object, alpha: object) -> tuple[int, float]:
    """``replicates`` (0: no check, else enough for a p-value below ``alpha``) and ``alpha``
    in (0, 1), checked."""
    if isinstance(alpha, bool) or not (isinstance(alpha, (int, float)) and 0 < alpha < 1):
        raise ProblemError("alpha", alpha, "must be a level in (0, 1)")
    if isinstance(replicates, bool) or not isinstance(replicates, (int, np.integer)) \
            or replicates < 0:
        raise ProblemError("gof_replicates", replicates, "must be a whole number >= 0 "
                           "(0: no goodness-of-fit check)")
    need = int(np.ceil(1 / alpha))  # p >= 1 / (R + 1): R >= 1/alpha reaches p < alpha
    if 0 < replicates < need:
        raise ProblemError("gof_replicates", int(replicates), f"must be >= {need} to reach a "
                           f"p-value below alpha = {alpha:g}", "or 0 for no check")
    return int(replicates), float(alpha)


def goodness_of_fit(objective: Callable[[NDArray, NDArray], float], d: NDArray,
                    sims: NDArray, alpha: float, scale: NDArray | None = None) -> GoodnessOfFit:
    """The test of the module docstring.

    Parameters
    ----------
    objective
        ``J(s, d)`` of the fit (the model's measures ``s`` against data measures ``d``).
    d
        The data's measures (conditions x measures).
    sims
        The replicates' measures (replicates x conditions x measures; NaN rows for replicates
        that did not complete).
    alpha
        The level.
    scale
        Per condition, :math:`\\sqrt{cap/n}` for a data set larger than its replicates (1
        otherwise).
    """
    ok = np.isfinite(sims).all(axis=(1, 2))
    reps = sims[ok]
    if scale is not None and reps.size:
        mean = reps.mean(axis=0)
        reps = mean + (reps - mean) * np.asarray(scale)[None, :, None]
    R = reps.shape[0]
    if R < 2:
        nan = np.full_like(d, np.nan)
        return GoodnessOfFit(objective=float("nan"), null=np.empty(0), p_value=float("nan"),
                             alpha=alpha, replicates=int(len(sims)), z=nan, null_mean=nan,
                             null_sd=nan)
    pooled = np.concatenate([d[None], reps])  # k = 0: the data
    others = (pooled.sum(axis=0)[None] - pooled) / R  # the mean of the other R data sets
    Q = np.array([objective(others[k], pooled[k]) for k in range(R + 1)])
    mu, sd = reps.mean(axis=0), reps.std(axis=0, ddof=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (d - mu) / sd
    return GoodnessOfFit(objective=float(Q[0]), null=Q[1:],
                         p_value=float((1 + np.sum(Q[1:] >= Q[0])) / (R + 1)), alpha=alpha,
                         replicates=int(len(sims)), z=z, null_mean=mu, null_sd=sd)
