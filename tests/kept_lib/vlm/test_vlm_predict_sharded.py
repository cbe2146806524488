"""The predict stage gives the same predictions through a sharded ``ctx.map`` as on the sequential map."""

from __future__ import annotations

import logging
import shutil

import pandas as pd
import pyarrow.parquet as pq
import pytest

from _vlm_helpers import make_clip_rows, make_dataset_view, make_retrieve, view
from kept_lib.engine.stage_api import StageContext
from kept_lib.vlm.config import PredictConfig, VLMConfig
from kept_lib.vlm.stage import run_predict_stage
from tests.support.reversing_map import ReversingMap


@pytest.mark.slow
def test_predict_sharded_equals_sequential(tmp_path, tiny_model_dir):
    ds, dataroot = make_dataset_view(tmp_path)
    clips = view(tmp_path, "clips")
    test = make_clip_rows(dataroot, 5, "test", seed=1)
    kb = make_clip_rows(dataroot, 4, "kb", seed=2)
    test.to_parquet(clips.path / "test.parquet")
    kb.to_parquet(clips.path / "kb.parquet")
    ret = view(tmp_path, "retrieve")
    make_retrieve(test, kb, k=2, seed=0).to_parquet(ret.path / "test.parquet")
    stage_c = view(tmp_path, "stage_c")
    shutil.copytree(tiny_model_dir, stage_c.path / "model")
    parents = {"dataset": ds, "clips": clips, "retrieve": ret, "stage_c": stage_c}
    cfg, vlm = PredictConfig(top_k=1, batch_size=2), VLMConfig()

    def run(name, map_fn=None):
        out = tmp_path / name
        out.mkdir()
        ctx = StageContext(stage="predict", config=cfg, parents=parents, out_dir=out,
                           sections={"vlm": vlm, "predict": cfg}, log=logging.getLogger("test"), show_progress=False)
        if map_fn is not None:
            ctx.map = map_fn
        summary = run_predict_stage(ctx, model=stage_c)
        return summary, pq.read_table(out / "predictions.parquet").to_pandas()

    s_seq, seq = run("seq")
    fake = ReversingMap()
    s_shd, shd = run("shd", fake)
    assert s_seq["shards"] == 1 and s_shd["shards"] == fake.calls[0] == 3  # 5 queries, batches of 2
    pd.testing.assert_frame_equal(seq, shd, check_exact=True)  # no timing column: every byte is content
    assert s_seq["parsed"] == s_shd["parsed"] and s_seq["n_clips"] == s_shd["n_clips"] == 5
