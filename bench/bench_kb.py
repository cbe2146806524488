"""Benchmark the four retrieval strategies (paper Table 5) for latency and recall.

How to run (from the repository root):

    .venv/bin/python bench/bench_kb.py --sizes 10000                       # 10k synthetic, full table + curve
    .venv/bin/python bench/bench_kb.py --sizes 1000000 --strategies exact,kmeans_hnsw --sweep-k 10
    .venv/bin/python bench/bench_kb.py --sizes 0 --kb-embeddings artifacts/kb/<key>/embeddings/kb.parquet \
        --kb-queries artifacts/kb/<key>/embeddings/val.parquet

For each dataset and strategy, at top-k 1..5: mean / p50 / p99 single-query latency (one Python call of
``search_one`` per query, perf_counter_ns, after warm-up), recall@k against exact cosine search, and
batched queries/s. ``--sweep`` adds the latency/recall curve of the graph strategies over ef_search and
the probe rule. Results: markdown on stdout, plus ``<out>/bench_kb.{parquet,md}``.

Synthetic data: ``tests.support.kb_vectors.clustered_unit_vectors`` (a mixture of 32 Gaussians in a 12-d
subspace, randomly rotated into 128-d, plus 0.02 isotropic noise, normalised); queries are held-out
draws from the same mixture.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from kept_lib.kb.benchmark import benchmark_searchers, render_latency_markdown  # noqa: E402
from kept_lib.kb.config import STRATEGIES, KBConfig  # noqa: E402
from kept_lib.kb.kmeans import fit_kmeans, normalize_rows  # noqa: E402
from kept_lib.kb.strategies import build_searcher  # noqa: E402
from tests.support.kb_vectors import clustered_unit_vectors  # noqa: E402

SWEEP_EF = (4, 8, 12, 14, 16, 20, 24, 32, 50, 100)
SWEEP_PROBE = ((1, None), (2, 0.05), (2, 0.1), (2, 0.15), (2, None), (3, 0.1))  # (n_probe, probe_margin)


def build_all(x: np.ndarray, strategies: list[str], cfg: KBConfig, log: logging.Logger) -> tuple[dict, dict]:
    """Build each strategy with cfg's parameters (one shared k-means partition). Returns searchers, seconds."""
    searchers, seconds = {}, {}
    partition, km_s = None, 0.0
    if any(s.startswith("kmeans") for s in strategies):
        t0 = time.perf_counter()
        partition = fit_kmeans(x, cfg.n_clusters, n_init=cfg.n_init, max_iter=cfg.max_iter, seed=cfg.seed)
        km_s = time.perf_counter() - t0
        log.info("k-means (%d clusters, n_init %d) on %d rows: %.1f s; sizes %s", len(partition.centroids),
                 cfg.n_init, len(x), km_s, partition.sizes.tolist())
    for s in strategies:
        t0 = time.perf_counter()
        searchers[s] = build_searcher(
            s, x, n_clusters=cfg.n_clusters, n_init=cfg.n_init, max_iter=cfg.max_iter, seed=cfg.seed, M=cfg.M,
            ef_construction=cfg.ef_construction, ef_search=cfg.ef_search, n_probe=cfg.n_probe,
            probe_margin=cfg.probe_margin, num_threads=cfg.num_threads, partition=partition,
        )
        seconds[s] = time.perf_counter() - t0 + (km_s if s.startswith("kmeans") else 0.0)
        log.info("built %s over %d rows in %.1f s", s, len(x), seconds[s])
    return searchers, seconds


def sweep_settings(strategies: list[str]) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    if "hnsw" in strategies:
        out["hnsw"] = [{"ef_search": ef} for ef in SWEEP_EF]
    if "kmeans_hnsw" in strategies:
        out["kmeans_hnsw"] = [{"ef_search": ef, "n_probe": p, "probe_margin": m} for p, m in SWEEP_PROBE for ef in SWEEP_EF]
    if "kmeans" in strategies:
        out["kmeans"] = [{"n_probe": p, "probe_margin": m} for p, m in SWEEP_PROBE]
    return out


def run_dataset(name: str, db: np.ndarray, queries: np.ndarray, args, cfg: KBConfig, log: logging.Logger) -> pd.DataFrame:
    strategies = args.strategies
    searchers, build_s = build_all(db, strategies, cfg, log)
    table = benchmark_searchers(searchers, db, queries, top_ks=args.top_ks, warmup=args.warmup,
                                max_seconds_per_cell=args.max_seconds, rounds=args.rounds,
                                batch_seconds=args.batch_seconds, dataset=name, log=log)
    table["build_s"] = table["strategy"].map(build_s)
    table["kind"] = "table5"
    frames = [table]
    if args.sweep:
        for s in searchers.values():
            s.configure(ef_search=cfg.ef_search, n_probe=cfg.n_probe, probe_margin=cfg.probe_margin)
        settings = sweep_settings(strategies)
        # exact search is timed inside the curve's own rounds, so each point's speed-up compares
        # latencies measured side by side (round-robin), not minutes apart
        curve_searchers = {k: v for k, v in searchers.items() if k in settings or k == "exact"}
        curve = benchmark_searchers(curve_searchers, db, queries,
                                    top_ks=args.sweep_k, settings=settings, warmup=args.warmup,
                                    max_seconds_per_cell=args.max_seconds, rounds=args.rounds,
                                    batch=args.sweep_batch, batch_seconds=args.batch_seconds,
                                    dataset=name, log=log)
        curve["build_s"] = curve["strategy"].map(build_s)
        curve["kind"] = "sweep"
        frames.append(curve)
    return pd.concat(frames, ignore_index=True)


