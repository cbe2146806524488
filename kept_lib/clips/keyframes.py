"""The keyframe index of the nuScenes tables: every sample sorted by scene then time, with its ego pose,
the CAM_FRONT and LIDAR_TOP calibrations and poses, and each channel's image path, built once with array
joins (``kept_lib.clips.tables``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from kept_lib.clips.geometry import quaternion_to_matrix, yaw_of
from kept_lib.clips.tables import (check_finite, column, float_rows, get_table, lookup_tokens, nonzero_norm,
                                   object_array, token_index, token_positions)
from kept_lib.dataset.constants import FRONT_CAMERA, LIDAR_CHANNEL, SURROUND_CAMERAS
from kept_lib.engine.stage_api import StageInputError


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
        channel = object_array([r["channel"] for r in recs])
    else:
        cs = get_table(source, "calibrated_sensor")
        sensor = get_table(source, "sensor")
        sensor_channel = dict(zip(column(sensor, "token", "sensor"), column(sensor, "channel", "sensor")))
        cs_channel = {r["token"]: sensor_channel.get(r["sensor_token"]) for r in cs}
        channel = object_array([cs_channel.get(r["calibrated_sensor_token"]) for r in recs])
        if (channel == None).any():  # noqa: E711 (elementwise on an object array)
            bad = recs[int(np.flatnonzero(channel == None)[0])]["token"]  # noqa: E711
            raise StageInputError(f"sample_data {bad!r}: its calibrated_sensor/sensor is not in the tables")
    keep = np.isin(channel, list(channels))
    recs = [r for r, k in zip(recs, keep) if k]
    return {
        "token": object_array(column(recs, "token", "sample_data")),
        "sample_token": object_array(column(recs, "sample_token", "sample_data")),
        "ego_pose_token": object_array(column(recs, "ego_pose_token", "sample_data")),
        "calibrated_sensor_token": object_array(column(recs, "calibrated_sensor_token", "sample_data")),
        "filename": object_array(column(recs, "filename", "sample_data")),
        "width": np.array([r.get("width", 0) or 0 for r in recs], dtype=np.float64),
        "height": np.array([r.get("height", 0) or 0 for r in recs], dtype=np.float64),
        "channel": channel[keep],
    }


def index_keyframes(source: Any, pose_channel: str = LIDAR_CHANNEL) -> Keyframes:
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
    scene_tok = object_array(column(scenes, "token", "scene"))
    scene_names = dict(zip(scene_tok, column(scenes, "name", "scene")))
    samples = get_table(source, "sample")
    tokens = object_array(column(samples, "token", "sample"))
    timestamp = np.asarray(column(samples, "timestamp", "sample"), dtype=np.int64)
    scene_order = lookup_tokens(token_index(scene_tok), object_array(column(samples, "scene_token", "sample")), "scene_token", "scene")
    srt = np.lexsort((timestamp, scene_order))  # by scene (table order), then time
    tokens, timestamp, order = tokens[srt], timestamp[srt], scene_order[srt]
    prev = object_array(column(samples, "prev", "sample"))[srt]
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
        pos = token_positions(index, tokens)
        if (pos < 0).any():
            bad = tokens[np.flatnonzero(pos < 0)[0]]
            raise StageInputError(f"sample {bad!r} has no keyframe sample_data for channel {ch}")
        rows[ch] = sel[pos]
        filename[ch] = sd["filename"][rows[ch]]
    pose_rows, cam_rows = rows[pose_channel], rows[FRONT_CAMERA]

    ego = get_table(source, "ego_pose")
    ego_index = token_index(column(ego, "token", "ego_pose"))
    # Only the poses of the keyframes' pose channel and CAM_FRONT are converted (2 of ~7 per sample).
    pp = lookup_tokens(ego_index, sd["ego_pose_token"][pose_rows], "ego_pose_token", "ego_pose")
    translation = float_rows(ego, pp, "translation", 3, "ego_pose")
    pose_timestamp = np.array([ego[i]["timestamp"] for i in pp], dtype=np.int64)
    quat = float_rows(ego, pp, "rotation", 4, "ego_pose")
    sample_scene = object_array([scene_names[t] for t in scene_tok])[order]

    def _pose_where(rows: np.ndarray, channel: str) -> Callable[[int], str]:
        return lambda i: f"{channel} keyframe of sample {tokens[rows[i]]!r}, scene {sample_scene[rows[i]]!r}"

    keyframe_rows = np.arange(n)
    check_finite(np.concatenate([translation, nonzero_norm(quat)], axis=1), sd["ego_pose_token"][pose_rows],
                  "ego_pose", _pose_where(keyframe_rows, pose_channel))
    rotation = quaternion_to_matrix(quat)

    cs = get_table(source, "calibrated_sensor")
    cs_index = token_index(column(cs, "token", "calibrated_sensor"))
    cs_t = np.asarray(column(cs, "translation", "calibrated_sensor"), dtype=np.float64).reshape(-1, 3)
    cs_q = np.asarray(column(cs, "rotation", "calibrated_sensor"), dtype=np.float64).reshape(-1, 4)
    cp = lookup_tokens(cs_index, sd["calibrated_sensor_token"][cam_rows], "calibrated_sensor_token", "calibrated_sensor")
    intr_rows = []
    for i in np.unique(cp):  # one per distinct CAM_FRONT calibration (one per log), not per keyframe
        k = cs[i].get("camera_intrinsic") or []
        if np.asarray(k).shape != (3, 3):
            raise StageInputError(f"calibrated_sensor {cs[i]['token']!r} (CAM_FRONT) has no 3x3 camera_intrinsic")
        intr_rows.append((i, np.asarray(k, dtype=np.float64)))
    intr_table = np.zeros((len(cs), 3, 3))
    for i, k in intr_rows:
        intr_table[i] = k
    ep = lookup_tokens(ego_index, sd["ego_pose_token"][cam_rows], "ego_pose_token", "ego_pose")
    cam_t, cam_q = float_rows(ego, ep, "translation", 3, "ego_pose"), float_rows(ego, ep, "rotation", 4, "ego_pose")
    check_finite(np.concatenate([cam_t, nonzero_norm(cam_q)], axis=1), sd["ego_pose_token"][cam_rows],
                  "ego_pose", _pose_where(keyframe_rows, FRONT_CAMERA))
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
    lp = lookup_tokens(ego_index, sd["ego_pose_token"][lidar_rows], "ego_pose_token", "ego_pose")
    lidar_t, lidar_q = float_rows(ego, lp, "translation", 3, "ego_pose"), float_rows(ego, lp, "rotation", 4, "ego_pose")
    check_finite(np.concatenate([lidar_t, nonzero_norm(lidar_q)], axis=1), sd["ego_pose_token"][lidar_rows],
                  "ego_pose", _pose_where(keyframe_rows, LIDAR_CHANNEL))
    lc = lookup_tokens(cs_index, sd["calibrated_sensor_token"][lidar_rows], "calibrated_sensor_token", "calibrated_sensor")
    check_finite(np.concatenate([cs_t[lc], nonzero_norm(cs_q[lc])], axis=1), sd["calibrated_sensor_token"][lidar_rows],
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
