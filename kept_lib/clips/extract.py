"""The ``clips`` stage: keyframe windows -> one Parquet file per subset, plus eval and VQA rows.

A clip is a keyframe t0 with 6 earlier and 6 later keyframes of the same scene (docs/contracts.md).
Everything is computed with whole-array operations over the keyframe index
(:mod:`kept_lib.clips.tables`): one gather of ``(M, 13)`` window indices per subset, one einsum
into the t0 ego frames, one join of the annotations; there is no Python loop per clip or per pose.

Ego pose: the ``ego_pose`` of each keyframe's ``LIDAR_TOP`` sample_data (``ClipsConfig.pose_channel``),
i.e. the rear-axle ego frame at the LiDAR sweep time. Kinematics come from poses only
(:func:`kept_lib.clips.geometry.ego_kinematics`), so they exist for the synthetic world and for
nuScenes alike, without the CAN bus expansion.
"""

from __future__ import annotations

import gc
import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from kept_lib.clips.config import ALL_SUBSETS, ClipsConfig
from kept_lib.clips.geometry import ego_kinematics, to_frame
from kept_lib.clips.schema import SURROUND_CHANNELS, write_table
from kept_lib.clips.split import SplitLeakError, read_split
from kept_lib.clips.tables import (
    Annotations,
    Keyframes,
    gather_annotations,
    index_annotations,
    index_keyframes,
)
from kept_lib.parallel import map_parallelism, shard_count, shard_slices
from kept_lib.stage_api import StageContext, StageInputError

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
COMMANDS = ("TURN LEFT", "TURN RIGHT", "KEEP FORWARD")

# Box corner template of nuscenes.utils.data_classes.Box.corners, scaled by (l, w, h) / 2.
_CORNERS = 0.5 * np.array(
    [[1, 1, 1, 1, -1, -1, -1, -1], [1, -1, -1, 1, 1, -1, -1, 1], [1, 1, -1, -1, 1, 1, -1, -1]], dtype=np.float64
)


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


def check_clip_leaks(windows: np.ndarray, clip_subset: str, row_subset: np.ndarray, row_scene: np.ndarray,
                     clip_rows: np.ndarray) -> None:
    """Check that every frame of every clip lies in the clip's own scene and subset.

    Args:
        windows: ``(M, T)`` keyframe indices of each clip's frames (history, t0, future).
        clip_subset: the subset the clips are filed under.
        row_subset: ``(N,)`` subset of each keyframe's scene (object; None when in no subset).
        row_scene: ``(N,)`` scene name of each keyframe.
        clip_rows: ``(M,)`` t0 keyframe index of each clip.

    Raises:
        SplitLeakError: naming the clip's scene and the scene/subset of the offending frame.
    """
    if windows.size == 0:
        return
    bad = (row_subset[windows] != clip_subset) | (row_scene[windows] != row_scene[clip_rows][:, None])
    if bad.any():
        m, t = np.argwhere(bad)[0]
        f = windows[m, t]
        raise SplitLeakError(
            f"clip leak: a {clip_subset!r} clip of scene {row_scene[clip_rows[m]]!r} has a frame from scene "
            f"{row_scene[f]!r} (subset {row_subset[f]!r})"
        )


