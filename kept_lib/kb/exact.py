"""``exact``: brute-force cosine over all rows, a numpy mat-vec then a partial sort (the paper's "simple
search" of Table 5)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from kept_lib.kb.searcher import as_queries, check_k, topk_1d, topk_2d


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
        check_k(k, self.count)
        sims = self.x @ query
        top = topk_1d(sims, k)
        return top.astype(np.int64), sims[top].astype(np.float32)

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        q = as_queries(queries, self.dim)
        check_k(k, self.count)
        ids = np.empty((len(q), k), dtype=np.int64)
        sims = np.empty((len(q), k), dtype=np.float32)
        for s in range(0, len(q), self._chunk):
            block = q[s : s + self._chunk] @ self.x.T  # (B, N)
            top = topk_2d(block, k)
            ids[s : s + self._chunk] = top
            sims[s : s + self._chunk] = np.take_along_axis(block, top, axis=1)
        return ids, sims

    def configure(self, *, ef_search: int | None = None, n_probe: int | None = None, **kwargs: Any) -> None:
        return None  # nothing to tune: exact search is exact

    def params(self) -> dict[str, Any]:
        return {"strategy": self.strategy}

    def save(self, directory: Path) -> list[str]:
        return []  # the knowledge base always stores embeddings.npy, which is all this needs
