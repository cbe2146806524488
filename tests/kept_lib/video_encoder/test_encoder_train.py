"""Training loop, the ``encoder`` stage, and embeddings of the saved checkpoint."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import torch
from _encoder_helpers import single_torch_thread, tiny_train_config, write_world
from _simulated_kill import SimulatedKill, kill_after_checkpoint
from pydantic import ValidationError

from kept_lib.stage_api import ArtifactView, StageContext, StageInputError
from kept_lib.training import list_checkpoints
from kept_lib.video_encoder import train as train_mod
from kept_lib.video_encoder.config import EncoderTrainConfig, encoder_train_config_paper
from kept_lib.video_encoder.data import ClipViews, preprocess_frame
from kept_lib.video_encoder.embed import RetrievalProbe, embed_clips, embed_clips_with, load_encoder
from kept_lib.video_encoder.losses import HardNegativeInfoNCE
from kept_lib.video_encoder.model import _create_tfsf
from kept_lib.video_encoder.quality import effective_rank, futures, knn_future_ade
from kept_lib.video_encoder.train import build_optimizer, save_encoder, split_train_val, train_encoder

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


def test_optimizer_groups_use_the_two_learning_rates():
    cfg = tiny_train_config(lr_encoder=1e-5, lr_head=1e-4, weight_decay=1e-4)
    model = _create_tfsf(cfg.model, seed=0)
    groups = {g["name"]: g for g in build_optimizer(model, cfg).param_groups}
    assert groups["encoder"]["lr"] == 1e-5 and groups["head"]["lr"] == 1e-4
    assert groups["encoder"]["weight_decay"] == groups["head"]["weight_decay"] == 1e-4
    assert sum(p.numel() for g in groups.values() for p in g["params"]) == sum(p.numel() for p in model.parameters())


CURVE_COLUMNS = ["epoch", "step", "train_loss", "val_loss", "pos_sim", "hard_neg_sim", "val_retrieval_ade",
                 "val_eff_rank", "lr_encoder"]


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


def test_retrieval_probe_equals_the_embedding_path(tmp_path):
    """The per-epoch probe scores exactly what embed_clips (the kb stage's embedding) would give."""
    root, clips = write_world(tmp_path, scenes=4)
    queries, db = clips[clips.scene_name == "scene-3"], clips[clips.scene_name != "scene-3"]
    model = _create_tfsf(tiny_train_config().model, seed=3).eval()
    for k in (1, 3):
        got = RetrievalProbe(queries, db, root, (32, 32), k=k)(model)
        q_emb = embed_clips_with(model, queries, root, batch_size=2)
        db_emb = embed_clips_with(model, db, root, batch_size=5)
        ref = knn_future_ade(q_emb, futures(queries.fut_x, queries.fut_y), db_emb, futures(db.fut_x, db.fut_y), k)
        assert got["val_retrieval_ade"] == pytest.approx(ref, abs=1e-6)
    assert got["val_eff_rank"] == pytest.approx(effective_rank(q_emb.astype(np.float64)), rel=1e-4)
    with pytest.raises(StageInputError, match="fut_x"):
        RetrievalProbe(queries.drop(columns=["fut_x"]), db, root, (32, 32))


def test_training_applies_the_schedule_to_both_groups(tmp_path):
    root, clips = write_world(tmp_path, scenes=4)
    held = clips.scene_name == "scene-3"
    cfg = tiny_train_config(epochs=2, lr_schedule="cosine", warmup_epochs=1.0, lr_encoder=1e-3, lr_head=4e-3)
    c = train_encoder(cfg, clips[~held], clips[held], root).curves  # 12 clips, B=4: 3 steps per epoch
    # the lr of each epoch's last step (transformers' schedule): warm-up step s of 3 -> s / 3, so 2/3 at s = 2;
    # cosine step 2 of 3 (s = 5) -> 0.5 * (1 + cos(pi * 2 / 3))
    np.testing.assert_allclose(c["lr_encoder"].iloc[1:], [1e-3 * 2 / 3, 1e-3 * 0.5 * (1 + np.cos(np.pi * 2 / 3))])


def test_holdout_split_is_scene_wise():
    clips = pd.DataFrame({"clip_id": [f"c{i}" for i in range(40)], "scene_name": [f"s{i // 4}" for i in range(40)],
                          "front_paths": [["a"] * 3] * 40})
    train, val = split_train_val(clips, None, tiny_train_config(val_source="holdout", val_fraction=0.2))
    assert len(train) + len(val) == 40 and val["scene_name"].nunique() == 2
    assert not set(train["scene_name"]) & set(val["scene_name"])
    with pytest.raises(StageInputError, match="val.parquet"):
        split_train_val(clips, clips.iloc[:0], tiny_train_config())
    capped, _ = split_train_val(clips, clips, tiny_train_config(max_train_clips=10))
    assert len(capped) == 10


def _stage_context(tmp_path, root, clips, cfg, monkeypatch) -> StageContext:
    ds = tmp_path / "artifacts" / "dataset" / "k1"
    ds.mkdir(parents=True)
    (ds / "dataroot.json").write_text(json.dumps({"dataroot": str(root), "relative": False, "version": "v1.0-mini",
                                                  "source": "nuscenes"}))
    cl = tmp_path / "artifacts" / "clips" / "k2"
    cl.mkdir(parents=True)
    clips[clips.scene_name != "scene-3"].to_parquet(cl / "encoder.parquet")
    clips[clips.scene_name == "scene-3"].to_parquet(cl / "val.parquet")
    clips[clips.scene_name.isin(["scene-0", "scene-1"])].to_parquet(cl / "kb.parquet")  # 8 clips
    try:
        from kept_lib.dataset import get_dataroot  # noqa: F401
    except ImportError:  # the dataset package is written separately; read the contract's file directly
        monkeypatch.setattr(train_mod, "get_dataroot", lambda view: (root, "v1.0-test"))
    out = tmp_path / "out"
    out.mkdir()
    return StageContext(stage="encoder", config=cfg, out_dir=out, show_progress=False,
                        parents={"dataset": ArtifactView("dataset", "k1", ds, {}),
                                 "clips": ArtifactView("clips", "k2", cl, {})})


def test_encoder_stage_writes_contract_files_and_checkpoint_embeds(tmp_path, monkeypatch):
    root, clips = write_world(tmp_path / "world", scenes=4)
    cfg = tiny_train_config(epochs=2)
    ctx = _stage_context(tmp_path, root, clips, cfg, monkeypatch)
    summary = train_mod.run_encoder_stage(ctx)
    json.dumps(summary)
    for name in ("model.safetensors", "encoder_config.json", "curves.parquet", "curves.png"):
        assert (ctx.out_dir / name).is_file(), name
    assert summary["epochs"] == 2 and summary["train_clips"] == 12 and summary["val_clips"] == 4
    curves = pd.read_parquet(ctx.out_dir / "curves.parquet")
    assert summary["select_by"] == "val_loss" and list(curves.columns) == CURVE_COLUMNS
    assert summary["best_val_loss"] == pytest.approx(curves["val_loss"].min(), abs=1e-6)
    best = curves["val_retrieval_ade"].iloc[summary["best_epoch"]]
    assert summary["best_val_retrieval_ade"] == pytest.approx(best, abs=1e-4)
    assert summary["untrained_val_retrieval_ade"] == pytest.approx(curves["val_retrieval_ade"].iloc[0], abs=1e-4)
    assert {p.name for p in ctx.out_dir.iterdir()} == {"model.safetensors", "encoder_config.json",
                                                       "curves.parquet", "curves.png"}

    emb = embed_clips(ctx.out_dir, clips, root, batch_size=3)
    assert emb.shape == (len(clips), 32) and emb.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-5)
    # another batch size sums in another order: equal up to float rounding (8.9e-8 seen under load), not bit for bit
    np.testing.assert_allclose(emb, embed_clips(ctx.out_dir, clips, root, batch_size=5), rtol=0, atol=1e-5)