def _clip_columns(kf: Keyframes, kin: dict[str, np.ndarray], g: np.ndarray, subset: str,
                  cfg: ClipsConfig) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Columns of the clips schema for t0 keyframes ``g``; also returns the ``(M, 13)`` windows."""
    h, f = cfg.history_frames, cfg.future_frames
    end = kf.scene_end[g][:, None]
    win = g[:, None] + np.arange(-h, f + 1)[None, :]  # (M, 13), oldest first
    fut_valid = win[:, h + 1:] <= end  # (M, 6)
    win = np.minimum(win, end)  # partial futures repeat the last keyframe; masked below
    local = to_frame(kf.translation[win], kf.translation[g], kf.rotation[g])  # (M, 13, 3) t0 frame
    speed = kin["speed"][win]
    fut_x = np.where(fut_valid, local[:, h + 1:, 0], np.nan)
    fut_y = np.where(fut_valid, local[:, h + 1:, 1], np.nan)
    fut_speed = np.where(fut_valid, speed[:, h + 1:], np.nan)
    m = len(g)

    if cfg.navigation == "none":
        nav_command = np.full(m, None, dtype=object)
    else:
        n_valid = fut_valid.sum(axis=1)
        end_y = local[np.arange(m), h + n_valid, 1]  # last valid future point (t0 itself when none)
        cmd = np.where(end_y >= cfg.command_threshold_m, 0, np.where(end_y <= -cfg.command_threshold_m, 1, 2))
        nav_command = np.array(COMMANDS, dtype=object)[cmd]
    if cfg.navigation == "waypoint":
        nav_idx = np.minimum(g + cfg.waypoint_steps, kf.scene_end[g])
        wp = to_frame(kf.translation[nav_idx][:, None, :], kf.translation[g], kf.rotation[g])[:, 0]
        nav_x, nav_y = wp[:, 0], wp[:, 1]
    else:
        nav_x = nav_y = np.full(m, np.nan)

    scene_name = kf.scene_name[g]
    sample_token = kf.sample_token[g]
    clip_id = (scene_name + "/" + sample_token).astype(object)  # elementwise str + on object arrays
    cols = {
        "clip_id": clip_id,
        "subset": np.full(m, subset, dtype=object),
        "scene_name": scene_name,
        "scene_token": kf.scene_token[g],
        "sample_token": sample_token,
        "t0_timestamp": kf.timestamp[g],
        "front_paths": kf.filename["CAM_FRONT"][win[:, : h + 1]],
        "surround_paths": np.stack([kf.filename[ch][g] for ch in SURROUND_CHANNELS], axis=1)
        if m
        else np.zeros((0, len(SURROUND_CHANNELS)), dtype=object),
        "hist_x": local[:, : h + 1, 0],
        "hist_y": local[:, : h + 1, 1],
        "hist_speed": speed[:, : h + 1],
        "fut_x": fut_x,
        "fut_y": fut_y,
        "fut_speed": fut_speed,
        "fut_valid": fut_valid,
        "speed_mps": kin["speed"][g],
        "speed_kmh": kin["speed"][g] * 3.6,
        "accel_forward": kin["accel_forward"][g],
        "accel_left": kin["accel_left"][g],
        "yaw_rate": kin["yaw_rate"][g],
        "nav_command": nav_command,
        "nav_x": nav_x,
        "nav_y": nav_y,
    }
    return cols, win


def _take(cols: dict[str, np.ndarray], keep: np.ndarray) -> dict[str, np.ndarray]:
    return {k: v[keep] for k, v in cols.items()}


def eval_agent_columns(kf: Keyframes, ann: Annotations, clip_id: np.ndarray, g: np.ndarray, win: np.ndarray,
                       fut_valid: np.ndarray, h: int) -> dict[str, np.ndarray]:
    """Annotated agents at each valid future keyframe of each clip, in the clip's t0 ego frame.

    Args:
        kf, ann: keyframe and annotation indices.
        clip_id: ``(M,)`` clip ids; g: ``(M,)`` t0 keyframes; win: ``(M, 13)`` windows;
        fut_valid: ``(M, 6)``; h: history length (window column of t0).

    Returns:
        Column dict of the eval_agents schema.
    """
    m_idx, step0 = np.nonzero(fut_valid)  # (P,) pairs clip x future step
    q, a = gather_annotations(ann, win[m_idx, h + 1 + step0])
    m = m_idx[q]
    rot0 = kf.rotation[g[m]]
    center = to_frame(ann.translation[a][:, None, :], kf.translation[g[m]], rot0)[:, 0]
    heading = np.einsum("aji,aj->ai", rot0, ann.rotation[a][:, :, 0])  # box x axis in the t0 frame
    return {
        "clip_id": clip_id[m],
        "step": (step0[q] + 1).astype(np.int8),
        "instance_token": ann.instance_token[a],
        "category": ann.category[a],
        "x": center[:, 0],
        "y": center[:, 1],
        "width": ann.size[a, 0],
        "length": ann.size[a, 1],
        "yaw": np.arctan2(heading[:, 1], heading[:, 0]),
    }


def vqa_object_columns(kf: Keyframes, ann: Annotations, clip_id: np.ndarray, g: np.ndarray,
                       cfg: ClipsConfig) -> dict[str, np.ndarray]:
    """Objects visible in CAM_FRONT at each clip's t0, with size, distance and 2D box.

    Visibility follows the devkit's ``box_in_image(..., BoxVisibility.ANY)``: every corner at least
    0.1 m in front of the camera and at least one corner inside the image and more than 1 m deep.
    Corners are projected with ``nuscenes.utils.geometry_utils.view_points`` and the camera
    intrinsic, one call per distinct CAM_FRONT calibration. The 2D box is the corners' bounding box
    clipped to the image. Distance is horizontal, from the ego (at the CAM_FRONT time) to the box centre.

    Returns:
        Column dict of the vqa_objects schema.
    """
    from nuscenes.utils.geometry_utils import view_points

    q, a = gather_annotations(ann, g)
    kfi = g[q]
    cf = kf.cam_front
    center_e = to_frame(ann.translation[a][:, None, :], cf["ego_translation"][kfi], cf["ego_rotation"][kfi])[:, 0]
    distance = np.linalg.norm(center_e[:, :2], axis=1)
    pre = (distance <= cfg.vqa_max_distance_m) & (ann.visibility[a] >= cfg.vqa_min_visibility)
    q, a, kfi, distance = q[pre], a[pre], kfi[pre], distance[pre]
    wlh = ann.size[a]
    local = _CORNERS[None] * wlh[:, [1, 0, 2], None]  # (A, 3, 8): x by length, y by width, z by height
    corners_g = np.einsum("aij,ajk->aki", ann.rotation[a], local) + ann.translation[a][:, None, :]  # (A, 8, 3)
    corners_e = to_frame(corners_g, cf["ego_translation"][kfi], cf["ego_rotation"][kfi])
    corners_s = to_frame(corners_e, cf["sensor_translation"][kfi], cf["sensor_rotation"][kfi])  # (A, 8, 3)
    depth = corners_s[:, :, 2]
    in_front = (depth > 0.1).all(axis=1)
    q, a, kfi, distance, corners_s, depth = (x[in_front] for x in (q, a, kfi, distance, corners_s, depth))
    uv = np.zeros(corners_s.shape[:2] + (2,))
    calib = cf["calib_index"][kfi]
    for c in np.unique(calib):  # one view_points call per camera calibration
        sel = calib == c
        pts = corners_s[sel].reshape(-1, 3).T  # (3, n*8)
        proj = view_points(pts, cf["intrinsic"][kfi[sel][0]], normalize=True)[:2]
        uv[sel] = proj.T.reshape(-1, 8, 2)
    width, height = cf["width"][kfi][:, None], cf["height"][kfi][:, None]
    vis = (uv[..., 0] > 0) & (uv[..., 0] < width) & (uv[..., 1] > 0) & (uv[..., 1] < height) & (depth > 1)
    x0 = np.clip(uv[..., 0].min(axis=1), 0, width[:, 0])
    x1 = np.clip(uv[..., 0].max(axis=1), 0, width[:, 0])
    y0 = np.clip(uv[..., 1].min(axis=1), 0, height[:, 0])
    y1 = np.clip(uv[..., 1].max(axis=1), 0, height[:, 0])
    keep = vis.any(axis=1) & (np.minimum(x1 - x0, y1 - y0) >= cfg.vqa_min_box_px)
    q, a, kfi = q[keep], a[keep], kfi[keep]
    return {
        "clip_id": clip_id[q],
        "sample_token": kf.sample_token[kfi],
        "instance_token": ann.instance_token[a],
        "category": ann.category[a],
        "width": ann.size[a, 0],
        "length": ann.size[a, 1],
        "height": ann.size[a, 2],
        "distance": distance[keep],
        "box2d_x0": x0[keep],
        "box2d_y0": y0[keep],
        "box2d_x1": x1[keep],
        "box2d_y1": y1[keep],
        "visibility": ann.visibility[a].astype(np.int8),
    }


@contextmanager
def _gc_paused() -> Iterator[None]:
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


def _missing_paths(dataroot: Path, paths: np.ndarray) -> set[str]:
    """The relative paths among ``paths`` with no file under ``dataroot`` (one stat per unique path)."""
    unique = pd.unique(paths.reshape(-1))
    root = os.fspath(dataroot)
    exists = np.fromiter((os.path.exists(os.path.join(root, p)) for p in unique), dtype=bool, count=len(unique))
    return set(unique[~exists].tolist())


_JPEG_SOI, _JPEG_EOI = b"\xff\xd8\xff", b"\xff\xd9"
_PNG_SIG, _PNG_IEND = b"\x89PNG\r\n\x1a\n", b"IEND"


def image_problem(path: str, mode: str) -> str | None:
    """Why the image file at ``path`` is unusable, or None if it passes the check.

    Args:
        path: an existing file.
        mode: ``"header"``: the JPEG start (SOI) and end (EOI) markers, or the PNG signature and IEND
            chunk; two small reads per file, so a truncated or random-bytes file is caught at nuScenes
            trainval scale. Other formats get PIL's header parse. ``"decode"``: a full PIL decode.
    """
    if mode == "decode":
        from PIL import Image

        try:
            with Image.open(path) as im:
                im.load()
        except Exception as e:  # PIL raises OSError, SyntaxError, ValueError, DecompressionBombError ...
            return f"does not decode ({type(e).__name__}: {e})"
        return None
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            size = f.seek(0, os.SEEK_END)
            f.seek(max(0, size - 32))
            tail = f.read(32)
    except OSError as e:
        return f"cannot be read ({e.strerror})"
    if not head:
        return "is empty (0 bytes)"
    if head.startswith(_JPEG_SOI[:2]):
        if not head.startswith(_JPEG_SOI):
            return "has a damaged JPEG header"
        if _JPEG_EOI not in tail:
            return "is a truncated JPEG (no end-of-image marker)"
        return None
    if head.startswith(_PNG_SIG):
        return None if _PNG_IEND in tail else "is a truncated PNG (no IEND chunk)"
    from PIL import Image

    try:
        with Image.open(path):  # header only
            return None
    except Exception as e:
        return f"is not an image PIL can read ({type(e).__name__})"


def _bad_images(dataroot: Path, paths: np.ndarray, missing: set[str], mode: str) -> dict[str, str]:
    """Relative path -> problem, for the existing images among ``paths`` that fail ``image_problem``."""
    root = os.fspath(dataroot)
    out = {}
    for p in pd.unique(paths.reshape(-1)):
        if p in missing:
            continue
        problem = image_problem(os.path.join(root, p), mode)
        if problem:
            out[p] = problem
    return out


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
    with _gc_paused():
        return _extract_clips(source, subsets, cfg, dataroot, progress)


def _extract_clips(source, subsets, cfg: ClipsConfig, dataroot, progress) -> ClipsResult:
    t_start = time.perf_counter()
    kf = index_keyframes(source, cfg.pose_channel)
    try:
        kin = ego_kinematics(kf.translation[:, :2], kf.yaw, kf.pose_timestamp, kf.scene_start, kf.scene_end)
    except ValueError as e:
        raise StageInputError(f"ego poses: {e}") from None
    t_index = time.perf_counter()

    scene_subset = scene_subsets(subsets)
    known = set(kf.scene_names.values())
    unknown = sorted(set(scene_subset) - known)
    if unknown:
        raise StageInputError(f"split names scenes that the dataroot does not have, e.g. {unknown[:3]}")
    row_subset = np.array([scene_subset.get(s) for s in kf.scene_name], dtype=object)  # None: in no subset
    pos = np.arange(len(kf)) - kf.scene_start
    scene_len = kf.scene_end - kf.scene_start + 1
    h, f = cfg.history_frames, cfg.future_frames

    # Scenes too short for a single clip (including scenes with no keyframes at all).
    len_by_scene = dict(zip(kf.scene_name, scene_len.tolist()))
    short_scenes: dict[str, list[str]] = {}
    for name in ALL_SUBSETS:
        partial = name == "test" and not cfg.require_full_future
        need = h + 1 if partial else h + f + 1
        short_scenes[name] = sorted(s for s in subsets.get(name, []) if len_by_scene.get(s, 0) < need)

    clips: dict[str, dict[str, np.ndarray]] = {}
    windows: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    files = list(CLIP_FILES)
    for stem, subset, stride_name in progress(files, desc="clips") if progress else files:
        stride = getattr(cfg, stride_name)
        mask = (row_subset == subset) & (pos >= h) & ((pos - h) % stride == 0)
        if not (subset == "test" and not cfg.require_full_future):
            mask &= pos + f <= scene_len - 1
        g = np.flatnonzero(mask)
        cols, win = _clip_columns(kf, kin, g, subset, cfg)
        check_clip_leaks(win, subset, row_subset, kf.scene_name, g)
        clips[stem] = cols
        windows[stem] = (g, win)
    t_clips = time.perf_counter()

    # Images: one existence check (and, with verify_images, one cheap validity check) per unique path;
    # fail names the path, skip drops the clips and counts them.
    skipped = {stem: 0 for stem in clips}
    skipped_corrupt = {stem: 0 for stem in clips}
    n_missing = n_corrupt = 0
    if cfg.on_missing_image != "ignore":
        if dataroot is None:
            raise StageInputError("extract_clips needs the dataroot to check images (or on_missing_image='ignore')")
        all_paths = np.concatenate(
            [np.concatenate([c["front_paths"], c["surround_paths"]], axis=1).reshape(-1) for c in clips.values()]
        )
        missing = _missing_paths(Path(dataroot), all_paths)
        n_missing = len(missing)
        if missing and cfg.on_missing_image == "fail":
            first = sorted(missing)[0]
            raise StageInputError(
                f"image {os.path.join(os.fspath(dataroot), first)} is missing ({n_missing} of {len(set(all_paths))} "
                "clip images missing); set clips.on_missing_image='skip' to drop those clips"
            )
        corrupt = {} if cfg.verify_images == "none" else _bad_images(Path(dataroot), all_paths, missing,
                                                                      cfg.verify_images)
        n_corrupt = len(corrupt)
        if corrupt and cfg.on_missing_image == "fail":
            first = sorted(corrupt)[0]
            raise StageInputError(
                f"image {os.path.join(os.fspath(dataroot), first)} {corrupt[first]} ({n_corrupt} corrupt clip images, "
                f"clips.verify_images={cfg.verify_images!r}); set clips.on_missing_image='skip' to drop those clips"
            )
        if missing or corrupt:
            miss = np.array(sorted(missing), dtype=object)
            bad_files = np.array(sorted(corrupt), dtype=object)
            for stem, c in clips.items():
                paths = np.concatenate([c["front_paths"], c["surround_paths"]], axis=1)
                has_missing = np.isin(paths, miss).any(axis=1) if len(miss) else np.zeros(len(paths), bool)
                has_corrupt = np.isin(paths, bad_files).any(axis=1) if len(bad_files) else np.zeros(len(paths), bool)
                bad = has_missing | has_corrupt
                skipped[stem] = int(has_missing.sum())
                skipped_corrupt[stem] = int((has_corrupt & ~has_missing).sum())
                clips[stem] = _take(c, ~bad)
                g, win = windows[stem]
                windows[stem] = (g[~bad], win[~bad])
    t_images = time.perf_counter()

    needed = np.zeros(len(kf), dtype=bool)  # keyframes whose annotations feed eval or VQA rows
    for stem in cfg.eval_agents_subsets:
        g, win = windows[stem]
        needed[win[:, h + 1:][clips[stem]["fut_valid"]]] = True
    for stem in cfg.vqa_subsets:
        needed[windows[stem][0]] = True
    ann = index_annotations(source, kf, needed, cfg.on_unknown_category)
    agent_parts, vqa_parts = [], []
    for stem in cfg.eval_agents_subsets:  # the stride-1 file of each subset (stem == subset)
        g, win = windows[stem]
        agent_parts.append(eval_agent_columns(kf, ann, clips[stem]["clip_id"], g, win, clips[stem]["fut_valid"], h))
    for stem in cfg.vqa_subsets:
        g, _ = windows[stem]
        vqa_parts.append(vqa_object_columns(kf, ann, clips[stem]["clip_id"], g, cfg))
    t_ann = time.perf_counter()

    def _concat(parts: list[dict[str, np.ndarray]], empty: Callable[[], dict[str, np.ndarray]]):
        if not parts:
            return empty()
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}

    eval_agents = _concat(agent_parts, lambda: eval_agent_columns(
        kf, ann, np.zeros(0, object), np.zeros(0, np.int64), np.zeros((0, h + f + 1), np.int64),
        np.zeros((0, f), bool), h))
    vqa_objects = _concat(vqa_parts, lambda: vqa_object_columns(
        kf, ann, np.zeros(0, object), np.zeros(0, np.int64), cfg))

    n_clips = {stem: len(c["clip_id"]) for stem, c in clips.items()}
    total = sum(n_clips.values())
    elapsed = time.perf_counter() - t_start
    stats = {
        "clips": n_clips,
        "clips_total": total,
        "skipped_missing_image": skipped,
        "missing_images": n_missing,
        "skipped_corrupt_image": skipped_corrupt,
        "corrupt_images": n_corrupt,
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


def write_clips(result: ClipsResult, out_dir: Path) -> dict[str, int]:
    """Write every table of ``result`` under ``out_dir``; returns rows per file name."""
    out_dir = Path(out_dir)
    rows = {}
    for stem, cols in result.clips.items():
        rows[f"{stem}.parquet"] = write_table("clips", cols, out_dir / f"{stem}.parquet")
    rows["eval_agents.parquet"] = write_table("eval_agents", result.eval_agents, out_dir / "eval_agents.parquet")
    rows["vqa_objects.parquet"] = write_table("vqa_objects", result.vqa_objects, out_dir / "vqa_objects.parquet")
    return rows


# ------------------------------------------------------------------------------------------------ sharding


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
    from kept_lib.clips.tables import get_table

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
    with _gc_paused():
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


def run_clips_stage(ctx: StageContext) -> dict:
    """Stage ``clips``: parents ``dataset`` and ``split``; writes the clip, eval and VQA Parquet files.

    Returns:
        Summary: clips per file, skipped and short-scene counts, leak check, timings, clips/s, shards (the
        scene groups extracted through ``ctx.map``; 1 on the sequential map).
    """
    from kept_lib.dataset import get_dataroot, load_nuscenes

    cfg = ctx.config
    if not isinstance(cfg, ClipsConfig):
        raise StageInputError(f"clips stage needs a ClipsConfig, got {type(cfg).__name__}")
    subsets = read_split(ctx.parent("split").file("split.json"))
    dataset = ctx.parent("dataset")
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
