"""Results: solutions and their checks, files, trials, metrics and plots, for a plant of any size.

Imports numerics, the statement and the ground floor; never a backend."""
