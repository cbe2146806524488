"""Scoring methods on one sample set: L2 and collision under every protocol, and the object-level ratio."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from kept_lib.evaluation.collision import (
    counted_hits,
    grid_collisions,
    grid_signature,
    obb_collisions,
    object_level_ratio,
)
from kept_lib.evaluation.config import EvalProtocol
from kept_lib.evaluation.metrics import HORIZONS_S, l2_per_step, score_protocol


def score_methods(
    preds: dict[str, np.ndarray],
    gt: np.ndarray,
    valid: np.ndarray,
    agents: list,
    protocols: list[EvalProtocol],
    include_pedestrians: bool | None = None,
    exact: bool = True,
    progress=None,
) -> dict[str, Any]:
    """Score every method under every protocol on one sample set.

    Args:
        preds: method -> [N, 6, 2] (failures already replaced).
        gt: [N, 6, 2]. valid: [N, 6]. agents: N ``ClipAgents``.
        protocols: frozen protocols to score under.
        include_pedestrians: occupancy override (None: each protocol's own classes).
        exact: also compute ``kept_obb``, KEPT's own oriented-box polygon variant (``ColOBB_*``).

    Returns:
        ``{"err": method -> [N,6], "grid": (protocol, method) -> (raw hits, gt hits), "exact": ..., "rows": [...]}``
    """
    err = {m: l2_per_step(p, gt, valid) for m, p in preds.items()}
    grid_cache: dict[tuple, tuple] = {}
    exact_cache: dict[tuple, tuple] = {}
    rows, grid_hits, exact_hits = [], {}, {}
    for proto in protocols:
        peds = proto.include_pedestrians if include_pedestrians is None else include_pedestrians
        gkey = grid_signature(proto, include_pedestrians)
        if gkey not in grid_cache:
            grid_cache[gkey] = grid_collisions(preds, gt, agents, proto, peds, progress)
        raw, gt_hit = grid_cache[gkey]
        ex_raw = ex_gt = None
        if exact:
            ekey = (gkey[-1], proto.lidar_ahead_m, proto.ego_box_center_ahead_m, proto.ego_length_m, proto.ego_width_m)
            if ekey not in exact_cache:
                exact_cache[ekey] = obb_collisions(preds, gt, agents, proto, peds, progress)
            ex_raw, ex_gt = exact_cache[ekey]
        for m in preds:
            hit = counted_hits(raw[m], gt_hit, valid)
            s = score_protocol(err[m], valid, proto, hit)
            row = {"protocol": proto.name, "horizon_mode": proto.horizon_mode, "method": m,
                   "include_pedestrians": bool(peds), **s}
            if exact:
                se = score_protocol(err[m], valid, proto, counted_hits(ex_raw[m], ex_gt, valid))
                row.update({f"ColOBB_{k}": se[f"Col_{k}"] for k in ("1s", "2s", "3s", "avg")})
            rows.append(row)
            grid_hits[(proto.name, m)] = (raw[m], gt_hit)
            if exact:
                exact_hits[(proto.name, m)] = (ex_raw[m], ex_gt)
    return {"err": err, "grid": grid_hits, "exact": exact_hits, "rows": rows}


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
