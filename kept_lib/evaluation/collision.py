"""Collision of a planned trajectory with the ground-truth future agent boxes.

Frame and conventions (docs/evaluation.md §Conventions):

- Every trajectory and box is in the t0 ego frame: x forward, y left, metres, origin at the ego pose
  of the current keyframe. In nuScenes the ego pose is the **rear axle on the ground**; the legacy
  protocols' trajectory point is the LIDAR_TOP origin, about 0.986 m further forward.
- Ego footprint: 4.084 m × 1.85 m. The legacy protocols centre it 0.5 m ahead of the LiDAR point, so
  for our rear-axle point it is centred ``protocol.ego_box_center_ahead_m`` = 0.5 + 0.985793 m ahead
  (BEV-Planner's ego-frame compensation). It spans [-0.556, +3.528] m longitudinally, ±0.925 m laterally.

Three variants:

1. ``grid`` (the published numbers; planning-metrics.md §3-§4): a 200 × 200 BEV occupancy grid at 0.5 m
   (±50 m) per future step, rows ↔ x forward, columns ↔ y left (ST-P3's axis order); box vertices snap to
   ``round((u + 50) / 0.5)`` and polygons fill OpenCV-style, boundary included. The ego footprint is the
   legacy fixed block of cells (skimage ``polygon`` semantics on the box at the origin), shifted by whole
   cells ``floor`` (or ``ceil`` for VAD) of the waypoint / 0.5 m, clipped into the grid. A step counts
   only if the GT footprint itself is collision-free there (``counted_hits``).
2. ``exact`` (diagnostic): the ego box oriented along the trajectory heading (consecutive waypoints),
   shapely polygon overlap with the oriented agent boxes; the same GT exclusion.
3. ``object-level cumulative ratio`` (the KEPT reference code, comparison only): colliding boxes over
   annotated boxes, accumulated over steps 1..t, ego box centred on the point, 0.1 m inflation.

Pure numpy (plus OpenCV's ``fillPoly`` for rasterisation and shapely for polygons, both brought by the
nuscenes-devkit). Shapes: N samples, T = 6 steps, M agents.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import shapely

from kept_lib.evaluation.config import EvalProtocol


@dataclass(frozen=True)
class ClipAgents:
    """The GT future agent boxes of one clip.

    Attributes:
        boxes: one array per future step t = 1..T, each [M_t, 5] = (x, y, yaw, length, width) in the t0 frame.
        categories: one array per step, each [M_t] nuScenes category names (``vehicle.car``, ``human.pedestrian.adult``).
    """

    boxes: tuple[np.ndarray, ...]
    categories: tuple[np.ndarray, ...]

    @staticmethod
    def empty(n_steps: int = 6) -> ClipAgents:
        return ClipAgents(
            tuple(np.zeros((0, 5)) for _ in range(n_steps)), tuple(np.zeros(0, dtype=object) for _ in range(n_steps))
        )

    def select(self, prefixes: Sequence[str]) -> tuple[np.ndarray, ...]:
        """Boxes per step whose category starts with one of ``prefixes`` (e.g. ``("vehicle", "human")``)."""
        out = []
        for b, c in zip(self.boxes, self.categories):
            keep = np.array([any(str(x).split(".")[0] == p for p in prefixes) for x in c], bool)
            out.append(b[keep] if len(b) else b)
        return tuple(out)


def occupancy_classes(include_pedestrians: bool) -> tuple[str, ...]:
    """Category-name prefixes that go into the occupancy grid (selected by name, never by index)."""
    return ("vehicle", "human") if include_pedestrians else ("vehicle",)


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


# ------------------------------------------------------------------------------------------------ grid


def rasterize_boxes(boxes: np.ndarray, protocol: EvalProtocol) -> np.ndarray:
    """Binary BEV occupancy of agent boxes at one step.

    Args:
        boxes: [M, 5] (x, y, yaw, length, width), t0 frame.
        protocol: gives the grid (resolution, half extent).

    Returns:
        [n_cells, n_cells] bool; ``occ[row, col]`` with row ↔ x forward, col ↔ y left, cell k centred at
        ``res * k - half``. Vertices snap to ``round((u + half) / res)`` and polygons fill with boundary.
    """
    n, res, half = protocol.n_cells, protocol.grid_resolution_m, protocol.grid_half_extent_m
    occ = np.zeros((n, n), np.uint8)
    if len(boxes):
        corners = box_corners(boxes)  # [M, 4, 2] (x, y)
        idx = np.round((corners + half) / res).astype(np.int32)  # [M, 4, 2] (row, col)
        polys = [np.ascontiguousarray(p[:, ::-1]) for p in idx]  # OpenCV wants (col, row)
        cv2.fillPoly(occ, polys, 1)
    return occ.astype(bool)


def occupancy(agent_steps: Sequence[np.ndarray], protocol: EvalProtocol) -> np.ndarray:
    """Occupancy grids of one clip's future steps: [T, n_cells, n_cells] bool from T arrays [M_t, 5]."""
    return np.stack([rasterize_boxes(b, protocol) for b in agent_steps])


