"""The split and clips stage functions, end to end on hand-built artifacts (no store, no Prefect)."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
from nuscenes_fixture import VERSION, build_fixture

from kept_lib.clips.config import ClipsConfig, SplitConfig
from kept_lib.clips.schema import read_clips, read_eval_agents, read_vqa_objects, stack_column
from kept_lib.clips.split import SplitLeakError
from kept_lib.clips.stage import run_clips_stage, run_split_stage
from kept_lib.engine.stage_api import ArtifactView, StageContext

FILES = ["encoder", "finetune", "finetune_sft", "kb", "val", "test"]


def _dataset_view(tmp_path, root, version):
    path = tmp_path / "dataset" / "k0"
    path.mkdir(parents=True)
    (path / "dataroot.json").write_text(json.dumps(
        {"dataroot": str(root), "relative": False, "version": version, "source": "nuscenes"}))
    return ArtifactView("dataset", "k0", path, {"stage": "dataset"})


def _run(stage, fn, cfg, parents, tmp_path):
    out = tmp_path / stage / "k1"
    out.mkdir(parents=True)
    ctx = StageContext(stage=stage, config=cfg, parents=parents, out_dir=out, sections={stage: cfg},
                       log=logging.getLogger("test"), show_progress=False)
    summary = fn(ctx)
    json.dumps(summary)  # the manifest must be able to hold it
    return ArtifactView(stage, "k1", out, {"stage": stage, "summary": summary}), summary


def test_split_then_clips_on_the_fixture(tmp_path):
    root = build_fixture(tmp_path / "root")  # official splits: scene-line is val, the other three train
    dataset = _dataset_view(tmp_path, root, VERSION)
    split_view, split_summary = _run("split", run_split_stage, SplitConfig(seed=0), {"dataset": dataset}, tmp_path)
    split = split_view.read_json("split.json")
    assert split["subsets"]["test"] == ["scene-line"]
    assert split_summary["scenes"]["test"] == 1 and split_summary["samples"]["test"] == 20
    assert sum(split_summary["scenes"][k] for k in ("encoder", "finetune", "kb", "val")) == 3
    assert split_summary["leak_check_passed"] is True

    clips_view, s = _run("clips", run_clips_stage, ClipsConfig(), {"dataset": dataset, "split": split_view}, tmp_path)
    for stem in FILES:
        df = read_clips(clips_view.file(f"{stem}.parquet"))
        assert len(df) == s["clips"][stem]
    assert s["clips"]["test"] == 8 and s["clips_total"] == sum(s["clips"].values())
    # scene-short (10 keyframes) landed in one train subset and gives no clip
    assert sum(s["short_scenes"].values()) == 1
    assert s["leak_check"]["passed"] and s["extract_clips_per_s"] > 0
    test = read_clips(clips_view.file("test.parquet"))
    np.testing.assert_allclose(stack_column(test, "fut_x"), np.tile(2.5 * np.arange(1, 7), (8, 1)), atol=1e-6)
    assert set(read_eval_agents(clips_view.file("eval_agents.parquet"))["clip_id"]) == set(test["clip_id"])
    assert s["rows"]["vqa_objects.parquet"] == len(read_vqa_objects(clips_view.file("vqa_objects.parquet")))

    # a planted leak in split.json (a test scene also in kb) fails the clips stage, naming the scene
    split["subsets"]["kb"] = split["subsets"]["kb"] + ["scene-line"]
    (split_view.path / "split.json").write_text(json.dumps(split))
    with pytest.raises(SplitLeakError, match="scene-line"):
        _run("clips2", run_clips_stage, ClipsConfig(), {"dataset": dataset, "split": split_view}, tmp_path)


@pytest.mark.slow
def test_stages_on_a_small_synthetic_world(tmp_path):
    """Integration: the real synthetic generator, the dataset accessors, both stages."""
    from kept_lib.synthetic import SyntheticWorldConfig, generate_world

    cfg = SyntheticWorldConfig.model_validate(
        {**SyntheticWorldConfig.tiny().model_dump(), "n_scenes": 3, "n_val_scenes": 1, "scene_keyframes": 14})
    root = generate_world(cfg, tmp_path / "world")
    dataset = _dataset_view(tmp_path, root, cfg.version)
    split_view, _ = _run("split", run_split_stage, SplitConfig(), {"dataset": dataset}, tmp_path)
    _, s = _run("clips", run_clips_stage, ClipsConfig(), {"dataset": dataset, "split": split_view}, tmp_path)
    assert s["clips"]["test"] == 2  # one 14-keyframe val scene -> t0 at keyframes 6 and 7
    assert s["missing_images"] == 0 and s["leak_check"]["passed"]
    assert s["eval_agents_rows"] > 0
