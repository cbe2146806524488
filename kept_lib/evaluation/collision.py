"""Collision of a planned trajectory with the ground-truth future agent boxes: what the three collision
metrics share (a clip's agent boxes in each frame, the classes a protocol collides with, box corners, the
frame of the points a protocol scores, and which hits count).

Frame and conventions (docs/evaluation.md §Conventions):

- The named grid protocols (UniAD, VAD, ST-P3) score what their official code scores: each future LIDAR_TOP
  origin in the t0 LiDAR frame (x right, y forward; ``point_frame`` ``lidar``), against boxes in the frame
  their label code draws in (``collision_grid.grid_box_frame``: the t0 LiDAR frame of the sample's own calibration for
  UniAD and VAD, the yaw-only t0 ego frame for ST-P3); ``ClipAgents`` carries each box in those frames.
- The ``*_rear_axle`` variants, ``kept_obb`` and the object-level ratios take rear-axle waypoints and boxes
  in the t0 ego frame (x forward, y left, origin at the nuScenes ego pose, the rear axle on the ground). The
  variants use a waypoint as a displacement of the LiDAR origin placed ``protocol.lidar_ahead_m``
  (0.985793 m) ahead (exact without yaw change; in turns off by d·(cos Δψ − 1, sin Δψ)).

Three variants, one module each:

1. ``kept_lib.evaluation.collision_grid``: the BEV occupancy grid of the published numbers (UniAD, VAD, ST-P3
   and their ``*_rear_axle`` variants).
2. ``kept_lib.evaluation.collision_obb``: ``kept_obb``, KEPT's own oriented-box metric.
3. ``kept_lib.evaluation.collision_object_level``: the object-level cumulative ratio of the KEPT reference
   code (``authors_object_level``, ``object_level_ratio``).

Shapes: N samples, T = 6 steps, M agents.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from kept_lib.evaluation.config import EvalProtocol


#: The t0 frames a clip's agent boxes are given in (``ClipAgents``): the ego frame (the project's), the
#: LIDAR_TOP frame (UniAD, VAD: x right, y forward) and the ego frame turned by the ego yaw only (ST-P3's).
BOX_FRAMES = ("ego", "lidar", "level")


@dataclass(frozen=True)
class ClipAgents:
    """The GT future agent boxes of one clip.

    Attributes:
        boxes: one array per future step t = 1..T, each [M_t, 5] = (x, y, yaw, length, width) in the t0 frame.
        categories: one array per step, each [M_t] nuScenes category names (``vehicle.car``, ``human.pedestrian.adult``).
        lidar_boxes: the same boxes [M_t, 5] in the t0 LIDAR_TOP frame (x right, y forward), or None.
        level_boxes: the same boxes [M_t, 5] in the t0 ego frame turned by the ego yaw only, or None.
        heights: per step [M_t, 3] = (z of the box centre in the t0 ego frame, box height, global box heading
            minus the t0 ego heading), what the KEPT authors' evaluator reads besides x and y; or None.
    """

    boxes: tuple[np.ndarray, ...]
    categories: tuple[np.ndarray, ...]
    lidar_boxes: tuple[np.ndarray, ...] | None = None
    level_boxes: tuple[np.ndarray, ...] | None = None
    heights: tuple[np.ndarray, ...] | None = None

    @staticmethod
    def empty(n_steps: int = 6) -> ClipAgents:
        none = tuple(np.zeros((0, 5)) for _ in range(n_steps))
        return ClipAgents(none, tuple(np.zeros(0, dtype=object) for _ in range(n_steps)), none, none,
                          tuple(np.zeros((0, 3)) for _ in range(n_steps)))

    def keep(self, prefixes: Sequence[str]) -> tuple[np.ndarray, ...]:
        """Per step, [M_t] bool: the category is one of ``prefixes`` or below one in the dotted name tree.

        ``"vehicle"`` matches every ``vehicle.*``; ``"vehicle.bus"`` matches ``vehicle.bus.bendy`` and
        ``vehicle.bus.rigid`` but ``"vehicle.car"`` never matches ``vehicle.carriage``.
        """
        return tuple(np.array([any(str(x) == p or str(x).startswith(p + ".") for p in prefixes) for x in c], bool)
                     for c in self.categories)

    def select(self, prefixes: Sequence[str], frame: str = "ego") -> tuple[np.ndarray, ...]:
        """Boxes per step (in ``frame``, one of ``BOX_FRAMES``) whose category matches ``prefixes`` (``keep``).

        Raises:
            ValueError: the boxes were not loaded in that frame.
        """
        boxes = {"ego": self.boxes, "lidar": self.lidar_boxes, "level": self.level_boxes}[frame]
        if boxes is None:
            raise ValueError(f"ClipAgents: no boxes in the {frame!r} frame (eval_agents without its {frame}_* columns)")
        return tuple(b[k] if len(b) else b for b, k in zip(boxes, self.keep(prefixes)))


def occupancy_classes(protocol: EvalProtocol, include_pedestrians: bool | None = None) -> tuple[str, ...]:
    """Category-name prefixes that go into a protocol's occupancy grid (selected by name, never by index).

    Args:
        protocol: gives ``vehicle_categories`` and ``include_pedestrians``.
        include_pedestrians: overrides the protocol's choice when not None (adds or removes ``human``).
    """
    peds = protocol.include_pedestrians if include_pedestrians is None else include_pedestrians
    return tuple(protocol.vehicle_categories) + (("human",) if peds else ())


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners of oriented boxes.

    Args:
        boxes: [M, 5] (x, y, yaw, length, width); length runs along the heading.

    Returns:
        [M, 4, 2] corners in order front-left, front-right, rear-right, rear-left (clockwise).
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 5)
    x, y, yaw, length, width = boxes.T
    hl, hw = length / 2, width / 2
    local = np.stack(
        [np.stack([hl, hw], -1), np.stack([hl, -hw], -1), np.stack([-hl, -hw], -1), np.stack([-hl, hw], -1)], 1
    )  # [M, 4, 2]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    gx = x[:, None] + c * local[..., 0] - s * local[..., 1]
    gy = y[:, None] + s * local[..., 0] + c * local[..., 1]
    return np.stack([gx, gy], -1)


def counted_hits(pred_hit: np.ndarray, gt_hit: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Collisions that count: the prediction collides, the GT does not, and the GT step exists. [N, T] bool.

    A missing GT step is excluded like a colliding one: UniAD gives it an all-255 (ignore) map, so its GT
    footprint always "collides".
    """
    return np.asarray(pred_hit, bool) & ~np.asarray(gt_hit, bool) & np.asarray(valid, bool)


def point_frame(protocol: EvalProtocol) -> str:
    """The frame of the points a protocol scores (L2 and grid): ``lidar`` (each future LIDAR_TOP origin, or UniAD's
    point just below it, in the t0 LiDAR frame, x right, y forward: UniAD, VAD, ST-P3) or ``ego`` (the rear-axle
    waypoint, t0 ego frame)."""
    return "ego" if protocol.trajectory_point == "rear_axle" else "lidar"