def footprint_block(protocol: EvalProtocol) -> tuple[int, int, int, int]:
    """The legacy ego footprint as a block of cell offsets from the grid centre cell.

    The box (``ego_length_m`` × ``ego_width_m``, centred ``ego_box_center_ahead_m`` ahead) is placed at the
    origin; its corners map to fractional indices ``(c + half - res/2) / res`` and the integer indices inside
    are kept. With the legacy 0.5 m centre offset this is the 8 × 4 = 32-cell block, forward -3..+4,
    lateral -2..+1 (planning-metrics.md §4.1); with our 1.486 m offset, forward -1..+6.

    Returns:
        (fwd_lo, fwd_hi, lat_lo, lat_hi), inclusive, relative to cell ``n_cells // 2``.
    """
    res, half, c = protocol.grid_resolution_m, protocol.grid_half_extent_m, protocol.n_cells // 2
    f0 = protocol.ego_box_center_ahead_m - protocol.ego_length_m / 2
    f1 = protocol.ego_box_center_ahead_m + protocol.ego_length_m / 2
    l0, l1 = -protocol.ego_width_m / 2, protocol.ego_width_m / 2
    to_idx = lambda u: (u + half - res / 2) / res  # noqa: E731
    eps = 1e-9
    return (
        int(np.ceil(to_idx(f0) - eps)) - c,
        int(np.floor(to_idx(f1) + eps)) - c,
        int(np.ceil(to_idx(l0) - eps)) - c,
        int(np.floor(to_idx(l1) + eps)) - c,
    )


def footprint_cells(point: Sequence[float], protocol: EvalProtocol) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of the footprint at one waypoint (for plots and tests), clipped into the grid."""
    (r0, r1), (c0, c1) = _footprint_ranges(np.asarray(point, np.float64).reshape(1, 1, 2), protocol)
    rows, cols = np.arange(r0[0, 0], r1[0, 0] + 1), np.arange(c0[0, 0], c1[0, 0] + 1)
    return rows, cols


def _footprint_ranges(traj: np.ndarray, protocol: EvalProtocol):
    """Inclusive row/col ranges of the footprint at every waypoint; each [N, T] int, clipped into the grid."""
    res, n = protocol.grid_resolution_m, protocol.n_cells
    fwd_lo, fwd_hi, lat_lo, lat_hi = footprint_block(protocol)
    rnd = np.floor if protocol.forward_rounding == "floor" else np.ceil
    base_r = n // 2 + rnd(traj[..., 0] / res).astype(np.int64)
    base_c = n // 2 + np.floor(traj[..., 1] / res).astype(np.int64)
    clip = lambda a: np.clip(a, 0, n - 1)  # noqa: E731  legacy: clipped, not dropped
    return (clip(base_r + fwd_lo), clip(base_r + fwd_hi)), (clip(base_c + lat_lo), clip(base_c + lat_hi))


def footprint_collides(occ: np.ndarray, traj: np.ndarray, protocol: EvalProtocol) -> np.ndarray:
    """Whether the ego footprint overlaps an occupied cell, per trajectory and step (vectorised).

    Args:
        occ: [T, n_cells, n_cells] bool occupancy of one clip's future steps.
        traj: [M, T, 2] waypoints of M trajectories for that clip (methods, GT), t0 frame.
        protocol: grid, footprint and forward rounding.

    Returns:
        [M, T] bool.
    """
    occ = np.asarray(occ, bool)
    traj = np.asarray(traj, np.float64)
    T = occ.shape[0]
    if traj.ndim != 3 or traj.shape[1] != T:
        raise ValueError(f"traj: expected [M, {T}, 2], got {traj.shape}")
    integral = np.zeros((T, occ.shape[1] + 1, occ.shape[2] + 1), np.int32)
    integral[:, 1:, 1:] = occ.cumsum(1).cumsum(2)
    (r0, r1), (c0, c1) = _footprint_ranges(traj, protocol)  # [M, T] each
    t = np.broadcast_to(np.arange(T), r0.shape)
    total = integral[t, r1 + 1, c1 + 1] - integral[t, r0, c1 + 1] - integral[t, r1 + 1, c0] + integral[t, r0, c0]
    finite = np.isfinite(traj).all(-1)
    return (total > 0) & finite


def counted_hits(pred_hit: np.ndarray, gt_hit: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Collisions that count: the prediction collides, the GT does not, and the GT step exists. [N, T] bool."""
    return np.asarray(pred_hit, bool) & ~np.asarray(gt_hit, bool) & np.asarray(valid, bool)


