"""The parquet tables of the kb and retrieve stages: the embeddings files, the clips tables they read, and
the neighbours table ``retrieve`` writes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from kept_lib.kb.index import KnowledgeBase
from kept_lib.engine.stage_api import ArtifactView, StageInputError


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


def read_clips(view: ArtifactView, subset: str, columns: tuple[str, ...]) -> pd.DataFrame:
    """A clips artifact's ``{subset}.parquet``, checked for ``columns`` and unique clip ids."""
    path = view.file(f"{subset}.parquet")
    df = pd.read_parquet(path)
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise StageInputError(f"{path} lacks columns {missing}")
    if df["clip_id"].duplicated().any():
        dup = df.loc[df["clip_id"].duplicated(), "clip_id"].iloc[0]
        raise StageInputError(f"{path}: clip_id {dup!r} appears more than once")
    return df.reset_index(drop=True)


def neighbours_table(clip_ids: list[str], scenes: list[str], kb: KnowledgeBase, ids: np.ndarray,
                     sims: np.ndarray) -> pa.Table:
    """The retrieve artifact's ``{subset}.parquet``: each query clip's neighbours and their futures.

    No timing column: a recompute of a key must write the same bytes, so query latencies go to the
    manifest's summary (``subset_summary``) instead.

    Args:
        clip_ids, scenes: the N query clips and their scenes. kb: the index that answered.
        ids, sims: (N, K) neighbour rows of ``kb`` and their cosine similarities.
    """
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
    })
