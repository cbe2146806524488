"""The four retrieval strategies of the paper's Table 5 behind one ``Searcher`` protocol.

* ``exact``: brute-force cosine (a numpy mat-vec over all rows; the paper's "simple search").
* ``kmeans``: k-means cells, brute force inside the probed cell(s) ("k-means only").
* ``hnsw``: one hnswlib graph over all rows ("HNSW only").
* ``kmeans_hnsw``: k-means cells, one hnswlib graph per cell (the paper's method).

Every searcher works on unit-norm float32 rows whose *global id* is the row number; the knowledge base
(``kept_lib.kb.index``) maps ids to clip ids and futures. Results are sorted by decreasing cosine
similarity (``1 - hnswlib cosine distance``). Clustered searchers probe the ``n_probe`` nearest cells
and keep probing the next-nearest ones until the probed cells hold at least ``k`` rows, so a cell
smaller than ``k`` still answers ``k``.

The single-query path ``search_one`` is what a user calls per clip, so it avoids numpy overhead: a
contiguous (C, D) centroid matrix, one mat-vec + argmax, one ``knn_query(num_threads=1)``, and ``set_ef``
only when the effective ef changes. hnswlib requires ef >= k (ALGO_PARAMS.md); the stated rule here is
``effective ef = max(ef_search, k)`` where k is what is asked of that graph.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from kept_lib.kb.kmeans import KMeansPartition, fit_kmeans

# --------------------------------------------------------------------------------------------- protocol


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


# --------------------------------------------------------------------------------------------- helpers

_MT_MIN_ROWS = 2048  # batched queries per graph call below which one thread is faster than several
_INT64 = np.dtype(np.int64)
_ONES: dict[int, np.ndarray] = {}  # k -> (k,) float32 ones: `ones - dist` is ~2x faster than `1.0 - dist`


def _ones(k: int) -> np.ndarray:
    ones = _ONES.get(k)
    if ones is None:
        ones = _ONES[k] = np.ones(k, dtype=np.float32)
        ones.setflags(write=False)
    return ones


def _topk_1d(sims: np.ndarray, k: int) -> np.ndarray:
    """(n,) -> (k,) indices of the k largest values, by decreasing value."""
    if k == 1:
        return np.array([int(sims.argmax())])
    if k >= len(sims):
        return np.argsort(-sims, kind="stable")
    part = np.argpartition(-sims, k - 1)[:k]
    return part[np.argsort(-sims[part], kind="stable")]


def _topk_2d(sims: np.ndarray, k: int) -> np.ndarray:
    """(Q, n) -> (Q, k) indices of each row's k largest values, by decreasing value."""
    if k >= sims.shape[1]:
        return np.argsort(-sims, axis=1, kind="stable")
    part = np.argpartition(-sims, k - 1, axis=1)[:, :k]
    order = np.argsort(-np.take_along_axis(sims, part, axis=1), axis=1, kind="stable")
    return np.take_along_axis(part, order, axis=1)


def _as_queries(queries: np.ndarray, dim: int) -> np.ndarray:
    q = np.ascontiguousarray(queries, dtype=np.float32)
    if q.ndim != 2 or q.shape[1] != dim:
        raise ValueError(f"queries must have shape (Q, {dim}), got {np.shape(queries)}")
    return q


def _check_k(k: int, count: int) -> None:
    if not 1 <= k <= count:
        raise ValueError(f"k must be in [1, {count}] (the number of indexed rows), got {k}")


class _HNSW:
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
              seed: int) -> _HNSW:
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


def _load_hnsw(path: Path, dim: int, count: int, ef_search: int) -> _HNSW:
    import hnswlib

    index = hnswlib.Index(space="cosine", dim=dim)
    index.load_index(str(path), max_elements=count)
    return _HNSW(index, ef_search)


# --------------------------------------------------------------------------------------------- exact


