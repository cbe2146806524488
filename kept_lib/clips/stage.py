"""The ``split`` and ``clips`` stages: adapters from the StageContext to the package's functions.

``split``: parent ``dataset``; writes ``split.json`` (:func:`kept_lib.clips.split.make_split`).
``clips``: parents ``dataset`` and ``split``; writes one clips Parquet file per ``CLIP_FILES`` stem plus
``eval_agents.parquet`` and ``vqa_objects.parquet`` (:func:`kept_lib.clips.extract.extract_clips`, or
:func:`kept_lib.clips.sharding.extract_clips_sharded` when ``ctx.map`` runs several items at once).
"""

from __future__ import annotations

import time

# `kept plan` imports every stage module to read its declaration, so this one imports only the standard
# library, the stage API and the package config at module level; the numpy/pandas/devkit modules that do
# the work are imported inside the adapters.
from kept_lib.clips.config import ClipsConfig, SplitConfig
from kept_lib.engine.stage_api import ArtifactView, StageContext, StageInputError, stage


@stage("split", sections=("split",), outputs=("split.json",), description="scene-level encoder / finetune / kb / val / test subsets with a leak check")
def run_split_stage(ctx: StageContext, dataset: ArtifactView) -> dict:
    """Stage ``split``: parent ``dataset``; writes ``split.json``.

    Returns:
        Summary: scenes and samples per subset, the achieved sample shares, the leak check.
    """
    from kept_lib.clips.split import make_split, read_scene_samples
    from kept_lib.dataset import get_dataroot, get_official_splits

    cfg = ctx.config
    if not isinstance(cfg, SplitConfig):
        raise StageInputError(f"split stage needs a SplitConfig, got {type(cfg).__name__}")
    dataroot, version = get_dataroot(dataset)
    official = get_official_splits(dataroot, version)
    split = make_split(read_scene_samples(dataroot, version), official, cfg)
    ctx.write_json("split.json", split)
    if split["empty_subsets"]:
        ctx.log.warning("split: subsets %s received no scene; stages that read them will refuse to run "
                        "(set split.proportions or use more scenes)", split["empty_subsets"])
    ctx.log.info(
        "split: %s",
        ", ".join(f"{k} {v['scenes']} scenes / {v['samples']} samples" for k, v in split["counts"].items()),
    )
    return {
        "scenes": {k: v["scenes"] for k, v in split["counts"].items()},
        "samples": {k: v["samples"] for k, v in split["counts"].items()},
        "achieved_share": split["achieved_share"],
        "leak_check_passed": split["leak_check"]["passed"],
        "empty_subsets": split["empty_subsets"],
    }


@stage("clips", sections=("clips",), outputs=("eval_agents.parquet", "vqa_objects.parquet"), description="7-frame clips, ego trajectories and status, eval agents, VQA rows (Parquet)")
def run_clips_stage(ctx: StageContext, dataset: ArtifactView, split: ArtifactView) -> dict:
    """Stage ``clips``: parents ``dataset`` and ``split``; writes the clip, eval and VQA Parquet files.

    Returns:
        Summary: clips per file, skipped and short-scene counts, leak check, timings, clips/s, shards (the
        scene groups extracted through ``ctx.map``; 1 on the sequential map).
    """
    from kept_lib.clips.extract import extract_clips, write_clips
    from kept_lib.clips.sharding import extract_clips_sharded
    from kept_lib.clips.split import read_split
    from kept_lib.dataset import get_dataroot, load_nuscenes
    from kept_lib.engine.parallel import map_parallelism, shard_count

    cfg = ctx.config
    if not isinstance(cfg, ClipsConfig):
        raise StageInputError(f"clips stage needs a ClipsConfig, got {type(cfg).__name__}")
    subsets = read_split(split.file("split.json"))
    dataroot, _version = get_dataroot(dataset)
    n_shards = shard_count(sum(len(v) for v in subsets.values()), map_parallelism(ctx.map))
    t0 = time.perf_counter()
    if n_shards > 1:  # each shard loads the devkit tables in its worker
        t_load = 0.0
        result = extract_clips_sharded(dataset, subsets, cfg, ctx.map, n_shards)
    else:
        nusc = load_nuscenes(dataset)
        t_load = time.perf_counter() - t0
        result = extract_clips(nusc, subsets, cfg, dataroot=dataroot, progress=ctx.progress)
        result.stats["shards"] = 1
    t1 = time.perf_counter()
    rows = write_clips(result, ctx.out_dir)
    t_write = time.perf_counter() - t1
    summary = dict(result.stats)
    summary["timing_s"] = {**summary["timing_s"], "devkit_load": t_load, "write": t_write}
    summary["stage_clips_per_s"] = summary["clips_total"] / max(summary["timing_s"]["total"] + t_write, 1e-9)
    summary["rows"] = rows
    ctx.log.info(
        "clips: %s; %.0f clips/s (extraction), skipped for missing images %s, short scenes %s",
        summary["clips"], summary["extract_clips_per_s"], summary["skipped_missing_image"], summary["short_scenes"],
    )
    return summary