def grid_collisions(
    trajs: Mapping[str, np.ndarray],
    gt: np.ndarray,
    agents: Sequence[ClipAgents],
    protocol: EvalProtocol,
    include_pedestrians: bool | None = None,
    progress=None,
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Grid collisions of several methods and the GT on the same clips; each clip's grid is rasterised once.

    Args:
        trajs: method name -> [N, T, 2] predicted waypoints.
        gt: [N, T, 2] GT waypoints.
        agents: N ``ClipAgents``.
        protocol: grid, footprint, classes.
        include_pedestrians: overrides ``protocol.include_pedestrians`` when not None.
        progress: optional ``iterable -> iterable`` wrapper (``ctx.progress``).

    Returns:
        (method -> [N, T] bool raw prediction collisions, [N, T] bool GT collisions).
    """
    names = list(trajs)
    stack = np.stack([np.asarray(trajs[m], np.float64) for m in names] + [np.asarray(gt, np.float64)], 1)  # [N, M+1, T, 2]
    if len(agents) != stack.shape[0]:
        raise ValueError(f"agents: {len(agents)} clips for {stack.shape[0]} trajectories")
    peds = protocol.include_pedestrians if include_pedestrians is None else include_pedestrians
    classes = occupancy_classes(peds)
    hits = np.zeros(stack.shape[:3], bool)  # [N, M+1, T]
    it = range(len(agents)) if progress is None else progress(range(len(agents)))
    for i in it:
        steps = agents[i].select(classes)
        if not any(len(b) for b in steps):
            continue
        hits[i] = footprint_collides(occupancy(steps, protocol), stack[i], protocol)
    return {m: hits[:, j] for j, m in enumerate(names)}, hits[:, -1]


# ----------------------------------------------------------------------------------------------- exact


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


def _overlaps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Area overlap (not mere touching) of polygons a [P] with b [Q] -> [P, Q] bool."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)), bool)
    A, B = a[:, None], b[None, :]
    return shapely.intersects(A, B) & ~shapely.touches(A, B)


def exact_collisions(
    trajs: Mapping[str, np.ndarray],
    gt: np.ndarray,
    agents: Sequence[ClipAgents],
    protocol: EvalProtocol,
    include_pedestrians: bool | None = None,
    progress=None,
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Oriented-box polygon collisions (diagnostic; not comparable with published numbers).

    Same arguments and returns as ``grid_collisions``: the ego box (``protocol`` size and centre offset)
    rotated to the heading from consecutive waypoints, overlap with the oriented agent boxes at that step.
    """
    names = list(trajs)
    stack = np.stack([np.asarray(trajs[m], np.float64) for m in names] + [np.asarray(gt, np.float64)], 1)
    N, M1, T, _ = stack.shape
    peds = protocol.include_pedestrians if include_pedestrians is None else include_pedestrians
    classes = occupancy_classes(peds)
    ego = ego_boxes(stack.reshape(N * M1, T, 2), protocol.ego_length_m, protocol.ego_width_m,
                    protocol.ego_box_center_ahead_m).reshape(N, M1, T, 5)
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
            hits[i, :, t] = _overlaps(ego_polys, agent_polys).any(1) & finite
    return {m: hits[:, j] for j, m in enumerate(names)}, hits[:, -1]


# ------------------------------------------------------------------------------- object-level (reference)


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
            hit = _overlaps(shapely.polygons(box_corners(ego[i, t][None])), shapely.polygons(box_corners(grown)))[0]
            n_col[t] += hit.sum()
            n_box[t] += len(b)
    with np.errstate(invalid="ignore", divide="ignore"):
        return 100.0 * np.cumsum(n_col) / np.cumsum(n_box)
