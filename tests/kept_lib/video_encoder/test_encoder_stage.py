"""The ``encoder`` stage: contract files, resume from ctx.checkpoint_dir, threads, inputs."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import torch
from _encoder_helpers import CURVE_COLUMNS, single_torch_thread, tiny_train_config, write_world
from _simulated_kill import SimulatedKill, kill_after_checkpoint

from kept_lib.engine.stage_api import ArtifactView, StageContext, StageInputError
from kept_lib.training.checkpoints import list_checkpoints
from kept_lib.video_encoder import checkpoint as checkpoint_mod
from kept_lib.video_encoder import train as train_mod
from kept_lib.video_encoder.artifact import load_encoder
from kept_lib.video_encoder.embed import embed_clips
from kept_lib.video_encoder.stage import run_encoder_stage
from kept_lib.video_encoder.validation import RetrievalProbe

__all__ = ["single_torch_thread"]  # autouse fixture: one torch thread per test


def _stage_context(tmp_path, root, clips, cfg) -> StageContext:
    ds = tmp_path / "artifacts" / "dataset" / "k1"
    ds.mkdir(parents=True)
    (ds / "dataroot.json").write_text(json.dumps({"dataroot": str(root), "relative": False, "version": "v1.0-mini",
                                                  "source": "nuscenes"}))
    cl = tmp_path / "artifacts" / "clips" / "k2"
    cl.mkdir(parents=True)
    clips[clips.scene_name != "scene-3"].to_parquet(cl / "encoder.parquet")
    clips[clips.scene_name == "scene-3"].to_parquet(cl / "val.parquet")
    clips[clips.scene_name.isin(["scene-0", "scene-1"])].to_parquet(cl / "kb.parquet")  # 8 clips
    out = tmp_path / "out"
    out.mkdir()
    return StageContext(stage="encoder", config=cfg, out_dir=out, show_progress=False,
                        parents={"dataset": ArtifactView("dataset", "k1", ds, {}),
                                 "clips": ArtifactView("clips", "k2", cl, {})})


def test_encoder_stage_writes_contract_files_and_checkpoint_embeds(tmp_path):
    root, clips = write_world(tmp_path / "world", scenes=4)
    cfg = tiny_train_config(epochs=2)
    ctx = _stage_context(tmp_path, root, clips, cfg)
    summary = run_encoder_stage(ctx)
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
    ctx = _stage_context(tmp_path, root, clips, cfg)
    ctx.checkpoint_dir = tmp_path / "checkpoints" / "encoder" / "k3"  # outside out_dir, survives the crash
    with monkeypatch.context() as m:
        kill_after_checkpoint(m, checkpoint_mod, step=3)  # the end of epoch 1 of 2
        with pytest.raises(SimulatedKill):
            run_encoder_stage(ctx)
    assert len(list_checkpoints(ctx.checkpoint_dir)) == 1
    summary = run_encoder_stage(ctx)
    assert summary["resumed_from_epoch"] == 1 and summary["epochs"] == 2 and summary["steps"] == 6
    fresh = tiny_train_config(epochs=2)
    ctx2 = _stage_context(tmp_path / "b", root, clips, fresh)
    ref = run_encoder_stage(ctx2)  # no checkpoint_dir: nothing written, a fresh run
    assert ref["resumed_from_epoch"] == 0
    pd.testing.assert_frame_equal(pd.read_parquet(ctx.out_dir / "curves.parquet"),
                                  pd.read_parquet(ctx2.out_dir / "curves.parquet"))
    assert {k: v for k, v in summary.items() if k not in ("seconds", "resumed_from_epoch")} == \
        {k: v for k, v in ref.items() if k not in ("seconds", "resumed_from_epoch")}


def test_encoder_stage_trains_on_the_configured_torch_threads(tmp_path, monkeypatch):
    root, clips = write_world(tmp_path / "world", scenes=4)
    before = torch.get_num_threads()
    threads = 2 if before == 1 else 1  # differs from the process's setting, so the assertion can fail
    ctx = _stage_context(tmp_path, root, clips, tiny_train_config(epochs=1, torch_threads=threads))
    seen = []

    def record_threads(*args, **kwargs):
        seen.append(torch.get_num_threads())
        raise SimulatedKill("enough")

    monkeypatch.setattr(train_mod, "train_encoder", record_threads)
    with pytest.raises(SimulatedKill):
        run_encoder_stage(ctx)
    assert seen == [threads] and torch.get_num_threads() == before


def test_encoder_stage_rejects_missing_inputs(tmp_path):
    root, clips = write_world(tmp_path / "world", scenes=4)
    ctx = _stage_context(tmp_path, root, clips, tiny_train_config())
    (ctx.parents["clips"].path / "kb.parquet").unlink()
    with pytest.raises(StageInputError, match="kb.parquet"):  # the validation retrieval database
        run_encoder_stage(ctx)
    (ctx.parents["clips"].path / "encoder.parquet").unlink()
    with pytest.raises(StageInputError, match="encoder.parquet"):
        run_encoder_stage(ctx)


@pytest.mark.parametrize("database", ["kb", "train"])
@pytest.mark.slow
def test_validation_retrieval_searches_the_configured_database(tmp_path, database):
    root, clips = write_world(tmp_path / "world", scenes=4)
    cfg = tiny_train_config(epochs=1, retrieval_database=database)
    ctx = _stage_context(tmp_path, root, clips, cfg)
    if database == "train":
        (ctx.parents["clips"].path / "kb.parquet").unlink()  # not needed
    summary = run_encoder_stage(ctx)
    model = load_encoder(ctx.out_dir)
    val = clips[clips.scene_name == "scene-3"]
    dbs = {"kb": clips[clips.scene_name.isin(["scene-0", "scene-1"])], "train": clips[clips.scene_name != "scene-3"]}
    ade = {name: RetrievalProbe(val, db, root, cfg.model.image_size)(model)["val_retrieval_ade"]
           for name, db in dbs.items()}
    assert summary["best_val_retrieval_ade"] == pytest.approx(ade[database], abs=1e-4)
    assert ade["kb"] != pytest.approx(ade["train"], abs=1e-3)  # the two databases are told apart
