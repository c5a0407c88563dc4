"""Solver backends (``lqg`` first, the default).

A backend is one module: a :class:`Backend` subclass with its options dataclass and its
:class:`Capabilities`, decorated with :func:`register_backend`; a built-in one is also an entry
point of the group ``ocbounce.backends`` (``pyproject.toml``), whose order is the registry's
order of preference. ``lqg``, the default, is imported here; the others when first used.
"""

import importlib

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
from ocbounce.backends.lqg import LQGBackend, LQGOptions  # the default: registered first

_LAZY = {  # the other built-ins load on first use (their entry points keep the preference order)
    "CollocationBackend": "collocation", "CollocationOptions": "collocation",
    "OSQPBackend": "osqp", "OSQPOptions": "osqp", "ShrinkingHorizonMPC": "osqp",
    "CvxpyBackend": "cvxpy_qp", "CvxpyOptions": "cvxpy_qp",
}


def __getattr__(name: str) -> object:
    """The classes of the built-in backends other than ``lqg``, imported when first asked for
    (``import ocbounce`` does not pay for scipy.sparse, OSQP or cvxpy)."""
    if name in _LAZY:
        module = importlib.import_module(f"ocbounce.backends.{_LAZY[name]}")
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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
