"""Latency / recall benchmark of the retrieval strategies (the paper's Table 5, plus recall).

Single-query latency is measured as a user calls it: one Python call of ``searcher.search_one(q, k)``
per query, timed with ``time.perf_counter_ns`` around the call, after untimed warm-up queries. Recall@k
is ``|approx top-k ∩ exact top-k| / k`` averaged over queries, against brute-force cosine search, on
the very results that were timed. Batched throughput is ``searcher.search(all queries, k)`` wall time,
best of several repetitions (hnswlib and BLAS use every core). ``bench/bench_kb.py`` drives this on synthetic data; the
``retrieve`` stage runs it on the real knowledge base and publishes the table.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from kept_lib.kb.exact import ExactSearcher
from kept_lib.kb.searcher import Searcher

STRATEGY_LABELS = {  # the paper's Table 5 row names
    "exact": "Simple search (exact cosine)",
    "kmeans": "k-means only",
    "hnsw": "HNSW only",
    "kmeans_hnsw": "k-means & HNSW",
}


def time_single_queries(
    searcher: Searcher, queries: np.ndarray, k: int, *, warmup: int = 200, max_seconds: float = 5.0
) -> tuple[np.ndarray, np.ndarray]:
    """Time ``search_one`` per query.

    Args:
        queries: (Q, D) float32.
        warmup: untimed calls first (cycling through the queries).
        max_seconds: stop early once this much time was spent timing (slow strategies at 1M rows); at
            least min(Q, 50) queries are always timed.

    Returns:
        latencies (n,) int64 ns, and ids (n, k) int64 of the n <= Q queries timed (in order).
    """
    n_q = len(queries)
    for i in range(warmup):
        searcher.search_one(queries[i % n_q], k)
    lat = np.empty(n_q, dtype=np.int64)
    ids = np.empty((n_q, k), dtype=np.int64)
    clock = time.perf_counter_ns
    budget = int(max_seconds * 1e9)
    spent = 0
    n = 0
    for i in range(n_q):
        q = queries[i]
        t0 = clock()
        got, _ = searcher.search_one(q, k)
        dt = clock() - t0
        lat[i] = dt
        ids[i] = got
        n = i + 1
        spent += dt
        if spent > budget and n >= min(n_q, 50):
            break
    return lat[:n], ids[:n]


def measure_batch_qps(searcher: Searcher, queries: np.ndarray, k: int, *, min_seconds: float = 0.3,
                      min_reps: int = 3) -> float:
    """Queries per second of ``search(queries, k)``: the best of >= ``min_reps`` repetitions spanning at
    least ``min_seconds`` (as ``timeit`` reports the minimum: other processes only ever add time)."""
    searcher.search(queries[: min(len(queries), 256)], k)  # warm-up
    best, reps, start = float("inf"), 0, time.perf_counter()
    while reps < min_reps or time.perf_counter() - start < min_seconds:
        t0 = time.perf_counter()
        searcher.search(queries, k)
        best = min(best, time.perf_counter() - t0)
        reps += 1
    return len(queries) / best


def recall_at_k(ids: np.ndarray, truth: np.ndarray) -> float:
    """Mean over rows of |ids ∩ truth| / k; ids and truth are (Q, k)."""
    k = truth.shape[1]
    hits = (ids[:, :, None] == truth[:, None, :]).any(axis=2).sum(axis=1)
    return float(hits.mean() / k)


def benchmark_searchers(
    searchers: Mapping[str, Searcher],
    db: np.ndarray,
    queries: np.ndarray,
    *,
    top_ks: Sequence[int] = (1, 2, 3, 4, 5),
    settings: Mapping[str, Sequence[Mapping[str, Any]]] | None = None,
    warmup: int = 200,
    max_seconds_per_cell: float = 5.0,
    rounds: int = 1,
    batch: bool = True,
    batch_seconds: float = 0.3,
    dataset: str = "",
    log: logging.Logger | None = None,
) -> pd.DataFrame:
    """Benchmark every searcher at every k (and every query-time setting in ``settings``).

    With ``rounds`` > 1 every (strategy, setting, k) cell is timed once per round, round-robin, and its
    latencies are pooled: a slow spell of a shared machine then hits every cell alike instead of whichever
    cell happened to run during it, so the speed-up against exact search is measured under the same
    conditions (the exact cells of the same rounds).

    Args:
        searchers: strategy name -> searcher over ``db``.
        db: (N, D) float32 unit rows (for the exact ground truth).
        queries: (Q, D) float32 unit rows.
        top_ks: the k values (Table 5: 1..5).
        settings: strategy -> list of ``configure`` kwargs to sweep (ef_search, n_probe, probe_margin);
            a strategy not listed is measured as configured.
        warmup, max_seconds_per_cell: see ``time_single_queries`` (per cell and round).
        rounds: timing rounds (>= 1).
        batch: also measure batched queries/s (repeated for at least ``batch_seconds``; best of rounds).
        dataset: a label stored in every row.

    Returns:
        One row per (strategy, setting, k): dataset, strategy, label, ef_search, n_probe, probe_margin, k,
        n_db, n_queries, rounds, mean_us, p50_us, p99_us, recall_at_k, batch_qps, speedup_p50_vs_exact.
    """
    if rounds < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds}")
    log = log or logging.getLogger("kept")
    queries = np.ascontiguousarray(queries, dtype=np.float32)
    k_max = max(top_ks)
    truth, _ = ExactSearcher(db).search(queries, k_max)  # (Q, k_max) exact ids
    cells = [(name, dict(setting), k) for name in searchers
             for setting in (settings or {}).get(name) or [{}] for k in top_ks]
    latencies: list[list[np.ndarray]] = [[] for _ in cells]
    first_ids: list[np.ndarray | None] = [None] * len(cells)
    qps = [0.0] * len(cells)
    params: list[dict[str, Any]] = [{}] * len(cells)
    for r in range(rounds):
        for i, (name, setting, k) in enumerate(cells):
            searcher = searchers[name]
            searcher.configure(**setting)
            params[i] = searcher.params()
            lat, ids = time_single_queries(searcher, queries, k, warmup=warmup if r == 0 else min(warmup, 20),
                                           max_seconds=max_seconds_per_cell)
            latencies[i].append(lat)
            if first_ids[i] is None:
                first_ids[i] = ids
            if batch:
                qps[i] = max(qps[i], measure_batch_qps(searcher, queries, k, min_seconds=batch_seconds))
    rows = []
    for i, (name, setting, k) in enumerate(cells):
        us = np.concatenate(latencies[i]) / 1e3
        ids = first_ids[i]
        p = params[i]
        row = {
            "dataset": dataset,
            "strategy": name,
            "label": STRATEGY_LABELS.get(name, name),
            "ef_search": p.get("ef_search"),
            "n_probe": p.get("n_probe"),
            "probe_margin": p.get("probe_margin"),
            "k": k,
            "n_db": len(db),
            "n_queries": len(ids),
            "rounds": rounds,
            "mean_us": float(us.mean()),
            "p50_us": float(np.percentile(us, 50)),
            "p99_us": float(np.percentile(us, 99)),
            "recall_at_k": recall_at_k(ids, truth[: len(ids), :k]),
            "batch_qps": qps[i] if batch else float("nan"),
        }
        rows.append(row)
        log.info("bench %s %s k=%d %s: p50 %.1f us, recall %.4f, %.0f q/s", dataset, name, k, setting,
                 row["p50_us"], row["recall_at_k"], row["batch_qps"])
    df = pd.DataFrame(rows)
    exact = df[df.strategy == "exact"].groupby("k")["p50_us"].first() if (df.strategy == "exact").any() else None
    df["speedup_p50_vs_exact"] = df["k"].map(exact) / df["p50_us"] if exact is not None else float("nan")
    return df


def render_latency_markdown(df: pd.DataFrame, title: str = "Retrieval latency (Table 5)", stat: str = "p50_us") -> str:
    """Table 5 layout (strategy x Top-k latency in µs, ``stat`` = p50_us or mean_us) plus a detail table.

    The grid shows the median by default: on a shared machine the mean is dominated by preemption
    outliers (see p99 in the detail table); the paper's Table 5 reports means.
    """
    word = {"p50_us": "p50", "mean_us": "mean"}.get(stat, stat)
    lines = [f"## {title}", ""]
    for dataset, part in df.groupby("dataset", sort=False):
        ks = sorted(part["k"].unique())
        head = ("| strategy | setting | " + " | ".join(f"Top-{k} {word} µs" for k in ks)
                + f" | overall {word} µs | mean recall@k |")
        lines += [f"### {dataset}  (N = {int(part['n_db'].iloc[0])})", "", head,
                  "|" + "---|" * (len(ks) + 4)]
        for (strategy, setting), g in part.groupby(["strategy", part.apply(_setting, axis=1)], sort=False):
            g = g.set_index("k")
            cells = " | ".join(f"{g.loc[k, stat]:.1f}" for k in ks)
            lines.append(f"| {STRATEGY_LABELS.get(strategy, strategy)} | {setting} | {cells} | "
                         f"{g[stat].mean():.1f} | {g['recall_at_k'].mean():.4f} |")
        lines += ["", "| strategy | setting | k | p50 µs | p99 µs | mean µs | recall@k | batch q/s | p50 speed-up vs exact |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for _, r in part.iterrows():
            lines.append(f"| {r['strategy']} | {_setting(r)} | {r['k']} | {r['p50_us']:.1f} | {r['p99_us']:.1f} | "
                         f"{r['mean_us']:.1f} | {r['recall_at_k']:.4f} | {r['batch_qps']:.0f} | {r['speedup_p50_vs_exact']:.1f}x |")
        lines.append("")
    return "\n".join(lines)


def _setting(r: pd.Series) -> str:
    parts = []
    if pd.notna(r.get("ef_search")):
        parts.append(f"ef={int(r['ef_search'])}")
    if pd.notna(r.get("n_probe")):
        parts.append(f"probe={int(r['n_probe'])}")
    if pd.notna(r.get("probe_margin")):
        parts.append(f"margin={r['probe_margin']:g}")
    return ", ".join(parts) or "-"
