"""Rows of ``eval_agents.parquet``: the annotated agents at each valid future keyframe of each clip, in the
clip's t0 ego frame (the boxes the collision metric checks the planned trajectory against)."""

from __future__ import annotations

import numpy as np

from kept_lib.clips.annotation_index import Annotations, gather_annotations
from kept_lib.clips.geometry import atan2, to_frame, to_sensor_frame, wrap_angle, yaw_of, yaw_rotation
from kept_lib.clips.keyframes import Keyframes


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
    # The official protocols' frames, from the LIDAR_TOP ego pose and calibration of t0 (docs/evaluation.md):
    lid, t0 = kf.lidar, g[m]
    glob = ann.translation[a][:, None, :]
    lidar = to_sensor_frame(glob, lid["ego_translation"][t0], lid["ego_rotation"][t0], lid["sensor_translation"][t0],
                            lid["sensor_rotation"][t0])[:, 0]
    to_lidar = np.einsum("aji,akj->aik", lid["sensor_rotation"][t0], lid["ego_rotation"][t0])  # global -> sensor
    box_in_lidar = np.einsum("aij,ajk->aik", to_lidar, ann.rotation[a])
    # The converters take the devkit's ``orientation.yaw_pitch_roll[0]``, i.e. atan2(2(wz − xy), 1 − 2(y² + z²)) =
    # atan2(−R01, R00): with the sensor's tilt that differs from the heading of the box axis by ~1e-6 rad.
    lidar_yaw = atan2(-box_in_lidar[:, 0, 1], box_in_lidar[:, 0, 0])
    ego_rot = lid["ego_rotation"][t0]
    # ST-P3's t0 frame turns by the devkit's yaw_pitch_roll[0] of the ego pose, atan2(−R01, R00) (it differs from
    # the heading atan2(R10, R00) by ~1e-4 rad when the ego pitches and rolls)
    level_rot = yaw_rotation(atan2(-ego_rot[:, 0, 1], ego_rot[:, 0, 0]))
    level = to_frame(glob, lid["ego_translation"][t0], level_rot)[:, 0]
    level_axis = np.einsum("aji,aj->ai", level_rot, ann.rotation[a][:, :, 0])
    return {
        "clip_id": clip_id[m],
        "step": (step0[q] + 1).astype(np.int8),
        "instance_token": ann.instance_token[a],
        "category": ann.category[a],
        "x": center[:, 0],
        "y": center[:, 1],
        "width": ann.size[a, 0],
        "length": ann.size[a, 1],
        "yaw": atan2(heading[:, 1], heading[:, 0]),
        "z": center[:, 2],
        "height": ann.size[a, 2],
        "lidar_x": lidar[:, 0],
        "lidar_y": lidar[:, 1],
        "lidar_yaw": lidar_yaw,
        "level_x": level[:, 0],
        "level_y": level[:, 1],
        "level_yaw": atan2(level_axis[:, 1], level_axis[:, 0]),
        # the KEPT authors' eval_collision.py: global box heading minus the t0 ego heading, both atan2(R10, R00)
        "yaw_diff": wrap_angle(yaw_of(ann.rotation[a]) - yaw_of(ego_rot)),
    }
