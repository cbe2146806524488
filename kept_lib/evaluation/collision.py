"""Collision of a planned trajectory with the ground-truth future agent boxes.

Frame and conventions (docs/evaluation.md §Conventions):

- The named grid protocols (UniAD, VAD, ST-P3) score what their official code scores: each future LIDAR_TOP
  origin in the t0 LiDAR frame (x right, y forward; ``point_frame`` ``lidar``), against boxes in the frame
  their label code draws in (``grid_box_frame``: the t0 LiDAR frame of the sample's own calibration for
  UniAD and VAD, the yaw-only t0 ego frame for ST-P3); ``ClipAgents`` carries each box in those frames.
- The ``*_rear_axle`` variants, ``kept_obb`` and the object-level ratios take rear-axle waypoints and boxes
  in the t0 ego frame (x forward, y left, origin at the nuScenes ego pose, the rear axle on the ground). The
  variants use a waypoint as a displacement of the LiDAR origin placed ``protocol.lidar_ahead_m``
  (0.985793 m) ahead (exact without yaw change; in turns off by d·(cos Δψ − 1, sin Δψ)).

Three variants:

1. ``grid`` (the published numbers; planning-metrics.md §3-§4): a 200 × 200 BEV occupancy grid at 0.5 m
   (±50 m) per future step, in each protocol's own frame and axis order, reproducing its official code
   step-hit for step-hit (tests/kept_lib/evaluation/oracles/ hold numpy re-implementations of the
   official functions):

   ========== ======================== ====================== ============================ ============
   protocol   grid centre              rows                   columns                      fwd rounding
   ========== ======================== ====================== ============================ ============
   uniad      t0 LiDAR (0.986 m ahead) forward (LiDAR y)      right (LiDAR x)              floor
   vad        t0 LiDAR                 backward (image, −y)   right (LiDAR x)              ceil
   stp3       rear axle (ego frame)    forward (ego x)        left (ego y)                 floor
   ========== ======================== ====================== ============================ ============

   Box vertices snap to ``round((u + 50) / 0.5)`` in the grid frame and each polygon fills with its own
   OpenCV ``fillPoly`` call (boundary included; overlapping boxes fill their union). The ego footprint is the legacy fixed block of cells (skimage
   ``polygon`` of the 4.084 m × 1.85 m box centred ``ego_box_center_ahead_m`` = 0.5 m ahead of the point:
   8 forward × 4 lateral cells), shifted by the displacement / 0.5 m along each grid axis, added to the
   block's cell index and then truncated as the official code does (VAD's backward rows make the forward
   shift a ``ceil``), indices clipped into the grid,
   never dropped. A step counts only if the GT footprint itself is collision-free there
   (``counted_hits``). The block is asymmetric (lateral −1.0 … +0.5 m along the column axis), so the
   column direction decides which side it leans to; with ST-P3's rear-axle grid the box is effectively
   0.5 m ahead of the rear axle, with UniAD's/VAD's LiDAR grid 1.486 m.
2. ``kept_obb`` (KEPT's own metric, not a published one; columns ``ColOBB_*``): the physical ego box,
   centred ``lidar_ahead_m + ego_box_center_ahead_m`` = 1.486 m ahead of the rear axle, oriented along the
   trajectory heading (consecutive waypoints), shapely area overlap (touching is not a collision) with
   the oriented agent boxes; the same GT exclusion.
3. ``object-level cumulative ratio`` (the KEPT reference code): colliding boxes over annotated boxes,
   accumulated over steps 1..t, ego box centred on the point, 0.1 m inflation; ``authors_object_level`` is
   their ``eval_collision.py`` rule for rule (the ``kept_authors`` protocols), ``object_level_ratio`` the
   earlier approximation kept for ``object_level.parquet``.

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


# ------------------------------------------------------------------------------------------------ grid


@dataclass(frozen=True)
class GridAxes:
    """How ego-frame coordinates map to a protocol's grid indices.

    Attributes:
        row_sign: +1 when the row index grows forward (UniAD, ST-P3), -1 when it grows backward (VAD's
            image rows, forward is up).
        col_sign: +1 when the column index grows to the left (ST-P3: ego y), -1 to the right (UniAD, VAD:
            LiDAR x).
        origin_x: ego-frame x of the grid centre: the t0 LiDAR origin (UniAD, VAD) or the rear axle (ST-P3).
    """

    row_sign: int
    col_sign: int
    origin_x: float

    @staticmethod
    def of(protocol: EvalProtocol) -> GridAxes:
        return GridAxes(
            row_sign=1 if protocol.grid_rows == "forward" else -1,
            col_sign=1 if protocol.grid_cols == "left" else -1,
            origin_x=protocol.lidar_ahead_m if protocol.grid_origin == "lidar" else 0.0,
        )


def grid_signature(protocol: EvalProtocol, include_pedestrians: bool | None = None) -> tuple:
    """Everything that decides a protocol's grid hits; protocols with equal signatures share one computation."""
    fields = ("trajectory_point", "grid_rows", "grid_cols", "grid_origin", "lidar_ahead_m", "ego_box_center_ahead_m",
              "grid_resolution_m", "grid_half_extent_m", "ego_length_m", "ego_width_m")
    return tuple(getattr(protocol, f) for f in fields) + (occupancy_classes(protocol, include_pedestrians),)


