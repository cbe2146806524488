"""The object-level collision ratio. Frames and conventions: ``kept_lib.evaluation.collision``.

``object-level cumulative ratio`` (the KEPT reference code): colliding boxes over annotated boxes,
accumulated over steps 1..t, ego box centred on the point, 0.1 m inflation; ``authors_object_level`` is
their ``eval_collision.py`` rule for rule (the ``kept_authors`` protocols), ``object_level_ratio`` the
earlier approximation kept for ``object_level.parquet``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely

from kept_lib.evaluation.collision import ClipAgents, box_corners
from kept_lib.evaluation.collision_obb import area_overlaps, ego_boxes
from kept_lib.evaluation.config import EvalProtocol


def object_level_ratio(
    traj: np.ndarray,
    agents: Sequence[ClipAgents],
    categories: Sequence[str] = ("vehicle", "human", "animal", "movable_object"),
    ego_length: float = 4.084,
    ego_width: float = 1.85,
    inflate: float = 0.1,
    valid: np.ndarray | None = None,
) -> np.ndarray:
    """The KEPT reference code's collision number: cumulative colliding boxes / cumulative annotated boxes.

    Ego box centred **on** the waypoint (no offset), heading from consecutive points, ego and agents
    inflated by ``inflate`` on every side; no GT exclusion. Comparison only: its object-level denominator
    makes it much smaller than the per-sample rate.

    Args:
        traj: [N, T, 2] waypoints of one method.
        agents: N ``ClipAgents``.
        valid: [N, T] GT-valid mask; invalid steps are skipped.

    Returns:
        [T] ratio in %, at step t over steps 1..t (NaN before the first annotated box).
    """
    traj = np.asarray(traj, np.float64)
    N, T, _ = traj.shape
    valid = np.ones((N, T), bool) if valid is None else np.asarray(valid, bool)
    ego = ego_boxes(traj, ego_length, ego_width, 0.0, inflate)
    n_col, n_box = np.zeros(T), np.zeros(T)
    for i in range(N):
        steps = agents[i].select(tuple(categories))
        for t in range(T):
            b = steps[t]
            if not valid[i, t] or not len(b):
                continue
            grown = b.copy()
            grown[:, 3:5] += 2 * inflate
            hit = area_overlaps(shapely.polygons(box_corners(ego[i, t][None])), shapely.polygons(box_corners(grown)))[0]
            n_col[t] += hit.sum()
            n_box[t] += len(b)
    with np.errstate(invalid="ignore", divide="ignore"):
        return 100.0 * np.cumsum(n_col) / np.cumsum(n_box)


# ----------------------------------------------------------------------------- the KEPT authors' protocol


def _authors_rect(cx: np.ndarray, cy: np.ndarray, yaw: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """[..., 4, 2] rectangle corners as ``eval_collision.py`` builds them (local corners times Rᵀ, plus the centre)."""
    hl, hw = np.asarray(length) / 2.0, np.asarray(width) / 2.0
    local = np.stack([np.stack([hl, hw], -1), np.stack([hl, -hw], -1), np.stack([-hl, -hw], -1),
                      np.stack([-hl, hw], -1)], -2)  # [..., 4, 2]
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    return np.stack([local[..., 0] * c + local[..., 1] * -s + cx[..., None],
                     local[..., 0] * s + local[..., 1] * c + cy[..., None]], -1)


def _sat_overlap(ego: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Separating-axis test of one rectangle [4, 2] against M rectangles [M, 4, 2] -> [M] bool.

    The edges 0→1 and 0→3 of each rectangle are the axes; two rectangles overlap unless their projections
    on one axis are disjoint (strictly), so touching counts as overlap, as in ``eval_collision.py``.
    """
    m = len(boxes)
    ego_axes = np.stack([ego[1] - ego[0], ego[3] - ego[0]])  # [2, 2]
    box_axes = np.stack([boxes[:, 1] - boxes[:, 0], boxes[:, 3] - boxes[:, 0]], 1)  # [M, 2, 2]
    axes = np.concatenate([np.broadcast_to(ego_axes, (m, 2, 2)), box_axes], 1)  # [M, 4, 2]
    axes = axes / (np.linalg.norm(axes, axis=-1, keepdims=True) + 1e-12)
    p_ego = np.einsum("kd,mad->mak", ego, axes)  # [M, 4 axes, 4 corners]
    p_box = np.einsum("mkd,mad->mak", boxes, axes)
    separated = (p_ego.max(-1) < p_box.min(-1)) | (p_box.max(-1) < p_ego.min(-1))
    return ~separated.any(-1)


