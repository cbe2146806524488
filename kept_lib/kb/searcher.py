"""The ``Searcher`` protocol behind which the four retrieval strategies of the paper's Table 5 answer, and
what every searcher shares: the query and ``k`` checks and the top-k selection.

Every searcher works on unit-norm float32 rows whose *global id* is the row number; the knowledge base
(``kept_lib.kb.index``) maps ids to clip ids and futures. Results are sorted by decreasing cosine
similarity (``1 - hnswlib cosine distance``). hnswlib requires ef >= k (ALGO_PARAMS.md); the stated rule
here is ``effective ef = max(ef_search, k)`` where k is what is asked of that graph.

The strategies: ``kept_lib.kb.exact`` (brute force), ``kept_lib.kb.hnsw`` (one graph over all rows),
``kept_lib.kb.clustered`` (k-means cells, brute force or one graph per cell); ``kept_lib.kb.strategies``
builds or loads one by name.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Searcher(Protocol):
    """k-nearest-neighbour search over ``count`` unit rows of dimension ``dim`` (ids are row numbers)."""

    strategy: str
    dim: int
    count: int

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(Q, D) queries -> ids (Q, k) int64, sims (Q, k) float32, each row by decreasing similarity."""
        ...

    def search_one(self, query: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(D,) query -> ids (k,) int64, sims (k,) float32: the low-latency path."""
        ...

    def configure(self, *, ef_search: int | None = None, n_probe: int | None = None, **kwargs: Any) -> None:
        """Change query-time parameters (ignored where they do not apply; probe_margin for clustered)."""
        ...

    def params(self) -> dict[str, Any]:
        """JSON-serialisable parameters (build and query) for metadata and reports."""
        ...

    def save(self, directory: Path) -> list[str]:
        """Write the strategy's own files into ``directory``; return their names."""
        ...


def effective_ef(ef_search: int, k: int) -> int:
    """hnswlib needs ef >= k (ALGO_PARAMS.md), so a query for k neighbours uses max(ef_search, k)."""
    return ef_search if ef_search >= k else k


def topk_1d(sims: np.ndarray, k: int) -> np.ndarray:
    """(n,) -> (k,) indices of the k largest values, by decreasing value."""
    if k == 1:
        return np.array([int(sims.argmax())])
    if k >= len(sims):
        return np.argsort(-sims, kind="stable")
    part = np.argpartition(-sims, k - 1)[:k]
    return part[np.argsort(-sims[part], kind="stable")]


def topk_2d(sims: np.ndarray, k: int) -> np.ndarray:
    """(Q, n) -> (Q, k) indices of each row's k largest values, by decreasing value."""
    if k >= sims.shape[1]:
        return np.argsort(-sims, axis=1, kind="stable")
    part = np.argpartition(-sims, k - 1, axis=1)[:, :k]
    order = np.argsort(-np.take_along_axis(sims, part, axis=1), axis=1, kind="stable")
    return np.take_along_axis(part, order, axis=1)


def as_queries(queries: np.ndarray, dim: int) -> np.ndarray:
    q = np.ascontiguousarray(queries, dtype=np.float32)
    if q.ndim != 2 or q.shape[1] != dim:
        raise ValueError(f"queries must have shape (Q, {dim}), got {np.shape(queries)}")
    return q


def check_k(k: int, count: int) -> None:
    if not 1 <= k <= count:
        raise ValueError(f"k must be in [1, {count}] (the number of indexed rows), got {k}")
