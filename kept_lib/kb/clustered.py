"""``kmeans`` and ``kmeans_hnsw``: k-means cells and a per-cell searcher, brute force inside the probed
cell(s) ("k-means only" in Table 5) or one hnswlib graph per cell (the paper's method).

Clustered searchers probe the ``n_probe`` nearest cells and keep probing the next-nearest ones until the
probed cells hold at least ``k`` rows, so a cell smaller than ``k`` still answers ``k``. The single-query
path ``search_one`` uses a contiguous (C, D) centroid matrix and one mat-vec + argmax before one cell's search.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from kept_lib.kb.hnsw import HNSWGraph
from kept_lib.kb.kmeans import KMeansPartition
from kept_lib.kb.searcher import as_queries, check_k, topk_1d, topk_2d

_MT_MIN_ROWS = 2048  # batched queries per graph call below which one thread is faster than several


class ExactCells:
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
        top = topk_1d(sims, k)
        return self.ids[c][top], sims[top].astype(np.float32)

    def one_fns(self) -> list[Any]:
        """Per cell, a ``(q (D,), k) -> (ids, sims)`` callable (one call level less on the hot path)."""
        return [lambda q, k, c=c: self.search_one(c, q, k) for c in range(len(self.blocks))]

    def search(self, c: int, q: np.ndarray, k: int, num_threads: int) -> tuple[np.ndarray, np.ndarray]:
        block = q @ self.blocks[c].T  # (B, n_c)
        top = topk_2d(block, k)
        return self.ids[c][top], np.take_along_axis(block, top, axis=1)

    def configure(self, ef_search: int | None) -> None:
        return None

    def save(self, directory: Path) -> list[str]:
        return []  # rebuilt from embeddings.npy + labels.npy on load (cheap: one gather)


class HNSWCells:
    """One hnswlib graph per k-means cell, labelled with global ids."""

    def __init__(self, graphs: list[HNSWGraph]):
        self.graphs = graphs

    @classmethod
    def build(cls, x: np.ndarray, labels: np.ndarray, n_cells: int, *, M: int, ef_construction: int,
              ef_search: int, seed: int) -> HNSWCells:
        graphs = []
        for c in range(n_cells):
            members = np.nonzero(labels == c)[0].astype(np.int64)
            graphs.append(HNSWGraph.build(x[members], members, M=M, ef_construction=ef_construction,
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

    def __init__(self, strategy: str, partition: KMeansPartition, cells: ExactCells | HNSWCells, *,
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
        check_k(k, self.count)
        cells = self._probe_list(cs, k)
        if len(cells) == 1:
            return self._cell_one[cells[0]](query, k)
        parts = [self._cell_one[c](query, min(k, self._sizes_list[c])) for c in cells]
        ids = np.concatenate([p[0] for p in parts])
        sims = np.concatenate([p[1] for p in parts])
        top = topk_1d(sims, k)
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
        q = as_queries(queries, self.dim)
        check_k(k, self.count)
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
        if isinstance(self.cells, HNSWCells):
            p["ef_search"] = self.ef_search
        else:
            p.pop("ef_search", None)
        return p

    def save(self, directory: Path) -> list[str]:
        np.save(directory / "centroids.npy", self.centroids, allow_pickle=False)
        np.save(directory / "labels.npy", self.partition.labels, allow_pickle=False)
        return ["centroids.npy", "labels.npy", *self.cells.save(directory)]
