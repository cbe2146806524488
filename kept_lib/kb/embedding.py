"""Embedding the clips subsets with the encoder artifact: one ``embed_clips`` call per subset, or contiguous
chunks of every subset fanned out over a ``ctx.map``; the result checked and normalised to unit rows."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from kept_lib.kb.kmeans import normalize_rows
from kept_lib.engine.parallel import shard_count, shard_slices, torch_threads
from kept_lib.engine.stage_api import StageInputError

EmbedFn = Callable[[pd.DataFrame], np.ndarray]  # clips table -> (N, D) float32 unit rows
EMBED_COLUMNS = ("clip_id", "scene_name", "front_paths")  # what embed_clips reads


def encoder_embedder(encoder_dir: Path, dataroot: Path, batch_size: int, progress=None) -> EmbedFn:
    """An ``EmbedFn`` that embeds with the encoder artifact in ``encoder_dir`` (``embed_clips``), in process."""
    from kept_lib.video_encoder.embed import embed_clips

    return lambda clips: embed_clips(encoder_dir, clips, dataroot, batch_size=batch_size, progress=progress)


def embed_shard(args: tuple) -> tuple[np.ndarray, float]:
    """One ``ctx.map`` item of the kb stage: embed a chunk of clips with the encoder artifact.

    Args:
        args: ``(encoder folder, dataroot, clips DataFrame with ``EMBED_COLUMNS``, batch size)``; the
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


def embed_sharded(map_fn: Callable[[Callable, Sequence], list], encoder_dir: str, dataroot: str,
                  tables: dict[str, pd.DataFrame], batch_size: int,
                  parallelism: int) -> tuple[dict[str, np.ndarray], dict[str, float], int]:
    """Every subset's embeddings through one ``map_fn`` over contiguous chunks of all subsets' clips.

    Args:
        map_fn: ``ctx.map``. encoder_dir, dataroot: the encoder artifact folder and the dataset root.
        tables: subset -> clips. batch_size: clips per encoder batch. parallelism: the map's workers.

    Returns:
        (subset -> raw (N, D) embeddings in table order, subset -> summed shard seconds, shard count).
    """
    total = sum(len(t) for t in tables.values())
    n_shards = shard_count(total, parallelism, min_size=batch_size)
    items, owners = [], []
    for subset, clips in tables.items():
        if not len(clips):
            continue
        share = max(1, round(n_shards * len(clips) / total))  # shards in proportion to the subset's size
        for sl in shard_slices(len(clips), share):
            items.append((encoder_dir, dataroot, clips.iloc[sl][list(EMBED_COLUMNS)].reset_index(drop=True),
                          batch_size))
            owners.append(subset)
    results = map_fn(embed_shard, items)
    out: dict[str, list[np.ndarray]] = {s: [] for s in tables}
    seconds = {s: 0.0 for s in tables}
    for subset, (emb, sec) in zip(owners, results):
        out[subset].append(np.asarray(emb))
        seconds[subset] += sec
    return {s: np.concatenate(v) if v else None for s, v in out.items()}, seconds, len(items)


def checked_embeddings(emb: Any, n: int, dim: int | None, subset: str) -> np.ndarray:
    """``emb`` as (n, dim) unit rows; StageInputError naming the subset on a wrong shape or a zero row."""
    emb = np.asarray(emb)
    if emb.ndim != 2 or emb.shape[0] != n or (dim is not None and emb.shape[1] != dim):
        want = f"({n}, {dim if dim is not None else 'D'})"
        raise StageInputError(f"encoder returned embeddings of shape {emb.shape} for subset {subset!r}; expected {want}")
    try:
        return normalize_rows(emb)
    except ValueError as e:
        raise StageInputError(f"encoder embeddings for subset {subset!r}: {e}") from None
