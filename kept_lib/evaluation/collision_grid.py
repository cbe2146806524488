"""The ``grid`` collision of the named protocols and their ``*_rear_axle`` variants (the published numbers;
planning-metrics.md §3-§4). Frames and conventions: ``kept_lib.evaluation.collision``.

A 200 × 200 BEV occupancy grid at 0.5 m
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

Pure numpy plus OpenCV's ``fillPoly`` for rasterisation (brought by the nuscenes-devkit).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from kept_lib.evaluation.collision import ClipAgents, box_corners, occupancy_classes, point_frame
from kept_lib.evaluation.config import EvalProtocol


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
