"""Every configured non-learned baseline's predictions of one clips subset, and the baselines artifact's
``predictions/<method>.parquet`` table (the MLPs are in ``mlp_baseline``)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from kept_lib.evaluation import data as D
from kept_lib.evaluation.baselines import (
    constant_velocity_current_speed,
    constant_velocity_last_displacement,
    constant_velocity_yaw_rate,
    retrieval_mean,
    stay_still,
)

RETRIEVAL_METHODS = ("retrieval_top1", "retrieval_mean_topk")  # the baselines that read the retrieve artifact


def analytic_predictions(clips: pd.DataFrame, methods, yaw_rate_eps: float, where: str) -> dict[str, np.ndarray]:
    """The analytic baselines among ``methods`` on one subset.

    Args:
        clips: the subset's clips (``speed_mps``, ``yaw_rate``, ``hist_x``, ``hist_y``).
        methods: the configured baselines (others are ignored).
        yaw_rate_eps: rad/s below which CTRV goes straight. where: the clips file, for error messages.

    Returns:
        method -> [N, 6, 2], for each of stay_still / constant_velocity_* in ``methods``.
    """
    n = len(clips)
    speed = clips["speed_mps"].to_numpy(np.float64)
    out: dict[str, np.ndarray] = {}
    if "stay_still" in methods:
        out["stay_still"] = stay_still(n)
    if "constant_velocity_current_speed" in methods:
        out["constant_velocity_current_speed"] = constant_velocity_current_speed(speed)
    if "constant_velocity_last_displacement" in methods:
        out["constant_velocity_last_displacement"] = constant_velocity_last_displacement(
            D.list_column(clips, "hist_x", 7, where), D.list_column(clips, "hist_y", 7, where))
    if "constant_velocity_yaw_rate" in methods:
        out["constant_velocity_yaw_rate"] = constant_velocity_yaw_rate(
            speed, clips["yaw_rate"].to_numpy(np.float64), yaw_rate_eps)
    return out


def retrieval_predictions(neigh_x: np.ndarray, neigh_y: np.ndarray, methods,
                          mean_k: int | None) -> tuple[dict[str, np.ndarray], int | None]:
    """The retrieval baselines among ``methods`` from the neighbours' futures.

    Args:
        neigh_x, neigh_y: [N, K, 6] neighbour futures, best first (``data.neighbour_futures``).
        methods: the configured baselines. mean_k: neighbours ``retrieval_mean_topk`` averages (None: all K).

    Returns:
        (method -> [N, 6, 2], the K ``retrieval_mean_topk`` averaged, or None when it is not configured).
    """
    out: dict[str, np.ndarray] = {}
    k = None
    if "retrieval_top1" in methods:
        out["retrieval_top1"] = retrieval_mean(neigh_x, neigh_y, 1)
    if "retrieval_mean_topk" in methods:
        k = neigh_x.shape[1] if mean_k is None else min(mean_k, neigh_x.shape[1])
        out["retrieval_mean_topk"] = retrieval_mean(neigh_x, neigh_y, k)
    return out, k


def predictions_table(clip_ids: dict[str, np.ndarray], by_subset: dict[str, np.ndarray]) -> pd.DataFrame:
    """``predictions/<method>.parquet``: clip_id, subset, pred_x, pred_y (list[6]) of every subset.

    Args:
        clip_ids: subset -> its clip ids. by_subset: subset -> the method's [N, 6, 2] predictions.
    """
    frames = []
    for s, p in by_subset.items():
        frames.append(pd.DataFrame({
            "clip_id": clip_ids[s],
            "subset": s,
            "pred_x": [row.tolist() for row in p[..., 0]],
            "pred_y": [row.tolist() for row in p[..., 1]],
        }))
    return pd.concat(frames, ignore_index=True)
