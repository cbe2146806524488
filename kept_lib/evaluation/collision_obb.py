"""The ``kept_obb`` collision: KEPT's own oriented-box metric. Frames and conventions:
``kept_lib.evaluation.collision``.

``kept_obb`` (KEPT's own metric, not a published one; columns ``ColOBB_*``): the physical ego box,
centred ``lidar_ahead_m + ego_box_center_ahead_m`` = 1.486 m ahead of the rear axle, oriented along the
trajectory heading (consecutive waypoints), shapely area overlap (touching is not a collision) with
the oriented agent boxes; the same GT exclusion.

Pure numpy plus shapely for polygons (brought by the nuscenes-devkit).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import shapely

from kept_lib.evaluation.collision import ClipAgents, box_corners, occupancy_classes
from kept_lib.evaluation.config import EvalProtocol


def trajectory_headings(traj: np.ndarray, min_step_m: float = 0.1) -> np.ndarray:
    """Heading of each waypoint from consecutive points, starting at the origin (the t0 pose, heading 0).

    A displacement shorter than ``min_step_m`` (standing still) keeps the previous heading.

    Args:
        traj: [N, T, 2].

    Returns:
        [N, T] radians.
    """
    traj = np.asarray(traj, np.float64)
    prev = np.concatenate([np.zeros_like(traj[:, :1]), traj[:, :-1]], 1)
    d = traj - prev
    moving = np.linalg.norm(d, axis=-1) >= min_step_m
    raw = np.arctan2(d[..., 1], d[..., 0])
    out = np.zeros(traj.shape[:2])
    h = np.zeros(traj.shape[0])
    for t in range(traj.shape[1]):
        h = np.where(moving[:, t], raw[:, t], h)
        out[:, t] = h
    return out


def ego_boxes(traj: np.ndarray, length: float, width: float, center_ahead: float, inflate: float = 0.0) -> np.ndarray:
    """Oriented ego boxes along a trajectory: [N, T, 5] (x, y, yaw, length, width) from [N, T, 2] waypoints."""
    traj = np.asarray(traj, np.float64)
    yaw = trajectory_headings(traj)
    cx = traj[..., 0] + center_ahead * np.cos(yaw)
    cy = traj[..., 1] + center_ahead * np.sin(yaw)
    return np.stack(
        [cx, cy, yaw, np.full_like(cx, length + 2 * inflate), np.full_like(cx, width + 2 * inflate)], -1
    )


def area_overlaps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Area overlap (not mere touching) of polygons a [P] with b [Q] -> [P, Q] bool."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)), bool)
    A, B = a[:, None], b[None, :]
    return shapely.intersects(A, B) & ~shapely.touches(A, B)


def exact_box_center_ahead_m(protocol: EvalProtocol) -> float:
    """Where ``kept_obb`` puts the ego box centre ahead of the rear axle: the legacy 0.5 m ahead of the LiDAR."""
    return protocol.lidar_ahead_m + protocol.ego_box_center_ahead_m


def obb_collisions(
    trajs: Mapping[str, np.ndarray],
    gt: np.ndarray,
    agents: Sequence[ClipAgents],
    protocol: EvalProtocol,
    include_pedestrians: bool | None = None,
    progress=None,
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """``kept_obb``: KEPT's own oriented-box collision (not a published metric; not comparable with one).

    Same arguments and returns as ``grid_collisions``: the ego box (``protocol`` size, centred
    ``exact_box_center_ahead_m(protocol)`` = 1.486 m ahead of the rear-axle waypoint) rotated to the heading
    from consecutive waypoints; a hit is an area overlap with an oriented agent box of the protocol's
    classes at that step (touching is not a hit).
    """
    names = list(trajs)
    stack = np.stack([np.asarray(trajs[m], np.float64) for m in names] + [np.asarray(gt, np.float64)], 1)
    N, M1, T, _ = stack.shape
    classes = occupancy_classes(protocol, include_pedestrians)
    ego = ego_boxes(stack.reshape(N * M1, T, 2), protocol.ego_length_m, protocol.ego_width_m,
                    exact_box_center_ahead_m(protocol)).reshape(N, M1, T, 5)
    hits = np.zeros((N, M1, T), bool)
    it = range(N) if progress is None else progress(range(N))
    for i in it:
        steps = agents[i].select(classes)
        for t in range(T):
            if not len(steps[t]):
                continue
            agent_polys = shapely.polygons(box_corners(steps[t]))
            finite = np.isfinite(ego[i, :, t]).all(-1)
            ego_polys = shapely.polygons(box_corners(np.nan_to_num(ego[i, :, t])))
            hits[i, :, t] = area_overlaps(ego_polys, agent_polys).any(1) & finite
    return {m: hits[:, j] for j, m in enumerate(names)}, hits[:, -1]
