"""Bad input to the LoRA stages: an empty training subset is named before any model is loaded."""

from __future__ import annotations

import json
import logging

import pytest

from kept_lib.clips.schema import EmptySubsetError
from kept_lib.finetune.config import StageAConfig, StageBConfig
from kept_lib.finetune.stage import run_stage_a, run_stage_b
from kept_lib.engine.stage_api import ArtifactView, StageContext
from kept_lib.vlm.config import VLMConfig


def _empty_clips(tmp_path) -> ArtifactView:
    import pyarrow.parquet as pq

    from kept_lib.clips.schema import SCHEMAS

    out = tmp_path / "clips"
    out.mkdir()
    for kind, name in (("clips", "finetune"), ("clips", "val"), ("vqa_objects", "vqa_objects")):
        pq.write_table(SCHEMAS[kind].empty_table(), out / f"{name}.parquet")
    summary = {"short_scenes": {"finetune": 0}, "clips": {"finetune": 0}}
    return ArtifactView("clips", "c0ffee" * 4, out, {"summary": summary})


@pytest.mark.parametrize("stage, cfg, run", [("stage_a", StageAConfig(), run_stage_a), ("stage_b", StageBConfig(), run_stage_b)])
def test_empty_finetune_subset_is_named(tmp_path, stage, cfg, run):
    ds = tmp_path / "dataset"
    (ds / "nuscenes").mkdir(parents=True)
    (ds / "dataroot.json").write_text(json.dumps({"dataroot": "nuscenes", "relative": True, "version": "v"}))
    vlm = VLMConfig()
    ctx = StageContext(stage, cfg, {"clips": _empty_clips(tmp_path), "dataset": ArtifactView("dataset", "d", ds)},
                       tmp_path / "out", sections={"vlm": vlm, stage: cfg}, log=logging.getLogger("t"),
                       show_progress=False)
    with pytest.raises(EmptySubsetError, match=rf"stage '{stage}' needs the 'finetune' clips.*has no rows"):
        run(ctx)
