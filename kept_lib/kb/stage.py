"""The ``kb`` stage (embed clips, build and save the index) and the ``retrieve`` stage (top-K per clip).

kb artifact:
    embeddings/{kb,finetune,val,test}.parquet   clip_id, embedding list<float32>[D]
    index/                                      the configured strategy (``kept_lib.kb.index.load_index``)
    ablation/<strategy>/                        the other strategies, for the Table 5 benchmark

retrieve artifact (answered by the index ``retrieve.strategy`` selects: index/ or ablation/<strategy>/):
    {finetune,val,test}.parquet   clip_id, scene_name, neighbor_ids, neighbor_scenes, neighbor_scores,
                                  neighbor_fut_x / _y / _speed, latency_us (the single-query call, scene
                                  filter included)
    latency.parquet, latency.md   the strategy x Top-k latency / recall table on this kb
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from kept_lib.kb.benchmark import benchmark_searchers, render_latency_markdown
from kept_lib.kb.config import STRATEGIES, SUBSETS, KBConfig, RetrieveConfig
from kept_lib.kb.index import ITEM_COLUMNS, KnowledgeBase, build_knowledge_base, load_index, save_index
from kept_lib.kb.kmeans import fit_kmeans, normalize_rows
from kept_lib.kb.strategies import Searcher
from kept_lib.parallel import map_parallelism, shard_count, shard_slices, torch_threads
from kept_lib.stage_api import ArtifactView, StageContext, StageInputError

EmbedFn = Callable[[pd.DataFrame], np.ndarray]  # clips table -> (N, D) float32 unit rows


# ------------------------------------------------------------------------------------------------ parquet I/O


def write_embeddings(path: Path, clip_ids: list[str], emb: np.ndarray) -> None:
    """Write ``embeddings/<subset>.parquet``: clip_id string, embedding list<float32>[D]."""
    emb = np.ascontiguousarray(emb, dtype=np.float32)
    if emb.ndim != 2 or len(emb) != len(clip_ids):
        raise ValueError(f"embeddings must be ({len(clip_ids)}, D), got {emb.shape}")
    offsets = pa.array(np.arange(len(emb) + 1, dtype=np.int32) * emb.shape[1])  # row i = values[i*D:(i+1)*D]
    table = pa.table({
        "clip_id": pa.array(list(clip_ids), type=pa.string()),
        "embedding": pa.ListArray.from_arrays(offsets, pa.array(emb.reshape(-1), type=pa.float32())),
    })
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def read_embeddings(path: Path) -> tuple[list[str], np.ndarray]:
    """Read an embeddings parquet -> (clip ids, (N, D) float32). Raises StageInputError on ragged rows."""
    try:
        table = pq.read_table(path, columns=["clip_id", "embedding"])
    except (OSError, pa.ArrowInvalid, KeyError) as e:
        raise StageInputError(f"cannot read embeddings {path}: {e}") from None
    col = table.column("embedding").combine_chunks()
    ids = table.column("clip_id").to_pylist()
    if len(col) == 0:
        return ids, np.zeros((0, 0), dtype=np.float32)
    lengths = col.value_lengths().to_numpy(zero_copy_only=False)
    if lengths.min() != lengths.max() or col.null_count:
        raise StageInputError(f"{path}: embedding lists must all have the same length (got {lengths.min()}..{lengths.max()})")
    emb = col.flatten().to_numpy(zero_copy_only=False).astype(np.float32).reshape(len(col), int(lengths[0]))
    return ids, emb


def _read_clips(view: ArtifactView, subset: str, columns: tuple[str, ...]) -> pd.DataFrame:
    path = view.file(f"{subset}.parquet")
    df = pd.read_parquet(path)
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise StageInputError(f"{path} lacks columns {missing}")
    if df["clip_id"].duplicated().any():
        dup = df.loc[df["clip_id"].duplicated(), "clip_id"].iloc[0]
        raise StageInputError(f"{path}: clip_id {dup!r} appears more than once")
    return df.reset_index(drop=True)


def _default_embedder(ctx: StageContext, batch_size: int) -> EmbedFn:
    """Embed with the parent encoder artifact (imported lazily: tests inject their own function)."""
    from kept_lib.dataset import get_dataroot
    from kept_lib.video_encoder.embed import embed_clips

    encoder_dir = ctx.parent("encoder").path
    dataroot, _version = get_dataroot(ctx.parent("dataset"))
    return lambda clips: embed_clips(encoder_dir, clips, dataroot, batch_size=batch_size, progress=ctx.progress)


_EMBED_COLUMNS = ("clip_id", "scene_name", "front_paths")  # what embed_clips reads


def embed_shard(args: tuple) -> tuple[np.ndarray, float]:
    """One ``ctx.map`` item of the kb stage: embed a chunk of clips with the encoder artifact.

    Args:
        args: ``(encoder folder, dataroot, clips DataFrame with ``_EMBED_COLUMNS``, batch size)``; the
            encoder is loaded from the folder in the worker, with one torch thread (the workers are the
            parallelism).

    Returns:
        ((n, D) float32 embeddings in the chunk's row order, seconds spent).
    """
    from kept_lib.video_encoder.embed import embed_clips

    encoder_dir, dataroot, clips, batch_size = args
    t0 = time.perf_counter()
    with torch_threads(1):
        emb = embed_clips(Path(encoder_dir), clips, Path(dataroot), batch_size=batch_size)
    return emb, time.perf_counter() - t0


def _embed_all_sharded(ctx: StageContext, tables: dict[str, pd.DataFrame], batch_size: int,
                       parallelism: int) -> tuple[dict[str, np.ndarray], dict[str, float], int]:
    """Every subset's embeddings through one ``ctx.map`` over contiguous chunks of all subsets' clips.

    Returns:
        (subset -> raw (N, D) embeddings in table order, subset -> summed shard seconds, shard count).
    """
    from kept_lib.dataset import get_dataroot

    encoder_dir = str(ctx.parent("encoder").path)
    dataroot = str(get_dataroot(ctx.parent("dataset"))[0])
    total = sum(len(t) for t in tables.values())
    n_shards = shard_count(total, parallelism, min_size=batch_size)
    items, owners = [], []
    for subset, clips in tables.items():
        if not len(clips):
            continue
        share = max(1, round(n_shards * len(clips) / total))  # shards in proportion to the subset's size
        for sl in shard_slices(len(clips), share):
            items.append((encoder_dir, dataroot, clips.iloc[sl][list(_EMBED_COLUMNS)].reset_index(drop=True),
                          batch_size))
            owners.append(subset)
    results = ctx.map(embed_shard, items)
    out: dict[str, list[np.ndarray]] = {s: [] for s in tables}
    seconds = {s: 0.0 for s in tables}
    for subset, (emb, sec) in zip(owners, results):
        out[subset].append(np.asarray(emb))
        seconds[subset] += sec
    return {s: np.concatenate(v) if v else None for s, v in out.items()}, seconds, len(items)


def _checked_embeddings(emb: Any, n: int, dim: int | None, subset: str) -> np.ndarray:
    emb = np.asarray(emb)
    if emb.ndim != 2 or emb.shape[0] != n or (dim is not None and emb.shape[1] != dim):
        want = f"({n}, {dim if dim is not None else 'D'})"
        raise StageInputError(f"encoder returned embeddings of shape {emb.shape} for subset {subset!r}; expected {want}")
    try:
        return normalize_rows(emb)
    except ValueError as e:
        raise StageInputError(f"encoder embeddings for subset {subset!r}: {e}") from None


# ------------------------------------------------------------------------------------------------ kb stage


def run_kb_stage(ctx: StageContext, *, embed_fn: EmbedFn | None = None) -> dict[str, Any]:
    """Embed the kb/finetune/val/test clips and build the knowledge-base index over the kb clips.

    Args:
        ctx: config ``KBConfig``; parents ``clips`` (and ``encoder``, ``dataset`` for the default embedder).
        embed_fn: clips table -> (N, D) embeddings; defaults to the encoder artifact's ``embed_clips``.

    Returns:
        Summary: clip counts, dimension, strategy, cluster sizes, k-means inertia, embed and build seconds,
        ``embed_shards`` (chunks embedded through ``ctx.map``; 1 on the sequential map, where every
        subset is one ``embed_clips`` call) and, when sharded, ``embed_wall_seconds``.

    Raises:
        StageInputError: a missing subset file or column, duplicate clip ids, an empty kb, bad embeddings.
    """
    cfg: KBConfig = ctx.config  # type: ignore[assignment]
    clips_view = ctx.parent("clips")
    kb_clips = _read_clips(clips_view, "kb", ITEM_COLUMNS + ("front_paths",))
    if len(kb_clips) == 0:
        raise StageInputError(f"{clips_view.file('kb.parquet')} has no clips: cannot build a knowledge base")
    tables = {s: kb_clips if s == "kb" else _read_clips(clips_view, s, ("clip_id", "scene_name", "front_paths"))
              for s in SUBSETS}
    parallelism = map_parallelism(ctx.map)
    sharded: dict[str, np.ndarray | None] = {}
    summary: dict[str, Any] = {"counts": {}, "embed_seconds": {}, "embed_shards": 1}
    if embed_fn is None and parallelism > 1:  # chunks of every subset fan out over ctx.map
        t0 = time.perf_counter()
        sharded, shard_seconds, summary["embed_shards"] = _embed_all_sharded(ctx, tables, cfg.embed_batch_size,
                                                                             parallelism)
        summary["embed_wall_seconds"] = round(time.perf_counter() - t0, 3)
    else:
        embed = embed_fn or _default_embedder(ctx, cfg.embed_batch_size)
    embeddings: dict[str, np.ndarray] = {}
    dim: int | None = None
    for subset in SUBSETS:
        clips = tables[subset]
        t0 = time.perf_counter()
        if len(clips):
            raw = sharded[subset] if sharded else embed(clips)
            emb = _checked_embeddings(raw, len(clips), dim, subset)
        else:
            emb = np.zeros((0, dim or 0), dtype=np.float32)
        seconds = shard_seconds[subset] if sharded else time.perf_counter() - t0
        summary["embed_seconds"][subset] = round(seconds, 3)
        dim = dim or int(emb.shape[1])
        embeddings[subset] = emb
        write_embeddings(ctx.out_dir / "embeddings" / f"{subset}.parquet", clips["clip_id"].tolist(), emb)
        summary["counts"][subset] = len(clips)
        ctx.log.info("kb: embedded %d %s clips in %.1f s", len(clips), subset, summary["embed_seconds"][subset])

    x = embeddings["kb"]
    items = kb_clips[list(ITEM_COLUMNS)]
    t0 = time.perf_counter()
    partition = fit_kmeans(x, cfg.n_clusters, n_init=cfg.n_init, max_iter=cfg.max_iter, seed=cfg.seed)
    kmeans_s = time.perf_counter() - t0
    build_s: dict[str, float] = {}
    strategies = [cfg.strategy] + [s for s in cfg.ablation_strategies if s != cfg.strategy]
    for strategy in ctx.progress(strategies, desc="kb: build index"):
        t0 = time.perf_counter()
        kb = build_knowledge_base(x, items, cfg, strategy=strategy, partition=partition)
        seconds = time.perf_counter() - t0 + (kmeans_s if strategy in ("kmeans", "kmeans_hnsw") else 0.0)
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


# ------------------------------------------------------------------------------------------------ retrieve stage


def index_folder_name(strategy: str, main_strategy: str) -> str:
    """Where a kb artifact keeps a strategy's index: ``index/`` for ``kb.strategy``, ``ablation/<strategy>/`` else."""
    return "index" if strategy == main_strategy else f"ablation/{strategy}"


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
    folder = kb_view.path.resolve() / index_folder_name(strategy, main_strategy)
    if folder.is_dir():
        return folder
    held = kb_view.summary.get("strategies_built") or [f.name for f in _index_folders(kb_view)]
    raise StageInputError(
        f"retrieve.strategy={strategy!r}, but kb artifact {kb_view.key} has no {strategy} index (it holds {held}); "
        f"add {strategy!r} to kb.ablation_strategies (or make it kb.strategy) so the kb stage builds it"
    )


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


def _neighbours_table(clip_ids: list[str], scenes: list[str], kb: KnowledgeBase, ids: np.ndarray,
                      sims: np.ndarray, latency_us: np.ndarray) -> pa.Table:
    nb = kb.lookup(ids, sims)
    f64_traj = pa.list_(pa.list_(pa.float64()))
    return pa.table({
        "clip_id": pa.array(clip_ids, type=pa.string()),
        "scene_name": pa.array(scenes, type=pa.string()),
        "neighbor_ids": pa.array(nb.clip_ids.tolist(), type=pa.list_(pa.string())),
        "neighbor_scenes": pa.array(nb.scenes.tolist(), type=pa.list_(pa.string())),
        "neighbor_scores": pa.array(nb.scores.tolist(), type=pa.list_(pa.float32())),
        "neighbor_fut_x": pa.array(nb.fut_x.tolist(), type=f64_traj),
        "neighbor_fut_y": pa.array(nb.fut_y.tolist(), type=f64_traj),
        "neighbor_fut_speed": pa.array(nb.fut_speed.tolist(), type=f64_traj),
        "latency_us": pa.array(latency_us, type=pa.float64()),
    })


def run_retrieve_stage(ctx: StageContext) -> dict[str, Any]:
    """Top-K kb neighbours of every finetune/val/test clip (never from its own scene), plus the benchmark.

    Args:
        ctx: config ``RetrieveConfig``; parents ``kb`` and ``clips``.

    Returns:
        Summary: the strategy that answered and its folder in the kb artifact; per subset the clip count,
        latency mean/p50/p99 (µs), mean top-1 score, own-scene neighbours (always 0); the index parameters
        used; headline benchmark figures per strategy.

    Raises:
        StageInputError: missing/corrupt index or embeddings, a ``retrieve.strategy`` the kb artifact did
            not build, embedded clips absent from the clips table, or a kb with fewer than K clips outside
            some query's scene.
    """
    cfg: RetrieveConfig = ctx.config  # type: ignore[assignment]
    kb_view, clips_view = ctx.parent("kb"), ctx.parent("clips")
    index_dir = select_index_folder(kb_view, cfg.strategy)
    kb = load_index(index_dir)
    if cfg.strategy is not None and kb.strategy != cfg.strategy:  # folder name and verified metadata disagree
        raise StageInputError(f"{index_dir} holds a {kb.strategy} index, not the {cfg.strategy} that retrieve.strategy asks for")
    kb.searcher.configure(ef_search=cfg.ef_search, n_probe=cfg.n_probe)
    k = cfg.top_k
    if k > kb.count:
        raise StageInputError(f"retrieve.top_k={k} exceeds the {kb.count} clips in kb index {index_dir}")

    summary: dict[str, Any] = {"top_k": k, "strategy": kb.strategy,
                               "index_folder": index_dir.relative_to(kb_view.path.resolve()).as_posix(),
                               "index": kb.searcher.params(), "subsets": {}}
    summary["index"].pop("cluster_sizes", None)
    bench_queries = []
    clock = time.perf_counter_ns
    for subset in cfg.subsets:
        clip_ids, emb = read_embeddings(kb_view.file(f"embeddings/{subset}.parquet"))
        clips = _read_clips(clips_view, subset, ("clip_id", "scene_name"))
        scene_of = dict(zip(clips["clip_id"], clips["scene_name"]))
        unknown = [c for c in clip_ids if c not in scene_of]
        if unknown:
            raise StageInputError(f"{len(unknown)} embedded {subset} clips (e.g. {unknown[0]!r}) are absent from "
                                  f"{clips_view.file(f'{subset}.parquet')}: kb and clips artifacts disagree")
        if len(clip_ids) and emb.shape[1] != kb.dim:
            raise StageInputError(f"embeddings/{subset}.parquet has dimension {emb.shape[1]}, the index {kb.dim}")
        scenes = [scene_of[c] for c in clip_ids]
        ids = np.empty((len(clip_ids), k), dtype=np.int64)
        sims = np.empty((len(clip_ids), k), dtype=np.float32)
        lat = np.empty(len(clip_ids), dtype=np.float64)
        for i in ctx.progress(range(len(clip_ids)), total=len(clip_ids), desc=f"retrieve {subset}"):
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
        pq.write_table(_neighbours_table(clip_ids, scenes, kb, ids, sims, lat), ctx.out_dir / f"{subset}.parquet")
        summary["subsets"][subset] = {
            "clips": len(clip_ids),
            "latency_us_mean": float(lat.mean()) if len(lat) else None,
            "latency_us_p50": float(np.percentile(lat, 50)) if len(lat) else None,
            "latency_us_p99": float(np.percentile(lat, 99)) if len(lat) else None,
            "top1_score_mean": float(sims[:, 0].mean()) if len(lat) else None,
            "own_scene_neighbours": own,
        }
        bench_queries.append(emb)

    if cfg.bench:
        queries = np.concatenate([q for q in bench_queries if len(q)]) if any(len(q) for q in bench_queries) else kb.embeddings
        if len(queries) > cfg.bench_max_queries:
            pick = np.random.default_rng(cfg.bench_seed).choice(len(queries), cfg.bench_max_queries, replace=False)
            queries = queries[np.sort(pick)]
        searchers = load_kb_searchers(kb_view, kb, index_dir)
        for s in searchers.values():
            s.configure(ef_search=cfg.ef_search, n_probe=cfg.n_probe)
        ks = [kk for kk in cfg.bench_top_ks if kk <= kb.count]
        table = benchmark_searchers(searchers, kb.embeddings, queries, top_ks=ks, warmup=cfg.bench_warmup,
                                    dataset="kb", log=ctx.log)
        table.to_parquet(ctx.out_dir / "latency.parquet", index=False)
        (ctx.out_dir / "latency.md").write_text(
            render_latency_markdown(table, f"Retrieval latency on this kb ({kb.count} clips, {len(queries)} queries)"),
            encoding="utf-8",
        )
        summary["latency"] = {
            s: {"mean_us": float(g["mean_us"].mean()), "p50_us": float(g["p50_us"].mean()),
                "recall_mean": float(g["recall_at_k"].mean()), "batch_qps": float(g["batch_qps"].mean())}
            for s, g in table.groupby("strategy", sort=False)
        }
    return summary
