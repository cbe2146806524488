"""k-means partition of unit-norm embeddings (paper eq. 23) and the cosine cluster-assignment rule.

The paper (and the reference code) fits scikit-learn's Euclidean ``KMeans`` on L2-normalised embeddings.
We keep that fit, then *normalise the centroids* and assign every point - database rows and queries alike -
to the centroid of highest dot product. Why:

* For unit vectors ``||e - c||^2 = 1 + ||c||^2 - 2 e.c``; with unit centroids that is ``2 - 2 e.c``, so
  nearest-centroid is argmax of a dot product: a single (C, D) @ (D,) product and an argmax, the cheapest
  possible per-query step (about 1 µs for C=10), with no norm term to add.
* It is spherical k-means' assignment step: cells are cosine Voronoi cells on the sphere, matching the
  cosine distance the HNSW indexes use.
* Database rows are assigned with *the same rule* as queries, so a query equal to a database row always
  probes that row's cluster (using sklearn's labels while predicting by dot product breaks this at cell
  borders).

Clusters that end up empty under the cosine rule are dropped, so every returned centroid owns >= 1 row.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class KMeansPartition:
    """A cosine partition of ``N`` rows.

    Attributes:
        centroids: (C, D) float32, C-contiguous, unit-norm.
        labels: (N,) int32 cluster of each row under the cosine rule.
        inertia: sklearn's Euclidean objective (eq. 23) of the best restart, before normalisation.
        n_iter: Lloyd iterations of the best restart.
    """

    centroids: np.ndarray
    labels: np.ndarray
    inertia: float
    n_iter: int

    @property
    def sizes(self) -> np.ndarray:
        """(C,) int64 rows per cluster."""
        return np.bincount(self.labels, minlength=len(self.centroids)).astype(np.int64)


def fit_kmeans(
    x: np.ndarray, n_clusters: int, *, n_init: int = 10, max_iter: int = 300, seed: int = 42
) -> KMeansPartition:
    """Fit scikit-learn KMeans on unit vectors and return the cosine partition.

    Args:
        x: (N, D) float32 unit-norm rows.
        n_clusters: requested clusters; clamped to N (a kb smaller than n_clusters gets one row per cluster).
        n_init: restarts, best inertia kept.
        max_iter: Lloyd iterations per restart.
        seed: KMeans random_state.

    Returns:
        The partition; empty cosine cells are dropped, so ``len(centroids)`` may be below ``n_clusters``.

    Raises:
        ValueError: on an empty or non-2-D input.
    """
    from sklearn.cluster import KMeans  # heavy import, only needed at build time
    from threadpoolctl import threadpool_limits

    if x.ndim != 2 or len(x) == 0:
        raise ValueError(f"fit_kmeans needs a non-empty (N, D) array, got shape {x.shape}")
    n_clusters = min(int(n_clusters), len(x))
    km = KMeans(n_clusters=n_clusters, n_init=n_init, max_iter=max_iter, random_state=seed)
    # One OpenMP / BLAS thread: Lloyd's per-thread partial sums are reduced in an order that depends on the
    # thread count, so the centroids and the inertia would differ in their last bits between a run on all
    # cores and one in a Dask worker (one thread): one thread everywhere writes the same bytes.
    with threadpool_limits(limits=1):
        km.fit(x)
    centroids = normalize_rows(km.cluster_centers_.astype(np.float32))
    labels = assign_clusters(x, centroids)
    used = np.unique(labels)
    if len(used) < len(centroids):  # drop empty cells and renumber labels 0..C'-1
        centroids = np.ascontiguousarray(centroids[used])
        labels = np.searchsorted(used, labels).astype(np.int32)
    return KMeansPartition(
        centroids=centroids, labels=labels, inertia=float(km.inertia_), n_iter=int(km.n_iter_)
    )


def normalize_rows(x: np.ndarray) -> np.ndarray:
    """(N, D) -> (N, D) float32 C-contiguous unit rows; raises ValueError on zero or non-finite rows."""
    x = np.asarray(x, dtype=np.float32)
    norms = np.linalg.norm(x, axis=1, keepdims=True)
    bad = ~np.isfinite(norms[:, 0]) | (norms[:, 0] <= 1e-12)
    if bad.any():
        raise ValueError(f"{int(bad.sum())} rows are zero or non-finite (first at row {int(np.argmax(bad))})")
    return np.ascontiguousarray(x / norms)


def assign_clusters(x: np.ndarray, centroids: np.ndarray, chunk: int = 65536) -> np.ndarray:
    """(N, D) unit rows -> (N,) int32 index of the highest-dot-product unit centroid (chunked for 1M rows)."""
    out = np.empty(len(x), dtype=np.int32)
    for s in range(0, len(x), chunk):
        out[s : s + chunk] = np.argmax(x[s : s + chunk] @ centroids.T, axis=1)
    return out


def cosine_inertia(x: np.ndarray, centroids: np.ndarray, labels: np.ndarray) -> float:
    """Sum over rows of ``1 - e.c`` for the assigned unit centroid (the spherical k-means objective)."""
    return float(np.sum(1.0 - np.einsum("nd,nd->n", x, centroids[labels])))
