"""Benchmark helpers: recall definition, table columns, markdown rendering."""

from __future__ import annotations

import numpy as np
from _kb_helpers import clustered

from kept_lib.kb.benchmark import benchmark_searchers, recall_at_k, render_latency_markdown, time_single_queries
from kept_lib.kb.strategies import build_searcher


def test_recall_at_k_counts_set_overlap():
    truth = np.array([[1, 2], [3, 4]])
    assert recall_at_k(np.array([[2, 1], [3, 9]]), truth) == 0.75


def test_benchmark_table_and_markdown():
    x, q = clustered(600, 40, seed=9)
    searchers = {s: build_searcher(s, x, n_clusters=3, n_init=1, num_threads=1) for s in ("exact", "kmeans_hnsw")}
    df = benchmark_searchers(searchers, x, q, top_ks=[1, 3], warmup=5, dataset="tiny",
                             settings={"kmeans_hnsw": [{"ef_search": 8}, {"ef_search": 40, "n_probe": 2}]})
    assert len(df) == 2 + 4
    assert {"mean_us", "p50_us", "p99_us", "recall_at_k", "batch_qps", "speedup_p50_vs_exact"} <= set(df.columns)
    assert (df[df.strategy == "exact"].recall_at_k == 1.0).all()
    assert (df.p99_us >= df.p50_us).all() and (df.batch_qps > 0).all() and (df.n_queries == 40).all()
    assert set(df[df.strategy == "kmeans_hnsw"].ef_search) == {8, 40}
    md = render_latency_markdown(df)
    assert "k-means & HNSW" in md and "Top-3 p50 µs" in md and "ef=40, probe=2" in md


def test_time_budget_stops_early_but_times_at_least_50():
    x, q = clustered(300, 120, seed=1)
    lat, ids = time_single_queries(build_searcher("exact", x), q, 2, warmup=0, max_seconds=0.0)
    assert len(lat) == 50 and ids.shape == (50, 2)
