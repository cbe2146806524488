"""A bounded least-recently-used cache with hit / miss counts, for per-stage caches of computed values.

The predict stage keeps three (decoded images, processed pixels, vision-tower features: kept_lib.vlm);
each computes its misses in one batched call, which is why :meth:`LRUCache.get_or_compute_many` exists
beside :meth:`LRUCache.get_or_compute`. ``functools.lru_cache`` fits neither: it caches a function's arguments (here
images and models, unhashable or too heavy to hold), counts nothing per stage, and cannot batch misses.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable, Sequence
from typing import Generic, TypeVar

K = TypeVar("K", bound=Hashable)
V = TypeVar("V")


class LRUCache(Generic[K, V]):
    """At most ``max_items`` values by key; the least recently used one is evicted first."""

    def __init__(self, max_items: int) -> None:
        if max_items < 1:
            raise ValueError(f"max_items must be >= 1, got {max_items}")
        self.max_items = max_items
        self._items: OrderedDict[K, V] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, key: object) -> bool:
        return key in self._items

    def _put(self, key: K, value: V) -> None:
        self._items[key] = value
        if len(self._items) > self.max_items:
            self._items.popitem(last=False)

    def get_or_compute(self, key: K, compute: Callable[[], V]) -> V:
        """The cached value of ``key``, or ``compute()`` stored under it."""
        if key in self._items:
            self.hits += 1
            self._items.move_to_end(key)
            return self._items[key]
        self.misses += 1
        value = compute()
        self._put(key, value)
        return value

    def get_or_compute_many(self, keys: Sequence[K | None], compute: Callable[[list[int]], Sequence[V]]) -> list[V]:
        """One value per key, computing every miss in one call.

        Args:
            keys: a key per item; None = an item that cannot be cached (always computed, never stored).
            compute: ``compute(positions)`` gets the position in ``keys`` of the first occurrence of each
                missing key (and of each None) and returns their values in that order.

        A key twice in ``keys`` is computed once (the second counts as a hit).
        """
        out: list[V | None] = [None] * len(keys)
        todo: dict[object, list[int]] = {}  # key (or a unique stand-in for a None key) -> positions
        for i, key in enumerate(keys):
            if key is not None and key in self._items:
                self.hits += 1
                self._items.move_to_end(key)
                out[i] = self._items[key]
            elif key is not None and key in todo:
                self.hits += 1
                todo[key].append(i)
            else:
                self.misses += 1
                todo[key if key is not None else (_UNCACHED, i)] = [i]
        if todo:
            values = compute([positions[0] for positions in todo.values()])
            if len(values) != len(todo):
                raise ValueError(f"compute returned {len(values)} values for {len(todo)} missing keys")
            for (key, positions), value in zip(todo.items(), values):
                for i in positions:
                    out[i] = value
                if not (isinstance(key, tuple) and len(key) == 2 and key[0] is _UNCACHED):
                    self._put(key, value)  # type: ignore[arg-type]
        return out  # type: ignore[return-value]


_UNCACHED = object()  # marks the stand-in key of an item that is not cached
