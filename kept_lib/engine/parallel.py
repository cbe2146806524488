"""How a stage cuts its embarrassingly parallel work into shards for ``StageContext.map``.

``ctx.map`` is sequential by default and fans out over Dask under ``run.task_runner=dask``. A map that
can run several items at once says so with a ``parallelism`` attribute (total worker threads); the
sequential map has none, so a stage keeps its unsharded code path (one call, no extra model loads).
With parallelism P > 1 a stage makes about 2P contiguous shards, so that a slow shard does not leave the
other workers idle, and never more shards than ``n_items // min_size``. Shards are contiguous and
``ctx.map`` returns results in item order, so concatenating them restores the sequential order.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

SHARDS_PER_WORKER = 2  # shards per unit of parallelism (load balance vs per-shard start-up cost)
MAX_LOCAL_PROCESSES = 4  # default cap of run.local_processes: beyond it process start-up and disk I/O dominate


def map_parallelism(map_fn: Callable[..., Any]) -> int:
    """Items ``map_fn`` runs at once: its ``parallelism`` attribute, 1 when it has none (sequential)."""
    return max(1, int(getattr(map_fn, "parallelism", 1) or 1))


def shard_count(n_items: int, parallelism: int, min_size: int = 1) -> int:
    """Number of shards: 1 when parallelism is 1, else ``SHARDS_PER_WORKER * parallelism`` capped by
    ``n_items // min_size`` (and at least 1)."""
    if parallelism <= 1 or n_items <= min_size:
        return 1
    return max(1, min(SHARDS_PER_WORKER * parallelism, n_items // max(1, min_size)))


def shard_slices(n_items: int, n_shards: int, unit: int = 1) -> list[slice]:
    """``n_shards`` contiguous, near-equal slices covering ``range(n_items)``; boundaries fall on multiples
    of ``unit`` (e.g. a generation batch size, so that shards batch exactly like the sequential loop).

    Empty slices are dropped, so fewer than ``n_shards`` may come back.
    """
    n_units = -(-n_items // max(1, unit))
    n_shards = max(1, min(n_shards, n_units))
    bounds = [min(n_items, (i * n_units // n_shards) * unit) for i in range(n_shards + 1)]
    bounds[-1] = n_items
    return [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


def local_process_count(requested: int | None, task_runner: str = "sequential") -> int:
    """Worker processes a stage may start on this machine (``StageContext.processes``).

    ``requested`` is ``run.local_processes`` (None: the machine's cores, at most ``MAX_LOCAL_PROCESSES``).
    Under ``run.task_runner=dask`` it is 1: the cluster is the parallelism, and a Dask worker process
    (a daemon) may not start processes of its own.
    """
    if task_runner == "dask":
        return 1
    if requested is not None:
        return max(1, int(requested))
    return max(1, min(MAX_LOCAL_PROCESSES, os.cpu_count() or 1))


def local_cluster_kwargs(n_workers: int) -> dict[str, Any]:
    """``distributed.LocalCluster`` settings of a temporary local cluster (``run.task_runner=dask`` without
    ``run.dask_address``): worker processes with one thread each, no dashboard, loopback only."""
    return {
        "n_workers": n_workers,
        "threads_per_worker": 1,
        "processes": True,
        "dashboard_address": None,  # no UI port to bind
        "host": "127.0.0.1",  # a local cluster listens on loopback only
    }


@contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads (None: leave torch's setting), then restore it; in the
    reproducible numeric mode always ``REPRODUCIBLE_THREADS``.

    Why: torch sizes its pool to the cores it sees; on a machine shared with another CPU-heavy process
    those threads contend and a 2-core box ran the encoder 9x slower on 2 threads than on 1.
    """
    import torch

    from kept_lib.engine.numerics import REPRODUCIBLE_THREADS, current_mode

    if current_mode() == "reproducible":  # its thread count is part of the numbers: nothing may change it
        n = REPRODUCIBLE_THREADS
    if n is None:
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)
