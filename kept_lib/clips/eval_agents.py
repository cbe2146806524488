"""Rows of ``eval_agents.parquet``: the annotated agents at each valid future keyframe of each clip, in the
clip's t0 ego frame (the boxes the collision metric checks the planned trajectory against)."""

from __future__ import annotations

import numpy as np

from kept_lib.clips.geometry import to_frame
from kept_lib.clips.tables import Annotations, Keyframes, gather_annotations


def eval_agent_columns(kf: Keyframes, ann: Annotations, clip_id: np.ndarray, g: np.ndarray, win: np.ndarray,
                       fut_valid: np.ndarray, h: int) -> dict[str, np.ndarray]:
    """Annotated agents at each valid future keyframe of each clip, in the clip's t0 ego frame.

    Args:
        kf, ann: keyframe and annotation indices.
        clip_id: ``(M,)`` clip ids; g: ``(M,)`` t0 keyframes; win: ``(M, 13)`` windows;
        fut_valid: ``(M, 6)``; h: history length (window column of t0).

    Returns:
        Column dict of the eval_agents schema.
    """
    m_idx, step0 = np.nonzero(fut_valid)  # (P,) pairs clip x future step
    q, a = gather_annotations(ann, win[m_idx, h + 1 + step0])
    m = m_idx[q]
    rot0 = kf.rotation[g[m]]
    center = to_frame(ann.translation[a][:, None, :], kf.translation[g[m]], rot0)[:, 0]
    heading = np.einsum("aji,aj->ai", rot0, ann.rotation[a][:, :, 0])  # box x axis in the t0 frame
    return {
        "clip_id": clip_id[m],
        "step": (step0[q] + 1).astype(np.int8),
        "instance_token": ann.instance_token[a],
        "category": ann.category[a],
        "x": center[:, 0],
        "y": center[:, 1],
        "width": ann.size[a, 0],
        "length": ann.size[a, 1],
        "yaw": np.arctan2(heading[:, 1], heading[:, 0]),
    }