def grid_box_frame(protocol: EvalProtocol) -> str:
    """The t0 frame (``BOX_FRAMES``) a protocol's grid is drawn from.

    The named protocols draw where their official label code does: UniAD and VAD in the t0 LIDAR_TOP frame
    of the sample's own calibration, ST-P3 in the t0 ego frame turned by the ego yaw only. The rear-axle
    variants keep the project's ego frame with the protocol's constant lever (``lidar_ahead_m``).
    """
    if protocol.trajectory_point == "rear_axle":
        return "ego"
    return "lidar" if protocol.grid_origin == "lidar" else "level"


def _grid_coords(xy: np.ndarray, protocol: EvalProtocol, frame: str) -> tuple[np.ndarray, np.ndarray]:
    """Coordinates [...] along the grid's row and column index directions, metres from the grid centre.

    ``xy`` [..., 2] is in ``frame``: ``lidar`` (x right, y forward: row ``row_sign·y``, column ``±x``) or an
    ego frame (``ego``, ``level``: x forward, y left: row ``row_sign·(x − origin_x)``, column ``col_sign·y``).
    """
    ax = GridAxes.of(protocol)
    if frame == "lidar":
        return ax.row_sign * xy[..., 1], (xy[..., 0] if protocol.grid_cols == "right" else -xy[..., 0])
    origin = ax.origin_x if frame == "ego" else 0.0
    return ax.row_sign * (xy[..., 0] - origin), ax.col_sign * xy[..., 1]


def rasterize_boxes(boxes: np.ndarray, protocol: EvalProtocol, frame: str = "ego") -> np.ndarray:
    """Binary BEV occupancy of agent boxes at one step, in the protocol's grid frame and axis order.

    Args:
        boxes: [M, 5] (x, y, yaw, length, width) in the t0 ``frame`` (``BOX_FRAMES``; ``ego``: the rear-axle
            mapping with the protocol's constant lever).
        protocol: grid (resolution, half extent) and axes (``GridAxes``).
        frame: the frame of ``boxes``.

    Returns:
        [n_cells, n_cells] bool ``occ[row, col]``: row index ``round((u_row + half) / res)``, column
        ``round((u_col + half) / res)`` at the vertices (``_grid_coords``; numpy's round half to even, in the
        official label code's order of operations, ``_vertex_index``), each polygon filled by its own
        ``cv2.fillPoly`` call with its boundary, so overlapping boxes fill their union.
    """
    n, res, half = protocol.n_cells, protocol.grid_resolution_m, protocol.grid_half_extent_m
    occ = np.zeros((n, n), np.uint8)
    if len(boxes):
        row_u, col_u = _grid_coords(box_corners(boxes), protocol, frame)  # [M, 4] each
        rows, cols = _vertex_index(row_u, res, half), _vertex_index(col_u, res, half)
        # OpenCV points are (x = column, y = row). One polygon per call, as the official label code: a
        # single call with several polygons fills even-odd, leaving the overlap of two boxes empty.
        for poly in np.stack([cols, rows], -1).astype(np.int32):
            cv2.fillPoly(occ, [np.ascontiguousarray(poly)], 1)
    return occ.astype(bool)


def _vertex_index(u: np.ndarray, res: float, half: float) -> np.ndarray:
    """Grid index of a box vertex at coordinate ``u``: the official label code's ``round((u - start + res/2) / res)``
    with ``start = -half + res/2`` the first cell's centre, in that order of operations (numpy's round half
    to even), so a vertex within an ulp of a half-cell rounds as theirs does."""
    start = -half + res / 2.0
    return np.round((u - start + res / 2.0) / res)


