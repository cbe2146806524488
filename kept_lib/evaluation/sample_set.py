"""The sample set ``evaluate`` scores: the failure policy applied, the ``sample_set.json`` record, and the
clips the report draws."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from kept_lib.evaluation import data as D
from kept_lib.evaluation.config import EvalProtocol, EvaluateConfig
from kept_lib.evaluation.failures import apply_failure_policy, failure_counts
from kept_lib.engine.stage_api import StageInputError


@dataclass
class SampleSet:
    """The evaluated clips, KEPT's failures among them, and the clips every method is scored on."""

    clips: pd.DataFrame  # the scored clips (rows aligned with gt, valid, kept)
    ids: list[str]  # their clip ids
    gt: np.ndarray  # [N, 6, 2] GT future of the scored clips
    valid: np.ndarray  # [N, 6] GT validity
    kept: np.ndarray  # [N, 6, 2] KEPT's trajectories, failures scored as the policy says
    failed: np.ndarray  # [M] bool over the evaluated clips (before any exclusion)
    keep: np.ndarray  # [M] bool: which evaluated clips are scored
    failures: list[dict]  # every failure: clip_id, reason, fallback_used
    counts: dict[str, Any]  # ``failures.failure_counts``


def apply_sample_set(cfg: EvaluateConfig, clips: pd.DataFrame, kept_raw: np.ndarray, reasons: list,
                     fallback: list, where: str) -> SampleSet:
    """Apply the failure policy to KEPT's predictions of the evaluated clips.

    ``stay_still`` / ``constant_velocity_*``: failures scored as that baseline's trajectory; ``exclude``:
    dropped from every method's sample set, and reported.

    Args:
        cfg: the evaluate config. clips: the M evaluated clips. kept_raw: [M, 6, 2], NaN rows for failures.
        reasons: [M] failure reason or None. fallback: [M] whether predict filled in its fallback.
        where: the clips file, for error messages.
    """
    failed = np.array([r is not None for r in reasons], bool)
    counts = failure_counts(reasons, fallback)
    gt, valid = D.gt_arrays(clips, where)
    kept, keep = apply_failure_policy(cfg.failure_policy, kept_raw, failed, clips, where)
    failures = [{"clip_id": c, "reason": r, "fallback_used": f}
                for c, r, f in zip(clips["clip_id"], reasons, fallback) if r is not None]
    scored = clips[keep].reset_index(drop=True)
    return SampleSet(clips=scored, ids=scored["clip_id"].tolist(), gt=gt[keep], valid=valid[keep], kept=kept[keep],
                     failed=failed, keep=keep, failures=failures, counts=counts)


def sample_set_record(cfg: EvaluateConfig, samples: SampleSet, protocols: list[EvalProtocol], *, n_subset_clips: int,
                      n_predicted: int, table: pd.DataFrame, scores: dict[str, Any]) -> dict[str, Any]:
    """``sample_set.json``: which clips were scored, the counts, every failure with its reason.

    Args:
        cfg: the evaluate config. samples: the scored sample set. protocols: the scored protocols.
        n_subset_clips: clips in the subset. n_predicted: clips the predict artifact holds.
        table: the metric table (its per-protocol sample counts). scores: ``scoring.score_methods`` output.
    """
    counts, valid = samples.counts, samples.valid
    gt_col = {p.name: int(scores["grid"][(p.name, cfg.kept_label)][1].any(1).sum()) for p in protocols
              if (p.name, cfg.kept_label) in scores["grid"]}  # grid protocols only: object-level has no GT test
    return {
        "subset": cfg.subset,
        "sample_set": cfg.sample_set,
        "n_subset_clips": int(n_subset_clips),
        "n_predicted": n_predicted,
        "n_evaluated": int(len(samples.ids)),
        "n_failed": int(samples.failed.sum()),
        "failure_policy": cfg.failure_policy,
        "n_excluded": int((~samples.keep).sum()),
        "parse_rate": counts["parse_rate"],
        "n_parsed": counts["n_parsed"],
        "n_fallback_used": counts["n_fallback_used"],
        "failures_by_reason": counts["failures_by_reason"],
        "n_complete_future": int(valid.all(1).sum()),
        "n_samples_per_protocol": {p.name: int(table[(table.protocol == p.name)].n_samples.iloc[0]) for p in protocols},
        "n_clips_with_gt_collision": gt_col,
        "failures": samples.failures,
        "clip_ids": samples.ids,
    }


def choose_report_clips(cfg: EvaluateConfig, ids: list[str], kept_err: np.ndarray) -> list[str]:
    """``report_clip_ids`` if given, else ``n_report_clips`` spread over KEPT's ADE from best to worst.

    Args:
        cfg: the evaluate config. ids: the N scored clip ids. kept_err: [N, 6] KEPT's per-step L2.
    """
    if cfg.report_clip_ids:
        unknown = [c for c in cfg.report_clip_ids if c not in ids]
        if unknown:
            raise StageInputError(f"evaluate.report_clip_ids: not in the evaluated sample set: {unknown}")
        return list(cfg.report_clip_ids)
    n = min(cfg.n_report_clips, len(ids))
    if n == 0:
        return []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ade = np.nanmean(kept_err, axis=1)  # all-invalid rows -> NaN -> sorted last
    ade = np.where(np.isnan(ade), np.inf, ade)
    order = np.argsort(ade, kind="stable")
    picks = np.unique(np.round(np.linspace(0, len(order) - 1, n)).astype(int))
    return [ids[j] for j in order[picks]]
