"""Training batches prepared ahead of the step by worker processes, in order: a torch ``DataLoader`` over a list.

``prepared(fn, items, workers)`` yields ``fn(items[0]), fn(items[1]), ...``. With ``workers`` = 0 it is that map,
in this process; with ``workers`` > 0 the calls run in that many spawned processes (spawn, not fork: a stage's
process holds Prefect's and torch's threads, which a forked child would inherit mid-lock), each on one torch
thread, and the ``DataLoader`` hands the results back in index order (``batch_size=None``: one item per call, no
re-batching). The sequence is therefore the same with any worker count (tested), which is why the count is a
run setting (``run.loader_workers``) and in no artifact key. ``fn`` and ``items`` must pickle (a module-level
function, a ``functools.partial`` of one); state ``fn`` memoises in a worker stays in that worker.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

import torch.utils.data

T = TypeVar("T")
R = TypeVar("R")


class _Mapped(torch.utils.data.Dataset):
    """``fn(items[i])`` as a map-style dataset."""

    def __init__(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> None:
        self.fn = fn
        self.items = list(items)

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> Any:
        return self.fn(self.items[i])


def _as_is(x: Any) -> Any:
    return x


def prepared(fn: Callable[[T], R], items: Sequence[T], workers: int = 0, prefetch: int = 2) -> Iterator[R]:
    """``fn`` of each item, in order, computed by ``workers`` processes ahead of the consumer (0: here, lazily).

    Args:
        fn: a picklable function of one item (``workers`` > 0).
        items: the items, picklable.
        workers: worker processes (``run.loader_workers[stage]``).
        prefetch: results each worker computes ahead (``DataLoader.prefetch_factor``).

    Raises:
        ValueError: ``workers`` < 0.
    """
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    if workers == 0 or len(items) == 0:
        yield from map(fn, items)
        return
    loader = torch.utils.data.DataLoader(_Mapped(fn, items), batch_size=None, shuffle=False, num_workers=workers,
                                         collate_fn=_as_is, prefetch_factor=prefetch, persistent_workers=False,
                                         multiprocessing_context="spawn")
    yield from loader


__all__ = ["prepared"]
