"""The LoRA training loop: learning, exact resume, checkpoints of another run, gradient checkpointing."""

from __future__ import annotations

import json
import math

import pytest
import torch
from _finetune_helpers import PAD, ToySFT, tiny_qwen2vl
from _simulated_kill import SimulatedKill, kill_after_checkpoint

from kept_lib.finetune import train as train_mod
from kept_lib.finetune.config import StageCConfig
from kept_lib.finetune.lora import apply_trainable
from kept_lib.finetune.curves import save_curves
from kept_lib.finetune.train import train_lora
from kept_lib.training.checkpoints import list_checkpoints


def _cfg(**kw):
    base = dict(epochs=2, lr=5e-3, per_device_batch_size=2, grad_accum=2, checkpoint_every_steps=2, seed=3)
    base.update(kw)
    return StageCConfig(**base)


@pytest.mark.slow
def test_training_reduces_train_and_val_loss(tmp_path):
    # a random tiny model needs its output head trained too (see kept_lib.config.DEMO_SECTIONS)
    cfg = _cfg(epochs=4, lr=1e-2, trainable={"language_model": "lora", "lm_head": "full"})
    model = apply_trainable(tiny_qwen2vl(), cfg)
    res = train_lora(model, ToySFT(24, seed=1), ToySFT(8, seed=2), cfg,
                     pad_token_id=PAD, checkpoint_dir=tmp_path / "ck")
    assert res.total_steps == res.steps_done == 24  # 4 epochs x 12 micro-batches / 2
    assert res.val_losses[-1] < res.val_losses[0] - 0.5
    assert sum(res.train_losses[-4:]) / 4 < sum(res.train_losses[:4]) / 4
    paths = save_curves(res.curves, tmp_path / "out", title="toy")
    import pandas as pd

    df = pd.read_parquet(paths["parquet"])
    assert list(df.columns) == ["step", "epoch", "lr", "train_loss", "val_loss"]
    assert len(df) == 25 and paths["png"].stat().st_size > 1000


def _weights(model):
    return {n: p.detach().clone() for n, p in model.named_parameters() if p.requires_grad}


def test_interrupted_run_resumes_to_identical_weights(tmp_path, monkeypatch):
    cfg = _cfg()
    train, val = ToySFT(12, seed=1), ToySFT(4, seed=2)

    ref = apply_trainable(tiny_qwen2vl(), cfg)
    r_ref = train_lora(ref, train, val, cfg, pad_token_id=PAD, checkpoint_dir=tmp_path / "a")

    run = apply_trainable(tiny_qwen2vl(), cfg)
    with monkeypatch.context() as m:
        kill_after_checkpoint(m, train_mod, step=2)  # killed after the checkpoint of step 2, in step 3
        with pytest.raises(SimulatedKill):
            train_lora(run, train, val, cfg, pad_token_id=PAD, checkpoint_dir=tmp_path / "b")
    assert [p.name for p in list_checkpoints(tmp_path / "b")] == ["step_00000002"]

    again = apply_trainable(tiny_qwen2vl(), cfg)  # a fresh process: new model, same config
    r = train_lora(again, train, val, cfg, pad_token_id=PAD, checkpoint_dir=tmp_path / "b")
    assert r.resumed_from_step == 2 and r.steps_done == r_ref.steps_done == 6
    assert r.micro_batches == (6 - 2) * cfg.grad_accum
    for n, w in _weights(ref).items():
        torch.testing.assert_close(_weights(again)[n], w, atol=1e-6, rtol=1e-5)
    assert [row["step"] for row in r.curves] == [row["step"] for row in r_ref.curves]
    for a, b in zip(r.curves, r_ref.curves):
        for k in ("train_loss", "val_loss", "lr"):
            assert (math.isnan(a[k]) and math.isnan(b[k])) or math.isclose(a[k], b[k], rel_tol=1e-5), (k, a, b)


def test_finished_run_is_not_retrained(tmp_path):
    cfg = _cfg(epochs=1)
    m = apply_trainable(tiny_qwen2vl(), cfg)
    r1 = train_lora(m, ToySFT(8), None, cfg, pad_token_id=PAD, checkpoint_dir=tmp_path)
    m2 = apply_trainable(tiny_qwen2vl(), cfg)
    r2 = train_lora(m2, ToySFT(8), None, cfg, pad_token_id=PAD, checkpoint_dir=tmp_path)
    assert r2.resumed_from_step == r1.total_steps and r2.micro_batches == 0
    for n, w in _weights(m).items():
        torch.testing.assert_close(_weights(m2)[n], w)


def test_checkpoint_of_another_run_is_ignored(tmp_path):
    cfg = _cfg(epochs=1)
    train_lora(apply_trainable(tiny_qwen2vl(), cfg), ToySFT(8), None, cfg, pad_token_id=PAD, checkpoint_dir=tmp_path)
    r = train_lora(apply_trainable(tiny_qwen2vl(), cfg), ToySFT(10), None, cfg, pad_token_id=PAD,
                   checkpoint_dir=tmp_path)
    assert r.resumed_from_step == 0


