"""``hnsw``: one hnswlib graph over all rows ("HNSW only" in Table 5), and the graph wrapper that the
per-cell graphs of ``kmeans_hnsw`` use too.

The single-query path ``query_one`` is what a user calls per clip, so it avoids numpy overhead: one
``knn_query(num_threads=1)``, and ``set_ef`` only when the effective ef changes (``max(ef_search, k)``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from kept_lib.kb.searcher import as_queries, check_k

_INT64 = np.dtype(np.int64)
_ONES: dict[int, np.ndarray] = {}  # k -> (k,) float32 ones: `ones - dist` is ~2x faster than `1.0 - dist`


def _ones(k: int) -> np.ndarray:
    ones = _ONES.get(k)
    if ones is None:
        ones = _ONES[k] = np.ones(k, dtype=np.float32)
        ones.setflags(write=False)
    return ones


class HNSWGraph:
    """One hnswlib graph plus the ef it is currently set to (set_ef only on change)."""

    __slots__ = ("index", "ef_search", "count", "_ef", "_knn")

    def __init__(self, index: Any, ef_search: int):
        self.index = index
        self._knn = index.knn_query  # bound once: the single-query path calls it per query
        self.ef_search = ef_search
        self.count = index.element_count
        self._ef = -1
        self._set_ef(ef_search)  # hnswlib's own default (10) would otherwise apply until the first query

    @classmethod
    def build(cls, x: np.ndarray, ids: np.ndarray, *, M: int, ef_construction: int, ef_search: int,
              seed: int) -> HNSWGraph:
        """Insert the rows one at a time in id order: with several threads, hnswlib's insertion order (and so
        the graph's links and saved bytes) depends on thread timing, and a key must name one set of bytes
        (``random_seed`` then fixes every node's level). Queries still use ``num_threads``."""
        import hnswlib

        index = hnswlib.Index(space="cosine", dim=x.shape[1])
        index.init_index(max_elements=len(x), ef_construction=ef_construction, M=M, random_seed=seed)
        index.add_items(x, ids, num_threads=1)
        return cls(index, ef_search)

    def _set_ef(self, ef: int) -> None:
        if ef != self._ef:
            self.index.set_ef(ef)
            self._ef = ef

    def query_one(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        ef = self.ef_search if self.ef_search >= k else k
        if ef != self._ef:  # inlined check: this is the hot path
            self._set_ef(ef)
        try:
            labels, dist = self._knn(q, k, 1)  # positional (k, num_threads=1): skips kwargs parsing
        except RuntimeError:  # graph search found < k (can happen on tiny/odd graphs): search it all
            labels, dist = self._exhaustive(q[None, :], k, 1)
        ones = _ONES.get(k)
        if ones is None:
            ones = _ones(k)
        return labels[0].view(_INT64), ones - dist[0]

    def query(self, q: np.ndarray, k: int, num_threads: int) -> tuple[np.ndarray, np.ndarray]:
        self._set_ef(self.ef_search if self.ef_search >= k else k)
        try:
            labels, dist = self.index.knn_query(q, k=k, num_threads=num_threads)
        except RuntimeError:
            labels, dist = self._exhaustive(q, k, num_threads)
        return labels.view(np.int64), 1.0 - dist

    def _exhaustive(self, q: np.ndarray, k: int, num_threads: int):
        self._set_ef(self.count)  # ef = graph size visits every reachable node
        try:
            return self.index.knn_query(q, k=k, num_threads=num_threads)
        except RuntimeError as e:
            raise RuntimeError(
                f"hnswlib could not return {k} neighbours from a graph of {self.count} rows even with "
                f"ef={self.count}; the graph is disconnected - rebuild with a larger M"
            ) from e


def load_hnsw_graph(path: Path, dim: int, count: int, ef_search: int) -> HNSWGraph:
    import hnswlib

    index = hnswlib.Index(space="cosine", dim=dim)
    index.load_index(str(path), max_elements=count)
    return HNSWGraph(index, ef_search)


def check_hnsw_graph(graph: HNSWGraph, expected_ids: np.ndarray, dim: int, name: str) -> None:
    """A loaded graph must hold exactly the expected global ids at the expected dimension."""
    if int(graph.index.dim) != dim:
        raise ValueError(f"{name}: graph dimension {graph.index.dim} != {dim}")
    got = np.sort(np.asarray(graph.index.get_ids_list(), dtype=np.int64))
    if got.shape != expected_ids.shape or not np.array_equal(got, np.sort(expected_ids)):
        raise ValueError(f"{name}: graph holds {len(got)} ids that differ from the {len(expected_ids)} expected")


class HNSWSearcher:
    """One hnswlib graph over every row."""

    strategy = "hnsw"

    def __init__(self, graph: HNSWGraph, build_params: dict[str, Any], num_threads: int = -1):
        self.graph = graph
        self.count = graph.count
        self.dim = int(graph.index.dim)
        self.build_params = build_params
        self.num_threads = num_threads
        self._query_shape = (self.dim,)

    def search_one(self, query: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        if query.shape != self._query_shape:
            raise ValueError(f"query must have shape ({self.dim},), got {query.shape}")
        if not 0 < k <= self.count:
            check_k(k, self.count)
        return self.graph.query_one(query, k)

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        q = as_queries(queries, self.dim)
        check_k(k, self.count)
        return self.graph.query(q, k, self.num_threads)

    def configure(self, *, ef_search: int | None = None, n_probe: int | None = None, **kwargs: Any) -> None:
        if ef_search is not None:
            if ef_search < 1:
                raise ValueError(f"ef_search must be >= 1, got {ef_search}")
            self.graph.ef_search = ef_search

    def params(self) -> dict[str, Any]:
        p = dict(self.build_params)
        p.update(strategy=self.strategy, ef_search=self.graph.ef_search)
        return p

    def save(self, directory: Path) -> list[str]:
        self.graph.index.save_index(str(directory / "hnsw_global.bin"))
        return ["hnsw_global.bin"]
