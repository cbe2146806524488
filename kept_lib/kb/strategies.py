"""Build or load one of the four retrieval strategies of the paper's Table 5 by name.

* ``exact``: brute-force cosine (``kept_lib.kb.exact``; the paper's "simple search").
* ``kmeans``: k-means cells, brute force inside the probed cell(s) (``kept_lib.kb.clustered``; "k-means only").
* ``hnsw``: one hnswlib graph over all rows (``kept_lib.kb.hnsw``; "HNSW only").
* ``kmeans_hnsw``: k-means cells, one hnswlib graph per cell (``kept_lib.kb.clustered``; the paper's method).

Each answers behind the ``Searcher`` protocol of ``kept_lib.kb.searcher``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from kept_lib.kb.clustered import ClusteredSearcher, ExactCells, HNSWCells
from kept_lib.kb.exact import ExactSearcher
from kept_lib.kb.hnsw import HNSWGraph, HNSWSearcher, check_hnsw_graph, load_hnsw_graph
from kept_lib.kb.kmeans import KMeansPartition, fit_kmeans
from kept_lib.kb.searcher import Searcher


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
        graph = HNSWGraph.build(x, np.arange(len(x), dtype=np.int64), **hnsw_params)
        return HNSWSearcher(graph, hnsw_params, num_threads)
    if strategy in ("kmeans", "kmeans_hnsw"):
        if partition is None:
            partition = fit_kmeans(x, n_clusters, n_init=n_init, max_iter=max_iter, seed=seed)
        n_cells = len(partition.centroids)
        if strategy == "kmeans":
            cells: ExactCells | HNSWCells = ExactCells(x, partition.labels, n_cells)
            params: dict[str, Any] = dict(seed=seed, n_init=n_init, max_iter=max_iter)
        else:
            cells = HNSWCells.build(x, partition.labels, n_cells, **hnsw_params)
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
        return ["centroids.npy", "labels.npy"] + [HNSWCells.file_name(c) for c in range(params["n_clusters"])]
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
        graph = load_hnsw_graph(directory / "hnsw_global.bin", dim, n, params["ef_search"])
        check_hnsw_graph(graph, np.arange(n, dtype=np.int64), dim, "hnsw_global.bin")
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
        cells: ExactCells | HNSWCells = ExactCells(x, labels, n_cells)
    else:
        graphs = []
        for c in range(n_cells):
            name = HNSWCells.file_name(c)
            g = load_hnsw_graph(directory / name, dim, int(sizes[c]), params["ef_search"])
            check_hnsw_graph(g, np.nonzero(labels == c)[0].astype(np.int64), dim, name)
            graphs.append(g)
        cells = HNSWCells(graphs)
    return ClusteredSearcher(strategy, partition, cells, n_probe=int(params.get("n_probe", 1)),
                             build_params=build_params, num_threads=num_threads,
                             probe_margin=params.get("probe_margin"))
