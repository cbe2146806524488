"""Clip extraction: keyframe windows -> one clip table per output file, plus eval and VQA rows.

A clip is a keyframe t0 with 6 earlier and 6 later keyframes of the same scene (docs/contracts.md).
Everything is computed with whole-array operations over the keyframe index
(:mod:`kept_lib.clips.keyframes`): one gather of ``(M, 13)`` window indices per subset, one einsum
into the t0 ego frames (:mod:`kept_lib.clips.clip_columns`), one join of the annotations
(:mod:`kept_lib.clips.eval_agents`, :mod:`kept_lib.clips.vqa_objects`); there is no Python loop per clip
or per pose. Clips whose images are missing or corrupt are failed on or dropped
(:mod:`kept_lib.clips.image_checks`). The scene-sharded variant is :mod:`kept_lib.clips.sharding`.

Ego pose: the ``ego_pose`` of each keyframe's ``LIDAR_TOP`` sample_data (``ClipsConfig.pose_channel``),
i.e. the rear-axle ego frame at the LiDAR sweep time. Kinematics come from poses only
(:func:`kept_lib.clips.geometry.ego_kinematics`), so they exist for the synthetic world and for
nuScenes alike, without the CAN bus expansion.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kept_lib.clips.annotation_index import Annotations, index_annotations
from kept_lib.clips.clip_columns import check_clip_leaks, clip_columns, take_rows
from kept_lib.clips.config import ALL_SUBSETS, ClipsConfig
from kept_lib.clips.eval_agents import eval_agent_columns
from kept_lib.clips.geometry import ego_kinematics
from kept_lib.clips.image_checks import find_bad_images
from kept_lib.clips.keyframes import Keyframes, index_keyframes
from kept_lib.clips.schema import write_table
from kept_lib.clips.split import SplitLeakError
from kept_lib.clips.vqa_objects import vqa_object_columns
from kept_lib.engine.stage_api import StageInputError

#: Output clip files: (file stem, subset whose scenes it uses, which stride). finetune_sft rows keep
#: subset "finetune": they are a sub-selection of the same scenes, not a new subset.
CLIP_FILES: tuple[tuple[str, str, str], ...] = (
    ("encoder", "encoder", "stride"),
    ("finetune", "finetune", "stride"),
    ("finetune_sft", "finetune", "finetune_sft_stride"),
    ("kb", "kb", "stride"),
    ("val", "val", "stride"),
    ("test", "test", "stride"),
)

#: file stem -> (``(M,)`` t0 keyframe indices, ``(M, 13)`` window keyframe indices) of its clips.
Windows = dict[str, tuple[np.ndarray, np.ndarray]]


@dataclass
class ClipsResult:
    """What :func:`extract_clips` computed, ready to write.

    Attributes:
        clips: file stem -> column dict of the clips schema.
        eval_agents: column dict of the eval_agents schema.
        vqa_objects: column dict of the vqa_objects schema.
        stats: counts for the manifest (clips per file, skipped, short scenes, leak check, ...).
    """

    clips: dict[str, dict[str, np.ndarray]]
    eval_agents: dict[str, np.ndarray]
    vqa_objects: dict[str, np.ndarray]
    stats: dict = field(default_factory=dict)


@contextmanager
def gc_paused() -> Iterator[None]:
    """Pause the cyclic garbage collector while the tables are converted.

    Converting a million table records allocates millions of small lists and tuples; each allocation
    burst triggers a collection that walks every live object, including the whole loaded NuScenes
    database, which more than doubles the extraction time on trainval-sized tables. Nothing here
    creates reference cycles, so reference counting frees everything and pausing is safe.
    """
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def scene_subsets(subsets: dict[str, list[str]]) -> dict[str, str]:
    """Scene name -> its subset, in ``ALL_SUBSETS`` then split order.

    Raises:
        SplitLeakError: a scene is in two subsets.
    """
    scene_subset: dict[str, str] = {}
    for name in ALL_SUBSETS:
        for scene in subsets.get(name, []):
            if scene in scene_subset:
                raise SplitLeakError(f"split leak: scene {scene!r} is in both {scene_subset[scene]!r} and {name!r}")
            scene_subset[scene] = name
    return scene_subset


def extract_clips(
    source,
    subsets: dict[str, list[str]],
    cfg: ClipsConfig,
    dataroot: Path | None = None,
    progress: Callable | None = None,
) -> ClipsResult:
    """Extract every clip of every subset, with eval agents and VQA objects.

    Args:
        source: a ``NuScenes`` object or ``{table_name: records}``.
        subsets: subset -> scene names (split.json ``subsets``), with every subset of ``ALL_SUBSETS``.
        cfg: the clips config.
        dataroot: the nuScenes dataroot, for the image-existence check (needed unless
            ``cfg.on_missing_image == "ignore"``).
        progress: optional ``ctx.progress``-style wrapper for the loop over output files.

    Returns:
        The computed tables and their counts.

    Raises:
        StageInputError: a split scene is not in the tables; an image is missing or fails the
            ``verify_images`` check and ``on_missing_image`` is ``"fail"`` (the message names the path);
            an ego pose or box is not finite (names the token and scene); an unknown category under
            ``on_unknown_category="fail"`` (names it).
        SplitLeakError: a scene is in two subsets, or a clip has a frame from another subset.
    """
    with gc_paused():
        return _extract_clips(source, subsets, cfg, dataroot, progress)


def _extract_clips(source, subsets, cfg: ClipsConfig, dataroot, progress) -> ClipsResult:
    t_start = time.perf_counter()
    kf = index_keyframes(source, cfg.pose_channel)
    try:
        kin = ego_kinematics(kf.translation[:, :2], kf.yaw, kf.pose_timestamp, kf.scene_start, kf.scene_end)
    except ValueError as e:
        raise StageInputError(f"ego poses: {e}") from None
    t_index = time.perf_counter()

    row_subset = _keyframe_subsets(kf, subsets)
    short_scenes = _short_scenes(kf, subsets, cfg)
    clips, windows = _clip_tables(kf, kin, row_subset, cfg, progress)
    t_clips = time.perf_counter()

    images = _drop_clips_with_bad_images(clips, windows, cfg, dataroot)
    t_images = time.perf_counter()

    ann = index_annotations(source, kf, _annotated_keyframes(len(kf), clips, windows, cfg), cfg.on_unknown_category)
    eval_agents, vqa_objects = _annotation_rows(kf, ann, clips, windows, cfg)
    t_ann = time.perf_counter()

    n_clips = {stem: len(c["clip_id"]) for stem, c in clips.items()}
    total = sum(n_clips.values())
    elapsed = time.perf_counter() - t_start
    stats = {
        "clips": n_clips,
        "clips_total": total,
        **images,
        "verify_images": cfg.verify_images if cfg.on_missing_image != "ignore" else "none",
        "unknown_category_annotations": ann.unknown_category,
        "short_scenes": {k: len(v) for k, v in short_scenes.items()},
        "short_scene_names": {k: v[:20] for k, v in short_scenes.items() if v},
        "partial_future_clips": int((~clips["test"]["fut_valid"].all(axis=1)).sum()),
        "leak_check": {"passed": True, "scene_level": True, "frame_level": True},
        "eval_agents_rows": len(eval_agents["clip_id"]),
        "vqa_objects_rows": len(vqa_objects["clip_id"]),
        "keyframes": len(kf),
        "navigation": cfg.navigation,
        "navigation_leaks_future": cfg.navigation != "none",
        "timing_s": {
            "index": t_index - t_start,
            "clips": t_clips - t_index,
            "images": t_images - t_clips,
            "annotations": t_ann - t_images,
            "total": elapsed,
        },
        "extract_clips_per_s": total / max(elapsed, 1e-9),
    }
    return ClipsResult(clips=clips, eval_agents=eval_agents, vqa_objects=vqa_objects, stats=stats)


def _keyframe_subsets(kf: Keyframes, subsets: dict[str, list[str]]) -> np.ndarray:
    """``(N,)`` object array: the subset of each keyframe's scene (None when its scene is in no subset).

    Raises:
        SplitLeakError: a scene is in two subsets.
        StageInputError: the split names a scene the tables do not have.
    """
    scene_subset = scene_subsets(subsets)
    known = set(kf.scene_names.values())
    unknown = sorted(set(scene_subset) - known)
    if unknown:
        raise StageInputError(f"split names scenes that the dataroot does not have, e.g. {unknown[:3]}")
    return np.array([scene_subset.get(s) for s in kf.scene_name], dtype=object)


def _short_scenes(kf: Keyframes, subsets: dict[str, list[str]], cfg: ClipsConfig) -> dict[str, list[str]]:
    """Subset -> its scenes too short for a single clip (including scenes with no keyframes at all)."""
    h, f = cfg.history_frames, cfg.future_frames
    scene_len = kf.scene_end - kf.scene_start + 1
    len_by_scene = dict(zip(kf.scene_name, scene_len.tolist()))
    short_scenes: dict[str, list[str]] = {}
    for name in ALL_SUBSETS:
        partial = name == "test" and not cfg.require_full_future
        need = h + 1 if partial else h + f + 1
        short_scenes[name] = sorted(s for s in subsets.get(name, []) if len_by_scene.get(s, 0) < need)
    return short_scenes


def _clip_tables(kf: Keyframes, kin: dict[str, np.ndarray], row_subset: np.ndarray, cfg: ClipsConfig,
                 progress: Callable | None) -> tuple[dict[str, dict[str, np.ndarray]], Windows]:
    """The clip columns and windows of every file of ``CLIP_FILES``, each clip checked for frame leaks.

    A file's t0 keyframes are those of its subset with a full history, every ``stride`` keyframes from the
    first such, and (except for ``test`` under ``require_full_future=False``) a full future.
    """
    h, f = cfg.history_frames, cfg.future_frames
    pos = np.arange(len(kf)) - kf.scene_start
    scene_len = kf.scene_end - kf.scene_start + 1
    clips: dict[str, dict[str, np.ndarray]] = {}
    windows: Windows = {}
    files = list(CLIP_FILES)
    for stem, subset, stride_name in progress(files, desc="clips") if progress else files:
        stride = getattr(cfg, stride_name)
        mask = (row_subset == subset) & (pos >= h) & ((pos - h) % stride == 0)
        if not (subset == "test" and not cfg.require_full_future):
            mask &= pos + f <= scene_len - 1
        g = np.flatnonzero(mask)
        cols, win = clip_columns(kf, kin, g, subset, cfg)
        check_clip_leaks(win, subset, row_subset, kf.scene_name, g)
        clips[stem] = cols
        windows[stem] = (g, win)
    return clips, windows


def _image_paths(cols: dict[str, np.ndarray]) -> np.ndarray:
    """``(M, 7 + 6)`` every image path of each clip: the CAM_FRONT history, then the surround views."""
    return np.concatenate([cols["front_paths"], cols["surround_paths"]], axis=1)


def _drop_clips_with_bad_images(clips: dict[str, dict[str, np.ndarray]], windows: Windows, cfg: ClipsConfig,
                                dataroot: Path | None) -> dict:
    """Apply ``cfg.on_missing_image`` to the clips' images; drops the clips of bad images in place.

    Images: one existence check (and, with verify_images, one cheap validity check) per unique path;
    fail names the path (:func:`kept_lib.clips.image_checks.find_bad_images`), skip drops the clips and
    counts them.

    Returns:
        The image counts of the stats: ``skipped_missing_image`` and ``skipped_corrupt_image`` (clips per
        file stem), ``missing_images`` and ``corrupt_images`` (unique files).
    """
    skipped = {stem: 0 for stem in clips}
    skipped_corrupt = {stem: 0 for stem in clips}
    n_missing = n_corrupt = 0
    if cfg.on_missing_image != "ignore":
        all_paths = np.concatenate([_image_paths(c).reshape(-1) for c in clips.values()])
        missing, corrupt = find_bad_images(dataroot, all_paths, cfg)
        n_missing, n_corrupt = len(missing), len(corrupt)
        if missing or corrupt:
            miss = np.array(sorted(missing), dtype=object)
            bad_files = np.array(sorted(corrupt), dtype=object)
            for stem, c in clips.items():
                paths = _image_paths(c)
                has_missing = np.isin(paths, miss).any(axis=1) if len(miss) else np.zeros(len(paths), bool)
                has_corrupt = np.isin(paths, bad_files).any(axis=1) if len(bad_files) else np.zeros(len(paths), bool)
                bad = has_missing | has_corrupt
                skipped[stem] = int(has_missing.sum())
                skipped_corrupt[stem] = int((has_corrupt & ~has_missing).sum())
                clips[stem] = take_rows(c, ~bad)
                g, win = windows[stem]
                windows[stem] = (g[~bad], win[~bad])
    return {
        "skipped_missing_image": skipped,
        "missing_images": n_missing,
        "skipped_corrupt_image": skipped_corrupt,
        "corrupt_images": n_corrupt,
    }


def _annotated_keyframes(n_keyframes: int, clips: dict[str, dict[str, np.ndarray]], windows: Windows,
                         cfg: ClipsConfig) -> np.ndarray:
    """``(N,)`` bool: the keyframes whose annotations feed eval rows (valid futures) or VQA rows (t0s)."""
    h = cfg.history_frames
    needed = np.zeros(n_keyframes, dtype=bool)
    for stem in cfg.eval_agents_subsets:
        g, win = windows[stem]
        needed[win[:, h + 1:][clips[stem]["fut_valid"]]] = True
    for stem in cfg.vqa_subsets:
        needed[windows[stem][0]] = True
    return needed


def _annotation_rows(kf: Keyframes, ann: Annotations, clips: dict[str, dict[str, np.ndarray]], windows: Windows,
                     cfg: ClipsConfig) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(eval_agents, vqa_objects) columns of the configured subsets, in config order of the subsets."""
    h, f = cfg.history_frames, cfg.future_frames
    agent_parts, vqa_parts = [], []
    for stem in cfg.eval_agents_subsets:  # the stride-1 file of each subset (stem == subset)
        g, win = windows[stem]
        agent_parts.append(eval_agent_columns(kf, ann, clips[stem]["clip_id"], g, win, clips[stem]["fut_valid"], h))
    for stem in cfg.vqa_subsets:
        g, _ = windows[stem]
        vqa_parts.append(vqa_object_columns(kf, ann, clips[stem]["clip_id"], g, cfg))
    eval_agents = _concat(agent_parts, lambda: eval_agent_columns(
        kf, ann, np.zeros(0, object), np.zeros(0, np.int64), np.zeros((0, h + f + 1), np.int64),
        np.zeros((0, f), bool), h))
    vqa_objects = _concat(vqa_parts, lambda: vqa_object_columns(
        kf, ann, np.zeros(0, object), np.zeros(0, np.int64), cfg))
    return eval_agents, vqa_objects


def _concat(parts: list[dict[str, np.ndarray]], empty: Callable[[], dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Column-wise concatenation of ``parts``; ``empty()`` (the zero-row columns) when there are none."""
    if not parts:
        return empty()
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def write_clips(result: ClipsResult, out_dir: Path) -> dict[str, int]:
    """Write every table of ``result`` under ``out_dir``; returns rows per file name."""
    out_dir = Path(out_dir)
    rows = {}
    for stem, cols in result.clips.items():
        rows[f"{stem}.parquet"] = write_table("clips", cols, out_dir / f"{stem}.parquet")
    rows["eval_agents.parquet"] = write_table("eval_agents", result.eval_agents, out_dir / "eval_agents.parquet")
    rows["vqa_objects.parquet"] = write_table("vqa_objects", result.vqa_objects, out_dir / "vqa_objects.parquet")
    return rows
