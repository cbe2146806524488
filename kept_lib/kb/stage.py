"""The ``kb`` stage (embed clips, build and save the index) and the ``retrieve`` stage (top-K per clip):
adapters from the StageContext to ``embedding``, ``build``, ``retrieval`` and ``tables``.

kb artifact:
    embeddings/{kb,finetune,val,test}.parquet   clip_id, embedding list<float32>[D]
    index/                                      the configured strategy (``kept_lib.kb.index.load_index``)
    ablation/<strategy>/                        the other strategies, for the Table 5 benchmark

retrieve artifact (answered by the index ``retrieve.strategy`` selects: index/ or ablation/<strategy>/):
    {finetune,val,test}.parquet   clip_id, scene_name, neighbor_ids, neighbor_scenes, neighbor_scores,
                                  neighbor_fut_x / _y / _speed
    timings (per-subset query latency, the strategy x Top-k latency / recall table) are measurements, not
    content: they go to the manifest's summary, so a recompute of the key writes the same bytes
"""

# Only the standard library, typing, stage_api and this package's config at module level: `kept plan` imports
# every stage module to read its declaration, so numpy, pandas, pyarrow, hnswlib and the kb modules that use
# them are imported inside the adapter functions.

from __future__ import annotations

import json
import time
from typing import TYPE_CHECKING, Any

from kept_lib.kb.config import SUBSETS, KBConfig, RetrieveConfig
from kept_lib.engine.stage_api import ArtifactView, StageContext, StageInputError, stage

if TYPE_CHECKING:
    import numpy as np
    import pandas as pd

    from kept_lib.kb.embedding import EmbedFn

# ------------------------------------------------------------------------------------------------ kb stage


@stage("kb", sections=("kb",), outputs=("embeddings/kb.parquet", "index/metadata.json"), description="clip embeddings and the k-means + per-cluster HNSW knowledge base")
def run_kb_stage(ctx: StageContext, dataset: ArtifactView, clips: ArtifactView, encoder: ArtifactView, *,
                 embed_fn: EmbedFn | None = None) -> dict[str, Any]:
    """Embed the kb/finetune/val/test clips and build the knowledge-base index over the kb clips.

    Args:
        ctx: config ``KBConfig``.
        dataset, encoder: the dataroot and the encoder artifact of the default embedder (unread with ``embed_fn``).
        clips: the clips artifact, every subset's table.
        embed_fn: clips table -> (N, D) embeddings; defaults to the encoder artifact's ``embed_clips``.

    Returns:
        Summary: clip counts, dimension, strategy, cluster sizes, k-means inertia, embed and build seconds,
        ``embed_shards`` (the chunks embedded through ``ctx.map``: ``kb.embed_chunk_clips`` clips each, for
        any runner) and ``embed_wall_seconds``.

    Raises:
        StageInputError: a missing subset file or column, duplicate clip ids, an empty kb, bad embeddings.
    """
    from kept_lib.kb.build import build_index, fit_partition, index_folder_name, strategies_to_build
    from kept_lib.kb.index import ITEM_COLUMNS, save_index

    cfg: KBConfig = ctx.config  # type: ignore[assignment]
    tables = _read_kb_clips(clips)
    summary: dict[str, Any] = {"counts": {}, "embed_seconds": {}, "embed_shards": 1}
    embeddings, dim = _embed_subsets(ctx, cfg, tables, embed_fn, summary, dataset=dataset, clips=clips, encoder=encoder)

    x = embeddings["kb"]
    items = tables["kb"][list(ITEM_COLUMNS)]
    partition, kmeans_s = fit_partition(x, cfg)
    build_s: dict[str, float] = {}
    strategies = strategies_to_build(cfg)
    for strategy in ctx.progress(strategies, desc="kb: build index"):
        kb, seconds = build_index(x, items, cfg, strategy, partition, kmeans_s)
        build_s[strategy] = round(seconds, 4)
        folder = index_folder_name(strategy, cfg.strategy)
        save_index(kb, ctx.out_dir / folder)
        ctx.log.info("kb: built %s over %d clips in %.2f s -> %s/", strategy, kb.count, seconds, folder)

    summary.update(
        dim=dim,
        strategy=cfg.strategy,
        strategies_built=strategies,
        n_clusters=int(len(partition.centroids)),
        cluster_sizes=partition.sizes.tolist(),
        kmeans_inertia=partition.inertia,
        kmeans_seconds=round(kmeans_s, 4),
        build_seconds=build_s,
        index_bytes=sum(p.stat().st_size for p in (ctx.out_dir / "index").iterdir()),
    )
    return summary


def _read_kb_clips(clips_view: ArtifactView) -> dict[str, pd.DataFrame]:
    """Every subset's clips table (the kb subset with the index's item columns; it must not be empty)."""
    from kept_lib.kb.embedding import EMBED_COLUMNS
    from kept_lib.kb.index import ITEM_COLUMNS
    from kept_lib.kb.tables import read_clips

    kb_clips = read_clips(clips_view, "kb", ITEM_COLUMNS + ("front_paths",))
    if len(kb_clips) == 0:
        raise StageInputError(f"{clips_view.file('kb.parquet')} has no clips: cannot build a knowledge base")
    return {s: kb_clips if s == "kb" else read_clips(clips_view, s, EMBED_COLUMNS) for s in SUBSETS}


def _check_frame_paths(dataroot, tables: dict[str, pd.DataFrame]) -> None:
    """Every frame the encoder will open stays inside the dataroot, checked before the first is opened."""
    from kept_lib.dataset.paths import check_table_paths

    for subset, table in tables.items():
        check_table_paths(dataroot, table, f"the clips artifact's {subset}.parquet", columns=("front_paths",))