def occupancy(agent_steps: Sequence[np.ndarray], protocol: EvalProtocol, frame: str = "ego") -> np.ndarray:
    """Occupancy grids of one clip's future steps: [T, n_cells, n_cells] bool from T arrays [M_t, 5] in ``frame``."""
    return np.stack([rasterize_boxes(b, protocol, frame) for b in agent_steps])


def footprint_block(protocol: EvalProtocol) -> tuple[int, int, int, int]:
    """The legacy ego footprint as a block of cell offsets from the grid centre cell, forward-positive.

    The box (``ego_length_m`` × ``ego_width_m``, centred ``ego_box_center_ahead_m`` ahead of the point) is
    placed at the grid origin; its corners map to fractional indices ``(c + half - res/2) / res`` and the
    integer indices inside or on the polygon are kept (skimage ``polygon``). With the legacy 0.5 m offset
    this is the 8 × 4 = 32-cell block, forward -3..+4, lateral -2..+1 (planning-metrics.md §4.1).

    Returns:
        (fwd_lo, fwd_hi, lat_lo, lat_hi), inclusive, relative to cell ``n_cells // 2``; lateral counts along
        the protocol's column direction.
    """
    res, half, c = protocol.grid_resolution_m, protocol.grid_half_extent_m, protocol.n_cells // 2
    f0 = protocol.ego_box_center_ahead_m - protocol.ego_length_m / 2
    f1 = protocol.ego_box_center_ahead_m + protocol.ego_length_m / 2
    l0, l1 = -protocol.ego_width_m / 2, protocol.ego_width_m / 2
    to_idx = lambda u: (u + half - res / 2) / res  # noqa: E731
    eps = 1e-12  # skimage's vertex tolerance
    return (
        int(np.ceil(to_idx(f0) - eps)) - c,
        int(np.floor(to_idx(f1) + eps)) - c,
        int(np.ceil(to_idx(l0) - eps)) - c,
        int(np.floor(to_idx(l1) + eps)) - c,
    )


def grid_points(traj: np.ndarray, protocol: EvalProtocol, frame: str = "ego") -> np.ndarray:
    """Waypoints as the official code places the footprint: [..., 2] (forward, column-direction) displacements.

    ``frame`` ``ego``: rear-axle waypoints in the t0 ego frame, moved as a displacement (x, col_sign·y) (the
    rear-axle variants). ``lidar``: LIDAR_TOP origins in the t0 LiDAR frame (x right, y forward), the named
    protocols' points: forward y, column x (UniAD, VAD) or −x (ST-P3, whose ``evaluate_coll`` negates x
    onto its ego-frame grid, the displacement drawn from the rear axle).
    """
    traj = np.asarray(traj, np.float64)
    if frame == "lidar":
        return np.stack([traj[..., 1], traj[..., 0] if protocol.grid_cols == "right" else -traj[..., 0]], -1)
    return np.stack([traj[..., 0], GridAxes.of(protocol).col_sign * traj[..., 1]], -1)


def footprint_cells(point: Sequence[float], protocol: EvalProtocol, frame: str = "ego") -> tuple[np.ndarray, np.ndarray]:
    """Grid rows and columns of the footprint at one waypoint (for plots and tests), clipped into the grid."""
    rows, cols = _footprint_indices(grid_points(np.asarray(point, np.float64).reshape(1, 1, 2), protocol, frame), protocol)
    return np.unique(rows[0, 0]), np.unique(cols[0, 0])


