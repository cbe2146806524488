"""Which predictions are failures, why, and what a failure is scored as.

A prediction is scored as itself only when it is the model's own parsed text and a finite, in-range
(6, 2) trajectory. Everything else is a failure with a reason, whatever the producer filled in:

- the predict stage's own failures keep its parser's reason (``truncated``, ``bad_json``,
  ``out_of_range`` …), also when ``predict.on_failure: constant_velocity_last_displacement`` filled in a fallback
  (``fallback_used``): a fallback is not the model's answer;
- a trajectory that is null (``missing``), has lists of the wrong length (``wrong_length``), a NaN or
  infinity (``not_finite``), a waypoint farther than ``max_abs_position_m`` (``out_of_range``) or is not
  a list of numbers at all (``bad_type``);
- a clip of the sample set without a prediction (``not_predicted``).

``apply_failure_policy`` then scores every failure the same way (``EvaluateConfig.failure_policy``):
``stay_still`` (zeros), ``constant_velocity_current_speed`` (t0 speed along +x), ``constant_velocity_last_displacement`` or ``exclude`` (dropped from every
method's sample set). ``failure_counts`` is what every table, summary and report shows.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

N_STEPS = 6

NOT_PARSED = "not_parsed"  # parsed is False but the producer gave no reason
NOT_PREDICTED = "not_predicted"


def _is_null(v: Any) -> bool:
    if v is None:
        return True
    try:
        return bool(np.isscalar(v) and np.isnan(v))
    except TypeError:
        return False


def check_trajectory(px: Any, py: Any, max_abs_position_m: float) -> tuple[np.ndarray | None, str | None]:
    """One prediction's waypoints, or why it cannot be scored; never raises.

    Args:
        px, py: the x and y lists (6 values each; m, t0 ego frame) as read from a table or a JSON file.
        max_abs_position_m: largest plausible |x| or |y|.

    Returns:
        ((6, 2) float64 array, None) or (None, reason).
    """
    if _is_null(px) or _is_null(py):
        return None, "missing"
    try:
        x, y = np.asarray(px, dtype=np.float64), np.asarray(py, dtype=np.float64)
    except (TypeError, ValueError):  # strings, dicts, ragged nesting
        return None, "bad_type"
    if x.shape != (N_STEPS,) or y.shape != (N_STEPS,):
        return None, "wrong_length"
    a = np.stack([x, y], -1)
    if not np.isfinite(a).all():
        return None, "not_finite"
    if np.abs(a).max() > max_abs_position_m:
        return None, "out_of_range"
    return a, None


def check_predictions(
    rows: Sequence[dict[str, Any] | None], max_abs_position_m: float
) -> tuple[np.ndarray, list[str | None]]:
    """Trajectories and failure reasons of aligned prediction rows.

    Args:
        rows: per sample, None (no prediction) or a dict with ``pred_x``, ``pred_y`` and optionally
            ``parsed`` (False: not the model's own answer) and ``failure_reason`` (the producer's reason).
        max_abs_position_m: see ``check_trajectory``.

    Returns:
        (trajectories [N, 6, 2], NaN rows for failures; reasons [N], None where scored as itself).
    """
    out = np.full((len(rows), N_STEPS, 2), np.nan)
    reasons: list[str | None] = []
    for i, row in enumerate(rows):
        if row is None:
            reasons.append(NOT_PREDICTED)
            continue
        parsed = row.get("parsed", True)
        if not _is_null(parsed) and not bool(parsed):
            why = row.get("failure_reason")
            reasons.append(NOT_PARSED if _is_null(why) or not str(why) else str(why))
            continue
        traj, why = check_trajectory(row.get("pred_x"), row.get("pred_y"), max_abs_position_m)
        if traj is not None:
            out[i] = traj
        reasons.append(why)
    return out, reasons


def apply_failure_policy(
    policy: str, pred: np.ndarray, failed: np.ndarray, clips: pd.DataFrame, where: str = "clips"
) -> tuple[np.ndarray, np.ndarray]:
    """Score every failure as ``policy`` says.

    Args:
        policy: ``stay_still``, ``constant_velocity_current_speed``, ``constant_velocity_last_displacement``
            or ``exclude``.
        pred: [N, 6, 2] with NaN rows where ``failed``. failed: [N] bool.
        clips: the N scored clips, aligned with ``pred`` (``speed_mps``, ``hist_x``, ``hist_y``: the same
            t0 inputs the matching baseline reads).
        where: the clips file, for error messages.

    Returns:
        (trajectories [N, 6, 2] to score, keep [N] bool: the samples every method is scored on).
    """
    from kept_lib.evaluation import data as D
    from kept_lib.evaluation.baselines import constant_velocity_current_speed, constant_velocity_last_displacement
    from kept_lib.evaluation.metrics import fill_failed

    failed = np.asarray(failed, bool)
    everyone = np.ones(len(pred), bool)
    if policy == "stay_still":
        return fill_failed(pred, failed, np.zeros_like(pred)), everyone
    if policy == "constant_velocity_current_speed":
        fill = constant_velocity_current_speed(clips["speed_mps"].to_numpy(np.float64))
        return fill_failed(pred, failed, fill), everyone
    if policy == "constant_velocity_last_displacement":
        fill = constant_velocity_last_displacement(D.list_column(clips, "hist_x", 7, where),
                                                   D.list_column(clips, "hist_y", 7, where))
        return fill_failed(pred, failed, fill), everyone
    if policy == "exclude":
        return pred, ~failed
    raise ValueError(f"unknown failure policy {policy!r}")


def failure_counts(reasons: Sequence[str | None], fallback_used: Sequence[bool] | None = None) -> dict[str, Any]:
    """The failure block of every table, summary and report.

    Args:
        reasons: per sample of the sample set, None (scored as itself) or the failure reason.
        fallback_used: per sample, whether the producer filled in a fallback trajectory (None: unknown).

    Returns:
        ``n_samples``, ``n_parsed`` (scored from the model's own text), ``parse_rate``, ``n_failed``,
        ``failures_by_reason`` (sorted), ``n_fallback_used`` (None when unknown).
    """
    n = len(reasons)
    by_reason = Counter(r for r in reasons if r is not None)
    n_failed = sum(by_reason.values())
    return {
        "n_samples": n,
        "n_parsed": n - n_failed,
        "parse_rate": (n - n_failed) / n if n else None,
        "n_failed": n_failed,
        "failures_by_reason": dict(sorted(by_reason.items())),
        "n_fallback_used": None if fallback_used is None else int(sum(bool(f) for f in fallback_used)),
    }


def describe_failures(counts: dict[str, Any], policy: str, label: str = "KEPT") -> str:
    """One sentence: how many failed, why, and how they were scored (under every table)."""
    by = ", ".join(f"{k} {v}" for k, v in counts["failures_by_reason"].items()) or "none"
    rate = counts["parse_rate"]
    fb = counts.get("n_fallback_used")
    fallback = "" if fb is None else (f"; the predict stage filled {fb} with its fallback, "
                                      "which is not scored as the model's answer" if fb else "; no fallback used")
    return (f"{label}: {counts['n_parsed']} of {counts['n_samples']} scored from its own output"
            f" (parse rate {'–' if rate is None else f'{rate:.3f}'}); {counts['n_failed']} failure"
            f"{'' if counts['n_failed'] == 1 else 's'}"
            f" ({by}), scored as `{policy}`{fallback}.")
