"""The LRU cache the predict stage's image, pixel and vision-feature caches are built on."""

import pytest

from kept_lib.caching import LRUCache


def test_get_or_compute_counts_and_evicts_the_least_recently_used():
    cache: LRUCache[str, int] = LRUCache(max_items=2)
    calls = []

    def compute(v):
        return lambda: calls.append(v) or v

    assert cache.get_or_compute("a", compute(1)) == 1 and cache.get_or_compute("b", compute(2)) == 2
    assert cache.get_or_compute("a", compute(99)) == 1  # a hit: not recomputed, and now the newest
    cache.get_or_compute("c", compute(3))  # evicts b, the least recently used
    assert "a" in cache and "b" not in cache and len(cache) == 2
    assert (cache.hits, cache.misses, calls) == (1, 3, [1, 2, 3])
    with pytest.raises(ValueError, match="max_items"):
        LRUCache(0)


def test_get_or_compute_many_batches_misses_and_never_stores_none_keys():
    cache: LRUCache[str, str] = LRUCache(max_items=8)
    batches = []

    def compute_from(keys):
        def compute(positions):
            batches.append(positions)
            return [f"v{keys[i]}" for i in positions]
        return compute

    keys = ["x", None, "x", "y", None]
    assert cache.get_or_compute_many(keys, compute_from(keys)) == ["vx", "vNone", "vx", "vy", "vNone"]
    assert batches == [[0, 1, 3, 4]]  # one call; "x" twice computed once; each None computed
    assert (cache.hits, cache.misses, len(cache)) == (1, 4, 2)
    again = ["y", "z"]
    assert cache.get_or_compute_many(again, compute_from(again)) == ["vy", "vz"]
    assert batches[-1] == [1] and cache.hits == 2
    with pytest.raises(ValueError, match="values for"):
        cache.get_or_compute_many(["q"], lambda positions: [])