class ExactSearcher:
    """Brute-force cosine similarity: ``X @ q`` then a partial sort."""

    strategy = "exact"

    def __init__(self, x: np.ndarray, chunk_elems: int = 1 << 25):
        self.x = np.ascontiguousarray(x, dtype=np.float32)  # (N, D) unit rows
        self.count, self.dim = self.x.shape
        self._chunk = max(1, chunk_elems // max(self.count, 1))  # queries per (chunk, N) sims block (<= 128 MiB)

    def search_one(self, query: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        if query.shape != (self.dim,):
            raise ValueError(f"query must have shape ({self.dim},), got {query.shape}")
        _check_k(k, self.count)
        sims = self.x @ query
        top = _topk_1d(sims, k)
        return top.astype(np.int64), sims[top].astype(np.float32)

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        q = _as_queries(queries, self.dim)
        _check_k(k, self.count)
        ids = np.empty((len(q), k), dtype=np.int64)
        sims = np.empty((len(q), k), dtype=np.float32)
        for s in range(0, len(q), self._chunk):
            block = q[s : s + self._chunk] @ self.x.T  # (B, N)
            top = _topk_2d(block, k)
            ids[s : s + self._chunk] = top
            sims[s : s + self._chunk] = np.take_along_axis(block, top, axis=1)
        return ids, sims

    def configure(self, *, ef_search: int | None = None, n_probe: int | None = None, **kwargs: Any) -> None:
        return None  # nothing to tune: exact search is exact

    def params(self) -> dict[str, Any]:
        return {"strategy": self.strategy}

    def save(self, directory: Path) -> list[str]:
        return []  # the knowledge base always stores embeddings.npy, which is all this needs


# --------------------------------------------------------------------------------------------- cells


class _ExactCells:
    """Brute force inside each k-means cell: rows grouped per cell, contiguous."""

    def __init__(self, x: np.ndarray, labels: np.ndarray, n_cells: int):
        self.blocks: list[np.ndarray] = []  # (n_c, D) float32 rows of cell c
        self.ids: list[np.ndarray] = []  # (n_c,) int64 global ids of those rows
        for c in range(n_cells):
            members = np.nonzero(labels == c)[0].astype(np.int64)
            self.ids.append(members)
            self.blocks.append(np.ascontiguousarray(x[members]))

    def search_one(self, c: int, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        sims = self.blocks[c] @ q
        top = _topk_1d(sims, k)
        return self.ids[c][top], sims[top].astype(np.float32)

    def one_fns(self) -> list[Any]:
        """Per cell, a ``(q (D,), k) -> (ids, sims)`` callable (one call level less on the hot path)."""
        return [lambda q, k, c=c: self.search_one(c, q, k) for c in range(len(self.blocks))]

    def search(self, c: int, q: np.ndarray, k: int, num_threads: int) -> tuple[np.ndarray, np.ndarray]:
        block = q @ self.blocks[c].T  # (B, n_c)
        top = _topk_2d(block, k)
        return self.ids[c][top], np.take_along_axis(block, top, axis=1)

    def configure(self, ef_search: int | None) -> None:
        return None

    def save(self, directory: Path) -> list[str]:
        return []  # rebuilt from embeddings.npy + labels.npy on load (cheap: one gather)


class _HNSWCells:
    """One hnswlib graph per k-means cell, labelled with global ids."""

    def __init__(self, graphs: list[_HNSW]):
        self.graphs = graphs

    @classmethod
    def build(cls, x: np.ndarray, labels: np.ndarray, n_cells: int, *, M: int, ef_construction: int,
              ef_search: int, seed: int) -> _HNSWCells:
        graphs = []
        for c in range(n_cells):
            members = np.nonzero(labels == c)[0].astype(np.int64)
            graphs.append(_HNSW.build(x[members], members, M=M, ef_construction=ef_construction,
                                      ef_search=ef_search, seed=seed))
        return cls(graphs)

    def search_one(self, c: int, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        return self.graphs[c].query_one(q, k)

    def one_fns(self) -> list[Any]:
        """Per cell, a ``(q (D,), k) -> (ids, sims)`` callable (one call level less on the hot path)."""
        return [g.query_one for g in self.graphs]

    def search(self, c: int, q: np.ndarray, k: int, num_threads: int) -> tuple[np.ndarray, np.ndarray]:
        return self.graphs[c].query(q, k, num_threads)

    def configure(self, ef_search: int | None) -> None:
        if ef_search is not None:
            for g in self.graphs:
                g.ef_search = ef_search

    @staticmethod
    def file_name(c: int) -> str:
        return f"hnsw_cell_{c:04d}.bin"

    def save(self, directory: Path) -> list[str]:
        names = []
        for c, g in enumerate(self.graphs):
            g.index.save_index(str(directory / self.file_name(c)))
            names.append(self.file_name(c))
        return names


class ClusteredSearcher:
    """k-means cells + a per-cell searcher (exact blocks or HNSW graphs), by composition.

    Probing: the ``n_probe`` cells with the highest centroid dot product - or, with ``probe_margin``,
    only those of them whose centroid cosine is within ``probe_margin`` of the best (a query deep inside
    a cell then costs one graph search; one near a border searches both sides) - extended with the
    next-nearest cells until the probed cells hold >= k rows. Each probed cell returns min(k, its size)
    candidates and the merged top k are returned. ``search_one`` and ``search`` apply the same rule.
    """

    def __init__(self, strategy: str, partition: KMeansPartition, cells: _ExactCells | _HNSWCells, *,
                 n_probe: int, build_params: dict[str, Any], num_threads: int = -1,
                 probe_margin: float | None = None):
        self.strategy = strategy
        self.partition = partition
        self.centroids = partition.centroids  # (C, D) float32 contiguous unit rows
        self.sizes = partition.sizes  # (C,) int64
        self._sizes_list = self.sizes.tolist()  # python ints: faster to index in the single-query path
        self.cells = cells
        self.count = int(self.sizes.sum())
        self.dim = int(self.centroids.shape[1])
        self.n_probe = min(n_probe, len(self.centroids))
        self.probe_margin = probe_margin  # None: always probe n_probe cells; else only those within the margin
        self.ef_search = build_params.get("ef_search")
        self.build_params = build_params
        self.num_threads = num_threads  # threads for batched knn_query
        self._query_shape = (self.dim,)
        self._cell_one = cells.one_fns()  # per cell: (q, k) -> (ids, sims)

    def search_one(self, query: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        if query.shape != self._query_shape:
            raise ValueError(f"query must have shape ({self.dim},), got {query.shape}")
        # C is small (10): python floats beat numpy's per-call overhead for argmax and the margin test
        cs = np.dot(self.centroids, query).tolist()  # (C,) cosine to each centroid
        if self.n_probe == 1 or self.probe_margin is not None:  # then one cell usually answers alone
            ranked = sorted(cs)
            best = ranked[-1]
            c = cs.index(best)
            if 0 < k <= self._sizes_list[c] and (
                self.n_probe == 1 or len(ranked) == 1 or ranked[-2] < best - self.probe_margin
            ):
                return self._cell_one[c](query, k)  # the nearest cell alone answers
        _check_k(k, self.count)
        cells = self._probe_list(cs, k)
        if len(cells) == 1:
            return self._cell_one[cells[0]](query, k)
        parts = [self._cell_one[c](query, min(k, self._sizes_list[c])) for c in cells]
        ids = np.concatenate([p[0] for p in parts])
        sims = np.concatenate([p[1] for p in parts])
        top = _topk_1d(sims, k)
        return ids[top], sims[top]

    def _probe_list(self, cs: list[float], k: int) -> list[int]:
        """Cells to probe for one query, nearest first: the probe rule of the class docstring."""
        order = sorted(range(len(cs)), key=cs.__getitem__, reverse=True)  # stable, like argsort(kind="stable")
        n_want = self.n_probe
        if self.probe_margin is not None and n_want > 1:
            floor = cs[order[0]] - self.probe_margin
            n_want = max(1, min(n_want, sum(v >= floor for v in cs)))
        cells, total = [], 0
        for c in order:
            cells.append(c)
            total += self._sizes_list[c]
            if len(cells) >= n_want and total >= k:
                break
        return cells

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        q = _as_queries(queries, self.dim)
        _check_k(k, self.count)
        n_cells = len(self.centroids)
        cs = q @ self.centroids.T  # (Q, C) cosine to each centroid
        if self.n_probe == 1 and int(self.sizes.min()) >= k:
            order = cs.argmax(axis=1)[:, None]  # (Q, 1)
            needed = np.ones(len(q), dtype=np.int64)
        else:
            order = np.argsort(-cs, axis=1, kind="stable")  # (Q, C) cells, nearest first
            cum = np.cumsum(self.sizes[order], axis=1)  # rows held by the first r+1 probed cells
            n_want = np.full(len(q), self.n_probe, dtype=np.int64)
            if self.probe_margin is not None and self.n_probe > 1:
                floor = np.take_along_axis(cs, order[:, :1], axis=1) - self.probe_margin  # (Q, 1)
                n_want = np.maximum(1, np.minimum(n_want, (cs >= floor).sum(axis=1)))
            needed = np.maximum(n_want, (cum < k).sum(axis=1) + 1)  # and the first r with >= k rows
            needed = np.minimum(needed, n_cells)
        n_rounds = int(needed.max())
        ids = np.full((len(q), n_rounds * k), -1, dtype=np.int64)
        sims = np.full((len(q), n_rounds * k), -np.inf, dtype=np.float32)
        for r in range(n_rounds):
            active = needed > r
            cell_of = order[:, r]
            for c in np.unique(cell_of[active]):
                rows = np.nonzero(active & (cell_of == c))[0]
                kc = min(k, self._sizes_list[c])
                # hnswlib starts its worker threads per call: for a small group that costs more than it
                # saves (1000 queries over 10 cells: 31k q/s with 2 threads per call, 71k with 1)
                threads = self.num_threads if len(rows) >= _MT_MIN_ROWS else 1
                ci, cs_ = self.cells.search(int(c), q[rows], kc, threads)
                ids[rows, r * k : r * k + kc] = ci
                sims[rows, r * k : r * k + kc] = cs_
        if n_rounds == 1:
            return ids[:, :k], sims[:, :k]
        top = np.argsort(-sims, axis=1, kind="stable")[:, :k]
        return np.take_along_axis(ids, top, axis=1), np.take_along_axis(sims, top, axis=1)

    def configure(self, *, ef_search: int | None = None, n_probe: int | None = None,
                  probe_margin: float | None | str = "keep") -> None:
        if n_probe is not None:
            if n_probe < 1:
                raise ValueError(f"n_probe must be >= 1, got {n_probe}")
            self.n_probe = min(n_probe, len(self.centroids))
        if probe_margin != "keep":
            if probe_margin is not None and not probe_margin >= 0:
                raise ValueError(f"probe_margin must be >= 0 or None, got {probe_margin}")
            self.probe_margin = probe_margin
        if ef_search is not None:
            if ef_search < 1:
                raise ValueError(f"ef_search must be >= 1, got {ef_search}")
            self.ef_search = ef_search
            self.cells.configure(ef_search)

    def params(self) -> dict[str, Any]:
        p = dict(self.build_params)
        p.update(strategy=self.strategy, n_clusters=len(self.centroids), n_probe=self.n_probe,
                 probe_margin=self.probe_margin,
                 cluster_sizes=self._sizes_list, inertia=self.partition.inertia, kmeans_iter=self.partition.n_iter)
        if isinstance(self.cells, _HNSWCells):
            p["ef_search"] = self.ef_search
        else:
            p.pop("ef_search", None)
        return p

    def save(self, directory: Path) -> list[str]:
        np.save(directory / "centroids.npy", self.centroids, allow_pickle=False)
        np.save(directory / "labels.npy", self.partition.labels, allow_pickle=False)
        return ["centroids.npy", "labels.npy", *self.cells.save(directory)]


# --------------------------------------------------------------------------------------------- hnsw only


class HNSWSearcher:
    """One hnswlib graph over every row."""

    strategy = "hnsw"

    def __init__(self, graph: _HNSW, build_params: dict[str, Any], num_threads: int = -1):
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
            _check_k(k, self.count)
        return self.graph.query_one(query, k)

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        q = _as_queries(queries, self.dim)
        _check_k(k, self.count)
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


# --------------------------------------------------------------------------------------------- build / load


def build_searcher(
    strategy: str,
    x: np.ndarray,
    *,
    n_clusters: int = 10,
    n_init: int = 10,
    max_iter: int = 300,
    seed: int = 42,
    M: int = 16,
    ef_construction: int = 200,
    ef_search: int = 50,
    n_probe: int = 1,
    probe_margin: float | None = None,
    num_threads: int = -1,
    partition: KMeansPartition | None = None,
) -> Searcher:
    """Build one strategy over (N, D) unit rows (ids = row numbers).

    Args:
        strategy: "exact", "kmeans", "hnsw" or "kmeans_hnsw".
        x: (N, D) float32 unit-norm rows.
        partition: a precomputed k-means partition to share between the two clustered strategies.
        Other args: see ``kept_lib.kb.config.KBConfig``.

    Raises:
        ValueError: unknown strategy or empty input.
    """
    x = np.ascontiguousarray(x, dtype=np.float32)
    if x.ndim != 2 or len(x) == 0:
        raise ValueError(f"build_searcher needs a non-empty (N, D) array, got shape {x.shape}")
    hnsw_params = dict(M=M, ef_construction=ef_construction, ef_search=ef_search, seed=seed)
    if strategy == "exact":
        return ExactSearcher(x)
    if strategy == "hnsw":
        graph = _HNSW.build(x, np.arange(len(x), dtype=np.int64), **hnsw_params)
        return HNSWSearcher(graph, hnsw_params, num_threads)
    if strategy in ("kmeans", "kmeans_hnsw"):
        if partition is None:
            partition = fit_kmeans(x, n_clusters, n_init=n_init, max_iter=max_iter, seed=seed)
        n_cells = len(partition.centroids)
        if strategy == "kmeans":
            cells: _ExactCells | _HNSWCells = _ExactCells(x, partition.labels, n_cells)
            params: dict[str, Any] = dict(seed=seed, n_init=n_init, max_iter=max_iter)
        else:
            cells = _HNSWCells.build(x, partition.labels, n_cells, **hnsw_params)
            params = dict(hnsw_params, n_init=n_init, max_iter=max_iter)
        params["n_clusters_requested"] = n_clusters
        return ClusteredSearcher(strategy, partition, cells, n_probe=n_probe, build_params=params,
                                 num_threads=num_threads, probe_margin=probe_margin)
    raise ValueError(f"unknown strategy {strategy!r}; expected one of exact, kmeans, hnsw, kmeans_hnsw")


def strategy_files(strategy: str, params: dict[str, Any]) -> list[str]:
    """The files ``save`` writes for a strategy (used by the loader to demand each one)."""
    if strategy == "exact":
        return []
    if strategy == "hnsw":
        return ["hnsw_global.bin"]
    if strategy == "kmeans":
        return ["centroids.npy", "labels.npy"]
    if strategy == "kmeans_hnsw":
        return ["centroids.npy", "labels.npy"] + [_HNSWCells.file_name(c) for c in range(params["n_clusters"])]
    raise ValueError(f"unknown strategy {strategy!r}")


def load_searcher(strategy: str, directory: Path, params: dict[str, Any], x: np.ndarray,
                  num_threads: int = -1) -> Searcher:
    """Rebuild a saved searcher. Files must already be checksum-verified (``kept_lib.kb.index``).

    Raises:
        ValueError: a file's shape, label set or graph size disagrees with ``params`` or ``x``.
    """
    n, dim = x.shape
    if strategy == "exact":
        return ExactSearcher(x)
    hnsw_params = {key: params[key] for key in ("M", "ef_construction", "ef_search", "seed") if key in params}
    if strategy == "hnsw":
        graph = _load_hnsw(directory / "hnsw_global.bin", dim, n, params["ef_search"])
        _check_graph(graph, np.arange(n, dtype=np.int64), dim, "hnsw_global.bin")
        return HNSWSearcher(graph, hnsw_params, num_threads)
    if strategy not in ("kmeans", "kmeans_hnsw"):
        raise ValueError(f"unknown strategy {strategy!r}")
    centroids = np.load(directory / "centroids.npy", allow_pickle=False)
    labels = np.load(directory / "labels.npy", allow_pickle=False)
    n_cells = int(params["n_clusters"])
    if centroids.shape != (n_cells, dim) or centroids.dtype != np.float32:
        raise ValueError(f"centroids.npy has shape {centroids.shape} {centroids.dtype}, expected ({n_cells}, {dim}) float32")
    if labels.shape != (n,) or labels.dtype != np.int32 or labels.min() < 0 or labels.max() >= n_cells:
        raise ValueError(f"labels.npy must be ({n},) int32 in [0, {n_cells}), got {labels.shape} {labels.dtype}")
    sizes = np.bincount(labels, minlength=n_cells)
    if list(sizes) != list(params["cluster_sizes"]):
        raise ValueError(f"labels.npy cluster sizes {sizes.tolist()} != metadata {params['cluster_sizes']}")
    partition = KMeansPartition(np.ascontiguousarray(centroids), labels, float(params.get("inertia", float("nan"))),
                                int(params.get("kmeans_iter", 0)))
    build_params = {key: val for key, val in params.items()
                    if key in ("M", "ef_construction", "ef_search", "seed", "n_init", "max_iter", "n_clusters_requested")}
    if strategy == "kmeans":
        cells: _ExactCells | _HNSWCells = _ExactCells(x, labels, n_cells)
    else:
        graphs = []
        for c in range(n_cells):
            name = _HNSWCells.file_name(c)
            g = _load_hnsw(directory / name, dim, int(sizes[c]), params["ef_search"])
            _check_graph(g, np.nonzero(labels == c)[0].astype(np.int64), dim, name)
            graphs.append(g)
        cells = _HNSWCells(graphs)
    return ClusteredSearcher(strategy, partition, cells, n_probe=int(params.get("n_probe", 1)),
                             build_params=build_params, num_threads=num_threads,
                             probe_margin=params.get("probe_margin"))


def _check_graph(graph: _HNSW, expected_ids: np.ndarray, dim: int, name: str) -> None:
    """A loaded graph must hold exactly the expected global ids at the expected dimension."""
    if int(graph.index.dim) != dim:
        raise ValueError(f"{name}: graph dimension {graph.index.dim} != {dim}")
    got = np.sort(np.asarray(graph.index.get_ids_list(), dtype=np.int64))
    if got.shape != expected_ids.shape or not np.array_equal(got, np.sort(expected_ids)):
        raise ValueError(f"{name}: graph holds {len(got)} ids that differ from the {len(expected_ids)} expected")

