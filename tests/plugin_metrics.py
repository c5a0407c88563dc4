"""A plug-in module of the tests (imported by name through a study's ``plugins``): it
registers one metric, the number of impacts a trial's measures use."""

from ocbounce.results.metrics import TrialData, register_metric


@register_metric("impacts_used", "1", "impacts the measures use (a test plug-in)")
def impacts_used(d: TrialData) -> float:
    return float(len(d.impacts))
