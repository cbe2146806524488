"""Trajectory baselines scored beside KEPT: the analytic ones, and what every baseline reads.

All baselines predict 6 waypoints (0.5 … 3.0 s) in the t0 ego frame (x forward, y left, m):

- ``stay_still``: every waypoint at the origin.
- ``constant_velocity_current_speed``: the t0 speed (ego status) along the t0 heading (+x): x_t = v·t, y_t = 0.
- ``constant_velocity_last_displacement``: the last history displacement (t0-0.5 s → t0, a 2-D vector in
  the t0 frame) repeated every 0.5 s: (x, y)_k = k·d. Reads past positions only (no ego status); it is also
  predict's ``on_failure`` fallback.
- ``constant_velocity_yaw_rate`` (CTRV): speed and yaw rate held; x = v/ω·sin ωt, y = v/ω·(1 − cos ωt).
- ``ego_mlp`` (AD-MLP style, uses ego status): MLP on the past trajectory, past speeds and the ego status
  (speed, forward/left acceleration, yaw rate) → the 6 future waypoints; trained with an L1 loss on the
  finetune subset; weights as safetensors (``kept_lib.evaluation.mlp_baseline``).
- ``traj_mlp`` (no ego status): the same MLP on the past trajectory only (AD-MLP's "past trajectory only").
- ``retrieval_top1`` / ``retrieval_mean_topk``: the future of the nearest knowledge-base clip, or the mean
  of the K nearest (retrieve artifact; no neighbour comes from the query's own scene).

Pure numpy. ``baseline_predictions`` predicts every configured baseline of a subset; the stage entry point
is ``kept_lib.evaluation.stage.run_baselines_stage``.
"""

from __future__ import annotations

import numpy as np

from kept_lib.dataset.constants import FUTURE_TIMES_S
from kept_lib.input_protocol import INPUT_PROTOCOLS

TIMES_S = np.asarray(FUTURE_TIMES_S)  # [6] waypoint times, s
BASELINE_INPUTS = {
    "stay_still": "no_command",  # reads nothing
    "constant_velocity_current_speed": "ego_no_command",  # t0 speed
    "constant_velocity_last_displacement": "no_command",  # past positions t0-0.5, t0
    "constant_velocity_yaw_rate": "ego_no_command",  # t0 speed and yaw rate
    "ego_mlp": "ego_no_command",  # past trajectory, past speeds, t0 ego status
    "traj_mlp": "no_command",  # past trajectory only
    "retrieval_top1": "no_command",  # the front frames (through the encoder)
    "retrieval_mean_topk": "no_command",
}
"""The input protocol (``kept_lib.input_protocol``) of what each baseline reads; none reads the command."""
USES_EGO_STATUS = {m: INPUT_PROTOCOLS[p].ego_status for m, p in BASELINE_INPUTS.items()}
"""Whether each baseline reads the t0 ego status (v, a, yaw rate); the table's ego-status column (``*``)."""


# --------------------------------------------------------------------------------- analytic baselines


def stay_still(n: int) -> np.ndarray:
    """[n, 6, 2] zeros."""
    return np.zeros((n, 6, 2))


def constant_velocity_current_speed(speed: np.ndarray) -> np.ndarray:
    """The t0 speed held along the t0 heading (+x): x_t = v·t, y_t = 0 (reads the ego status).

    Args:
        speed: [N] m/s at t0 (``speed_mps``).

    Returns:
        [N, 6, 2] waypoints.
    """
    speed = np.asarray(speed, np.float64)
    return np.stack([speed[:, None] * TIMES_S, np.zeros((len(speed), 6))], -1)


def constant_velocity_last_displacement(hist_x: np.ndarray, hist_y: np.ndarray) -> np.ndarray:
    """The last history displacement (t0-0.5 s → t0) repeated at every 0.5 s step (reads past positions only).

    The displacement is the 2-D vector from the t0-0.5 s pose to the origin in the t0 frame, so a car
    that was drifting sideways keeps drifting; a standing car stays standing.

    Args:
        hist_x, hist_y: [N, 7] past positions t0-3.0 … t0 in the t0 frame (the last is the origin), or [7].

    Returns:
        [N, 6, 2] waypoints (``[6, 2]`` for one [7] history).
    """
    hx, hy = np.asarray(hist_x, np.float64), np.asarray(hist_y, np.float64)
    one = hx.ndim == 1
    hx, hy = np.atleast_2d(hx), np.atleast_2d(hy)
    d = np.stack([hx[:, -1] - hx[:, -2], hy[:, -1] - hy[:, -2]], -1)  # [N, 2] metres per 0.5 s step
    out = np.arange(1, 7)[None, :, None] * d[:, None, :]  # [N, 6, 2]
    return out[0] if one else out


def constant_velocity_yaw_rate(speed: np.ndarray, yaw_rate: np.ndarray, eps: float = 1e-3) -> np.ndarray:
    """Constant speed and yaw rate (CTRV) from the t0 pose; straight CV where |yaw rate| < eps.

    Args:
        speed: [N] m/s.
        yaw_rate: [N] rad/s, positive = turning left.
        eps: rad/s threshold for the straight-line limit.

    Returns:
        [N, 6, 2] waypoints.
    """
    v = np.asarray(speed, np.float64)[:, None]
    w = np.asarray(yaw_rate, np.float64)[:, None]
    t = TIMES_S[None]
    turning = np.abs(w) >= eps
    w_safe = np.where(turning, w, 1.0)
    x = np.where(turning, v / w_safe * np.sin(w_safe * t), v * t)
    y = np.where(turning, v / w_safe * (1 - np.cos(w_safe * t)), 0.0)
    return np.stack([x, y], -1)


def retrieval_mean(neigh_x: np.ndarray, neigh_y: np.ndarray, k: int | None) -> np.ndarray:
    """Mean future of the top-``k`` neighbours (k = 1: the top-1 neighbour's future).

    Args:
        neigh_x, neigh_y: [N, K, 6] neighbour futures (best first).
        k: neighbours to average; None: all K.

    Returns:
        [N, 6, 2].
    """
    k = neigh_x.shape[1] if k is None else min(k, neigh_x.shape[1])
    return np.stack([neigh_x[:, :k].mean(1), neigh_y[:, :k].mean(1)], -1)