@pytest.mark.slow
def test_encoder_stage_resumes_from_its_checkpoint_dir(tmp_path, monkeypatch):
    root, clips = write_world(tmp_path / "world", scenes=4)
    cfg = tiny_train_config(epochs=2)
    ctx = _stage_context(tmp_path, root, clips, cfg, monkeypatch)
    ctx.checkpoint_dir = tmp_path / "checkpoints" / "encoder" / "k3"  # outside out_dir, survives the crash
    with monkeypatch.context() as m:
        kill_after_checkpoint(m, train_mod, step=3)  # the end of epoch 1 of 2
        with pytest.raises(SimulatedKill):
            train_mod.run_encoder_stage(ctx)
    assert len(list_checkpoints(ctx.checkpoint_dir)) == 1
    summary = train_mod.run_encoder_stage(ctx)
    assert summary["resumed_from_epoch"] == 1 and summary["epochs"] == 2 and summary["steps"] == 6
    fresh = tiny_train_config(epochs=2)
    ctx2 = _stage_context(tmp_path / "b", root, clips, fresh, monkeypatch)
    ref = train_mod.run_encoder_stage(ctx2)  # no checkpoint_dir: nothing written, a fresh run
    assert ref["resumed_from_epoch"] == 0
    pd.testing.assert_frame_equal(pd.read_parquet(ctx.out_dir / "curves.parquet"),
                                  pd.read_parquet(ctx2.out_dir / "curves.parquet"))
    assert {k: v for k, v in summary.items() if k not in ("seconds", "resumed_from_epoch")} == \
        {k: v for k, v in ref.items() if k not in ("seconds", "resumed_from_epoch")}


