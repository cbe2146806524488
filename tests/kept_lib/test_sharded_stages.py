"""The clips and kb stages give the same artifact through a sharded ``ctx.map`` as on the sequential map.

The fake map runs the shards in reverse order (a shard that depends on an earlier one, or a merge that
trusts completion order, shows up as a difference), round-trips every item and result through pickle (what
Dask does to them) and returns results in item order, as ``ctx.map`` must.
"""

from __future__ import annotations

import json
import logging

import numpy as np
import pandas as pd
import pytest

from kept_lib.engine.parallel import shard_count, shard_slices, torch_threads
from kept_lib.engine.stage_api import ArtifactView, StageContext
from tests.support.reversing_map import ReversingMap

pytestmark = pytest.mark.slow  # a 6-scene synthetic world; every sharded stage runs twice (sequential, sharded)


def _run(stage, fn, cfg, parents, out, map_fn=None):
    out.mkdir(parents=True)
    ctx = StageContext(stage=stage, config=cfg, parents=parents, out_dir=out, sections={stage: cfg},
                       log=logging.getLogger("test"), show_progress=False)
    if map_fn is not None:
        ctx.map = map_fn
    summary = fn(ctx)
    json.dumps(summary)
    return ArtifactView(stage, out.name, out, {"stage": stage, "summary": summary}), summary


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A 6-scene synthetic world with its dataset and split views."""
    from kept_lib.clips.config import SplitConfig
    from kept_lib.clips.stage import run_split_stage
    from kept_lib.synthetic import SyntheticWorldConfig, generate_world

    tmp = tmp_path_factory.mktemp("sharded")
    cfg = SyntheticWorldConfig.model_validate(
        {**SyntheticWorldConfig.tiny().model_dump(), "n_scenes": 6, "n_val_scenes": 1, "scene_keyframes": 14})
    root = generate_world(cfg, tmp / "world")
    ds = tmp / "dataset" / "k0"
    ds.mkdir(parents=True)
    (ds / "dataroot.json").write_text(json.dumps(
        {"dataroot": str(root), "relative": False, "version": cfg.version, "source": "nuscenes"}))
    dataset = ArtifactView("dataset", "k0", ds, {"stage": "dataset"})
    split_cfg = SplitConfig.model_validate({"proportions": {"encoder": 1, "finetune": 1, "kb": 2, "val": 1}})
    split, _ = _run("split", run_split_stage, split_cfg, {"dataset": dataset}, tmp / "split")
    return tmp, dataset, split


def test_shard_rule():
    assert shard_count(100, 1) == 1  # the sequential map: no sharding
    assert shard_count(100, 2) == 4 and shard_count(3, 2) == 3 and shard_count(100, 4, min_size=30) == 3
    for n, k, unit in [(10, 3, 1), (10, 4, 3), (7, 10, 2), (0, 2, 1)]:
        sl = shard_slices(n, k, unit)
        assert [i for s in sl for i in range(n)[s]] == list(range(n))
        assert all(s.start % unit == 0 for s in sl)


def test_torch_threads_sets_and_restores_even_on_error():
    import torch

    before = torch.get_num_threads()
    with torch_threads(None):
        assert torch.get_num_threads() == before
    with pytest.raises(RuntimeError):
        with torch_threads(1):
            assert torch.get_num_threads() == 1
            raise RuntimeError("stage failed")
    assert torch.get_num_threads() == before


def test_clips_sharded_equals_sequential(world):
    from kept_lib.clips.config import ClipsConfig
    from kept_lib.clips.extract import CLIP_FILES
    from kept_lib.clips.stage import run_clips_stage

    tmp, dataset, split = world
    parents = {"dataset": dataset, "split": split}
    seq, s_seq = _run("clips", run_clips_stage, ClipsConfig(), parents, tmp / "clips_seq")
    fake = ReversingMap()
    shd, s_shd = _run("clips", run_clips_stage, ClipsConfig(), parents, tmp / "clips_shd", fake)
    assert s_seq["shards"] == 1 and s_shd["shards"] == fake.calls[0] > 1
    names = [f"{stem}.parquet" for stem, _, _ in CLIP_FILES] + ["eval_agents.parquet", "vqa_objects.parquet"]
    for name in names:
        a, b = pd.read_parquet(seq.path / name), pd.read_parquet(shd.path / name)
        assert len(a) > 0 or name in ("finetune_sft.parquet", "vqa_objects.parquet"), name  # tiny world
        pd.testing.assert_frame_equal(a, b, check_exact=True, obj=name)
    for k in ("clips", "clips_total", "short_scenes", "eval_agents_rows", "vqa_objects_rows", "missing_images",
              "keyframes", "partial_future_clips"):
        assert s_seq[k] == s_shd[k], k


def test_kb_sharded_equals_sequential(world):
    from kept_lib.clips.config import ClipsConfig
    from kept_lib.clips.stage import run_clips_stage
    from kept_lib.kb.config import KBConfig
    from kept_lib.kb.stage import run_kb_stage
    from kept_lib.kb.tables import read_embeddings
    from kept_lib.video_encoder.config import TFSFModelConfig
    from kept_lib.video_encoder.model import _create_tfsf
    from kept_lib.video_encoder.artifact import save_encoder

    tmp, dataset, split = world
    clips, _ = _run("clips", run_clips_stage, ClipsConfig(), {"dataset": dataset, "split": split}, tmp / "clips_kb")
    enc_dir = tmp / "encoder" / "k0"
    model_cfg = TFSFModelConfig(swin="test", image_size=(32, 32), patch_size=8, fused_channels=16, temporal_layers=1,
                                temporal_heads=2, frames=7, embed_dim=32, freq_hidden=16, head_hidden=32)
    save_encoder(_create_tfsf(model_cfg, seed=0), enc_dir)
    encoder = ArtifactView("encoder", "k0", enc_dir, {"stage": "encoder"})
    parents = {"clips": clips, "encoder": encoder, "dataset": dataset}
    cfg = KBConfig.model_validate({"n_clusters": 2, "n_init": 1, "ablation_strategies": [], "embed_batch_size": 1,
                                   "embed_chunk_clips": 2})  # chunks of 2 clips: several per subset
    seq, s_seq = _run("kb", run_kb_stage, cfg, parents, tmp / "kb_seq")
    fake = ReversingMap()
    shd, s_shd = _run("kb", run_kb_stage, cfg, parents, tmp / "kb_shd", fake)
    # the chunks are fixed by the data, not by the map's parallelism: the same ones, whoever maps them
    assert s_seq["embed_shards"] == s_shd["embed_shards"] == fake.calls[0] > 4
    assert s_seq["counts"] == s_shd["counts"]
    for subset in ("kb", "finetune", "val", "test"):
        ids_a, emb_a = read_embeddings(seq.path / "embeddings" / f"{subset}.parquet")
        ids_b, emb_b = read_embeddings(shd.path / "embeddings" / f"{subset}.parquet")
        assert ids_a == ids_b
        np.testing.assert_array_equal(emb_a, emb_b)  # same chunks, same batches, one thread each: the same bits
