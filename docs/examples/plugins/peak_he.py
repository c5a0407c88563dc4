"""A metric: the largest |height error| of a trial (mm). One file; the decorator registers it."""

import numpy as np

from ocbounce.results.metrics import TrialData, register_metric


@register_metric("peak_he_mm", "mm", "largest |height error| over the trial")
def peak_he_mm(d: TrialData) -> float:
    return 1e3 * float(np.max(np.abs(d.height_errors)))
