"""Embedding the clips subsets with the encoder artifact, in contiguous chunks of every subset mapped over
``ctx.map``; the result checked and normalised to unit rows.

The chunks are fixed by the data alone (``embed_chunk_clips`` clips, a multiple of the batch size), never by
the number of workers, and each is embedded on one torch thread: a chunk's distinct frames go through the
encoder in the same batches whether the sequential map or a Dask cluster runs it, so both write the same
bytes (a frame's features depend, in their last bits, on the batch it shares and the threads that sum it).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from kept_lib.kb.kmeans import normalize_rows
import functools

from kept_lib.engine.parallel import torch_threads
from kept_lib.engine.stage_api import StageInputError

EmbedFn = Callable[[pd.DataFrame], np.ndarray]  # clips table -> (N, D) float32 unit rows
EMBED_COLUMNS = ("clip_id", "scene_name", "front_paths")  # what embed_clips reads


def chunk_slices(n_clips: int, chunk_clips: int, batch_size: int) -> list[slice]:
    """Contiguous slices of ``range(n_clips)`` of ``chunk_clips`` rounded down to a multiple of ``batch_size``
    (at least one batch); the last may be short."""
    step = max(batch_size, chunk_clips // batch_size * batch_size)
    return [slice(a, min(a + step, n_clips)) for a in range(0, n_clips, step)]


@functools.lru_cache(maxsize=1)
def _encoder(encoder_dir: str):
    """The encoder artifact's model, loaded once per process (a worker embeds many chunks with it)."""
    from kept_lib.video_encoder.artifact import load_encoder

    return load_encoder(Path(encoder_dir))


def embed_shard(args: tuple) -> tuple[np.ndarray, float]:
    """One ``ctx.map`` item of the kb stage: embed a chunk of clips with the encoder artifact.

    Args:
        args: ``(encoder folder, dataroot, clips DataFrame with ``EMBED_COLUMNS``, batch size)``; the
            encoder is loaded from the folder in the process that runs the item, and runs on one torch
            thread (the workers are the parallelism, and the thread count is part of what the bytes are).

    Returns:
        ((n, D) float32 embeddings in the chunk's row order, seconds spent).
    """
    from kept_lib.video_encoder.embed import embed_clips_with

    encoder_dir, dataroot, clips, batch_size = args
    t0 = time.perf_counter()
    with torch_threads(1):
        emb = embed_clips_with(_encoder(str(encoder_dir)), clips, Path(dataroot), batch_size=batch_size)
    return emb, time.perf_counter() - t0


def embed_chunked(map_fn: Callable[[Callable, Sequence], list], encoder_dir: str, dataroot: str,
                  tables: dict[str, pd.DataFrame], batch_size: int,
                  chunk_clips: int) -> tuple[dict[str, np.ndarray | None], dict[str, float], int]:
    """Every subset's embeddings through one ``map_fn`` over contiguous chunks of each subset's clips.

    Args:
        map_fn: ``ctx.map`` (sequential, or a Dask client's). encoder_dir, dataroot: the encoder artifact
            folder and the dataset root. tables: subset -> clips. batch_size: clips per encoder batch.
        chunk_clips: clips per chunk (``chunk_slices``), whatever the map's parallelism.

    Returns:
        (subset -> raw (N, D) embeddings in table order, subset -> summed chunk seconds, chunk count).
    """
    items, owners = [], []
    for subset, clips in tables.items():
        for sl in chunk_slices(len(clips), chunk_clips, batch_size):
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
