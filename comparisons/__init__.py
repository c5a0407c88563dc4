"""Scripted studies; run each as ``python -m comparisons.<name> --out DIR``."""