def _footprint_indices(traj: np.ndarray, protocol: EvalProtocol) -> tuple[np.ndarray, np.ndarray]:
    """Row and column index of every footprint cell at every waypoint, clipped into the grid.

    The waypoint is a (forward, column-direction) displacement from the grid origin (``grid_points``).
    Forward: cell ``trunc(x / res + (centre + block))``; on a backward row axis (VAD)
    ``trunc(n - (x / res + (centre + block)))``, which is a ``ceil`` of the shift. Lateral:
    ``trunc(c / res + (centre + block))`` (c: the column-direction displacement). That is the official order of operations (add, then
    truncate), which differs from flooring first only within an ulp of a cell boundary. Each cell is clipped
    into ``[0, n - 1]`` (legacy: an off-grid footprint lands on the border cells, it is never dropped).

    Args:
        traj: [..., 2] finite waypoints.

    Returns:
        (rows, cols), each [..., F·L] int64 for the F × L cells of the block.
    """
    res, n = protocol.grid_resolution_m, protocol.n_cells
    ax = GridAxes.of(protocol)
    c = n // 2
    fwd_lo, fwd_hi, lat_lo, lat_hi = footprint_block(protocol)
    fwd, lat = np.meshgrid(np.arange(fwd_lo, fwd_hi + 1), np.arange(lat_lo, lat_hi + 1), indexing="ij")
    fwd, lat = (c + fwd.ravel()).astype(np.float64), (c + lat.ravel()).astype(np.float64)  # [F·L] absolute cells
    # The official order: the displacement in cells plus the block's cell index, then truncation
    # (``astype(int)``). Flooring first and adding after decides a point 1 ulp below a boundary differently:
    # 15.999999999999998 + 97 rounds to 113.0 before the truncation.
    u = traj[..., 0][..., None] / res + fwd
    rows = np.trunc(u) if ax.row_sign > 0 else np.trunc(n - u)
    cols = np.trunc(traj[..., 1][..., None] / res + lat)
    # Clipping in float first keeps far-off points out of int64 overflow; values are whole numbers by then.
    return np.clip(rows, 0, n - 1).astype(np.int64), np.clip(cols, 0, n - 1).astype(np.int64)


def footprint_collides(occ: np.ndarray, traj: np.ndarray, protocol: EvalProtocol, frame: str = "ego") -> np.ndarray:
    """Whether the ego footprint overlaps an occupied cell, per trajectory and step (vectorised).

    Args:
        occ: [T, n_cells, n_cells] bool occupancy of one clip's future steps (``occupancy``).
        traj: [M, T, 2] waypoints of M trajectories for that clip (methods, GT) in ``frame`` (``grid_points``).
        protocol: grid axes and footprint.
        frame: ``ego`` (rear-axle displacements) or ``lidar`` (LIDAR_TOP origins in the t0 LiDAR frame).

    Returns:
        [M, T] bool; False where a waypoint is not finite.
    """
    occ = np.asarray(occ, bool)
    traj = np.asarray(traj, np.float64)
    T = occ.shape[0]
    if traj.ndim != 3 or traj.shape[1] != T:
        raise ValueError(f"traj: expected [M, {T}, 2], got {traj.shape}")
    finite = np.isfinite(traj).all(-1)
    rows, cols = _footprint_indices(grid_points(np.where(finite[..., None], traj, 0.0), protocol, frame), protocol)  # [M, T, F·L]
    steps = np.arange(T)[None, :, None]
    return occ[steps, rows, cols].any(-1) & finite


def counted_hits(pred_hit: np.ndarray, gt_hit: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Collisions that count: the prediction collides, the GT does not, and the GT step exists. [N, T] bool.

    A missing GT step is excluded like a colliding one: UniAD gives it an all-255 (ignore) map, so its GT
    footprint always "collides".
    """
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
        trajs: method name -> [N, T, 2] predicted points in the protocol's point frame
            (``point_frame``: the t0 LiDAR frame's future LiDAR origins for the named protocols, rear-axle
            waypoints in the t0 ego frame for the ``*_rear_axle`` variants).
        gt: [N, T, 2] GT points in the same frame (NaN where invalid).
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
    classes = occupancy_classes(protocol, include_pedestrians)
    box_frame, frame = grid_box_frame(protocol), point_frame(protocol)
    hits = np.zeros(stack.shape[:3], bool)  # [N, M+1, T]
    it = range(len(agents)) if progress is None else progress(range(len(agents)))
    for i in it:
        steps = agents[i].select(classes, box_frame)
        if not any(len(b) for b in steps):
            continue
        hits[i] = footprint_collides(occupancy(steps, protocol, box_frame), stack[i], protocol, frame)
    return {m: hits[:, j] for j, m in enumerate(names)}, hits[:, -1]


def point_frame(protocol: EvalProtocol) -> str:
    """The frame of the points a protocol scores (L2 and grid): ``lidar`` (each future LIDAR_TOP origin, or UniAD's
    point just below it, in the t0 LiDAR frame, x right, y forward: UniAD, VAD, ST-P3) or ``ego`` (the rear-axle
    waypoint, t0 ego frame)."""
    return "ego" if protocol.trajectory_point == "rear_axle" else "lidar"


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
