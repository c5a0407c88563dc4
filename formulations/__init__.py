"""Problem statements built on :mod:`ocbounce`; ``ronsse2010`` is the paper's formulation."""

from . import ronsse2010

__all__ = ["ronsse2010"]
