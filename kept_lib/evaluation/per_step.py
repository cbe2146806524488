"""The per-step and per-sample frames of an evaluation: the vectors every protocol's table derives from."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from kept_lib.evaluation.collision import counted_hits
from kept_lib.evaluation.collision_object_level import cumulative_ratio
from kept_lib.evaluation.config import EvalProtocol
from kept_lib.evaluation.metrics import per_step_mean, protocol_step_means, sample_filter_mask


def per_step_frame(scores: dict[str, Any], valid: np.ndarray, protocols: list[EvalProtocol],
                   methods: list[str]) -> pd.DataFrame:
    """``per_step.parquet``: per protocol, method and 0.5 s step, the mean L2, collision and GT collision.

    L2 is on the protocol's own points with its denominator (``metrics.protocol_step_means``); for an
    ``object_level`` protocol Col is the cumulative box ratio at that step and gt_col is NaN (no GT exclusion).

    Args:
        scores: ``scoring.score_methods`` output. valid: [N, 6] GT validity.
        protocols: the scored protocols; each row is on that protocol's sample set (its sample filter).
        methods: the scored methods, in table order.

    Returns:
        Columns protocol, method, step (1..6), time_s, L2 (m), Col and gt_col (%), n_samples.
    """
    per_step = []
    for proto in protocols:
        keep_p = sample_filter_mask(valid, proto.sample_filter)  # the table's sample set for this protocol
        for m in methods:
            L = protocol_step_means(scores["err_by"][(proto.name, m)], valid, proto)
            if proto.collision_metric == "object_level":
                C, G = cumulative_ratio(*scores["object_level"][(proto.name, m)]), np.full(6, np.nan)
            else:
                raw, g = scores["grid"][(proto.name, m)]
                hit = counted_hits(raw, g, valid)[keep_p]
                C = per_step_mean(hit.astype(float), valid[keep_p])
                G = per_step_mean(g[keep_p].astype(float), valid[keep_p])
            for t in range(6):
                per_step.append({"protocol": proto.name, "method": m, "step": t + 1, "time_s": 0.5 * (t + 1),
                                 "L2": float(L[t]), "Col": 100 * float(C[t]), "gt_col": 100 * float(G[t]),
                                 "n_samples": int(keep_p.sum())})
    return pd.DataFrame(per_step)


def per_sample_frame(scores: dict[str, Any], ids: list[str], valid: np.ndarray, protocol: str,
                     methods: list[str]) -> pd.DataFrame:
    """``per_sample.parquet``: per clip, method and step under ``protocol``: L2, raw collision, GT collision.

    Args:
        scores: ``scoring.score_methods`` output. ids: the N scored clip ids. valid: [N, 6].
        protocol: a grid protocol whose hits and L2 (on its own points) are written (evaluate: the first
            configured grid protocol).
        methods: the scored methods.
    """
    per_sample = []
    for m in methods:
        raw, g = scores["grid"][(protocol, m)]
        err = scores["err_by"][(protocol, m)]
        for t in range(6):
            per_sample.append(pd.DataFrame({"clip_id": ids, "method": m, "protocol": protocol, "step": t + 1, "l2": err[:, t],
                                            "col": raw[:, t], "gt_col": g[:, t], "valid": valid[:, t]}))
    return pd.concat(per_sample, ignore_index=True)
