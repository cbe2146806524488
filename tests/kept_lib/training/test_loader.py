"""Batches prepared by loader workers: the same values in the same order as without them."""

from __future__ import annotations

import functools

import pytest
import torch

from kept_lib.training.loader import prepared


def _batch(seed: int, n: int) -> dict[str, torch.Tensor]:
    """A batch that depends on its item only (module level: a spawned worker imports it)."""
    g = torch.Generator().manual_seed(seed)
    return {"x": torch.randn(n, 3, generator=g), "i": torch.tensor([seed])}


def test_workers_give_the_same_batches_in_order_as_none():
    items = list(range(11))
    fn = functools.partial(_batch, n=4)
    ref = list(prepared(fn, items, workers=0))
    got = list(prepared(fn, items, workers=2))
    assert [b["i"].item() for b in got] == items
    assert all(torch.equal(a["x"], b["x"]) for a, b in zip(ref, got)) and len(got) == len(ref)


def test_zero_workers_is_lazy_and_negative_is_refused():
    calls = []
    it = prepared(lambda i: calls.append(i) or i, [1, 2, 3], workers=0)
    assert next(it) == 1 and calls == [1]
    with pytest.raises(ValueError, match="workers"):
        next(prepared(_batch, [1], workers=-1))
    assert list(prepared(_batch, [], workers=2)) == []
