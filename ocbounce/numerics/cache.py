"""The one cache of what is built once per symbolic statement (compiled CasADi functions of its
plant, cost and constraints, a backend's model of a horizon).

A statement is keyed by the identity of its objects (``id`` of the symbols, the plant, the
constraints, ...). An entry keeps those objects alive, so that their ids cannot be reused while
the entry exists; the least recently used entry is dropped first.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any, Generic, TypeVar

__all__ = ["StatementCache"]

V = TypeVar("V")


class StatementCache(Generic[V]):
    """A bounded, thread-safe map ``statement key -> value`` (least recently used dropped).

    Parameters
    ----------
    maxsize
        Entries kept.
    """

    def __init__(self, maxsize: int = 64) -> None:
        self.maxsize = maxsize
        self._entries: OrderedDict[Hashable, tuple[V, Any]] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: Hashable, make: Callable[[], V], owners: Any) -> V:
        """The value of ``key``, made by ``make()`` on a miss and stored with ``owners`` (the
        objects whose ids are in ``key``) kept alive."""
        with self._lock:
            hit = self._entries.get(key)
            if hit is not None:
                self._entries.move_to_end(key)
                return hit[0]
        value = make()
        with self._lock:
            self._entries[key] = (value, owners)
            while len(self._entries) > self.maxsize:
                self._entries.popitem(last=False)
        return value

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._entries

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()
