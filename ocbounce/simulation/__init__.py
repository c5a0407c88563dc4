"""The simulated trial: the two-layer controller over many impacts (driver, compiled loop,
Python reference loop).

Imports backends, results, numerics, the statement and the ground floor."""

from ocbounce.simulation.driver import Trial, simulate

__all__ = ["Trial", "simulate"]
