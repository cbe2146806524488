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


def _naive_lru(ops, max_items, max_bytes, sizes):
    """The reference: a list of keys, newest last, trimmed from the front; what the cache must hold after ``ops``."""
    held: list[str] = []
    for key in ops:
        if key in held:
            held.remove(key)
            held.append(key)
            continue
        if max_bytes is not None and sizes[key] > max_bytes:
            continue  # larger than the whole budget: returned, never stored
        held.append(key)
        while ((max_items is not None and len(held) > max_items)
               or (max_bytes is not None and sum(sizes[k] for k in held) > max_bytes)):
            held.pop(0)
    return held


@pytest.mark.parametrize("seed", range(6))
def test_byte_budget_is_never_exceeded_and_order_is_lru(seed):
    import numpy as np

    rng = np.random.RandomState(seed)
    keys = [f"k{i}" for i in range(12)]
    sizes = {k: int(rng.randint(1, 40)) for k in keys}
    max_bytes = int(rng.randint(30, 120))
    max_items = [None, 4][seed % 2]
    cache: LRUCache[str, bytes] = LRUCache(max_items=max_items, max_bytes=max_bytes)
    ops = [keys[i] for i in rng.randint(0, len(keys), 300)]
    for n, key in enumerate(ops, start=1):
        if rng.rand() < 0.5:
            value = cache.get_or_compute(key, lambda: bytes(sizes[key]))
        else:  # the batched path, with a None item and a repeated key
            value = cache.get_or_compute_many([key, None, key], lambda pos: [bytes(sizes[key])] * len(pos))[0]
        assert value == bytes(sizes[key])  # a hit equals a recompute
        assert cache.nbytes <= max_bytes and cache.nbytes == sum(sizes[k] for k in cache._items)
        assert list(cache._items) == _naive_lru(ops[:n], max_items, max_bytes, sizes)


def test_nbytes_of_counts_what_each_value_holds():
    import numpy as np
    import torch
    from PIL import Image

    from kept_lib.caching import nbytes_of

    pixels = torch.zeros(720, 1176)  # one 504x280 frame's Qwen2-VL pixel_values, float32
    assert nbytes_of((pixels, torch.tensor([1, 20, 36]))) == 720 * 1176 * 4 + 3 * 8
    assert nbytes_of(Image.new("RGB", (504, 280))) == 504 * 280 * 3
    assert nbytes_of(torch.zeros(3, 336, 336, dtype=torch.uint8)) == 3 * 336 * 336
    assert nbytes_of(np.zeros((4, 5), np.float64)) == 160 and nbytes_of(None) == 0
    with pytest.raises(TypeError, match="cannot size"):
        nbytes_of(object())


def test_a_value_larger_than_the_budget_is_returned_not_stored():
    cache: LRUCache[str, bytes] = LRUCache(max_bytes=10)
    cache.get_or_compute("small", lambda: bytes(4))
    assert cache.get_or_compute("big", lambda: bytes(11)) == bytes(11)
    assert "big" not in cache and "small" in cache and cache.nbytes == 4
    with pytest.raises(ValueError, match="max_bytes"):
        LRUCache(max_bytes=-1)
