"""Answering the retrieve stage from a kb artifact: which index answers, top-K neighbours per query clip
(never from its own scene) with single-query latency, and the strategy x Top-k benchmark on the kb."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from kept_lib.dataset.paths import RootedPaths
from kept_lib.kb.benchmark import benchmark_searchers
from kept_lib.kb.build import index_folder_name
from kept_lib.kb.config import STRATEGIES, RetrieveConfig
from kept_lib.kb.index import KnowledgeBase, load_index
from kept_lib.kb.searcher import Searcher
from kept_lib.engine.stage_api import ArtifactView, StageInputError

# ---------------------------------------------------------------------------------------- which index


def _index_folders(kb_view: ArtifactView) -> list[Path]:
    """Every index folder of a kb artifact: index/ first, then ablation/<strategy>/ by name."""
    ablation = kb_view.path / "ablation"
    extra = sorted(p for p in ablation.iterdir() if p.is_dir()) if ablation.is_dir() else []
    return [kb_view.file("index"), *extra]


def select_index_folder(kb_view: ArtifactView, strategy: str | None) -> Path:
    """The folder of the kb artifact whose index answers ``retrieve.strategy``.

    Args:
        kb_view: the kb artifact.
        strategy: None (the main ``index/``, i.e. ``kb.strategy``) or a strategy name: ``index/`` if it was
            built with that strategy, else ``ablation/<strategy>/``.

    Raises:
        StageInputError: the kb artifact holds no index of ``strategy`` (the message names the strategy,
            what the artifact holds, and the ``kb.ablation_strategies`` setting that builds it).
    """
    main_strategy = kb_view.summary.get("strategy")  # the kb stage's kb.strategy: what index/ holds
    if strategy is None or strategy == main_strategy:
        return kb_view.file("index")
    # a folder inside the artifact, not one a planted symlink leads to (kept_lib/dataset/paths.py)
    folder = RootedPaths(kb_view.path, f"kb artifact {kb_view.key}").join(
        index_folder_name(strategy, main_strategy), f"kb/{kb_view.key}, the index of retrieve.strategy={strategy!r}")
    if folder.is_dir():
        return folder
    held = kb_view.summary.get("strategies_built") or [f.name for f in _index_folders(kb_view)]
    raise StageInputError(
        f"retrieve.strategy={strategy!r}, but kb artifact {kb_view.key} has no {strategy} index (it holds {held}); "
        f"add {strategy!r} to kb.ablation_strategies (or make it kb.strategy) so the kb stage builds it"
    )


def load_answering_index(kb_view: ArtifactView, cfg: RetrieveConfig) -> tuple[KnowledgeBase, Path]:
    """The index ``retrieve.strategy`` selects, configured with the query-time parameters, and its folder.

    Raises:
        StageInputError: no such index, a folder whose verified metadata names another strategy, or
            ``top_k`` above the kb's clip count.
    """
    index_dir = select_index_folder(kb_view, cfg.strategy)
    kb = load_index(index_dir)
    if cfg.strategy is not None and kb.strategy != cfg.strategy:  # folder name and verified metadata disagree
        raise StageInputError(f"{index_dir} holds a {kb.strategy} index, not the {cfg.strategy} that retrieve.strategy asks for")
    kb.searcher.configure(ef_search=cfg.ef_search, n_probe=cfg.n_probe)
    if cfg.top_k > kb.count:
        raise StageInputError(f"retrieve.top_k={cfg.top_k} exceeds the {kb.count} clips in kb index {index_dir}")
    return kb, index_dir


def load_kb_searchers(kb_view: ArtifactView, loaded: KnowledgeBase, loaded_from: Path | None = None) -> dict[str, Searcher]:
    """Every index of a kb artifact (index/ and ablation/*) by strategy name, in Table 5 order.

    Args:
        kb_view: the kb artifact.
        loaded: an index already loaded from it, used as is rather than read again.
        loaded_from: the folder ``loaded`` came from (default: index/).
    """
    loaded_from = (loaded_from or kb_view.file("index")).resolve()
    found: dict[str, Searcher] = {loaded.strategy: loaded.searcher}
    for folder in _index_folders(kb_view):
        if folder.resolve() != loaded_from:
            kb = load_index(folder, expected_dim=loaded.dim)
            found.setdefault(kb.strategy, kb.searcher)
    rank = {s: i for i, s in enumerate(STRATEGIES)}
    return {s: found[s] for s in sorted(found, key=lambda s: rank.get(s, len(rank)))}


# ------------------------------------------------------------------------------------------ queries


def query_scenes(clip_ids: list[str], clips: pd.DataFrame, subset: str, where: Path) -> list[str]:
    """The scene of each embedded clip, from the clips table; StageInputError when kb and clips disagree."""
    scene_of = dict(zip(clips["clip_id"], clips["scene_name"]))
    unknown = [c for c in clip_ids if c not in scene_of]
    if unknown:
        raise StageInputError(f"{len(unknown)} embedded {subset} clips (e.g. {unknown[0]!r}) are absent from "
                              f"{where}: kb and clips artifacts disagree")
    return [scene_of[c] for c in clip_ids]


def retrieve_subset(kb: KnowledgeBase, emb: np.ndarray, clip_ids: list[str], scenes: list[str], k: int,
                    subset: str, progress: Callable = lambda it, **_: it) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Top-``k`` neighbours of each query clip outside its own scene, one ``query_one`` call each.

    Args:
        kb: the answering index. emb: (N, D) query embeddings. clip_ids, scenes: the N queries.
        k: neighbours per query. subset: for messages. progress: ``ctx.progress``.

    Returns:
        (ids (N, k) int64 kb rows, sims (N, k) float32, latency (N,) µs of each call, scene filter included).

    Raises:
        StageInputError: a query with fewer than ``k`` kb clips outside its scene.
    """
    ids = np.empty((len(clip_ids), k), dtype=np.int64)
    sims = np.empty((len(clip_ids), k), dtype=np.float32)
    lat = np.empty(len(clip_ids), dtype=np.float64)
    clock = time.perf_counter_ns
    for i in progress(range(len(clip_ids)), total=len(clip_ids), desc=f"retrieve {subset}"):
        q = emb[i]
        t0 = clock()
        try:
            ids[i], sims[i] = kb.query_one(q, k, scenes[i])
        except ValueError as e:
            raise StageInputError(f"{subset} clip {clip_ids[i]!r}: {e}") from None
        lat[i] = (clock() - t0) / 1e3
    own = int(sum(kb.scene_names[j] == s for row, s in zip(ids, scenes) for j in row))
    if own:  # the over-fetch rule makes this impossible; never publish a leak
        raise RuntimeError(f"{own} {subset} neighbours come from the query's own scene")
    return ids, sims, lat


def subset_summary(sims: np.ndarray, lat: np.ndarray) -> dict[str, Any]:
    """A retrieved subset's summary: clip count, latency mean / p50 / p99 (µs), mean top-1 score, own-scene 0."""
    return {
        "clips": len(lat),
        "latency_us_mean": float(lat.mean()) if len(lat) else None,
        "latency_us_p50": float(np.percentile(lat, 50)) if len(lat) else None,
        "latency_us_p99": float(np.percentile(lat, 99)) if len(lat) else None,
        "top1_score_mean": float(sims[:, 0].mean()) if len(lat) else None,
        "own_scene_neighbours": 0,
    }


# --------------------------------------------------------------------------------------- benchmark


def benchmark_kb(kb_view: ArtifactView, kb: KnowledgeBase, index_dir: Path, query_sets: list[np.ndarray],
                 cfg: RetrieveConfig, log=None) -> tuple[pd.DataFrame, int]:
    """The strategy x Top-k latency / recall table of every index in the kb artifact.

    Args:
        kb_view: the kb artifact. kb, index_dir: the answering index and its folder (not loaded again).
        query_sets: the retrieved subsets' query embeddings (empty: the kb's own rows are the queries),
            subsampled to ``bench_max_queries``. cfg: the retrieve config. log: a logger.

    Returns:
        (the ``benchmark_searchers`` table, number of queries).
    """
    queries = np.concatenate([q for q in query_sets if len(q)]) if any(len(q) for q in query_sets) else kb.embeddings
    if len(queries) > cfg.bench_max_queries:
        pick = np.random.default_rng(cfg.bench_seed).choice(len(queries), cfg.bench_max_queries, replace=False)
        queries = queries[np.sort(pick)]
    searchers = load_kb_searchers(kb_view, kb, index_dir)
    for s in searchers.values():
        s.configure(ef_search=cfg.ef_search, n_probe=cfg.n_probe)
    ks = [kk for kk in cfg.bench_top_ks if kk <= kb.count]
    table = benchmark_searchers(searchers, kb.embeddings, queries, top_ks=ks, warmup=cfg.bench_warmup,
                                dataset="kb", log=log)
    return table, len(queries)


def latency_summary(table: pd.DataFrame) -> dict[str, dict[str, float]]:
    """Headline benchmark figures per strategy (means over Top-k): latency mean / p50 (µs), recall, batch qps."""
    return {
        s: {"mean_us": float(g["mean_us"].mean()), "p50_us": float(g["p50_us"].mean()),
            "recall_mean": float(g["recall_at_k"].mean()), "batch_qps": float(g["batch_qps"].mean())}
        for s, g in table.groupby("strategy", sort=False)
    }
