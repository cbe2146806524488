"""The training loop: the loss falls, the best-validation model and its curves are returned."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _encoder_helpers import CURVE_COLUMNS, single_torch_thread, tiny_train_config, write_world

from kept_lib.video_encoder.data import ClipViews
from kept_lib.video_encoder.losses import HardNegativeInfoNCE
from kept_lib.video_encoder.model import _create_tfsf
from kept_lib.video_encoder.optimizer import build_optimizer
from kept_lib.video_encoder.train import train_encoder
from kept_lib.video_encoder.validation import RetrievalProbe

__all__ = ["single_torch_thread"]  # autouse fixture: one torch thread per test


def test_loss_falls_over_a_few_steps(tmp_path):
    root, clips = write_world(tmp_path, scenes=4)
    cfg = tiny_train_config(lr_encoder=2e-3, lr_head=2e-3)
    torch.manual_seed(0)
    model = _create_tfsf(cfg.model, seed=0).train()
    loss_fn = HardNegativeInfoNCE(cfg.model.embed_dim, cfg.temperature, cfg.hard_negatives, queue_size=0)
    opt = build_optimizer(model, cfg)
    v1, v2 = next(ClipViews(clips, root, cfg.model.image_size, cfg.augment, seed=0).batches(8, 1, True, True))
    losses = []
    for _ in range(8):
        loss = loss_fn(model(v1), model(v2))["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.isfinite(losses).all()
    assert losses[-1] < 0.8 * losses[0], losses


@pytest.mark.parametrize("literal", [False, True])  # demo false-negative mask + scene-diverse batches / paper
@pytest.mark.parametrize("select_by", ["val_loss", "val_retrieval"])
@pytest.mark.slow
def test_train_encoder_returns_best_validation_model(tmp_path, literal, select_by):
    root, clips = write_world(tmp_path, scenes=5)
    held = clips.scene_name.isin(["scene-3", "scene-4"])
    train, val = clips[~held], clips[held]
    cfg = tiny_train_config(epochs=3, select_by=select_by)
    if literal:
        cfg = cfg.model_copy(update={"exclude_same_scene_negatives": False, "batch_sampler": "random"})
    result = train_encoder(cfg, train, val, root)
    c = result.curves
    assert list(c.columns) == CURVE_COLUMNS
    assert c["epoch"].tolist() == [0, 1, 2, 3] and np.isnan(c["train_loss"].iloc[0])
    score = c["val_loss"] if select_by == "val_loss" else c["val_retrieval_ade"]
    assert result.best_epoch == int(score.idxmin())  # the first epoch with the lowest score (epoch 0 counts)
    assert c["val_loss"].iloc[result.best_epoch] == pytest.approx(result.best_val_loss)
    assert c["val_retrieval_ade"].iloc[result.best_epoch] == pytest.approx(result.best_val_retrieval_ade)
    assert not result.model.training
    # the returned weights are the selected epoch's: the probe reproduces its score
    probe = RetrievalProbe(val, train, root, cfg.model.image_size, k=cfg.retrieval_k)
    assert probe(result.model)["val_retrieval_ade"] == pytest.approx(result.best_val_retrieval_ade, abs=1e-6)
    assert (c["val_eff_rank"] >= 1.0).all() and (c["val_eff_rank"] <= cfg.model.embed_dim).all()
