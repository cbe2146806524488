"""Shared helpers of the video_encoder tests: a tiny on-disk clip world and tiny configs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from PIL import Image

from kept_lib.video_encoder.config import AugmentConfig, EncoderTrainConfig, TFSFModelConfig


@pytest.fixture(autouse=True)
def single_torch_thread():
    """Tiny models run ~10x faster on one intra-op thread on a shared CPU; restore the setting after."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# the columns of curves.parquet, in the contract's order (docs/contracts.md, "encoder")
CURVE_COLUMNS = ["epoch", "step", "train_loss", "val_loss", "pos_sim", "hard_neg_sim", "val_retrieval_ade",
                 "val_eff_rank", "lr_encoder"]


def tiny_model_config(**overrides) -> TFSFModelConfig:
    """The ``tfsf_encoder_test`` dimensions as a config (32 x 32, 3 frames)."""
    base = dict(swin="test", image_size=(32, 32), patch_size=8, fused_channels=16, temporal_layers=1,
                temporal_heads=2, frames=3, embed_dim=32, freq_hidden=16, head_hidden=32)
    return TFSFModelConfig(**{**base, **overrides})


def tiny_train_config(**overrides) -> EncoderTrainConfig:
    base = dict(model=tiny_model_config(), augment=AugmentConfig(load_scale=1.25), epochs=2, batch_size=4,
                lr_encoder=1e-3, lr_head=1e-3, queue_size=16, hard_negatives=5, max_val_clips=None)
    return EncoderTrainConfig(**{**base, **overrides})


def write_world(root: Path, scenes: int = 3, frames_per_scene: int = 6, clip_frames: int = 3, seed: int = 0,
                size: tuple[int, int] = (40, 48)) -> tuple[Path, pd.DataFrame]:
    """Random JPEG frames under ``root/samples/CAM_FRONT`` and a clips table of sliding windows.

    Each scene has a base colour pattern with a drifting bright bar, so clips differ between scenes and in
    time. Returns (dataroot, clips) with ``front_paths`` relative to the dataroot, oldest first.
    """
    rng = np.random.RandomState(seed)
    cam = root / "samples" / "CAM_FRONT"
    cam.mkdir(parents=True, exist_ok=True)
    h, w = size
    rows = []
    for s in range(scenes):
        base = rng.randint(0, 255, size=(1, 1, 3))
        paths = []
        for f in range(frames_per_scene):
            img = np.clip(base + rng.randint(-40, 40, size=(h, w, 3)), 0, 255).astype(np.uint8)
            x0 = (5 * f + 7 * s) % (w - 6)
            img[:, x0:x0 + 6] = 255
            rel = f"samples/CAM_FRONT/scene{s}_{f:02d}.jpg"
            Image.fromarray(img).save(root / rel, quality=90)
            paths.append(rel)
        for t0 in range(clip_frames - 1, frames_per_scene):
            rows.append({
                "clip_id": f"scene-{s}/tok{t0}",
                "scene_name": f"scene-{s}",
                "front_paths": paths[t0 - clip_frames + 1:t0 + 1],
                "fut_x": list(np.linspace(0.5, 3.0, 6) * (s + 1)),
                "fut_y": list(np.zeros(6) + 0.1 * t0),
            })
    return root, pd.DataFrame(rows)
