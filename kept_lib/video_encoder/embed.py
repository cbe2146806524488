"""Clip embeddings with a trained TFSF encoder (paper §3.3, eq. 22; Algorithm 2 step 1).

Preprocessing is deterministic: each frame is resized to the encoder's image size (aspect squashed, as the
paper's 224 x 224) and ImageNet-normalised. In eval mode the per-frame part of the encoder (both branches,
fusion, BN with running statistics, GAP) depends on the frame alone, so every distinct frame is encoded
once even when clips overlap (stride-1 clips share 6 of 7 frames), and the temporal transformer + head run
per clip. The result equals ``model(clip)`` exactly (tests check it).

:class:`RetrievalProbe` runs the same computation on frames decoded once, for the per-epoch validation
retrieval metric of training (a monitor, and the checkpoint selection with ``select_by="val_retrieval"``).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from kept_lib.stage_api import StageInputError
from kept_lib.video_encoder.data import check_clips, load_frame, normalize, preprocess_frame
from kept_lib.video_encoder.model import TFSFEncoder, _create_tfsf
from kept_lib.video_encoder.quality import effective_rank, futures, knn_future_ade
from kept_lib.video_encoder.train import WEIGHTS_FILE, read_model_config


def load_encoder(encoder_dir: Path) -> TFSFEncoder:
    """Rebuild the encoder from ``encoder_config.json`` and load ``model.safetensors``; eval mode.

    Raises:
        StageInputError: a file is missing or the weights do not match the config.
    """
    from safetensors.torch import load_file

    encoder_dir = Path(encoder_dir)
    cfg = read_model_config(encoder_dir)
    weights = encoder_dir / WEIGHTS_FILE
    if not weights.is_file():
        raise StageInputError(f"encoder folder {encoder_dir} has no {WEIGHTS_FILE}")
    model = _create_tfsf(cfg, seed=0)
    try:
        model.load_state_dict(load_file(str(weights)), strict=True)
    except RuntimeError as e:
        raise StageInputError(f"{weights} does not match {encoder_dir / 'encoder_config.json'}: {e}") from e
    return model.eval()


@torch.inference_mode()
def embed_frames(model: TFSFEncoder, paths: list[str], dataroot: Path, batch_size: int = 64,
                 progress: Callable | None = None) -> torch.Tensor:
    """Per-frame features h_t (N, C') of the frames ``paths`` (relative to ``dataroot``), eval mode."""
    model.eval()
    size = tuple(model.image_size)
    chunks = [paths[i:i + batch_size] for i in range(0, len(paths), batch_size)]
    if progress is not None:
        chunks = progress(chunks, total=len(chunks), desc="embed frames")
    out = []
    for chunk in chunks:
        x = torch.stack([preprocess_frame(Path(dataroot) / p, size) for p in chunk])  # (n, 3, H, W)
        out.append(model.forward_frames(x))  # (n, C')
    return torch.cat(out) if out else torch.empty(0, model.num_features)


def frame_index(clips: pd.DataFrame) -> tuple[list[str], torch.Tensor]:
    """The distinct frames of ``clips`` (sorted paths) and each clip's frames as indices into them (N, T)."""
    clip_paths = [list(p) for p in clips["front_paths"]]
    unique = sorted({p for paths in clip_paths for p in paths})
    where = {p: i for i, p in enumerate(unique)}
    return unique, torch.tensor([[where[p] for p in paths] for paths in clip_paths], dtype=torch.long)


@torch.inference_mode()
def clips_from_frame_features(model: TFSFEncoder, frame_feats: torch.Tensor, index: torch.Tensor,
                              batch_size: int = 16) -> np.ndarray:
    """Per-frame features (F, C') and clip frame indices (N, T) -> (N, m) float32 unit embeddings (eval mode)."""
    model.eval()
    out = []
    for start in range(0, len(index), batch_size):
        h_seq = frame_feats[index[start:start + batch_size]]  # (b, T, C')
        out.append(model.forward_head(model.forward_temporal(h_seq)))  # (b, m)
    emb = torch.cat(out) if out else torch.empty(0, model.embed_dim)
    return emb.float().numpy().astype(np.float32, copy=False)


@torch.inference_mode()
def embed_clips_with(model: TFSFEncoder, clips: pd.DataFrame, dataroot: Path, batch_size: int = 16,
                     progress: Callable | None = None) -> np.ndarray:
    """:func:`embed_clips` with an already loaded model -> (N, m) float32, L2-normalised rows."""
    check_clips(clips, model.cfg.frames, "clips to embed")
    model.eval()
    unique, index = frame_index(clips)  # (N, T) into the distinct frames
    frame_feats = embed_frames(model, unique, dataroot, batch_size=8 * batch_size, progress=progress)  # (F, C')
    return clips_from_frame_features(model, frame_feats, index, batch_size)


class RetrievalProbe:
    """The validation retrieval metric of a model under training, on frames decoded once.

    Queries (the validation clips) and a database (clips/kb.parquet, or the training clips) are preprocessed
    exactly as :func:`embed_clips` does (the uint8 resized frames are cached; ImageNet normalisation at use);
    each call embeds both with the model in eval mode and scores :func:`quality.knn_future_ade` (the futures of
    each query's k nearest database clips) and the effective rank of the query embeddings.

    Args:
        queries, database: clips tables with ``front_paths``, ``fut_x``, ``fut_y``.
        dataroot: the dataset root.
        image_size: (H, W) of the encoder.
        k: neighbours per query.
        batch_size: clips per temporal forward; frames go in batches of 8 x this.
    """

    def __init__(self, queries: pd.DataFrame, database: pd.DataFrame, dataroot: Path, image_size: tuple[int, int],
                 k: int = 1, batch_size: int = 16):
        missing = [c for c in ("fut_x", "fut_y") for t in (queries, database) if c not in t.columns]
        if missing:
            raise StageInputError(f"validation retrieval needs future columns fut_x, fut_y in the clips; "
                                  f"missing {sorted(set(missing))}")
        unique, index = frame_index(pd.concat([queries[["front_paths"]], database[["front_paths"]]],
                                              ignore_index=True))
        size = tuple(image_size)
        self.frames = torch.stack([load_frame(Path(dataroot) / p, size) for p in unique])  # (F, 3, H, W) uint8
        self.query_index, self.db_index = index[:len(queries)], index[len(queries):]
        self.query_fut = futures(queries["fut_x"], queries["fut_y"])  # (Nq, 6, 2)
        self.db_fut = futures(database["fut_x"], database["fut_y"])  # (Nd, 6, 2)
        self.k = min(k, len(database))
        self.batch_size = batch_size

    @torch.inference_mode()
    def __call__(self, model: TFSFEncoder) -> dict[str, float]:
        """-> {"val_retrieval_ade": metres (lower is better), "val_eff_rank": of the query embeddings}."""
        was_training = model.training
        model.eval()
        step = 8 * self.batch_size
        feats = torch.cat([model.forward_frames(normalize(self.frames[i:i + step]))
                           for i in range(0, len(self.frames), step)])  # (F, C')
        q = clips_from_frame_features(model, feats, self.query_index, self.batch_size)
        db = clips_from_frame_features(model, feats, self.db_index, self.batch_size)
        model.train(was_training)
        return {"val_retrieval_ade": knn_future_ade(q, self.query_fut, db, self.db_fut, self.k),
                "val_eff_rank": effective_rank(q.astype(np.float64))}


def embed_clips(encoder_dir: Path, clips: pd.DataFrame, dataroot: Path, batch_size: int = 16,
                progress: Callable | None = None) -> np.ndarray:
    """Embed clips with the trained encoder in ``encoder_dir``.

    Args:
        encoder_dir: the encoder artifact folder (model.safetensors, encoder_config.json).
        clips: clips table with ``front_paths`` (7 paths, oldest first, relative to ``dataroot``).
        dataroot: the dataset root.
        batch_size: clips per temporal forward (frames go in batches of 8 x this).
        progress: optional ``progress(iterable, total=, desc=)`` wrapper (e.g. ctx.progress).

    Returns:
        (N, 128) float32, L2-normalised, in the row order of ``clips``.
    """
    return embed_clips_with(load_encoder(encoder_dir), clips, dataroot, batch_size, progress)
