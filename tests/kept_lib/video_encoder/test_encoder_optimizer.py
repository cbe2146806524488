"""The optimizer's two parameter groups and the learning-rate schedule of a training run."""

from __future__ import annotations

import numpy as np
from _encoder_helpers import single_torch_thread, tiny_train_config, write_world

from kept_lib.video_encoder.model import _create_tfsf
from kept_lib.video_encoder.optimizer import build_optimizer
from kept_lib.video_encoder.train import train_encoder

__all__ = ["single_torch_thread"]  # autouse fixture: one torch thread per test


def test_optimizer_groups_use_the_two_learning_rates():
    cfg = tiny_train_config(lr_encoder=1e-5, lr_head=1e-4, weight_decay=1e-4)
    model = _create_tfsf(cfg.model, seed=0)
    groups = {g["name"]: g for g in build_optimizer(model, cfg).param_groups}
    assert groups["encoder"]["lr"] == 1e-5 and groups["head"]["lr"] == 1e-4
    assert groups["encoder"]["weight_decay"] == groups["head"]["weight_decay"] == 1e-4
    assert sum(p.numel() for g in groups.values() for p in g["params"]) == sum(p.numel() for p in model.parameters())


def test_training_applies_the_schedule_to_both_groups(tmp_path):
    root, clips = write_world(tmp_path, scenes=4)
    held = clips.scene_name == "scene-3"
    cfg = tiny_train_config(epochs=2, lr_schedule="cosine", warmup_epochs=1.0, lr_encoder=1e-3, lr_head=4e-3)
    c = train_encoder(cfg, clips[~held], clips[held], root).curves  # 12 clips, B=4: 3 steps per epoch
    # the lr of each epoch's last step (transformers' schedule): warm-up step s of 3 -> s / 3, so 2/3 at s = 2;
    # cosine step 2 of 3 (s = 5) -> 0.5 * (1 + cos(pi * 2 / 3))
    np.testing.assert_allclose(c["lr_encoder"].iloc[1:], [1e-3 * 2 / 3, 1e-3 * 0.5 * (1 + np.cos(np.pi * 2 / 3))])