def main(argv: list[str] | None = None) -> pd.DataFrame:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="10000", help="comma-separated synthetic database sizes (0 = none)")
    ap.add_argument("--queries", type=int, default=1000, help="query rows per synthetic dataset")
    ap.add_argument("--kb-embeddings", type=Path, help="an embeddings parquet (e.g. a kb artifact's embeddings/kb.parquet)")
    ap.add_argument("--kb-queries", type=Path, nargs="*", default=[], help="query embeddings parquet(s); default: 10%% of the kb held out")
    ap.add_argument("--strategies", default=",".join(STRATEGIES))
    ap.add_argument("--top-ks", default="1,2,3,4,5")
    ap.add_argument("--sweep", action=argparse.BooleanOptionalAction, default=True, help="ef / probe curve")
    ap.add_argument("--sweep-k", default="2", help="k values of the curve (e.g. 2,10)")
    ap.add_argument("--sweep-batch", action="store_true", help="also measure batched q/s for every curve point")
    ap.add_argument("--n-clusters", type=int, default=KBConfig().n_clusters)
    ap.add_argument("--n-init", type=int, default=KBConfig().n_init)
    ap.add_argument("--ef-search", type=int, default=KBConfig().ef_search)
    ap.add_argument("--n-probe", type=int, default=KBConfig().n_probe)
    ap.add_argument("--probe-margin", type=float, default=KBConfig().probe_margin, help="< 0 = always n_probe")
    ap.add_argument("--rounds", type=int, default=3,
                    help="round-robin timing rounds per cell, latencies pooled (same conditions for every cell)")
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--max-seconds", type=float, default=5.0, help="timing budget per (strategy, setting, k)")
    ap.add_argument("--batch-seconds", type=float, default=0.3, help="min wall time of each batched q/s measurement")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("/tmp/kept_bench_kb"))
    args = ap.parse_args(argv)
    args.strategies = [s for s in args.strategies.split(",") if s]
    args.top_ks = [int(k) for k in args.top_ks.split(",")]
    args.sweep_k = [int(k) for k in args.sweep_k.split(",")]
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    log = logging.getLogger("bench_kb")
    margin = None if args.probe_margin is not None and args.probe_margin < 0 else args.probe_margin
    cfg = KBConfig(n_clusters=args.n_clusters, n_init=args.n_init, ef_search=args.ef_search,
                   n_probe=args.n_probe, probe_margin=margin)
    log.info("machine: %s, %d CPUs visible, python %s; config %s", platform.processor() or platform.machine(),
             os.cpu_count(), platform.python_version(), cfg.model_dump_json())

    frames = []
    if args.kb_embeddings:
        from kept_lib.kb.tables import read_embeddings

        _, x = read_embeddings(args.kb_embeddings)
        x = normalize_rows(x)
        if args.kb_queries:
            db, q = x, normalize_rows(np.concatenate([read_embeddings(p)[1] for p in args.kb_queries]))
        else:
            perm = np.random.default_rng(args.seed).permutation(len(x))
            n_q = max(1, len(x) // 10)
            db, q = x[perm[n_q:]], x[perm[:n_q]]
        frames.append(run_dataset(f"kb ({args.kb_embeddings.parent.parent.name})", db, q, args, cfg, log))
    for n in (int(s) for s in args.sizes.split(",") if int(s) > 0):
        t0 = time.perf_counter()
        db, q = clustered_unit_vectors(n, n_queries=args.queries, seed=args.seed)
        log.info("synthetic %d x 128 + %d queries in %.1f s", n, len(q), time.perf_counter() - t0)
        label = f"{n // 10**6}M" if n >= 10**6 and n % 10**6 == 0 else f"{n // 1000}k" if n % 1000 == 0 else str(n)
        frames.append(run_dataset(f"synthetic {label}",
                                  db, q, args, cfg, log))
    df = pd.concat(frames, ignore_index=True)
    args.out.mkdir(parents=True, exist_ok=True)
    df.to_parquet(args.out / "bench_kb.parquet", index=False)
    md = render_latency_markdown(df[df.kind == "table5"], "Table 5 rows (configured parameters)")
    if (df.kind == "sweep").any():
        md += "\n" + render_latency_markdown(df[df.kind == "sweep"], "ef / probe curve")
    (args.out / "bench_kb.md").write_text(md, encoding="utf-8")
    (args.out / "bench_kb_args.json").write_text(json.dumps({k: str(v) for k, v in vars(args).items()}, indent=2))
    print(md)
    return df


if __name__ == "__main__":
    main()
