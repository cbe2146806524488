"""Open-loop planning metrics: per-step L2, per-step collision means, NoAvg / TemAvg horizon reduction.

Pure numpy. Shapes: ``N`` samples (clips), ``T = 6`` future waypoints at 0.5 … 3.0 s, ``2`` = (x forward,
y left) in the t0 ego frame, metres. Horizon k s ∈ {1, 2, 3} is waypoint 2k (1-based).

The per-step vectors L̄_t and C̄_t are primary; both protocols derive from them
(reference/planning-metrics.md §2, §4, §5):

- NoAvg (UniAD):  X@k = X̄_{2k}
- TemAvg (ST-P3, VAD, AD-MLP):  X@k = mean(X̄_1 … X̄_{2k})
- Avg column: the mean of the three horizons.

Masking (UniAD): a missing GT step contributes 0 to the numerator and still 1 to the denominator.
"""

from __future__ import annotations

import numpy as np

from kept_lib.evaluation.config import EvalProtocol

N_STEPS = 6  # future waypoints
STEP_S = 0.5  # seconds between waypoints
HORIZONS_S = (1, 2, 3)  # reported horizons; horizon k is waypoint 2k


def _check_traj(name: str, a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 3 or a.shape[2] != 2:
        raise ValueError(f"{name}: expected shape [num_samples, horizon, 2], got {a.shape}")
    return a


def l2_per_step(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Euclidean error per sample and waypoint.

    Args:
        pred: predicted waypoints, [num_samples, horizon, 2] (x, y), metres.
        gt: ground-truth waypoints, [num_samples, horizon, 2].
        valid: GT-valid mask, [num_samples, horizon] bool; None means all valid.

    Returns:
        [num_samples, horizon] float64 errors in metres, NaN where ``valid`` is False.

    Raises:
        ValueError: on shape mismatch or a non-finite prediction at a valid step.
    """
    pred, gt = _check_traj("pred", pred), _check_traj("gt", gt)
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} differ in shape")
    valid = np.ones(pred.shape[:2], bool) if valid is None else np.asarray(valid, bool)
    if valid.shape != pred.shape[:2]:
        raise ValueError(f"valid: expected shape {pred.shape[:2]}, got {valid.shape}")
    if not np.isfinite(pred[valid]).all():
        raise ValueError("pred: non-finite waypoint at a valid step (apply the failure policy first)")
    err = np.linalg.norm(pred - gt, axis=-1)
    return np.where(valid, err, np.nan)


def per_step_mean(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Mean over samples per waypoint, UniAD masking (invalid steps: 0 in the numerator, 1 in the denominator).

    Args:
        values: [num_samples, horizon] per-sample scores (L2 in m, or 0/1 collision hits); NaN allowed where invalid.
        valid: [num_samples, horizon] bool.

    Returns:
        [horizon] float64; all-NaN when there are no samples.
    """
    values = np.asarray(values, dtype=np.float64)
    valid = np.asarray(valid, bool)
    if values.shape != valid.shape:
        raise ValueError(f"values {values.shape} and valid {valid.shape} differ in shape")
    n = values.shape[0]
    if n == 0:
        return np.full(values.shape[1], np.nan)
    return np.where(valid, values, 0.0).sum(axis=0) / n


def per_step_valid_mean(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Mean over samples per waypoint of the valid steps only (the KEPT authors' ``eval_L2.py``: a step
    without a future sample is skipped, in the numerator and the denominator).

    Args:
        values: [num_samples, horizon]; valid: [num_samples, horizon] bool.

    Returns:
        [horizon] float64; NaN at a step no sample has.
    """
    values = np.asarray(values, dtype=np.float64)
    valid = np.asarray(valid, bool)
    if values.shape != valid.shape:
        raise ValueError(f"values {values.shape} and valid {valid.shape} differ in shape")
    n = valid.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.where(valid, values, 0.0).sum(axis=0) / np.maximum(n, 1), np.nan)


def reduce_horizons(per_step: np.ndarray, mode: str) -> dict[str, float]:
    """Reduce a per-step vector to the 1 s / 2 s / 3 s / Avg columns.

    Args:
        per_step: [horizon] per-step means (horizon >= 6).
        mode: ``"noavg"`` (value at waypoint 2k) or ``"temavg"`` (mean of waypoints 1..2k).

    Returns:
        ``{"1s": ..., "2s": ..., "3s": ..., "avg": ...}``.
    """
    per_step = np.asarray(per_step, dtype=np.float64)
    out: dict[str, float] = {}
    for k in HORIZONS_S:
        s = 2 * k
        if mode == "noavg":
            out[f"{k}s"] = float(per_step[s - 1])
        elif mode == "temavg":
            out[f"{k}s"] = float(per_step[:s].mean())
        else:
            raise ValueError(f"mode: expected 'noavg' or 'temavg', got {mode!r}")
    out["avg"] = float(np.mean([out[f"{k}s"] for k in HORIZONS_S]))
    return out


def sample_filter_mask(valid: np.ndarray, sample_filter: str) -> np.ndarray:
    """Which samples a protocol scores.

    Args:
        valid: [num_samples, horizon] GT-valid mask.
        sample_filter: ``"all_masked"`` (every sample, UniAD), ``"complete_future"`` (all steps valid,
            VAD/ST-P3) or ``"valid_steps"`` (every sample; each step is averaged over its valid ones).

    Returns:
        [num_samples] bool.
    """
    valid = np.asarray(valid, bool)
    if sample_filter in ("all_masked", "valid_steps"):
        return np.ones(valid.shape[0], bool)
    if sample_filter == "complete_future":
        return valid.all(axis=1)
    raise ValueError(f"sample_filter: expected 'all_masked', 'complete_future' or 'valid_steps', got {sample_filter!r}")


def protocol_step_means(err: np.ndarray, valid: np.ndarray, protocol: EvalProtocol) -> np.ndarray:
    """The per-step L2 means [horizon] a protocol reduces, on its sample set with its denominator."""
    keep = sample_filter_mask(valid, protocol.sample_filter)
    err, valid = np.asarray(err, np.float64)[keep], np.asarray(valid, bool)[keep]
    return per_step_valid_mean(err, valid) if protocol.sample_filter == "valid_steps" else per_step_mean(err, valid)


def score_protocol(
    err: np.ndarray,
    valid: np.ndarray,
    protocol: EvalProtocol,
    hit: np.ndarray | None = None,
    col_per_step: np.ndarray | None = None,
) -> dict[str, float]:
    """Score one method under one protocol.

    Args:
        err: [num_samples, horizon] L2 errors (``l2_per_step``) on the protocol's points.
        valid: [num_samples, horizon] GT-valid mask.
        protocol: the frozen protocol (horizon_mode, sample_filter, any_collision_so_far).
        hit: [num_samples, horizon] bool, collisions already net of GT collisions
            (``collision.counted_hits``); None skips the collision columns.
        col_per_step: [horizon] fractions that replace the grid hits (an ``object_level`` protocol's
            cumulative ratio, ``collision_object_level.authors_object_level``), reduced by the protocol's horizon mode.

    Returns:
        ``L2_1s, L2_2s, L2_3s, L2_avg`` (m), ``Col_1s … Col_avg`` (%, when ``hit`` is given),
        ``n_samples`` (the protocol's sample count).
    """
    keep = sample_filter_mask(valid, protocol.sample_filter)
    out: dict[str, float] = {"n_samples": int(keep.sum())}
    for k, v in reduce_horizons(protocol_step_means(err, valid, protocol), protocol.horizon_mode).items():
        out[f"L2_{k}"] = v
    valid = np.asarray(valid, bool)[keep]
    if col_per_step is not None:
        for k, v in reduce_horizons(col_per_step, protocol.horizon_mode).items():
            out[f"Col_{k}"] = 100.0 * v
    elif hit is not None:
        hit = np.asarray(hit, bool)[keep] & valid
        if protocol.any_collision_so_far:
            n = max(len(hit), 1)
            cols = {f"{k}s": float(hit[:, : 2 * k].any(axis=1).sum() / n) if len(hit) else float("nan")
                    for k in HORIZONS_S}
            cols["avg"] = float(np.mean([cols[f"{k}s"] for k in HORIZONS_S]))
        else:
            cols = reduce_horizons(per_step_mean(hit.astype(np.float64), valid), protocol.horizon_mode)
        for k, v in cols.items():
            out[f"Col_{k}"] = 100.0 * v
    return out


def fill_failed(pred: np.ndarray, failed: np.ndarray, replacement: np.ndarray) -> np.ndarray:
    """Replace the waypoints of failed predictions (the failure penalty).

    Args:
        pred: [num_samples, horizon, 2]; rows of failed samples may be NaN.
        failed: [num_samples] bool.
        replacement: [num_samples, horizon, 2] what a failed sample is scored as
            (zeros = stay still, or the constant-velocity baseline).

    Returns:
        a new [num_samples, horizon, 2] array.
    """
    pred = _check_traj("pred", pred).copy()
    replacement = _check_traj("replacement", replacement)
    failed = np.asarray(failed, bool)
    if replacement.shape != pred.shape or failed.shape != pred.shape[:1]:
        raise ValueError(f"shapes: pred {pred.shape}, replacement {replacement.shape}, failed {failed.shape}")
    pred[failed] = replacement[failed]
    return pred