def test_encoder_stage_trains_on_the_configured_torch_threads(tmp_path, monkeypatch):
    root, clips = write_world(tmp_path / "world", scenes=4)
    before = torch.get_num_threads()
    threads = 2 if before == 1 else 1  # differs from the process's setting, so the assertion can fail
    ctx = _stage_context(tmp_path, root, clips, tiny_train_config(epochs=1, torch_threads=threads), monkeypatch)
    seen = []

    def record_threads(*args, **kwargs):
        seen.append(torch.get_num_threads())
        raise SimulatedKill("enough")

    monkeypatch.setattr(train_mod, "train_encoder", record_threads)
    with pytest.raises(SimulatedKill):
        train_mod.run_encoder_stage(ctx)
    assert seen == [threads] and torch.get_num_threads() == before
    # the thread count is not part of what a checkpoint must match: a resumed run may use other cores
    cfg = tiny_train_config(epochs=1)
    assert train_mod.train_digest(cfg, clips, clips) == \
        train_mod.train_digest(cfg.model_copy(update={"torch_threads": 1}), clips, clips)


def test_encoder_stage_rejects_missing_inputs(tmp_path, monkeypatch):
    root, clips = write_world(tmp_path / "world", scenes=4)
    ctx = _stage_context(tmp_path, root, clips, tiny_train_config(), monkeypatch)
    (ctx.parents["clips"].path / "kb.parquet").unlink()
    with pytest.raises(StageInputError, match="kb.parquet"):  # the validation retrieval database
        train_mod.run_encoder_stage(ctx)
    (ctx.parents["clips"].path / "encoder.parquet").unlink()
    with pytest.raises(StageInputError, match="encoder.parquet"):
        train_mod.run_encoder_stage(ctx)


@pytest.mark.parametrize("database", ["kb", "train"])
@pytest.mark.slow
def test_validation_retrieval_searches_the_configured_database(tmp_path, monkeypatch, database):
    root, clips = write_world(tmp_path / "world", scenes=4)
    cfg = tiny_train_config(epochs=1, retrieval_database=database)
    ctx = _stage_context(tmp_path, root, clips, cfg, monkeypatch)
    if database == "train":
        (ctx.parents["clips"].path / "kb.parquet").unlink()  # not needed
    summary = train_mod.run_encoder_stage(ctx)
    model = load_encoder(ctx.out_dir)
    val = clips[clips.scene_name == "scene-3"]
    dbs = {"kb": clips[clips.scene_name.isin(["scene-0", "scene-1"])], "train": clips[clips.scene_name != "scene-3"]}
    ade = {name: RetrievalProbe(val, db, root, cfg.model.image_size)(model)["val_retrieval_ade"]
           for name, db in dbs.items()}
    assert summary["best_val_retrieval_ade"] == pytest.approx(ade[database], abs=1e-4)
    assert ade["kb"] != pytest.approx(ade["train"], abs=1e-3)  # the two databases are told apart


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


def test_load_encoder_errors(tmp_path):
    with pytest.raises(StageInputError, match="encoder_config.json"):
        load_encoder(tmp_path)
    save_encoder(_create_tfsf(tiny_train_config().model, seed=0), tmp_path)
    (tmp_path / "model.safetensors").unlink()
    with pytest.raises(StageInputError, match="model.safetensors"):
        load_encoder(tmp_path)


def test_train_config_presets_and_validation():
    paper = encoder_train_config_paper()
    assert (paper.epochs, paper.batch_size, paper.lr_encoder, paper.lr_head) == (50, 8, 1e-5, 1e-4)
    assert (paper.temperature, paper.queue_size, paper.hard_negatives) == (0.07, 1024, 10)
    assert paper.model.swin == "tiny"
    assert (paper.exclude_same_scene_negatives, paper.batch_sampler) == (False, "random")  # the literal pool
    assert (paper.lr_schedule, paper.warmup_epochs, paper.select_by) == ("constant", 0.0, "val_loss")
    demo = EncoderTrainConfig()
    assert (demo.epochs, demo.lr_schedule, demo.warmup_epochs, demo.select_by) == (10, "cosine", 0.5, "val_loss")
    with pytest.raises(ValidationError, match="warmup_epochs"):
        EncoderTrainConfig(warmup_epochs=-1)
    with pytest.raises(ValidationError, match="retrieval_k"):
        EncoderTrainConfig(retrieval_k=0)
    with pytest.raises(ValidationError, match="negative_window"):
        EncoderTrainConfig(negative_window=-1)
    with pytest.raises(ValidationError, match="batch_size"):
        EncoderTrainConfig(batch_size=1)
    with pytest.raises(ValidationError, match="temperature"):
        EncoderTrainConfig(temperature=0)
    with pytest.raises(ValidationError, match="torch_threads"):
        EncoderTrainConfig(torch_threads=0)
    with pytest.raises(ValidationError, match="extra"):
        EncoderTrainConfig(unknown=1)
    assert EncoderTrainConfig.model_validate_json(paper.model_dump_json()) == paper
