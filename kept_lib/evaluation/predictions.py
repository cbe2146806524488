"""The predictions ``evaluate`` scores: KEPT's (predict artifact) and the baselines', aligned to the sample set.

Every malformed or mismatched input raises ``StageInputError`` naming the file.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from kept_lib.evaluation import data as D
from kept_lib.evaluation.baselines import BASELINE_INPUTS
from kept_lib.evaluation.config import BASELINE_METHODS, EvaluateConfig
from kept_lib.input_protocol import INPUT_PROTOCOLS
from kept_lib.engine.stage_api import ArtifactView, StageInputError

KEPT_PREDICTION_COLUMNS = (*D.PREDICTION_COLUMNS, "parsed", "failure_reason", "fallback_used")


def kept_input_protocol(config: Any) -> str | None:
    """The predict artifact's input protocol from its resolved config (``vlm.input_protocol``).

    None when it names none: artifacts from before the protocols existed named only ``include_ego_status``,
    but their prompts showed the current speed (then read at t0+0.5 s) whatever it said, so no protocol
    describes them; their rows are marked ``?``.
    """
    vlm = config.get("vlm", {}) if isinstance(config, dict) else {}
    return vlm["input_protocol"] if vlm.get("input_protocol") in INPUT_PROTOCOLS else None


def load_kept_predictions(view: ArtifactView, cfg: EvaluateConfig, clips: pd.DataFrame):
    """KEPT predictions aligned to the sample set.

    Every row not parsed from the model's own text is a failure (``kept_lib.evaluation.failures``),
    whatever trajectory the predict stage filled in.

    Args:
        view: the predict artifact. cfg: the evaluate config. clips: the evaluated subset's clips.

    Returns:
        (clips, pred [N,6,2] with NaN rows for failures, failure reasons [N], fallback_used [N], info).
    """
    from kept_lib.evaluation.failures import check_predictions

    where = f"predict/{view.key}/predictions.parquet"
    pred = D.read_table(view, "predictions.parquet", KEPT_PREDICTION_COLUMNS).set_index("clip_id", drop=False)
    in_subset = set(clips["clip_id"])
    stray = [c for c in pred.index if c not in in_subset]
    if stray:
        raise StageInputError(
            f"{where}: {len(stray)} predicted clips are not in clips subset {cfg.subset!r} (e.g. {stray[0]!r}); "
            "evaluate the subset the predict stage ran on"
        )
    if cfg.sample_set == "predicted":
        clips = clips[clips["clip_id"].isin(pred.index)].reset_index(drop=True)
        if clips.empty:
            raise StageInputError(f"{where}: no predicted clip is in subset {cfg.subset!r}")
    ids = clips["clip_id"].tolist()
    records = {str(r["clip_id"]): r for r in pred.to_dict("records")}
    rows = [records.get(c) for c in ids]
    arr, reasons = check_predictions(rows, cfg.max_abs_position_m)
    fallback = [bool(r["fallback_used"]) if r is not None and not pd.isna(r["fallback_used"]) else False for r in rows]
    info = {
        "n_predicted": int(len(pred)),
        "n_parsed": int(pred["parsed"].astype(bool).sum()),
        "n_fallback_used": int(pred["fallback_used"].astype(bool).sum()),
        # a timing, from predict's manifest (never from a content file): evaluate's summary carries it on
        "latency_s_mean": (view.summary or {}).get("latency_s_mean"),
        "input_protocol": kept_input_protocol(view.config),
    }
    p = INPUT_PROTOCOLS.get(info["input_protocol"])
    info["ego_status"] = p.ego_status if p else None
    info["gt_command"] = p.command if p else None
    return clips, arr, reasons, fallback, info


def load_baseline_predictions(view: ArtifactView, cfg: EvaluateConfig,
                              ids: list[str]) -> tuple[dict[str, np.ndarray], dict[str, str | None]]:
    """The baselines' predictions of the scored clips.

    Args:
        view: the baselines artifact. cfg: the evaluate config (``methods``: None = every file, in
            ``BASELINE_METHODS`` order). ids: the scored clip ids.

    Returns:
        (method -> [N, 6, 2] in ``ids`` order, method -> its input protocol name or None).
    """
    pred_dir = view.path / "predictions"
    files = sorted(pred_dir.glob("*.parquet")) if pred_dir.is_dir() else []
    available = [f.stem for f in files]
    order = {m: i for i, m in enumerate(BASELINE_METHODS)}
    names = sorted(available, key=lambda m: (order.get(m, len(order)), m)) if cfg.methods is None else list(cfg.methods)
    unknown = [m for m in names if m not in available]
    if unknown:
        raise StageInputError(f"baselines/{view.key}/predictions: no file for methods {unknown}; has {available}")
    input_map = dict(BASELINE_INPUTS)
    if (view.path / "baselines.json").is_file():
        input_map.update(view.read_json("baselines.json").get("input_protocol", {}))
    out = {}
    for m in names:
        rel = f"predictions/{m}.parquet"
        df = D.read_table(view, rel, D.PREDICTION_COLUMNS).set_index("clip_id", drop=False)
        missing = [c for c in ids if c not in df.index]
        if missing:
            raise StageInputError(f"baselines/{view.key}/{rel}: no prediction for {len(missing)} evaluated clips, e.g. {missing[0]!r}")
        out[m] = D.trajectory(df.loc[ids], "pred_x", "pred_y", f"baselines/{view.key}/{rel}")
    return out, {m: input_map.get(m) for m in names}
