"""The simulated trial: the two-layer controller over many impacts (driver, compiled loop,
Python reference loop).

Imports backends, results, numerics, the statement and the ground floor."""

from ocbounce.results.trial import Trial
from ocbounce.simulation.driver import simulate

__all__ = ["Trial", "simulate"]
