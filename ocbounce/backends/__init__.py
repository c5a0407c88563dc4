"""Solver backends. Importing this package registers the built-in ones (``lqg`` first).

A backend is one module: a :class:`Backend` subclass with its options dataclass and its
:class:`Capabilities`, decorated with :func:`register_backend`; a built-in one is also imported
below (one line), which sets its place in the registry.
"""

from ocbounce.backends.base import (
    DEFAULT_BACKEND,
    Backend,
    Capabilities,
    NoiseHandling,
    available_backends,
    capability_table,
    get_backend,
    make_options,
    register_backend,
    registered_backends,
    solve,
)

# isort: off
# import order = registry order = preference
from ocbounce.backends.lqg import LQGBackend, LQGOptions
from ocbounce.backends.collocation import CollocationBackend, CollocationOptions
from ocbounce.backends.osqp import OSQPBackend, OSQPOptions, ShrinkingHorizonMPC
from ocbounce.backends.cvxpy_qp import CvxpyBackend, CvxpyOptions
# isort: on

__all__ = [
    "solve",
    "Backend",
    "Capabilities",
    "NoiseHandling",
    "DEFAULT_BACKEND",
    "register_backend",
    "available_backends",
    "registered_backends",
    "get_backend",
    "make_options",
    "capability_table",
    "LQGBackend",
    "CvxpyBackend",
    "CvxpyOptions",
    "LQGOptions",
    "CollocationBackend",
    "CollocationOptions",
    "OSQPBackend",
    "OSQPOptions",
    "ShrinkingHorizonMPC",
]