def authors_object_level(traj: np.ndarray, agents: Sequence[ClipAgents], valid: np.ndarray,
                         protocol: EvalProtocol) -> tuple[np.ndarray, np.ndarray]:
    """The KEPT authors' ``eval/eval_collision.py`` counts of one method (``collision_metric: object_level``).

    Per clip and future step that has a future sample: the boxes whose category starts with one of
    ``protocol.object_level_categories`` (plain prefix, as the script), each grown by ``2·inflate`` in length
    and width, at (x, y) of the t0 ego frame (``boxes``) with yaw = global box yaw − t0 ego yaw (``heights``);
    the
    ego rectangle (``ego_length_m`` × ``ego_width_m`` + ``2·inflate``) centred on the waypoint, heading the
    chord from the previous waypoint (the first from the origin; ``atan2(0, 0) = 0`` standing still); a box
    collides on a separating-axis overlap (touching included) and, with ``object_level_height_overlap``,
    an overlap of [z ± h/2] with the ego's [−ego_height_m/2, +ego_height_m/2] (the t0 pose's height).

    Args:
        traj: [N, T, 2] rear-axle waypoints, t0 ego frame. agents: N ``ClipAgents`` with ``heights``.
            valid: [N, T] steps with a future sample.

    Returns:
        (colliding boxes [N, T], annotated boxes [N, T]) int64; 0 where the step is not valid.
        The script's number at step t is ``cumsum(colliding.sum(0)) / cumsum(annotated.sum(0))``.
    """
    traj = np.asarray(traj, np.float64)
    N, T, _ = traj.shape
    valid = np.asarray(valid, bool)
    inflate = protocol.object_level_inflate_m
    prev = np.concatenate([np.zeros_like(traj[:, :1]), traj[:, :-1]], 1)
    heading = np.arctan2(traj[..., 1] - prev[..., 1], traj[..., 0] - prev[..., 0])
    ego = _authors_rect(traj[..., 0], traj[..., 1], heading, np.full((N, T), protocol.ego_length_m + 2 * inflate),
                        np.full((N, T), protocol.ego_width_m + 2 * inflate))  # [N, T, 4, 2]
    prefixes = tuple(protocol.object_level_categories)
    half_ego = protocol.ego_height_m / 2.0
    n_col, n_box = np.zeros((N, T), np.int64), np.zeros((N, T), np.int64)
    for i, a in enumerate(agents):
        if a.heights is None:
            raise ValueError("authors_object_level: agents need heights (eval_agents' z, height, yaw_diff)")
        for t in range(T):
            if not valid[i, t]:
                continue
            keep = np.array([str(c).startswith(prefixes) for c in a.categories[t]], bool)
            n_box[i, t] = int(keep.sum())
            if not n_box[i, t]:
                continue
            b, yaw = a.boxes[t][keep], a.heights[t][keep][:, 2]  # centre: full t0 ego frame; yaw: the yaw difference
            grown = _authors_rect(b[:, 0], b[:, 1], yaw, np.maximum(0.0, b[:, 3] + 2 * inflate),
                                  np.maximum(0.0, b[:, 4] + 2 * inflate))
            hit = _sat_overlap(ego[i, t], grown)
            if protocol.object_level_height_overlap:
                z, h = a.heights[t][keep][:, 0], a.heights[t][keep][:, 1]
                hit &= (-half_ego <= z + h / 2.0) & (z - h / 2.0 <= half_ego)
            n_col[i, t] = int(hit.sum())
    return n_col, n_box


def cumulative_ratio(n_col: np.ndarray, n_box: np.ndarray) -> np.ndarray:
    """[T] the authors' rate: colliding over annotated boxes, both summed over clips and accumulated over steps
    1..t (a fraction; NaN before the first annotated box)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        c, b = np.cumsum(n_col.sum(0)), np.cumsum(n_box.sum(0))
        return np.where(b > 0, c / np.maximum(b, 1), np.nan)
