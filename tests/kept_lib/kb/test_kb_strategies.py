"""The four strategies: recall vs brute force, single == batched, small cells, ef clamping, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from _kb_helpers import clustered, recall

from kept_lib.kb.exact import ExactSearcher
from kept_lib.kb.kmeans import KMeansPartition, fit_kmeans, normalize_rows
from kept_lib.kb.searcher import Searcher, effective_ef
from kept_lib.kb.strategies import build_searcher

STRATS = ["exact", "kmeans", "hnsw", "kmeans_hnsw"]


@pytest.fixture(scope="module")
def data():
    x, q = clustered(2000, 200, seed=0)
    partition = fit_kmeans(x, 8, n_init=2, seed=0)
    built = {s: build_searcher(s, x, n_clusters=8, ef_search=32, n_probe=2, probe_margin=0.1, num_threads=1,
                               partition=partition) for s in STRATS}
    return x, q, built


# recall floors on this seeded data (measured: exact 1.0, hnsw ~1.0, clustered >= 0.99 with 2 probes)
FLOOR = {"exact": 1.0, "kmeans": 0.97, "hnsw": 0.97, "kmeans_hnsw": 0.95}


@pytest.mark.parametrize("strategy", STRATS)
@pytest.mark.parametrize("k", [1, 2, 5])
def test_recall_against_brute_force(data, strategy, k):
    x, q, built = data
    truth = np.argsort(-(q @ x.T), axis=1)[:, :k]
    ids, _ = built[strategy].search(q, k)
    assert recall(ids, truth) >= FLOOR[strategy]


@pytest.mark.parametrize("strategy", STRATS)
def test_results_are_distinct_sorted_true_cosines(data, strategy):
    x, q, built = data
    s = built[strategy]
    assert isinstance(s, Searcher)
    ids, sims = s.search(q, 5)
    assert ids.shape == sims.shape == (len(q), 5) and ids.dtype == np.int64 and sims.dtype == np.float32
    assert all(len(set(r.tolist())) == 5 for r in ids)
    assert np.all(np.diff(sims, axis=1) <= 1e-6)
    np.testing.assert_allclose(sims, np.einsum("qd,qkd->qk", q, x[ids]), atol=1e-5)  # 1 - cosine distance


@pytest.mark.parametrize("strategy", STRATS)
@pytest.mark.parametrize("probe", [(1, None), (2, None), (3, 0.05)])
def test_single_query_path_equals_batched(data, strategy, probe):
    x, q, built = data
    s = built[strategy]
    s.configure(n_probe=probe[0], probe_margin=probe[1])
    try:
        for k in (1, 3):
            ids, sims = s.search(q[:60], k)
            for i in range(60):
                i1, s1 = s.search_one(q[i], k)
                np.testing.assert_array_equal(i1, ids[i])
                np.testing.assert_allclose(s1, sims[i], atol=1e-6)
    finally:
        s.configure(n_probe=2, probe_margin=0.1)


def _tiny_cell_partition(x: np.ndarray, u: np.ndarray) -> KMeansPartition:
    """Cell 0 = the 2 rows nearest u (centroid u); the rest split by sign of the first coordinate."""
    near = np.argsort(-(x @ u))[:2]
    labels = np.where(x[:, 0] > 0, 1, 2).astype(np.int32)
    labels[near] = 0
    cents = np.stack([u] + [x[labels == c].mean(0) for c in (1, 2)])
    return KMeansPartition(normalize_rows(cents), labels, inertia=0.0, n_iter=0)


@pytest.mark.parametrize("strategy", ["kmeans", "kmeans_hnsw"])
def test_cell_smaller_than_k_still_answers_k(strategy):
    rng = np.random.RandomState(7)
    x = normalize_rows(rng.randn(300, 16))
    u = normalize_rows(rng.randn(1, 16))[0]
    part = _tiny_cell_partition(x, u)
    s = build_searcher(strategy, x, n_probe=1, ef_search=64, num_threads=1, partition=part)
    probed = np.nonzero(np.isin(part.labels, [0, int(np.argmax(part.centroids[1:] @ u)) + 1]))[0]
    for k in (1, 2, 3, 5):
        ids, sims = s.search_one(u, k)
        assert len(ids) == k == len(set(ids.tolist()))
        # exactly the top k among the probed cells (cell 0 plus the next-nearest cell)
        want = probed[np.argsort(-(x[probed] @ u))[:k]]
        if strategy == "kmeans":
            np.testing.assert_array_equal(ids, want)
        else:
            assert recall(ids[None], want[None]) >= 0.8
        bi, _ = s.search(u[None, :], k)
        np.testing.assert_array_equal(bi[0], ids)
    assert set(np.nonzero(part.labels == 0)[0]) <= set(s.search_one(u, 5)[0].tolist())


def test_every_cell_tiny_probes_until_k_rows():
    x = normalize_rows(np.random.RandomState(3).randn(12, 8))
    part = fit_kmeans(x, 10, n_init=1)
    s = build_searcher("kmeans_hnsw", x, n_probe=1, num_threads=1, partition=part)
    exact = ExactSearcher(x)
    for k in (4, 12):
        ids, _ = s.search(x, k)
        assert all(len(set(r.tolist())) == k for r in ids)
        np.testing.assert_array_equal(np.sort(s.search_one(x[0], 12)[0]), np.arange(12))
    np.testing.assert_array_equal(s.search(x, 12)[0][:, 0], exact.search(x, 1)[0][:, 0])


def test_ef_is_clamped_to_k():
    assert effective_ef(50, 5) == 50 and effective_ef(3, 20) == 20
    x, q = clustered(500, 10, seed=5)
    for strategy in ("hnsw", "kmeans_hnsw"):
        s = build_searcher(strategy, x, n_clusters=2, ef_search=3, n_probe=1, num_threads=1)
        ids, _ = s.search_one(q[0], 40)  # ef 3 < k 40: must still return 40 distinct neighbours
        assert len(set(ids.tolist())) == 40
        graphs = [s.graph] if strategy == "hnsw" else s.cells.graphs
        assert max(g.index.ef for g in graphs) == 40
        s.search_one(q[0], 2)
        assert max(g.index.ef for g in graphs) == 3  # back to the configured ef when k <= ef_search


@pytest.mark.parametrize("strategy", STRATS)
def test_bad_queries_and_k_raise(data, strategy):
    x, q, built = data
    s = built[strategy]
    with pytest.raises(ValueError, match="shape"):
        s.search(q[:, :64], 2)
    with pytest.raises(ValueError, match="shape"):
        s.search_one(q[0, :64], 2)
    with pytest.raises(ValueError, match="k must be"):
        s.search(q, len(x) + 1)
    with pytest.raises(ValueError, match="k must be"):
        s.search_one(q[0], 0)


def test_unknown_strategy():
    with pytest.raises(ValueError, match="unknown strategy"):
        build_searcher("lsh", np.eye(4, dtype=np.float32))
