"""Clip embeddings equal the full forward pass and keep the row order."""

from __future__ import annotations

import numpy as np
import torch
from _encoder_helpers import single_torch_thread, tiny_train_config, write_world

from kept_lib.video_encoder.artifact import load_encoder, save_encoder
from kept_lib.video_encoder.data import preprocess_frame
from kept_lib.video_encoder.embed import embed_clips_with
from kept_lib.video_encoder.model import _create_tfsf

__all__ = ["single_torch_thread"]  # autouse fixture: one torch thread per test


def test_embed_equals_full_forward_and_keeps_row_order(tmp_path):
    root, clips = write_world(tmp_path, scenes=2)
    cfg = tiny_train_config()
    model = _create_tfsf(cfg.model, seed=1).eval()
    save_encoder(model, tmp_path / "enc")
    loaded = load_encoder(tmp_path / "enc")
    shuffled = clips.sample(frac=1.0, random_state=0).reset_index(drop=True)
    emb = embed_clips_with(loaded, shuffled, root, batch_size=2)
    with torch.no_grad():
        x = torch.stack([torch.stack([preprocess_frame(root / p, (32, 32)) for p in paths])
                         for paths in shuffled["front_paths"]])  # (N, T, 3, H, W)
        ref = model(x).numpy()
    np.testing.assert_allclose(emb, ref, atol=1e-5)
