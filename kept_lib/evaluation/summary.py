"""The ``evaluate`` stage's summary: headline numbers and every table row's metrics, as strict JSON."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from kept_lib.evaluation.config import EvalProtocol, EvaluateConfig
from kept_lib.evaluation.sample_set import SampleSet
from kept_lib.evaluation.tables import EXACT_COLUMNS, METRIC_COLUMNS


def evaluate_summary(cfg: EvaluateConfig, protocols: list[EvalProtocol], samples: SampleSet, *, rows: list[dict],
                     methods: list[str], inputs: dict[str, str | None], kept_info: dict[str, Any],
                     report_clips: list[str], object_level: pd.DataFrame | None) -> dict[str, Any]:
    """The summary ``run_evaluate_stage`` returns.

    Args:
        cfg: the evaluate config. protocols: the scored protocols. samples: the scored sample set.
        rows: ``scoring.score_methods`` rows. methods: the scored methods. inputs: method -> input protocol.
        kept_info: ``predictions.load_kept_predictions`` info. report_clips: the clips the report draws.
        object_level: ``scoring.object_level_frame`` output, or None.

    Returns:
        Headline numbers (``kept_<protocol>_L2_avg`` …), ``metrics[protocol][method]`` for every row, the
        sample-set counts and the failure count; NaN / inf as None.
    """
    failed, counts = samples.failed, samples.counts
    metrics: dict[str, dict] = {p.name: {} for p in protocols}
    for r in rows:
        metrics[r["protocol"]][r["method"]] = {k: r[k] for k in METRIC_COLUMNS + EXACT_COLUMNS + ["n_samples"] if k in r}
    summary: dict[str, Any] = {
        "subset": cfg.subset,
        "n_evaluated": int(len(samples.ids)),
        "n_failed": int(failed.sum()),
        "failure_rate": float(failed.mean()) if len(failed) else 0.0,
        "failure_policy": cfg.failure_policy,
        "parse_rate": counts["parse_rate"],
        "n_fallback_used": counts["n_fallback_used"],
        "failures_by_reason": counts["failures_by_reason"],
        "methods": list(methods),
        "kept_ego_status": kept_info["ego_status"],
        "kept_input_protocol": kept_info["input_protocol"],
        "kept_gt_command": kept_info["gt_command"],
        "input_protocols": inputs,
        "kept_latency_s_mean": kept_info["latency_s_mean"],
        "report_clips": report_clips,
        "metrics": metrics,
    }
    for p in protocols:
        k = metrics[p.name][cfg.kept_label]
        summary[f"kept_{p.name}_L2_avg"] = k["L2_avg"]
        summary[f"kept_{p.name}_Col_avg"] = k["Col_avg"]
    if object_level is not None:
        summary["object_level_ratio_avg"] = {r["method"]: r["ObjRatio_avg"] for r in object_level.to_dict("records")}
    return _clean(json.loads(json.dumps(summary, default=_json_default)))


def _clean(o: Any) -> Any:
    """NaN / inf -> None, so the summary is strict JSON."""
    if isinstance(o, float) and not np.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, list):
        return [_clean(v) for v in o]
    return o


def _json_default(o: Any):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o))
