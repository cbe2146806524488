"""Scoring methods on one sample set: L2 and collision under every protocol, and the object-level ratio."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from kept_lib.evaluation.collision import counted_hits, point_frame
from kept_lib.evaluation.collision_grid import grid_collisions, grid_signature
from kept_lib.evaluation.collision_obb import obb_collisions
from kept_lib.evaluation.collision_object_level import authors_object_level, cumulative_ratio, object_level_ratio
from kept_lib.evaluation.config import EvalProtocol
from kept_lib.evaluation.metrics import HORIZONS_S, l2_per_step, score_protocol

EXACT_KEYS = ("1s", "2s", "3s", "avg")


def lidar_points(preds: dict[str, np.ndarray], translation: np.ndarray, rotation: np.ndarray) -> dict[str, np.ndarray]:
    """Every method's rear-axle waypoints as future LIDAR_TOP origins in each clip's t0 LiDAR frame.

    Args:
        preds: method -> [N, 6, 2] (t0 ego frame). translation: [N, 3], rotation: [N, 3, 3] each clip's t0
            LIDAR_TOP calibration (sensor → ego).

    Returns:
        method -> [N, 6, 2] (x right, y forward), by ``planner_frames.ego_to_lidar`` (heading from the chords).
    """
    from kept_lib.evaluation.planner_frames import ego_to_lidar

    return {m: np.stack([ego_to_lidar(p[i], translation[i], rotation[i]) for i in range(len(p))]) if len(p)
            else np.zeros((0, 6, 2)) for m, p in preds.items()}


def score_methods(
    preds: dict[str, np.ndarray],
    gt: np.ndarray,
    valid: np.ndarray,
    agents: list,
    protocols: list[EvalProtocol],
    include_pedestrians: bool | None = None,
    exact: bool = True,
    progress=None,
    lidar: tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]] | None = None,
    lidar_preds: dict[str, np.ndarray] | None = None,
) -> dict[str, Any]:
    """Score every method under every protocol on one sample set.

    Each protocol scores its own points (``collision.point_frame``): the named UniAD / VAD / ST-P3 protocols
    the future LIDAR_TOP origins in the t0 LiDAR frame (the GT's from the clips, a method's through
    ``lidar_points``), the ``*_rear_axle`` variants and ``kept_authors`` the rear-axle waypoints.

    Args:
        preds: method -> [N, 6, 2] (failures already replaced), rear-axle waypoints in the t0 ego frame.
        gt: [N, 6, 2] rear-axle GT. valid: [N, 6]. agents: N ``ClipAgents``.
        protocols: frozen protocols to score under.
        include_pedestrians: occupancy override (None: each protocol's own classes).
        exact: also compute ``kept_obb``, KEPT's own oriented-box polygon variant (``ColOBB_*``).
        lidar: (t0 LIDAR_TOP translation [N, 3], rotation [N, 3, 3], trajectory_point -> GT points [N, 6, 2])
            (``data.load_lidar_frames``); needed by the LiDAR-frame protocols.
        lidar_preds: method -> [N, 6, 2] LiDAR-frame points to score instead of converting ``preds`` (a
            planner's own LiDAR-frame output, ``kept score --frame lidar``).

    Returns:
        ``{"err": method -> [N,6] rear-axle L2, "err_by": (protocol, method) -> [N,6] L2 on the protocol's
        points, "grid": (protocol, method) -> (raw hits, gt hits) for grid protocols, "object_level":
        (protocol, method) -> (colliding, annotated) box counts [N,6], "exact": ..., "rows": [...]}``
    """
    err = {m: l2_per_step(p, gt, valid) for m, p in preds.items()}
    # trajectory_point -> (method points, GT points, method L2 on them); a method's LiDAR-frame point is one for
    # both LiDAR kinds (a planner outputs one point), only the GT differs (UniAD's sits 0.78 m lower)
    points: dict[str, tuple[dict[str, np.ndarray], np.ndarray, dict[str, np.ndarray]]] = {"rear_axle": (preds, gt, err)}
    if any(point_frame(p) == "lidar" for p in protocols):
        if lidar is None:
            raise ValueError("score_methods: the LiDAR-frame protocols need lidar=(translation, rotation, gt points)")
        lp = lidar_points({m: p for m, p in preds.items() if m not in (lidar_preds or {})}, lidar[0], lidar[1])
        lp.update({m: np.asarray(lidar_preds[m], np.float64) for m in preds if m in (lidar_preds or {})})
        for kind in {p.trajectory_point for p in protocols if point_frame(p) == "lidar"}:
            points[kind] = (lp, lidar[2][kind], {m: l2_per_step(p, lidar[2][kind], valid) for m, p in lp.items()})
    grid_cache: dict[tuple, tuple] = {}
    exact_cache: dict[tuple, tuple] = {}
    rows, grid_hits, exact_hits, err_by, object_level = [], {}, {}, {}, {}
    for proto in protocols:
        peds = proto.include_pedestrians if include_pedestrians is None else include_pedestrians
        p_preds, p_gt, p_err = points[proto.trajectory_point]
        raw = gt_hit = ex_raw = ex_gt = None
        if proto.collision_metric == "grid":
            gkey = grid_signature(proto, include_pedestrians)
            if gkey not in grid_cache:
                grid_cache[gkey] = grid_collisions(p_preds, p_gt, agents, proto, peds, progress)
            raw, gt_hit = grid_cache[gkey]
            if exact:
                ekey = (gkey[-1], proto.lidar_ahead_m, proto.ego_box_center_ahead_m, proto.ego_length_m, proto.ego_width_m)
                if ekey not in exact_cache:
                    exact_cache[ekey] = obb_collisions(preds, gt, agents, proto, peds, progress)
                ex_raw, ex_gt = exact_cache[ekey]
        for m in preds:
            err_by[(proto.name, m)] = p_err[m]
            if proto.collision_metric == "object_level":
                counts = authors_object_level(p_preds[m], agents, valid, proto)
                object_level[(proto.name, m)] = counts
                s = score_protocol(p_err[m], valid, proto, col_per_step=cumulative_ratio(*counts))
            else:
                s = score_protocol(p_err[m], valid, proto, counted_hits(raw[m], gt_hit, valid))
                grid_hits[(proto.name, m)] = (raw[m], gt_hit)
            row = {"protocol": proto.name, "horizon_mode": proto.horizon_mode, "method": m,
                   "include_pedestrians": bool(peds), **s}
            if exact:
                if ex_raw is None:  # kept_obb is a grid protocols' companion; the authors' protocol has none
                    row.update({f"ColOBB_{k}": float("nan") for k in EXACT_KEYS})
                else:
                    se = score_protocol(err[m], valid, proto, counted_hits(ex_raw[m], ex_gt, valid))
                    row.update({f"ColOBB_{k}": se[f"Col_{k}"] for k in EXACT_KEYS})
                    exact_hits[(proto.name, m)] = (ex_raw[m], ex_gt)
            rows.append(row)
    return {"err": err, "err_by": err_by, "grid": grid_hits, "object_level": object_level, "exact": exact_hits,
            "rows": rows}


def object_level_frame(preds: dict[str, np.ndarray], agents: list, valid: np.ndarray, categories,
                       inflate_m: float) -> pd.DataFrame:
    """``object_level.parquet``: the KEPT reference code's object-level cumulative ratio per method.

    Args:
        preds: method -> [N, 6, 2]. agents: N ``ClipAgents``. valid: [N, 6].
        categories: the agent categories counted. inflate_m: box inflation (m).

    Returns:
        One row per method: ``ObjRatio_{1,2,3}s``, ``ObjRatio_avg`` and the 6 ``per_step`` ratios.
    """
    rows = []
    for m, p in preds.items():
        r = object_level_ratio(p, agents, categories, inflate=inflate_m, valid=valid)
        rows.append({"method": m, **{f"ObjRatio_{k}s": float(r[2 * k - 1]) for k in HORIZONS_S},
                     "ObjRatio_avg": float(np.nanmean([r[2 * k - 1] for k in HORIZONS_S])),
                     "per_step": [float(x) for x in r]})
    return pd.DataFrame(rows)
