"""Numerics: the grid and horizon rules, ZOH discretization, the Riccati recursion, the NLP
transcription, the estimator and the compiled kernels.

Imports the statement and the ground floor."""
