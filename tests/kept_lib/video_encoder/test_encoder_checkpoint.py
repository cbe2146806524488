"""Resumable encoder training (issue 10): checkpoints in checkpoint_dir, exact resume, bad checkpoints ignored,
the fingerprint a checkpoint must match."""

from __future__ import annotations

import logging

import pandas as pd
import pytest
import torch
from _encoder_helpers import single_torch_thread, tiny_model_config, tiny_train_config, write_world
from _simulated_kill import SimulatedKill, kill_after_checkpoint
from safetensors.torch import load_file

from kept_lib.training.checkpoints import list_checkpoints
from kept_lib.video_encoder import checkpoint as checkpoint_mod
from kept_lib.video_encoder.checkpoint import train_digest
from kept_lib.video_encoder.train import train_encoder

__all__ = ["single_torch_thread"]  # autouse fixture: one torch thread per test


def _cfg(**overrides):
    # dropout on, so the restored torch RNG state matters
    return tiny_train_config(**{"model": tiny_model_config(temporal_dropout=0.1), "epochs": 2, **overrides})


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root, clips = write_world(tmp_path_factory.mktemp("world"), scenes=4)
    held = clips.scene_name == "scene-3"
    return root, clips[~held].reset_index(drop=True), clips[held].reset_index(drop=True)  # 12 train: 3 steps/epoch


@pytest.fixture(scope="module")
def reference(world, tmp_path_factory):
    """The uninterrupted run (checkpointing into its own folder) and its last-epoch weights."""
    root, train, val = world
    ck = tmp_path_factory.mktemp("ck_ref")
    before = torch.get_num_threads()  # module scope runs before the function-scoped single_torch_thread
    torch.set_num_threads(1)  # the same reduction order as the tests' runs
    try:
        result = train_encoder(_cfg(), train, val, root, checkpoint_dir=ck)
    finally:
        torch.set_num_threads(before)
    (last,) = list_checkpoints(ck)
    return result, load_file(str(last / "model.safetensors"))


def _assert_same_run(result, last_weights, ref) -> None:
    ref_result, ref_last = ref
    pd.testing.assert_frame_equal(result.curves, ref_result.curves)
    assert result.best_epoch == ref_result.best_epoch and result.best_val_loss == ref_result.best_val_loss
    for name, t in ref_result.model.state_dict().items():  # the returned best-validation weights
        assert torch.allclose(result.model.state_dict()[name], t, atol=1e-6), name
    for name, t in ref_last.items():  # the last-epoch training state
        assert torch.allclose(last_weights[name], t, atol=1e-6), name


@pytest.mark.slow  # complete encoder trainings
def test_resume_after_an_epoch_matches_the_uninterrupted_run(world, reference, tmp_path, caplog, monkeypatch):
    root, train, val = world
    ck = tmp_path / "ck"
    with monkeypatch.context() as m:
        kill_after_checkpoint(m, checkpoint_mod, step=3)  # the end of epoch 1
        with pytest.raises(SimulatedKill):
            train_encoder(_cfg(), train, val, root, checkpoint_dir=ck)
    (saved,) = list_checkpoints(ck)
    assert {p.name for p in saved.iterdir()} == {"model.safetensors", "best.safetensors", "optimizer.safetensors",
                                                 "queue.safetensors", "rng.safetensors", "state.json"}
    assert len(load_file(str(saved / "queue.safetensors"))["embeddings"]) == 12  # 3 steps x B=4 rows enqueued
    with caplog.at_level(logging.INFO, logger="kept_lib.video_encoder.train"):
        result = train_encoder(_cfg(), train, val, root, checkpoint_dir=ck)
    assert "resumed encoder training from epoch 1 step 3" in caplog.text
    assert (result.resumed_from_epoch, result.resumed_from_step) == (1, 3)
    assert reference[0].resumed_from_epoch == 0
    (last,) = list_checkpoints(ck)
    _assert_same_run(result, load_file(str(last / "model.safetensors")), reference)


@pytest.mark.slow  # complete encoder trainings
def test_resume_mid_epoch_with_checkpoint_every_steps(world, reference, tmp_path, monkeypatch):
    root, train, val = world
    ck = tmp_path / "ck"
    cfg = _cfg()  # checkpoints at steps 2, 3 (epoch end), 4, 6 (end)
    with monkeypatch.context() as m:
        kill_after_checkpoint(m, checkpoint_mod, step=4)
        with pytest.raises(SimulatedKill):
            train_encoder(cfg, train, val, root, checkpoint_dir=ck, checkpoint_every_steps=2)
    result = train_encoder(cfg, train, val, root, checkpoint_dir=ck, checkpoint_every_steps=2)
    assert (result.resumed_from_epoch, result.resumed_from_step) == (1, 4)  # epoch 2, one batch in
    (last,) = list_checkpoints(ck)
    _assert_same_run(result, load_file(str(last / "model.safetensors")), reference)


@pytest.mark.slow  # complete encoder trainings
def test_incompatible_or_half_written_checkpoint_is_ignored(world, tmp_path, caplog):
    root, train, val = world
    ck = tmp_path / "ck"
    one = _cfg(epochs=1)
    train_encoder(one, train, val, root, checkpoint_dir=ck)
    with caplog.at_level(logging.WARNING, logger="kept_lib.video_encoder.checkpoint"):
        other = train_encoder(one.model_copy(update={"lr_head": 5e-4}), train, val, root, checkpoint_dir=ck)
    assert other.resumed_from_epoch == 0 and "another config" in caplog.text
    (saved,) = list_checkpoints(ck)  # now the lr_head=5e-4 run's
    (saved / "optimizer.safetensors").write_bytes((saved / "optimizer.safetensors").read_bytes()[:100])
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="kept_lib.video_encoder.checkpoint"):
        again = train_encoder(one.model_copy(update={"lr_head": 5e-4}), train, val, root, checkpoint_dir=ck)
    assert again.resumed_from_epoch == 0 and "unreadable" in caplog.text
    pd.testing.assert_frame_equal(again.curves, other.curves)  # a clean fresh run, not a half-restored one
    (ck / list_checkpoints(ck)[0].name / "state.json").unlink()  # incomplete: no state.json
    assert list_checkpoints(ck) == []


def test_fingerprint_ignores_the_thread_count(world):
    """The thread count is not part of what a checkpoint must match: a resumed run may use other cores."""
    _, clips, _ = world
    cfg = tiny_train_config(epochs=1)
    assert train_digest(cfg, clips, clips) == train_digest(cfg.model_copy(update={"torch_threads": 1}), clips, clips)
    assert train_digest(cfg, clips, clips) != train_digest(cfg.model_copy(update={"lr_head": 5e-4}), clips, clips)
