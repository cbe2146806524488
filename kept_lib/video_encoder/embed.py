"""Clip embeddings with a trained TFSF encoder (paper §3.3, eq. 22; Algorithm 2 step 1).

Preprocessing is deterministic: each frame is resized to the encoder's image size (aspect squashed, as the
paper's 224 x 224) and ImageNet-normalised. In eval mode the per-frame part of the encoder (both branches,
fusion, BN with running statistics, GAP) depends on the frame alone, so every distinct frame is encoded
once even when clips overlap (stride-1 clips share 6 of 7 frames), and the temporal transformer + head run
per clip. The result equals ``model(clip)`` exactly (tests check it).

The trained encoder is read with ``kept_lib.video_encoder.artifact.load_encoder``. The per-epoch validation
retrieval metric of training (``kept_lib.video_encoder.validation.RetrievalProbe``) runs the same
computation (:func:`frame_index`, :func:`clips_from_frame_features`) on frames decoded once.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from kept_lib.dataset.paths import RootedPaths
from kept_lib.video_encoder.artifact import load_encoder
from kept_lib.video_encoder.data import check_clips, preprocess_frame
from kept_lib.video_encoder.model import TFSFEncoder


@torch.inference_mode()
def embed_frames(model: TFSFEncoder, paths: list[str], dataroot: Path, batch_size: int = 64,
                 progress: Callable | None = None) -> torch.Tensor:
    """Per-frame features h_t (N, C') of the frames ``paths`` (relative to ``dataroot``), eval mode."""
    model.eval()
    size = tuple(model.image_size)
    rooted = RootedPaths(dataroot)
    chunks = [paths[i:i + batch_size] for i in range(0, len(paths), batch_size)]
    if progress is not None:
        chunks = progress(chunks, total=len(chunks), desc="embed frames")
    out = []
    for chunk in chunks:
        x = torch.stack([preprocess_frame(rooted.join(p, "clip field front_paths"), size) for p in chunk])  # (n, 3, H, W)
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
