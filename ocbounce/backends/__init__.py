"""Solver backends. Importing this package registers the built-in ones (``lqg`` first)."""

from .base import (
    Backend,
    available_backends,
    get_backend,
    make_options,
    register_backend,
    registered_backends,
)
from .collocation import CollocationBackend, CollocationOptions  # noqa: I001 (order = preference)
from .lqg import LQGBackend, LQGOptions

__all__ = [
    "Backend",
    "register_backend",
    "available_backends",
    "registered_backends",
    "get_backend",
    "make_options",
    "LQGBackend",
    "LQGOptions",
    "CollocationBackend",
    "CollocationOptions",
]
