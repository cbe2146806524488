"""Training and inference paths agree: Stage C memorises 8 clips, and the predict stage's own code gives
their futures back (catches a training-vs-inference prompt mismatch, a label shift or a decoding error).

Slow: the tiny random LM needs ~640 full-fine-tuning steps to memorise 8 K=2 prompts (~130 CPU s).
"""

from __future__ import annotations

import shutil

import numpy as np
import pandas as pd
import pytest
from _finetune_helpers import make_world, write_stage_inputs

import kept_lib.finetune.recipe as recipe
import kept_lib.finetune.stage as stage_mod
import kept_lib.vlm.predict as predict
import kept_lib.vlm.stage as vlm_stage
from kept_lib.finetune.config import StageCConfig
from kept_lib.engine.stage_api import ArtifactView, StageContext
from kept_lib.vlm.config import PredictConfig, VLMConfig
from kept_lib.vlm.prediction_table import PREDICTIONS_FILE

pytestmark = pytest.mark.slow

#: Full fine-tuning of the tiny random LM: LoRA on a random base is too slow to memorise (docs/finetune.md).
FULL = {"vision_tower": "frozen", "merger": "frozen", "language_model": "full", "lm_head": "full"}
N_CLIPS = 8
MAX_LOSS = 0.05
MAX_ERROR_M = 0.1
#: The 8 clips' speeds (m/s), 1.8 m/s apart: seeded uniform speeds put two clips 0.5 m/s apart, and the
#: tiny model needs many more steps to tell such near-twins apart (what is tested is the path, not that).
SPEEDS = [2.0 + 1.8 * i for i in (0, 4, 1, 5, 2, 6, 3, 7)]
MEMORISE = dict(epochs=80, lr=3e-3, per_device_batch_size=1, grad_accum=1, warmup_ratio=0.05,
                checkpoint_every_steps=0, val_limit=0, max_samples=N_CLIPS, top_k=2,
                clips_file="finetune.parquet", trainable=FULL, save_merged=True)


def _view(root, stage, key):
    return ArtifactView(stage=stage, key=key, path=root / stage / key, manifest={})


def train_memorised(root, **overrides):
    """Write a miniature world (8 finetune clips in 2 scenes, kb from 2 other scenes) under ``root`` and
    train Stage C on those 8 clips with K=2 exemplars; returns (clip tables, stage summary)."""
    data = root / "dataset" / "d0" / "nuscenes"
    data.mkdir(parents=True)
    tables = make_world(data, n_scenes=2, clips_per_scene=N_CLIPS // 2, seed=3, finetune_speeds=SPEEDS)
    write_stage_inputs(root, tables)
    cfg = StageCConfig(**{**MEMORISE, **overrides})
    out = root / "stage_c" / "s0"
    out.mkdir(parents=True)
    parents = {"dataset": ("dataset", "d0"), "clips": ("clips", "c0"), "retrieve": ("retrieve", "r0"),
               "backbone": ("backbone", "b0")}
    ctx = StageContext(stage="stage_c", config=cfg, parents={p: _view(root, *v) for p, v in parents.items()},
                       out_dir=out, sections={"vlm": VLMConfig(), "stage_c": cfg}, show_progress=False)
    mp = pytest.MonkeyPatch()
    mp.setattr(recipe, "get_dataroot", lambda view: (view.path / "nuscenes", "v1.0-synthetic"))
    try:
        summary = stage_mod.run_stage_c(ctx, start=ctx.parents["backbone"])
    finally:
        mp.undo()
    return tables, summary


@pytest.fixture(scope="module")
def memorised(tmp_path_factory):
    root = tmp_path_factory.mktemp("agree")
    tables, summary = train_memorised(root)
    return root, tables, summary


def _predict_finetune(root, monkeypatch) -> pd.DataFrame:
    """Run the predict stage (its own code) over the finetune clips with the memorised model."""
    # the predict stage imports get_dataroot from kept_lib.dataset when it runs
    monkeypatch.setattr("kept_lib.dataset.get_dataroot", lambda view: (view.path / "nuscenes", "v1.0-synthetic"))
    cfg = PredictConfig(subset="finetune", top_k=2, batch_size=4, constrained=True, on_failure="fail")
    out = root / "predict" / "p0"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    parents = {"stage_c": ("stage_c", "s0"), "dataset": ("dataset", "d0"), "clips": ("clips", "c0"),
               "retrieve": ("retrieve", "r0")}
    ctx = StageContext(stage="predict", config=cfg, parents={p: _view(root, *v) for p, v in parents.items()},
                       out_dir=out, sections={"vlm": VLMConfig(), "predict": cfg}, show_progress=False)
    vlm_stage.run_predict_stage(ctx, model=ctx.parents["stage_c"])
    return pd.read_parquet(out / PREDICTIONS_FILE)


def _max_errors(preds: pd.DataFrame, truth: pd.DataFrame) -> dict[str, float]:
    """Per clip, the largest position error (m) over the 6 horizons; inf when it did not parse."""
    preds = preds.set_index("clip_id")
    assert sorted(preds.index) == sorted(truth["clip_id"])
    errors = {}
    for row in truth.itertuples():
        p = preds.loc[row.clip_id]
        if not p["parsed"]:
            errors[row.clip_id] = float("inf")
            continue
        d = np.hypot(np.asarray(p["pred_x"]) - np.asarray(row.fut_x), np.asarray(p["pred_y"]) - np.asarray(row.fut_y))
        errors[row.clip_id] = float(d.max())
    return errors


def test_predict_reproduces_the_memorised_stage_c_futures(memorised, monkeypatch):
    root, tables, summary = memorised
    assert summary["n_train"] == N_CLIPS
    assert summary["final_train_loss"] < MAX_LOSS, summary["final_train_loss"]
    errors = _max_errors(_predict_finetune(root, monkeypatch), tables["finetune"])
    assert max(errors.values()) < MAX_ERROR_M, errors


def test_the_check_sees_exemplars_in_another_order(memorised, monkeypatch):
    """The same model, prompted with its two exemplars swapped, misses some future: the first test can fail."""
    root, tables, _ = memorised
    original = predict.prediction_messages
    monkeypatch.setattr(predict, "prediction_messages",
                        lambda target, exemplars, vlm: original(target, list(exemplars)[::-1], vlm))
    errors = _max_errors(_predict_finetune(root, monkeypatch), tables["finetune"])
    assert max(errors.values()) > MAX_ERROR_M, errors
