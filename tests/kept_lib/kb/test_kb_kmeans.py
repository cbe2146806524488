"""k-means partition: the objective decreases, the cosine rule is self-consistent, tiny inputs work."""

from __future__ import annotations

import numpy as np
import pytest
from _kb_helpers import clustered
from sklearn.cluster import KMeans

from kept_lib.kb.kmeans import assign_clusters, cosine_inertia, fit_kmeans, normalize_rows


def test_inertia_decreases_with_iterations():
    x, _ = clustered(1500, 0, seed=1)
    inertias = [KMeans(n_clusters=8, n_init=1, max_iter=it, random_state=0).fit(x).inertia_ for it in (1, 2, 5, 50)]
    assert all(b <= a + 1e-6 for a, b in zip(inertias, inertias[1:])), inertias
    assert inertias[-1] < inertias[0]


def test_objective_decreases_with_more_clusters():
    x, _ = clustered(1500, 0, seed=2)
    inertia = [fit_kmeans(x, c, n_init=3, seed=0).inertia for c in (2, 4, 8, 16)]
    assert all(b < a for a, b in zip(inertia, inertia[1:])), inertia
    # the cosine objective of the cosine assignment decreases too
    cos = []
    for c in (2, 4, 8, 16):
        p = fit_kmeans(x, c, n_init=3, seed=0)
        cos.append(cosine_inertia(x, p.centroids, p.labels))
    assert all(b < a for a, b in zip(cos, cos[1:])), cos


def test_partition_is_cosine_voronoi_and_contiguous():
    x, q = clustered(1000, 100, seed=3)
    p = fit_kmeans(x, 10, n_init=2, seed=0)
    c = p.centroids
    assert c.dtype == np.float32 and c.flags["C_CONTIGUOUS"]
    np.testing.assert_allclose(np.linalg.norm(c, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(p.labels, np.argmax(x @ c.T, axis=1))  # same rule as queries
    assert p.sizes.min() >= 1 and p.sizes.sum() == len(x)  # no empty cell survives
    np.testing.assert_array_equal(assign_clusters(q, c, chunk=7), np.argmax(q @ c.T, axis=1))


def test_more_clusters_than_rows_clamps():
    x = normalize_rows(np.random.RandomState(0).randn(3, 16))
    p = fit_kmeans(x, 10, n_init=1)
    assert len(p.centroids) == 3 and sorted(p.labels.tolist()) == [0, 1, 2]


def test_normalize_rows_rejects_zero_and_nan():
    with pytest.raises(ValueError, match="zero or non-finite"):
        normalize_rows(np.array([[1.0, 0.0], [0.0, 0.0]]))
    with pytest.raises(ValueError, match="row 0"):
        normalize_rows(np.array([[np.nan, 1.0]]))
