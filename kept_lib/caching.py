"""A bounded least-recently-used cache with hit / miss counts, for per-stage caches of computed values.

The predict stage keeps three (decoded images, processed pixels, vision-tower features: kept_lib.vlm),
fine-tuning two (kept_lib.finetune.encoding) and the encoder one (decoded frames: kept_lib.video_encoder.data);
each computes its misses in one batched call, which is why :meth:`LRUCache.get_or_compute_many` exists
beside :meth:`LRUCache.get_or_compute`. ``functools.lru_cache`` fits neither: it caches a function's arguments (here
images and models, unhashable or too heavy to hold), counts nothing per stage, cannot batch misses, and
bounds entries by count where these must be bounded by bytes (a 504x280 frame's pixels are 3.4 MB,
its decoded image 0.4 MB): ``max_bytes`` counts each value's real size (:func:`nbytes_of`).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable, Sequence
from typing import Any, Generic, TypeVar

K = TypeVar("K", bound=Hashable)
V = TypeVar("V")

MIB = 2**20


def nbytes_of(value: Any) -> int:
    """The bytes a cached value holds: a PIL image ``w * h * bands``, a tensor ``numel * element_size``, a numpy
    array ``nbytes``, bytes their length, a tuple / list the sum of its items, None 0.

    A tensor that is a view of a larger one keeps the larger storage alive; callers store compact copies.

    Raises:
        TypeError: a value of another type (a cache must not guess what it holds).
    """
    if value is None:
        return 0
    if isinstance(value, (bytes, bytearray)):
        return len(value)
    if isinstance(value, (tuple, list)):
        return sum(nbytes_of(v) for v in value)
    if hasattr(value, "element_size") and hasattr(value, "numel"):  # torch.Tensor
        return int(value.numel()) * int(value.element_size())
    if hasattr(value, "nbytes"):  # numpy.ndarray
        return int(value.nbytes)
    if hasattr(value, "getbands") and hasattr(value, "size"):  # PIL.Image.Image
        w, h = value.size
        return int(w) * int(h) * len(value.getbands())
    raise TypeError(f"cannot size a cached {type(value).__name__}")


class LRUCache(Generic[K, V]):
    """Values by key within ``max_items`` entries and ``max_bytes`` bytes (either None: unbounded); the least
    recently used entry is evicted first. A value larger than ``max_bytes`` alone is returned, never stored.

    Args:
        max_items: the most entries held (None: no count bound).
        max_bytes: the most bytes held, each value sized by ``sizeof`` (None: no byte bound).
        sizeof: a value's bytes (default :func:`nbytes_of`).
    """

    def __init__(self, max_items: int | None = None, max_bytes: int | None = None,
                 sizeof: Callable[[Any], int] = nbytes_of) -> None:
        if max_items is not None and max_items < 1:
            raise ValueError(f"max_items must be >= 1 or None, got {max_items}")
        if max_bytes is not None and max_bytes < 0:
            raise ValueError(f"max_bytes must be >= 0 or None, got {max_bytes}")
        self.max_items = max_items
        self.max_bytes = max_bytes
        self.sizeof = sizeof
        self._items: OrderedDict[K, V] = OrderedDict()
        self._sizes: dict[K, int] = {}
        self.nbytes = 0  # bytes held now (sum of sizeof over the entries)
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, key: object) -> bool:
        return key in self._items

    def stats(self) -> dict[str, int | None]:
        """Hits, misses, entries and bytes held, and the bounds (for a stage's summary)."""
        return {"hits": self.hits, "misses": self.misses, "entries": len(self), "bytes": self.nbytes,
                "max_bytes": self.max_bytes}

    def _put(self, key: K, value: V) -> None:
        size = self.sizeof(value) if self.max_bytes is not None else 0
        if self.max_bytes is not None and size > self.max_bytes:
            return  # would evict everything and still not fit
        if key in self._items:
            self.nbytes -= self._sizes[key]
        self._items[key] = value
        self._items.move_to_end(key)
        self._sizes[key] = size
        self.nbytes += size
        while ((self.max_items is not None and len(self._items) > self.max_items)
               or (self.max_bytes is not None and self.nbytes > self.max_bytes)):
            old, _ = self._items.popitem(last=False)
            self.nbytes -= self._sizes.pop(old)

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
