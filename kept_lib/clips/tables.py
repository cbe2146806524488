"""Column views of the nuScenes tables that clip extraction needs, built once with array joins.

The source is either a loaded ``nuscenes.nuscenes.NuScenes`` (its table attributes) or a plain
mapping ``{table_name: [records]}`` (the JSON files as loaded), so the code runs the same on the
synthetic world, v1.0-mini and v1.0-trainval. Token lookups are ``pandas.Index.get_indexer`` calls
over whole columns, never a Python loop per record.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from itertools import chain
from typing import Any

import numpy as np
import pandas as pd

from kept_lib.clips.geometry import quaternion_to_matrix, yaw_of
from kept_lib.dataset.constants import LIDAR_CHANNEL, NUSCENES_CATEGORIES, SURROUND_CAMERAS
from kept_lib.engine.context import StageInputError

UNKNOWN_CATEGORY = "unknown"


def get_table(source: Any, name: str) -> list[dict]:
    """The records of table ``name`` from a NuScenes object or a ``{name: records}`` mapping."""
    if isinstance(source, Mapping):
        if name not in source:
            raise StageInputError(f"nuScenes table {name!r} is missing (have {sorted(source)})")
        return source[name]
    try:
        return getattr(source, name)
    except AttributeError:
        raise StageInputError(f"nuScenes table {name!r} is missing from {type(source).__name__}") from None


def _col(records: list[dict], field: str, table: str) -> list:
    try:
        return [r[field] for r in records]
    except KeyError:
        raise StageInputError(f"nuScenes table {table!r}: a record has no field {field!r}") from None


def _obj(values) -> np.ndarray:
    """An object array of Python strings (pandas 3 would otherwise infer slower Arrow-backed strings)."""
    return np.array(values, dtype=object)


def _floats(records: list[dict], rows: np.ndarray, field: str, width: int, table: str) -> np.ndarray:
    """``(len(rows), width)`` float64 array of a list field, converting only the rows needed."""
    try:
        # fromiter over the flattened lists: ~2x faster than np.array on a list of lists
        flat = np.fromiter(chain.from_iterable([records[i][field] for i in rows]), dtype=np.float64,
                           count=len(rows) * width)
    except (KeyError, ValueError, TypeError):
        raise StageInputError(f"nuScenes table {table!r}: field {field!r} missing or not {width} numbers") from None
    return flat.reshape(len(rows), width)


def _check_finite(values: np.ndarray, tokens: np.ndarray, table: str, where: Callable[[int], str] | None = None,
                  fields: str = "translation/rotation") -> None:
    """Raise naming the first record whose values are NaN or infinite (or whose quaternion has norm 0).

    Args:
        values: ``(M, W)`` converted values of the records ``tokens``.
        tokens: ``(M,)`` their tokens.
        table: the table name.
        where: row -> extra context for the message (e.g. the scene).
        fields: the field names in the message.
    """
    bad = ~np.isfinite(values).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        extra = f" ({where(i)})" if where else ""
        raise StageInputError(
            f"{table} {tokens[i]!r}{extra}: {fields} has a non-finite value {values[i].tolist()} "
            f"({int(bad.sum())} such {table} record(s))"
        )


def _index(values) -> pd.Index:
    return pd.Index(_obj(values), dtype=object)


def _lookup(index: pd.Index, tokens: np.ndarray, what: str, table: str) -> np.ndarray:
    """Positions of ``tokens`` in ``index``; a dangling token raises naming it and the table."""
    pos = _positions(index, tokens)
    if (pos < 0).any():
        bad = tokens[np.flatnonzero(pos < 0)[0]]
        raise StageInputError(f"{what} {bad!r} not found in table {table!r}")
    return pos


def _nonzero_norm(q: np.ndarray) -> np.ndarray:
    """Quaternions with a zero norm (no rotation can be derived) replaced by NaN, for :func:`_check_finite`."""
    return np.where(np.linalg.norm(q, axis=1, keepdims=True) > 0, q, np.nan)


def _positions(index: pd.Index, tokens: np.ndarray) -> np.ndarray:
    # The target must be an object Index too: given a bare object array, pandas 3 first infers and
    # converts it to Arrow strings, which costs 5x the lookup itself on trainval-sized tables.
    return index.get_indexer(pd.Index(tokens, dtype=object))


@dataclass
class Keyframes:
    """Every keyframe (sample) sorted by scene then time, with its pose and per-channel sample_data.

    Attributes:
        sample_token, scene_token, scene_name: ``(N,)`` object arrays.
        timestamp: ``(N,)`` int64 µs, the sample's timestamp.
        pose_timestamp: ``(N,)`` int64 µs of the pose below (differs from ``timestamp`` by the sensor's
            offset when ``pose_channel`` is not the one that defines the sample time, e.g. CAM_FRONT).
        scene_start, scene_end: ``(N,)`` index of the first / last keyframe of the row's scene.
        translation: ``(N, 3)`` global ego position of the pose channel's keyframe ego_pose.
        rotation: ``(N, 3, 3)`` ego orientation (body to global) of that pose.
        yaw: ``(N,)`` ego heading.
        filename: channel -> ``(N,)`` object array of paths relative to the dataroot.
        cam_front: CAM_FRONT calibration and ego pose per keyframe (``ego_translation (N,3)``,
            ``ego_rotation (N,3,3)``, ``sensor_translation``, ``sensor_rotation``, ``intrinsic (N,3,3)``,
            ``calib_index (N,)`` into the calibrated_sensor table, ``width``, ``height``).
        lidar: LIDAR_TOP ego pose and calibration per keyframe, whatever ``pose_channel`` is (the frames the
            nuScenes planning protocols score in): ``ego_translation (N,3)``, ``ego_rotation (N,3,3)``,
            ``sensor_translation (N,3)``, ``sensor_rotation (N,3,3)``, ``sensor_quaternion (N,4)`` (w, x, y, z;
            sensor → ego, the sample's own ``calibrated_sensor``).
        scene_names: every scene name in the table (for "scene not found" checks), by token.
    """

    sample_token: np.ndarray
    scene_token: np.ndarray
    scene_name: np.ndarray
    timestamp: np.ndarray
    pose_timestamp: np.ndarray
    scene_start: np.ndarray
    scene_end: np.ndarray
    translation: np.ndarray
    rotation: np.ndarray
    yaw: np.ndarray
    filename: dict[str, np.ndarray]
    cam_front: dict[str, np.ndarray]
    scene_names: dict[str, str]
    lidar: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.sample_token)


def _sample_data_keyframes(source: Any, channels: set[str]) -> dict[str, np.ndarray]:
    """Keyframe sample_data of the given channels (channel joined through calibrated_sensor -> sensor)."""
    sd = get_table(source, "sample_data")
    recs = [r for r in sd if r["is_key_frame"]]
    if recs and "channel" in recs[0]:
        # A loaded NuScenes object has already decorated every sample_data with its channel.
        channel = _obj([r["channel"] for r in recs])
    else:
        cs = get_table(source, "calibrated_sensor")
        sensor = get_table(source, "sensor")
        sensor_channel = dict(zip(_col(sensor, "token", "sensor"), _col(sensor, "channel", "sensor")))
        cs_channel = {r["token"]: sensor_channel.get(r["sensor_token"]) for r in cs}
        channel = _obj([cs_channel.get(r["calibrated_sensor_token"]) for r in recs])
        if (channel == None).any():  # noqa: E711 (elementwise on an object array)
            bad = recs[int(np.flatnonzero(channel == None)[0])]["token"]  # noqa: E711
            raise StageInputError(f"sample_data {bad!r}: its calibrated_sensor/sensor is not in the tables")
    keep = np.isin(channel, list(channels))
    recs = [r for r, k in zip(recs, keep) if k]
    return {
        "token": _obj(_col(recs, "token", "sample_data")),
        "sample_token": _obj(_col(recs, "sample_token", "sample_data")),
        "ego_pose_token": _obj(_col(recs, "ego_pose_token", "sample_data")),
        "calibrated_sensor_token": _obj(_col(recs, "calibrated_sensor_token", "sample_data")),
        "filename": _obj(_col(recs, "filename", "sample_data")),
        "width": np.array([r.get("width", 0) or 0 for r in recs], dtype=np.float64),
        "height": np.array([r.get("height", 0) or 0 for r in recs], dtype=np.float64),
        "channel": channel[keep],
    }


def index_keyframes(source: Any, pose_channel: str = "LIDAR_TOP") -> Keyframes:
    """Sort the keyframes by scene and time and attach poses and image paths.

    Args:
        source: a ``NuScenes`` object or ``{table_name: records}``.
        pose_channel: whose keyframe ``ego_pose`` is the ego pose of a sample (``LIDAR_TOP``: the
            pose the nuScenes planning benchmarks use; ``CAM_FRONT``: the pose at the front image).

    Returns:
        The keyframe index.

    Raises:
        StageInputError: a dangling token, a scene whose prev/next chain disagrees with the time
            order, a keyframe without a sample_data for a required channel, or an ego pose with a NaN /
            infinite value or a zero quaternion (the message names the ego_pose token, sample and scene).
    """
    scenes = get_table(source, "scene")
    scene_tok = _obj(_col(scenes, "token", "scene"))
    scene_names = dict(zip(scene_tok, _col(scenes, "name", "scene")))
    samples = get_table(source, "sample")
    tokens = _obj(_col(samples, "token", "sample"))
    timestamp = np.asarray(_col(samples, "timestamp", "sample"), dtype=np.int64)
    scene_order = _lookup(_index(scene_tok), _obj(_col(samples, "scene_token", "sample")), "scene_token", "scene")
    srt = np.lexsort((timestamp, scene_order))  # by scene (table order), then time
    tokens, timestamp, order = tokens[srt], timestamp[srt], scene_order[srt]
    prev = _obj(_col(samples, "prev", "sample"))[srt]
    n = len(tokens)
    first = np.ones(n, dtype=bool)
    first[1:] = order[1:] != order[:-1]
    scene_start = np.maximum.accumulate(np.where(first, np.arange(n), 0))
    last = np.ones(n, dtype=bool)
    last[:-1] = first[1:]
    scene_end = np.minimum.accumulate(np.where(last, np.arange(n), n)[::-1])[::-1]

    # The time order must agree with the devkit's prev/next chain, else "6 earlier keyframes" is ambiguous.
    expected_prev = np.empty(n, dtype=object)
    expected_prev[1:] = tokens[:-1]
    expected_prev[first] = ""
    broken = np.flatnonzero(prev != expected_prev)
    if len(broken):
        i = broken[0]
        raise StageInputError(
            f"scene {scene_names[scene_tok[order[i]]]!r}: sample {tokens[i]!r} has prev {prev[i]!r} but the "
            f"time order puts {expected_prev[i]!r} before it (sample.prev chain and timestamps disagree)"
        )

    channels = set(SURROUND_CAMERAS) | {pose_channel, LIDAR_CHANNEL}
    sd = _sample_data_keyframes(source, channels)
    filename: dict[str, np.ndarray] = {}
    rows: dict[str, np.ndarray] = {}
    for ch in sorted(channels):  # a handful of channels, not a loop over records
        sel = np.flatnonzero(sd["channel"] == ch)
        index = pd.Index(sd["sample_token"][sel], dtype=object)
        if not index.is_unique:
            dup = index[index.duplicated()][0]
            raise StageInputError(f"sample {dup!r} has two keyframe sample_data for {ch}")
        pos = _positions(index, tokens)
        if (pos < 0).any():
            bad = tokens[np.flatnonzero(pos < 0)[0]]
            raise StageInputError(f"sample {bad!r} has no keyframe sample_data for channel {ch}")
        rows[ch] = sel[pos]
        filename[ch] = sd["filename"][rows[ch]]
    pose_rows, cam_rows = rows[pose_channel], rows["CAM_FRONT"]

    ego = get_table(source, "ego_pose")
    ego_index = _index(_col(ego, "token", "ego_pose"))
    # Only the poses of the keyframes' pose channel and CAM_FRONT are converted (2 of ~7 per sample).
    pp = _lookup(ego_index, sd["ego_pose_token"][pose_rows], "ego_pose_token", "ego_pose")
    translation = _floats(ego, pp, "translation", 3, "ego_pose")
    pose_timestamp = np.array([ego[i]["timestamp"] for i in pp], dtype=np.int64)
    quat = _floats(ego, pp, "rotation", 4, "ego_pose")
    sample_scene = _obj([scene_names[t] for t in scene_tok])[order]

    def _pose_where(rows: np.ndarray, channel: str) -> Callable[[int], str]:
        return lambda i: f"{channel} keyframe of sample {tokens[rows[i]]!r}, scene {sample_scene[rows[i]]!r}"

    keyframe_rows = np.arange(n)
    _check_finite(np.concatenate([translation, _nonzero_norm(quat)], axis=1), sd["ego_pose_token"][pose_rows],
                  "ego_pose", _pose_where(keyframe_rows, pose_channel))
    rotation = quaternion_to_matrix(quat)

    cs = get_table(source, "calibrated_sensor")
    cs_index = _index(_col(cs, "token", "calibrated_sensor"))
    cs_t = np.asarray(_col(cs, "translation", "calibrated_sensor"), dtype=np.float64).reshape(-1, 3)
    cs_q = np.asarray(_col(cs, "rotation", "calibrated_sensor"), dtype=np.float64).reshape(-1, 4)
    cp = _lookup(cs_index, sd["calibrated_sensor_token"][cam_rows], "calibrated_sensor_token", "calibrated_sensor")
    intr_rows = []
    for i in np.unique(cp):  # one per distinct CAM_FRONT calibration (one per log), not per keyframe
        k = cs[i].get("camera_intrinsic") or []
        if np.asarray(k).shape != (3, 3):
            raise StageInputError(f"calibrated_sensor {cs[i]['token']!r} (CAM_FRONT) has no 3x3 camera_intrinsic")
        intr_rows.append((i, np.asarray(k, dtype=np.float64)))
    intr_table = np.zeros((len(cs), 3, 3))
    for i, k in intr_rows:
        intr_table[i] = k
    ep = _lookup(ego_index, sd["ego_pose_token"][cam_rows], "ego_pose_token", "ego_pose")
    cam_t, cam_q = _floats(ego, ep, "translation", 3, "ego_pose"), _floats(ego, ep, "rotation", 4, "ego_pose")
    _check_finite(np.concatenate([cam_t, _nonzero_norm(cam_q)], axis=1), sd["ego_pose_token"][cam_rows],
                  "ego_pose", _pose_where(keyframe_rows, "CAM_FRONT"))
    cam_front = {
        "ego_translation": cam_t,
        "ego_rotation": quaternion_to_matrix(cam_q),
        "sensor_translation": cs_t[cp],
        "sensor_rotation": quaternion_to_matrix(cs_q[cp]),
        "intrinsic": intr_table[cp],
        "calib_index": cp,
        "width": sd["width"][cam_rows],
        "height": sd["height"][cam_rows],
    }
    lidar_rows = rows[LIDAR_CHANNEL]
    lp = _lookup(ego_index, sd["ego_pose_token"][lidar_rows], "ego_pose_token", "ego_pose")
    lidar_t, lidar_q = _floats(ego, lp, "translation", 3, "ego_pose"), _floats(ego, lp, "rotation", 4, "ego_pose")
    _check_finite(np.concatenate([lidar_t, _nonzero_norm(lidar_q)], axis=1), sd["ego_pose_token"][lidar_rows],
                  "ego_pose", _pose_where(keyframe_rows, LIDAR_CHANNEL))
    lc = _lookup(cs_index, sd["calibrated_sensor_token"][lidar_rows], "calibrated_sensor_token", "calibrated_sensor")
    _check_finite(np.concatenate([cs_t[lc], _nonzero_norm(cs_q[lc])], axis=1), sd["calibrated_sensor_token"][lidar_rows],
                  "calibrated_sensor", _pose_where(keyframe_rows, LIDAR_CHANNEL))
    lidar = {
        "ego_translation": lidar_t,
        "ego_rotation": quaternion_to_matrix(lidar_q),
        "sensor_translation": cs_t[lc],
        "sensor_rotation": quaternion_to_matrix(cs_q[lc]),
        "sensor_quaternion": cs_q[lc] / np.linalg.norm(cs_q[lc], axis=1, keepdims=True),
    }
    return Keyframes(
        lidar=lidar,
        sample_token=tokens,
        scene_token=scene_tok[order],
        scene_name=sample_scene,
        timestamp=timestamp,
        pose_timestamp=pose_timestamp,
        scene_start=scene_start,
        scene_end=scene_end,
        translation=translation,
        rotation=rotation,
        yaw=yaw_of(rotation),
        filename=filename,
        cam_front=cam_front,
        scene_names=scene_names,
    )


@dataclass
class Annotations:
    """sample_annotation rows sorted by keyframe index, for range lookups per keyframe.

    Attributes:
        keyframe: ``(A,)`` index into :class:`Keyframes` of each annotation's sample, ascending.
        first: ``(N + 1,)`` ``first[k]:first[k+1]`` are the annotations of keyframe k.
        instance_token, category: ``(A,)`` object arrays.
        translation: ``(A, 3)``; size: ``(A, 3)`` (width, length, height); rotation: ``(A, 3, 3)``.
        visibility: ``(A,)`` int8 nuScenes visibility level (0 when unknown).
        unknown_category: annotations whose category was mapped to ``"unknown"`` (policy ``"unknown"``).
    """

    keyframe: np.ndarray
    first: np.ndarray
    instance_token: np.ndarray
    category: np.ndarray
    translation: np.ndarray
    size: np.ndarray
    rotation: np.ndarray
    visibility: np.ndarray
    unknown_category: int = 0


def index_annotations(source: Any, keyframes: Keyframes, needed: np.ndarray | None = None,
                      on_unknown_category: str = "fail") -> Annotations:
    """Join sample_annotation with instance/category and sort it by keyframe.

    Args:
        source: a ``NuScenes`` object or ``{table_name: records}``.
        keyframes: the keyframe index.
        needed: optional ``(N,)`` bool mask of the keyframes whose annotations are wanted; the
            others are dropped before any conversion (eval/VQA rows cover a few subsets only).
        on_unknown_category: ``"fail"`` or ``"unknown"`` (see :func:`_check_categories`).

    Raises:
        StageInputError: an annotation points to an unknown sample, instance or category token, has a
            category name outside the nuScenes taxonomy (policy "fail"), or a non-finite box.
    """
    anns = get_table(source, "sample_annotation")
    n_kf = len(keyframes)
    kf = _lookup(pd.Index(keyframes.sample_token, dtype=object),
                 _obj(_col(anns, "sample_token", "sample_annotation")), "sample_token", "sample")
    rows = np.flatnonzero(needed[kf]) if needed is not None else np.arange(len(anns))
    rows = rows[np.argsort(kf[rows], kind="stable")]  # sorted by keyframe for range lookups
    kf_sorted = kf[rows]
    sel = [anns[i] for i in rows]
    inst_tok = _obj(_col(sel, "instance_token", "sample_annotation"))
    if sel and "category_name" in sel[0]:
        category = _obj([r["category_name"] for r in sel])  # devkit decoration
    else:
        inst = get_table(source, "instance")
        cat = get_table(source, "category")
        cat_name = _obj(_col(cat, "name", "category"))
        inst_cat = _lookup(_index(_col(cat, "token", "category")), _obj(_col(inst, "category_token", "instance")),
                           "category_token", "category")
        ip = _lookup(_index(_col(inst, "token", "instance")), inst_tok, "instance_token", "instance")
        category = cat_name[inst_cat[ip]] if len(ip) else _obj([])
    category, n_unknown = _check_categories(category, inst_tok, on_unknown_category)
    # Visibility tokens are "1".."4" in nuScenes; anything else (empty, unknown) counts as level 0.
    vis_level = {"1": 1, "2": 2, "3": 3, "4": 4}
    visibility = np.fromiter((vis_level.get(r["visibility_token"], 0) for r in sel), dtype=np.int8, count=len(sel))
    all_rows = np.arange(len(sel))
    translation = _floats(sel, all_rows, "translation", 3, "sample_annotation")
    size = _floats(sel, all_rows, "size", 3, "sample_annotation")
    quat = _floats(sel, all_rows, "rotation", 4, "sample_annotation")
    ann_tok = _obj([r["token"] for r in sel]) if sel else _obj([])
    _check_finite(np.concatenate([translation, size, _nonzero_norm(quat)], axis=1), ann_tok, "sample_annotation",
                  lambda i: f"sample {sel[i]['sample_token']!r}", fields="translation/size/rotation")
    return Annotations(
        keyframe=kf_sorted,
        first=np.searchsorted(kf_sorted, np.arange(n_kf + 1), side="left"),
        instance_token=inst_tok,
        category=category,
        translation=translation,
        size=size,
        rotation=quaternion_to_matrix(quat),
        visibility=visibility,
        unknown_category=n_unknown,
    )


def _check_categories(category: np.ndarray, inst_tok: np.ndarray, policy: str) -> tuple[np.ndarray, int]:
    """Apply the unknown-category policy (``ClipsConfig.on_unknown_category``).

    A name outside :data:`kept_lib.dataset.constants.NUSCENES_CATEGORIES` would otherwise drop silently out of the collision
    grid (selected by the ``vehicle`` / ``human`` prefixes) and become a made-up Stage A label.

    Returns:
        (categories, how many annotations were mapped to ``"unknown"``).

    Raises:
        StageInputError: ``policy == "fail"`` and a name is unknown (the message names it and an instance).
    """
    if not len(category):
        return category, 0
    names = pd.unique(category)
    unknown = sorted(str(c) for c in names if c not in NUSCENES_CATEGORIES)
    if not unknown:
        return category, 0
    bad = np.isin(category, np.array(unknown, dtype=object))
    if policy == "fail":
        i = int(np.flatnonzero(bad)[0])
        raise StageInputError(
            f"unknown category {category[i]!r} (instance {inst_tok[i]!r}; {int(bad.sum())} annotations, categories "
            f"{unknown[:5]}) is not in the nuScenes taxonomy; set clips.on_unknown_category='unknown' to map such "
            "annotations to 'unknown' (counted, left out of the collision grid)"
        )
    out = category.copy()
    out[bad] = UNKNOWN_CATEGORY
    return out, int(bad.sum())


def gather_annotations(ann: Annotations, keyframe_idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All annotations of the given keyframes, as (which query, which annotation) index pairs.

    Args:
        ann: the annotation index.
        keyframe_idx: ``(Q,)`` keyframe indices (may repeat).

    Returns:
        ``(query, ann_row)`` int arrays of equal length: annotation ``ann_row[i]`` belongs to keyframe
        ``keyframe_idx[query[i]]``.
    """
    start = ann.first[keyframe_idx]
    count = ann.first[keyframe_idx + 1] - start
    query = np.repeat(np.arange(len(keyframe_idx)), count)
    # position within each query's run: global position minus the run's start offset
    offsets = np.cumsum(count) - count
    within = np.arange(count.sum()) - np.repeat(offsets, count)
    return query, np.repeat(start, count) + within
