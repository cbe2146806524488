"""The columns of the clips schema for a set of t0 keyframes: the 13-keyframe window of each clip, its ego
trajectory and status in the t0 ego frame, its navigation command; and the frame-level leak check.

A clip is a keyframe t0 with ``history_frames`` earlier and ``future_frames`` later keyframes of the same
scene (docs/contracts.md). Everything is one gather of ``(M, 13)`` window indices and one einsum into the
t0 ego frames; there is no Python loop per clip or per pose.
"""

from __future__ import annotations

import numpy as np

from kept_lib.clips.config import ClipsConfig
from kept_lib.clips.geometry import to_frame, to_sensor_frame, wrap_angle, yaw_of
from kept_lib.clips.keyframes import Keyframes
from kept_lib.clips.split import SplitLeakError
from kept_lib.dataset.constants import FRONT_CAMERA, SURROUND_CAMERAS

COMMANDS = ("TURN LEFT", "TURN RIGHT", "KEEP FORWARD")
#: UniAD's GT point (``trajectory_api.get_sdc_planning_label``): the bottom centre of its pseudo ego box, 1.56 m
#: tall and centred on the LIDAR_TOP origin (mmdet3d moves a (0.5, 0.5, 0.5)-origin box to its bottom), i.e.
#: this far along the future sensor's z axis.
UNIAD_SDC_BOTTOM_M = -0.78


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


def clip_columns(kf: Keyframes, kin: dict[str, np.ndarray], g: np.ndarray, subset: str,
                 cfg: ClipsConfig) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Columns of the clips schema for t0 keyframes ``g``; also returns the ``(M, 13)`` windows.

    Args:
        kf: the keyframe index.
        kin: per-keyframe ego kinematics (:func:`kept_lib.clips.geometry.ego_kinematics`).
        g: ``(M,)`` t0 keyframe indices.
        subset: the subset label of the rows.
        cfg: the clips config (window lengths, navigation).
    """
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
    nav_command, nav_x, nav_y = _navigation(kf, g, local, fut_valid, cfg)
    fut_yaw, fut_lidar, fut_sdc = _protocol_points(kf, g, win[:, h + 1:])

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
        "front_paths": kf.filename[FRONT_CAMERA][win[:, : h + 1]],
        "surround_paths": np.stack([kf.filename[ch][g] for ch in SURROUND_CAMERAS], axis=1)
        if m
        else np.zeros((0, len(SURROUND_CAMERAS)), dtype=object),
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
        "fut_yaw": np.where(fut_valid, fut_yaw, np.nan),
        "fut_lidar_x": np.where(fut_valid, fut_lidar[..., 0], np.nan),
        "fut_lidar_y": np.where(fut_valid, fut_lidar[..., 1], np.nan),
        "fut_sdc_x": np.where(fut_valid, fut_sdc[..., 0], np.nan),
        "fut_sdc_y": np.where(fut_valid, fut_sdc[..., 1], np.nan),
        "lidar_translation": kf.lidar["sensor_translation"][g],
        "lidar_rotation": kf.lidar["sensor_quaternion"][g],
    }
    return cols, win


def _protocol_points(kf: Keyframes, g: np.ndarray, fut: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Future ego headings in the t0 ego frame, future LIDAR_TOP origins and UniAD's points in the t0 LIDAR_TOP frame.

    The LiDAR origins are what UniAD (``get_sdc_planning_label``), VAD (``vad_nuscenes_converter``) and ST-P3
    (``get_gt_trajectory``) score as the ego position: each future sample's sensor origin
    ``R_e,k t_l,k + t_e,k`` (its own LIDAR_TOP ego pose and calibration) carried into the t0 sensor frame
    through the t0 ego pose and calibration, in 3-D, as their converters do.

    Args:
        kf: the keyframe index. g: ``(M,)`` t0 keyframes. fut: ``(M, 6)`` future keyframes (clamped).

    UniAD's own point is its pseudo ego box's bottom centre, ``UNIAD_SDC_BOTTOM_M`` along each future sensor's z
    axis: it differs from the origin by that times the tilt between the two sensor frames (a few mm).

    Returns:
        ``(M, 6)`` heading (rad, wrapped), ``(M, 6, 2)`` LiDAR-frame (x right, y forward) origins and
        ``(M, 6, 2)`` UniAD points.
    """
    rel = np.einsum("mji,mtjk->mtik", kf.rotation[g], kf.rotation[fut])  # future body axes in the t0 frame
    fut_yaw = wrap_angle(yaw_of(rel))
    lid = kf.lidar
    bottom = np.array([0.0, 0.0, UNIAD_SDC_BOTTOM_M])
    in_ego = {"origin": lid["sensor_translation"][fut],
              "sdc": np.einsum("mtij,j->mti", lid["sensor_rotation"][fut], bottom) + lid["sensor_translation"][fut]}
    out = {}
    for name, p in in_ego.items():
        world = np.einsum("mtij,mtj->mti", lid["ego_rotation"][fut], p) + lid["ego_translation"][fut]
        out[name] = to_sensor_frame(world, lid["ego_translation"][g], lid["ego_rotation"][g],
                                    lid["sensor_translation"][g], lid["sensor_rotation"][g])[..., :2]
    return fut_yaw, out["origin"], out["sdc"]


def _navigation(kf: Keyframes, g: np.ndarray, local: np.ndarray, fut_valid: np.ndarray,
                cfg: ClipsConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(nav_command, nav_x, nav_y)`` of each clip under ``cfg.navigation`` (None / NaN where not used).

    The command comes from the last valid future point's lateral offset (``command_threshold_m``); the
    waypoint is the ego position ``waypoint_steps`` keyframes ahead, capped at the scene's last keyframe.
    """
    h = cfg.history_frames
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
    return nav_command, nav_x, nav_y


def take_rows(cols: dict[str, np.ndarray], keep: np.ndarray) -> dict[str, np.ndarray]:
    """The rows ``keep`` (a bool mask or indices) of every column."""
    return {k: v[keep] for k, v in cols.items()}