def _embed_subsets(ctx: StageContext, cfg: KBConfig, tables: dict[str, pd.DataFrame], embed_fn: EmbedFn | None,
                   summary: dict[str, Any], *, dataset: ArtifactView, clips: ArtifactView, encoder: ArtifactView
                   ) -> tuple[dict[str, np.ndarray], int | None]:
    """Embed every subset (in chunks over ``ctx.map`` unless an ``embed_fn`` is given) and
    write ``embeddings/<subset>.parquet``; fills the summary's counts, seconds and shard count.

    Returns:
        (subset -> (N, D) unit embeddings, D).
    """
    import numpy as np

    from kept_lib.dataset import get_dataroot
    from kept_lib.kb.embedding import checked_embeddings, embed_chunked
    from kept_lib.kb.tables import write_embeddings

    chunked: dict[str, np.ndarray | None] = {}
    if embed_fn is None:  # chunks of every subset, through ctx.map (in process, or over a cluster)
        t0 = time.perf_counter()
        dataroot = str(get_dataroot(dataset)[0])
        _check_frame_paths(dataroot, tables)
        chunked, chunk_seconds, summary["embed_shards"] = embed_chunked(ctx.map, str(encoder.path), dataroot, tables,
                                                                        cfg.embed_batch_size, cfg.embed_chunk_clips)
        summary["embed_wall_seconds"] = round(time.perf_counter() - t0, 3)
    embeddings: dict[str, np.ndarray] = {}
    dim: int | None = None
    for subset in SUBSETS:
        clips = tables[subset]
        t0 = time.perf_counter()
        if len(clips):
            raw = chunked[subset] if chunked else embed_fn(clips)
            emb = checked_embeddings(raw, len(clips), dim, subset)
        else:
            emb = np.zeros((0, dim or 0), dtype=np.float32)
        seconds = chunk_seconds[subset] if chunked else time.perf_counter() - t0
        summary["embed_seconds"][subset] = round(seconds, 3)
        dim = dim or int(emb.shape[1])
        embeddings[subset] = emb
        write_embeddings(ctx.out_dir / "embeddings" / f"{subset}.parquet", clips["clip_id"].tolist(), emb)
        summary["counts"][subset] = len(clips)
        ctx.log.info("kb: embedded %d %s clips in %.1f s", len(clips), subset, summary["embed_seconds"][subset])
    return embeddings, dim


# ------------------------------------------------------------------------------------------------ retrieve stage


@stage("retrieve", sections=("retrieve",), outputs=("*.parquet",), description="top-K neighbours (other scenes only) for every finetune / val / test clip")
def run_retrieve_stage(ctx: StageContext, kb: ArtifactView, clips: ArtifactView) -> dict[str, Any]:
    """Top-K kb neighbours of every finetune/val/test clip (never from its own scene), plus the benchmark.

    Args:
        ctx: config ``RetrieveConfig``.
        kb: the kb artifact (index and embeddings).
        clips: the clips artifact (each query's scene).

    Returns:
        Summary: the strategy that answered and its folder in the kb artifact; per subset the clip count,
        latency mean/p50/p99 (µs), mean top-1 score, own-scene neighbours (always 0); the index parameters
        used; headline benchmark figures per strategy (``latency``) and the whole table (``latency_table`` rows).

    Raises:
        StageInputError: missing/corrupt index or embeddings, a ``retrieve.strategy`` the kb artifact did
            not build, embedded clips absent from the clips table, or a kb with fewer than K clips outside
            some query's scene.
    """
    import pyarrow.parquet as pq

    from kept_lib.kb.benchmark import render_latency_markdown
    from kept_lib.kb.retrieval import (
        benchmark_kb,
        latency_summary,
        load_answering_index,
        query_scenes,
        retrieve_subset,
        subset_summary,
    )
    from kept_lib.kb.tables import neighbours_table, read_clips, read_embeddings

    cfg: RetrieveConfig = ctx.config  # type: ignore[assignment]
    kb_view, clips_view = kb, clips  # `kb` is the loaded index from here on
    kb, index_dir = load_answering_index(kb_view, cfg)
    k = cfg.top_k
    summary: dict[str, Any] = {"top_k": k, "strategy": kb.strategy,
                               "index_folder": index_dir.relative_to(kb_view.path.resolve()).as_posix(),
                               "index": kb.searcher.params(), "subsets": {}}
    summary["index"].pop("cluster_sizes", None)
    bench_queries = []
    for subset in cfg.subsets:
        clip_ids, emb = read_embeddings(kb_view.file(f"embeddings/{subset}.parquet"))
        clips = read_clips(clips_view, subset, ("clip_id", "scene_name"))
        scenes = query_scenes(clip_ids, clips, subset, clips_view.file(f"{subset}.parquet"))
        if len(clip_ids) and emb.shape[1] != kb.dim:
            raise StageInputError(f"embeddings/{subset}.parquet has dimension {emb.shape[1]}, the index {kb.dim}")
        ids, sims, lat = retrieve_subset(kb, emb, clip_ids, scenes, k, subset, ctx.progress)
        pq.write_table(neighbours_table(clip_ids, scenes, kb, ids, sims), ctx.out_dir / f"{subset}.parquet")
        summary["subsets"][subset] = subset_summary(sims, lat)
        bench_queries.append(emb)

    if cfg.bench:
        table, n_queries = benchmark_kb(kb_view, kb, index_dir, bench_queries, cfg, ctx.log)
        ctx.log.info("%s", render_latency_markdown(
            table, f"Retrieval latency on this kb ({kb.count} clips, {n_queries} queries)"))
        summary["latency"] = latency_summary(table)
        # the whole table, in the summary rather than a file: timings differ on every recompute of the key
        summary["latency_table"] = json.loads(table.to_json(orient="records"))
    return summary
