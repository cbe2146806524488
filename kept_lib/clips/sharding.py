"""The clips stage over scene groups: cut the split into contiguous scene shards, extract each shard in a
``ctx.map`` worker (which loads the devkit tables itself), and merge the shard results back into exactly
what one :func:`kept_lib.clips.extract.extract_clips` call over all scenes returns (same rows, same order).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from kept_lib.clips.config import ALL_SUBSETS, ClipsConfig
from kept_lib.clips.extract import CLIP_FILES, ClipsResult, extract_clips, gc_paused, scene_subsets
from kept_lib.clips.tables import get_table
from kept_lib.engine.parallel import shard_slices


def scene_shards(subsets: dict[str, list[str]], n_shards: int) -> list[dict[str, list[str]]]:
    """Cut the split into ``n_shards`` contiguous scene groups, each a full ``subsets`` dict (every subset of
    ``ALL_SUBSETS`` present, most of them empty)."""
    pairs = [(name, scene) for name in ALL_SUBSETS for scene in subsets.get(name, [])]
    out = []
    for sl in shard_slices(len(pairs), n_shards):
        group: dict[str, list[str]] = {name: [] for name in ALL_SUBSETS}
        for name, scene in pairs[sl]:
            group[name].append(scene)
        out.append(group)
    return out or [{name: [] for name in ALL_SUBSETS}]


def scene_tables(source, scenes: set[str]) -> dict[str, list[dict]]:
    """The records of ``source`` that the extractor reads, restricted to the scenes named ``scenes``.

    Tables keep their order, so the keyframe and annotation indices of a scene are the ones the whole
    tables give; the per-scene tables (scene, sample, sample_data, ego_pose, sample_annotation) shrink to
    the group, the lookup tables (calibrated_sensor, sensor, instance, category) stay whole.
    """
    scene = [r for r in get_table(source, "scene") if r["name"] in scenes]
    scene_tokens = {r["token"] for r in scene}
    sample = [r for r in get_table(source, "sample") if r["scene_token"] in scene_tokens]
    sample_tokens = {r["token"] for r in sample}
    sample_data = [r for r in get_table(source, "sample_data") if r["sample_token"] in sample_tokens]
    pose_tokens = {r["ego_pose_token"] for r in sample_data}
    return {
        "scene": scene,
        "sample": sample,
        "sample_data": sample_data,
        "ego_pose": [r for r in get_table(source, "ego_pose") if r["token"] in pose_tokens],
        "sample_annotation": [r for r in get_table(source, "sample_annotation") if r["sample_token"] in sample_tokens],
        **{name: get_table(source, name) for name in ("calibrated_sensor", "sensor", "instance", "category")},
    }


def extract_clips_shard(args: tuple) -> tuple[ClipsResult, dict[str, int]]:
    """One ``ctx.map`` item of the clips stage: ``extract_clips`` on one scene group.

    Args:
        args: ``(dataset ArtifactView, subsets of this group, ClipsConfig)``. The devkit tables are loaded in
            the worker (once per process, ``kept_lib.dataset.load_nuscenes``), so nothing large is shipped,
            and cut to the group's scenes (``scene_tables``), so a shard's work grows with its scenes only.

    Returns:
        (the group's result, scene name -> position in the scene table for the group's scenes).
    """
    from kept_lib.dataset import get_dataroot, load_nuscenes

    dataset, subsets, cfg = args
    dataroot, _version = get_dataroot(dataset)
    nusc = load_nuscenes(dataset)
    mine = {s for scenes in subsets.values() for s in scenes}
    with gc_paused():
        tables = scene_tables(nusc, mine)
    result = extract_clips(tables, subsets, cfg, dataroot=dataroot)
    result.stats["keyframes"] = len(nusc.sample)  # every sample is a keyframe; the unsharded count
    rank = {rec["name"]: i for i, rec in enumerate(nusc.scene) if rec["name"] in mine}
    return result, rank


def _sorted_concat(parts: list[dict[str, np.ndarray]], key_of: Callable[[dict[str, np.ndarray]], np.ndarray]):
    cols = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    order = np.argsort(np.concatenate([key_of(p) for p in parts]), kind="stable")
    return {k: v[order] for k, v in cols.items()}


def merge_clips_results(parts: list[tuple[ClipsResult, dict[str, int]]], cfg: ClipsConfig) -> ClipsResult:
    """Concatenate shard results into what one ``extract_clips`` call over all scenes returns.

    Rows are put back in the unsharded order: clip files by scene-table position (a scene lies in one shard,
    in time order there); eval/VQA rows by the position of their stem in the config, then by scene.
    """
    rank: dict[str, int] = {}
    for _, r in parts:
        rank.update(r)
    results = [res for res, _ in parts]
    scene_rank = np.vectorize(rank.__getitem__, otypes=[np.int64])

    def by_scene(cols):
        return scene_rank(cols["scene_name"]) if len(cols["scene_name"]) else np.zeros(0, np.int64)

    clips = {stem: _sorted_concat([r.clips[stem] for r in results], by_scene) for stem, _, _ in CLIP_FILES}

    def by_stem_then_scene(stems: list[str]):
        where = {}
        for i, stem in enumerate(stems):
            ids, scenes = clips[stem]["clip_id"], clips[stem]["scene_name"]
            where.update({c: i * (len(rank) + 1) + rank[s] for c, s in zip(ids.tolist(), scenes.tolist())})
        return lambda cols: np.array([where[c] for c in cols["clip_id"].tolist()], dtype=np.int64)

    eval_agents = _sorted_concat([r.eval_agents for r in results], by_stem_then_scene(cfg.eval_agents_subsets))
    vqa_objects = _sorted_concat([r.vqa_objects for r in results], by_stem_then_scene(cfg.vqa_subsets))

    stats = dict(results[0].stats)
    for name in ("clips", "skipped_missing_image", "skipped_corrupt_image", "short_scenes"):
        stats[name] = {k: sum(r.stats[name][k] for r in results) for k in results[0].stats[name]}
    for name in ("missing_images", "corrupt_images", "unknown_category_annotations", "partial_future_clips"):
        stats[name] = sum(r.stats[name] for r in results)
    names: dict[str, list[str]] = {}
    for r in results:
        for k, v in r.stats["short_scene_names"].items():
            names.setdefault(k, []).extend(v)
    stats["short_scene_names"] = {k: sorted(v)[:20] for k, v in names.items()}
    stats["clips_total"] = sum(stats["clips"].values())
    stats["eval_agents_rows"] = len(eval_agents["clip_id"])
    stats["vqa_objects_rows"] = len(vqa_objects["clip_id"])
    stats["timing_s"] = {k: sum(r.stats["timing_s"][k] for r in results) for k in results[0].stats["timing_s"]}
    return ClipsResult(clips=clips, eval_agents=eval_agents, vqa_objects=vqa_objects, stats=stats)


def extract_clips_sharded(dataset, subsets: dict[str, list[str]], cfg: ClipsConfig, map_fn: Callable,
                          n_shards: int) -> ClipsResult:
    """``extract_clips`` over scene groups through ``map_fn`` (``ctx.map``); same tables, same row order.

    The image and category checks run per shard, so a failure names the first bad path of the first
    failing shard and its counts are that shard's.
    """
    scene_subsets(subsets)  # a scene in two subsets could otherwise land in two shards unnoticed
    t0 = time.perf_counter()
    items = [(dataset, group, cfg) for group in scene_shards(subsets, n_shards)]
    result = merge_clips_results(map_fn(extract_clips_shard, items), cfg)
    wall = time.perf_counter() - t0
    result.stats["timing_s"] = {"shards_sum": result.stats["timing_s"]["total"], "total": wall}
    result.stats["extract_clips_per_s"] = result.stats["clips_total"] / max(wall, 1e-9)
    result.stats["shards"] = len(items)
    return result