def test_gradient_checkpointing_gives_same_loss(tmp_path):
    cfg = _cfg(epochs=1, checkpoint_every_steps=0)
    a = train_lora(apply_trainable(tiny_qwen2vl(), cfg), ToySFT(8), None, cfg, pad_token_id=PAD,
                   checkpoint_dir=tmp_path / "a")
    cfg_gc = _cfg(epochs=1, checkpoint_every_steps=0, gradient_checkpointing=True)
    b = train_lora(apply_trainable(tiny_qwen2vl(), cfg_gc), ToySFT(8), None, cfg_gc, pad_token_id=PAD,
                   checkpoint_dir=tmp_path / "b")
    assert a.train_losses == pytest.approx(b.train_losses, rel=1e-4)


@pytest.mark.slow
def test_head_lr_is_the_head_groups_rate_and_resumes_exactly(tmp_path, monkeypatch):
    """``head_lr`` trains the head at its own rate (a near-zero rate leaves it in place while LoRA learns;
    the rate of the rest is the same computation as no ``head_lr``), and a run with two parameter groups
    resumes to the weights of an uninterrupted one."""
    policy = {"language_model": "lora", "lm_head": "full"}
    train, val = ToySFT(12, seed=1), ToySFT(4, seed=2)

    def trained(cfg, ck, model=None):
        model = model or apply_trainable(tiny_qwen2vl(), cfg)
        train_lora(model, train, val, cfg, pad_token_id=PAD, checkpoint_dir=tmp_path / ck)
        return _weights(model)

    head = "base_model.model.lm_head.modules_to_save.default.weight"
    start = _weights(apply_trainable(tiny_qwen2vl(), _cfg(trainable=policy)))[head]
    still = trained(_cfg(trainable=policy, head_lr=1e-12), "still")
    assert (still[head] - start).abs().max() < 1e-6
    assert any(".lora_B." in n and w.abs().max() > 1e-4 for n, w in still.items())

    one_group = trained(_cfg(trainable=policy), "one")
    same_rate = trained(_cfg(trainable=policy, head_lr=5e-3), "same")
    assert (one_group[head] - start).abs().max() > 1e-3
    for n, w in one_group.items():
        torch.testing.assert_close(same_rate[n], w, atol=1e-6, rtol=1e-5)

    cfg = _cfg(trainable=policy, head_lr=5e-4)
    ref = trained(cfg, "ref")
    with monkeypatch.context() as m:
        kill_after_checkpoint(m, train_mod, step=2)
        with pytest.raises(SimulatedKill):
            trained(cfg, "killed")
    again = trained(cfg, "killed")
    for n, w in ref.items():
        torch.testing.assert_close(again[n], w, atol=1e-6, rtol=1e-5)


def test_head_lr_without_a_trained_head_is_refused():
    with pytest.raises(ValueError, match="head_lr"):
        _cfg(head_lr=1e-4)  # the default policy trains LoRA only


def test_number_label_sigma_and_number_targets_go_together(tmp_path):
    from kept_lib.finetune.loss import NumberTargets

    targets = NumberTargets(torch.arange(3, 8), torch.linspace(1.0, 1.4, 5, dtype=torch.float64), 0.1, torch.tensor([2]))
    cfg = _cfg(epochs=1)
    with pytest.raises(ValueError, match="number_targets is given"):
        train_lora(apply_trainable(tiny_qwen2vl(), cfg), ToySFT(4), None, cfg, pad_token_id=PAD,
                   checkpoint_dir=tmp_path / "a", number_targets=targets)
    smoothed = _cfg(epochs=1, number_label_sigma=0.1)
    with pytest.raises(ValueError, match="number_targets is missing"):
        train_lora(apply_trainable(tiny_qwen2vl(), smoothed), ToySFT(4), None, smoothed, pad_token_id=PAD,
                   checkpoint_dir=tmp_path / "b")
    res = train_lora(apply_trainable(tiny_qwen2vl(), smoothed), ToySFT(4), ToySFT(2, seed=2), smoothed,
                     pad_token_id=PAD, checkpoint_dir=tmp_path / "c", number_targets=targets)
    assert res.steps_done == 1 and all(math.isfinite(x) for x in res.train_losses + res.val_losses)


def test_loader_workers_train_the_same_run(tmp_path):
    """Micro-batches encoded by 2 loader workers (run.loader_workers) train the same weights and curves as 0."""
    cfg = _cfg(epochs=1)
    train, val = ToySFT(8, seed=1), ToySFT(2, seed=2)
    a = apply_trainable(tiny_qwen2vl(), cfg)
    ra = train_lora(a, train, val, cfg, pad_token_id=PAD, checkpoint_dir=tmp_path / "a")
    b = apply_trainable(tiny_qwen2vl(), cfg)
    rb = train_lora(b, train, val, cfg, pad_token_id=PAD, checkpoint_dir=tmp_path / "b", loader_workers=2)
    assert json.dumps(ra.curves) == json.dumps(rb.curves) and ra.micro_batches == rb.micro_batches  # NaN-safe
    wa, wb = _weights(a), _weights(b)
    assert all(torch.equal(wa[n], wb[n]) for n in wa)
