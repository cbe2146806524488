"""The ``evaluate`` stage: Table-2-style open-loop metrics for KEPT and every baseline, and the report.

Entry point: ``run_evaluate_stage(ctx)`` (parents predict, baselines, clips, dataset; config
``EvaluateConfig``). Writes under ``ctx.out_dir``:

- ``table.parquet`` / ``table.md``: one row per (protocol, method): L2 (m) and grid collision (%) at
  1 / 2 / 3 s and Avg, the exact-geometry collision beside it, the row's input protocol with its ego-status
  (``*``) and GT-command (``†``) flags, sample counts.
- ``object_level.parquet``: the KEPT reference code's object-level cumulative ratio (comparison only).
- ``per_step.parquet``: per-step means (the primary vectors both protocols derive from).
- ``per_sample.parquet``: per clip, method and step: L2, raw prediction collision, GT collision.
- ``sample_set.json``: which clips were scored, counts, every failure with its reason.
- ``provenance.json``: what the result is: artifact key, config digest, dataset, backbone (demo banner).
- ``report.html`` (self-contained), ``report.md``, ``figures/``.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from kept_lib.evaluation import data as D
from kept_lib.evaluation.baselines import BASELINE_INPUTS
from kept_lib.evaluation.collision import (
    counted_hits,
    grid_collisions,
    grid_signature,
    obb_collisions,
    object_level_ratio,
)
from kept_lib.evaluation.config import BASELINE_METHODS, EvalProtocol, EvaluateConfig, get_protocol
from kept_lib.evaluation.failures import apply_failure_policy, failure_counts
from kept_lib.evaluation.metrics import (
    HORIZONS_S,
    l2_per_step,
    per_step_mean,
    sample_filter_mask,
    score_protocol,
)
from kept_lib.evaluation.provenance import provenance_markdown
from kept_lib.input_protocol import INPUT_PROTOCOLS, MARKS_LEGEND
from kept_lib.stage_api import StageContext, StageInputError

METRIC_COLUMNS = [f"L2_{k}" for k in ("1s", "2s", "3s", "avg")] + [f"Col_{k}" for k in ("1s", "2s", "3s", "avg")]
EXACT_COLUMNS = [f"ColOBB_{k}" for k in ("1s", "2s", "3s", "avg")]  # kept_obb: KEPT's own oriented-box metric


# ----------------------------------------------------------------------------------------------- inputs


def kept_input_protocol(config: Any) -> str | None:
    """The predict artifact's input protocol from its resolved config (``vlm.input_protocol``).

    None when it names none: artifacts from before the protocols existed named only ``include_ego_status``,
    but their prompts showed the current speed (then read at t0+0.5 s) whatever it said, so no protocol
    describes them; their rows are marked ``?``.
    """
    vlm = config.get("vlm", {}) if isinstance(config, dict) else {}
    return vlm["input_protocol"] if vlm.get("input_protocol") in INPUT_PROTOCOLS else None


def label_inputs(table: pd.DataFrame, inputs: dict[str, str | None]) -> pd.DataFrame:
    """Add, after ``method``, each row's input protocol and its two flags (None where unknown).

    Args:
        table: rows with a ``method`` column.
        inputs: method -> input protocol name (``kept_lib.input_protocol``), or None.

    Returns:
        ``table`` with ``input_protocol``, ``ego_status`` (``*``, paper Table 2) and ``gt_command``
        (``†``: reads the GT-derived navigation command) columns.
    """
    at = list(table.columns).index("method") + 1
    proto = table["method"].map(lambda m: inputs.get(m))
    flag = lambda attr: proto.map(lambda p: getattr(INPUT_PROTOCOLS[p], attr) if p in INPUT_PROTOCOLS else None)  # noqa: E731
    for i, (name, col) in enumerate((("input_protocol", proto), ("ego_status", flag("ego_status")),
                                     ("gt_command", flag("command")))):
        table.insert(at + i, name, col)
    return table


KEPT_PREDICTION_COLUMNS = (*D.PREDICTION_COLUMNS, "parsed", "failure_reason", "fallback_used")


def _load_kept(ctx: StageContext, cfg: EvaluateConfig, clips: pd.DataFrame):
    """KEPT predictions aligned to the sample set.

    Every row not parsed from the model's own text is a failure (``kept_lib.evaluation.failures``),
    whatever trajectory the predict stage filled in.

    Returns:
        (clips, pred [N,6,2] with NaN rows for failures, failure reasons [N], fallback_used [N], info).
    """
    from kept_lib.evaluation.failures import check_predictions

    view = ctx.parent("predict")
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
        "latency_s_mean": float(pred["latency_s"].mean()) if "latency_s" in pred.columns and len(pred) else None,
        "input_protocol": kept_input_protocol(view.config),
    }
    p = INPUT_PROTOCOLS.get(info["input_protocol"])
    info["ego_status"] = p.ego_status if p else None
    info["gt_command"] = p.command if p else None
    return clips, arr, reasons, fallback, info


def _load_baselines(ctx: StageContext, cfg: EvaluateConfig, ids: list[str]) -> tuple[dict[str, np.ndarray], dict[str, str | None]]:
    view = ctx.parent("baselines")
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


# --------------------------------------------------------------------------------------------- scoring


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


# ---------------------------------------------------------------------------------------------- tables


def _fmt(v: Any, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def input_protocol_line(kept_label: str, protocol: str | None) -> str:
    """One sentence naming the input protocol of the KEPT row (for table.md and the report)."""
    p = INPUT_PROTOCOLS.get(protocol)
    if p is None:
        return f"{kept_label} input protocol: unknown (the predict artifact names none)."
    return f"{kept_label} input protocol: `{p.name}` ({p.description})."


def marked_name(row: Any) -> str:
    """A row's method name with the paper's marks: ``*`` ego status, ``†`` GT-derived command, ``?`` unknown."""
    p = INPUT_PROTOCOLS.get(row.get("input_protocol"))
    return f"{row['method']}{p.marks if p else '?'}"


def add_failure_columns(table: pd.DataFrame, label: str, counts: dict[str, Any], policy: str) -> None:
    """The failure block (``failures.failure_counts``) as columns of ``label``'s rows; other rows: 0 failed."""
    mine = (table["method"] == label).to_numpy()
    fb = counts["n_fallback_used"]
    table["n_failed"] = np.where(mine, counts["n_failed"], 0)
    table["n_parsed"] = np.where(mine, counts["n_parsed"], table["n_samples"])
    table["parse_rate"] = np.where(mine, np.nan if counts["parse_rate"] is None else counts["parse_rate"], np.nan)
    table["n_fallback_used"] = np.where(mine, np.nan if fb is None else fb, np.nan)
    table["failures_by_reason"] = np.where(mine, json.dumps(counts["failures_by_reason"], sort_keys=True), "{}")
    table["failure_policy"] = policy


def _failure_lines(table: pd.DataFrame) -> list[str]:
    """Under a table: per method with a parse rate, how many failed, why, and how they were scored."""
    from kept_lib.evaluation.failures import describe_failures

    if "parse_rate" not in table.columns:
        return []
    lines = []
    for m, r in table.drop_duplicates("method").set_index("method").iterrows():
        if pd.isna(r["parse_rate"]) and not r.get("n_failed", 0):
            continue
        fb = r.get("n_fallback_used")
        counts = {"n_samples": int(r["n_parsed"]) + int(r["n_failed"]), "n_parsed": int(r["n_parsed"]),
                  "parse_rate": None if pd.isna(r["parse_rate"]) else float(r["parse_rate"]),
                  "n_failed": int(r["n_failed"]), "failures_by_reason": json.loads(r["failures_by_reason"]),
                  "n_fallback_used": None if fb is None or pd.isna(fb) else int(fb)}
        lines.append(describe_failures(counts, str(r["failure_policy"]), str(m)))
    return lines


def table_markdown(table: pd.DataFrame, title: str = "") -> str:
    """Render the metric table like the paper's Table 2: one block per protocol, ``*`` marks ego status.

    The ``failed`` column and the lines under the table say how many predictions failed and how they were
    scored."""
    lines = [f"### {title}", ""] if title else []
    lines += [
        "| Protocol | Method | Inputs | L2 1s | L2 2s | L2 3s | L2 Avg | Col 1s | Col 2s | Col 3s | Col Avg | kept_obb Col Avg | n | failed |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for _, r in table.iterrows():
        vals = [_fmt(r[c]) for c in METRIC_COLUMNS]
        lines.append(f"| {r['protocol']} | {marked_name(r)} | {r.get('input_protocol') or '?'} | " + " | ".join(vals)
                     + f" | {_fmt(r.get('ColOBB_avg'))} | {int(r['n_samples'])} | {int(r.get('n_failed', 0))} |")
    lines += [""] + _failure_lines(table)
    lines += ["", "L2 in m, collision in % (per sample and step, BEV grid, GT-colliding steps excluded). "
              f"{MARKS_LEGEND}; `?` = unknown. Inputs: the row's input protocol (kept_lib/input_protocol.py). "
              "NoAvg: value at the horizon; TemAvg: mean of the 0.5 s steps up to the horizon. kept_obb: KEPT's own "
              "oriented-box collision (not a published metric)."]
    return "\n".join(lines) + "\n"


def build_ablation_table(
    runs: list[dict],
    *,
    method: str = "KEPT",
    protocol: str = "uniad_noavg",
    columns: Iterable[str] = METRIC_COLUMNS,
) -> pd.DataFrame:
    """Paper-style ablation table (Tables 3-7) from several evaluate runs.

    Args:
        runs: one dict per ablation run: ``{"labels": {"Stage A": "✓", "Top-K": 2, ...}, "summary": <evaluate
            summary>}``, or ``"table": <table.parquet DataFrame>`` instead of ``"summary"``. Optional
            ``"extra": {"Avg. Inf. Time (s)": 7.36}`` columns are appended.
        method: the table row to take from each run (``"KEPT"``).
        protocol: the protocol (the paper's ablations use NoAvg only).
        columns: metric columns to keep.

    Returns:
        One row per run: the label columns, the metric columns (L2 in m, collision in %), ``n_failed``,
        ``parse_rate`` and ``failure_policy`` (how many predictions failed and how they were scored), then
        extras.

    Raises:
        ValueError: a run lacks labels, or the method/protocol is not in it.
    """
    cols = list(columns)
    rows = []
    for i, run in enumerate(runs):
        if "labels" not in run or not isinstance(run["labels"], dict):
            raise ValueError(f"runs[{i}]: needs a 'labels' dict naming the ablation value(s)")
        if "table" in run:
            t = pd.DataFrame(run["table"])
            sel = t[(t["method"] == method) & (t["protocol"] == protocol)]
            if sel.empty:
                raise ValueError(f"runs[{i}]: table has no row for method {method!r} under protocol {protocol!r}")
            metrics = sel.iloc[0].to_dict()
            failures = {k: metrics.get(k) for k in ("n_failed", "parse_rate", "failure_policy")}
        elif "summary" in run:
            try:
                metrics = run["summary"]["metrics"][protocol][method]
            except KeyError:
                raise ValueError(f"runs[{i}]: summary has no metrics[{protocol!r}][{method!r}]") from None
            failures = {k: run["summary"].get(k) for k in ("n_failed", "parse_rate", "failure_policy")}
        else:
            raise ValueError(f"runs[{i}]: needs 'summary' (evaluate summary) or 'table' (table.parquet)")
        row = dict(run["labels"])
        row.update({c: metrics.get(c, np.nan) for c in cols})
        # how many of the method's predictions failed and how they were scored, in every table
        row.update({k: (np.nan if v is None else v) for k, v in failures.items() if k != "failure_policy"})
        row["failure_policy"] = failures["failure_policy"] if failures["failure_policy"] is not None else "–"
        row.update(run.get("extra", {}))
        rows.append(row)
    return pd.DataFrame(rows)


# ----------------------------------------------------------------------------------------------- stage


def _choose_report_clips(cfg: EvaluateConfig, ids: list[str], kept_err: np.ndarray) -> list[str]:
    """``report_clip_ids`` if given, else ``n_report_clips`` spread over KEPT's ADE from best to worst."""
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


def _provenance(ctx: StageContext, cfg: EvaluateConfig) -> dict[str, Any]:
    """What this result is (key, config digest, dataset, backbone), from the manifests the stage was given."""
    from kept_lib.evaluation.provenance import evaluation_provenance

    sections = {name: section.model_dump(mode="json") for name, section in ctx.sections.items()} or {
        "evaluate": cfg.model_dump(mode="json")}  # the manifest's `config`, as planned
    return evaluation_provenance(ctx.key, sections, {name: view.manifest for name, view in ctx.parents.items()})


def run_evaluate_stage(ctx: StageContext) -> dict:
    """Score KEPT and the baselines on the evaluated subset; write the tables and the report.

    Returns:
        summary: headline numbers (``kept_<protocol>_L2_avg`` …), ``metrics[protocol][method]`` for every
        row, the sample-set counts and the failure count.
    """
    from kept_lib.evaluation.report import render_report

    cfg: EvaluateConfig = ctx.config  # type: ignore[assignment]
    protocols = [get_protocol(p) for p in cfg.protocols]
    clips_view = ctx.parent("clips")
    subset_clips = D.load_clips(clips_view, cfg.subset)
    clips, kept_raw, reasons, fallback, kinfo = _load_kept(ctx, cfg, subset_clips)
    failed = np.array([r is not None for r in reasons], bool)
    fail_counts = failure_counts(reasons, fallback)

    gt, valid = D.gt_arrays(clips, f"clips/{clips_view.key}/{cfg.subset}.parquet")
    # stay_still / constant_velocity_*: failures scored as that baseline's trajectory; exclude: dropped
    # from every method's sample set, and reported
    kept, keep = apply_failure_policy(cfg.failure_policy, kept_raw, failed, clips,
                                      f"clips/{clips_view.key}/{cfg.subset}.parquet")
    failures = [{"clip_id": c, "reason": r, "fallback_used": f}
                for c, r, f in zip(clips["clip_id"], reasons, fallback) if r is not None]
    scored = clips[keep].reset_index(drop=True)
    if scored.empty:
        raise StageInputError(f"predict/{ctx.parent('predict').key}: every prediction failed; nothing to score under failure_policy='exclude'")
    ids = scored["clip_id"].tolist()
    gt, valid, kept = gt[keep], valid[keep], kept[keep]

    baselines, base_inputs = _load_baselines(ctx, cfg, ids)
    preds = {cfg.kept_label: kept, **baselines}
    inputs = {cfg.kept_label: kinfo["input_protocol"], **base_inputs}
    agents = D.load_agents(clips_view, ids)
    scores = score_methods(preds, gt, valid, agents, protocols, cfg.include_pedestrians, cfg.exact_collision,
                           lambda it: ctx.progress(it, desc="evaluate: collisions"))

    table = pd.DataFrame(scores["rows"])
    table = label_inputs(table, inputs)
    add_failure_columns(table, cfg.kept_label, fail_counts, cfg.failure_policy)
    table.to_parquet(ctx.out_dir / "table.parquet", index=False)

    # per-step vectors and per-sample arrays
    per_step, per_sample = [], []
    for proto in protocols:
        keep_p = sample_filter_mask(valid, proto.sample_filter)  # the table's sample set for this protocol
        for m in preds:
            raw, g = scores["grid"][(proto.name, m)]
            hit = counted_hits(raw, g, valid)[keep_p]
            L = per_step_mean(scores["err"][m][keep_p], valid[keep_p])
            C = per_step_mean(hit.astype(float), valid[keep_p])
            G = per_step_mean(g[keep_p].astype(float), valid[keep_p])
            for t in range(6):
                per_step.append({"protocol": proto.name, "method": m, "step": t + 1, "time_s": 0.5 * (t + 1),
                                 "L2": float(L[t]), "Col": 100 * float(C[t]), "gt_col": 100 * float(G[t]),
                                 "n_samples": int(keep_p.sum())})
    first = protocols[0].name
    for m in preds:
        raw, g = scores["grid"][(first, m)]
        for t in range(6):
            per_sample.append(pd.DataFrame({"clip_id": ids, "method": m, "protocol": first, "step": t + 1, "l2": scores["err"][m][:, t],
                                            "col": raw[:, t], "gt_col": g[:, t], "valid": valid[:, t]}))
    per_step_df = pd.DataFrame(per_step)
    per_step_df.to_parquet(ctx.out_dir / "per_step.parquet", index=False)
    pd.concat(per_sample, ignore_index=True).to_parquet(ctx.out_dir / "per_sample.parquet", index=False)

    obj = None
    if cfg.object_level_ratio:
        obj_rows = []
        for m, p in preds.items():
            r = object_level_ratio(p, agents, cfg.object_level_categories, inflate=cfg.object_level_inflate_m, valid=valid)
            obj_rows.append({"method": m, **{f"ObjRatio_{k}s": float(r[2 * k - 1]) for k in HORIZONS_S},
                             "ObjRatio_avg": float(np.nanmean([r[2 * k - 1] for k in HORIZONS_S])),
                             "per_step": [float(x) for x in r]})
        obj = pd.DataFrame(obj_rows)
        obj.to_parquet(ctx.out_dir / "object_level.parquet", index=False)

    gt_col = {p.name: int(scores["grid"][(p.name, cfg.kept_label)][1].any(1).sum()) for p in protocols}
    sample_set = {
        "subset": cfg.subset,
        "sample_set": cfg.sample_set,
        "n_subset_clips": int(len(subset_clips)),
        "n_predicted": kinfo["n_predicted"],
        "n_evaluated": int(len(ids)),
        "n_failed": int(failed.sum()),
        "failure_policy": cfg.failure_policy,
        "n_excluded": int((~keep).sum()),
        "parse_rate": fail_counts["parse_rate"],
        "n_parsed": fail_counts["n_parsed"],
        "n_fallback_used": fail_counts["n_fallback_used"],
        "failures_by_reason": fail_counts["failures_by_reason"],
        "n_complete_future": int(valid.all(1).sum()),
        "n_samples_per_protocol": {p.name: int(table[(table.protocol == p.name)].n_samples.iloc[0]) for p in protocols},
        "n_clips_with_gt_collision": gt_col,
        "failures": failures,
        "clip_ids": ids,
    }
    ctx.write_json("sample_set.json", sample_set)

    provenance = _provenance(ctx, cfg)
    ctx.write_json("provenance.json", provenance)
    md = [f"# Evaluation on `{cfg.subset}`", "", provenance_markdown(provenance),
          f"Scored {len(ids)} of {len(subset_clips)} clips ({kinfo['n_predicted']} predicted); "
          f"failures and how they were scored are under the table.", "",
          input_protocol_line(cfg.kept_label, kinfo["input_protocol"]), "",
          table_markdown(table)]
    (ctx.out_dir / "table.md").write_text("\n".join(md), encoding="utf-8")

    report_ids = _choose_report_clips(cfg, ids, scores["err"][cfg.kept_label])
    render_report(
        ctx.out_dir,
        table=table,
        per_step=per_step_df,
        object_level=obj,
        sample_set=sample_set,
        clips=scored,
        preds=preds,
        agents=agents,
        report_clip_ids=report_ids,
        overlay_methods=[m for m in cfg.report_overlay_methods if m in preds],
        kept_label=cfg.kept_label,
        dataset_view=ctx.parents.get("dataset"),
        kept_info=kinfo,
        provenance=provenance,
    )

    metrics = {p.name: {} for p in protocols}
    for r in scores["rows"]:
        metrics[r["protocol"]][r["method"]] = {k: r[k] for k in METRIC_COLUMNS + EXACT_COLUMNS + ["n_samples"] if k in r}
    summary: dict[str, Any] = {
        "subset": cfg.subset,
        "n_evaluated": int(len(ids)),
        "n_failed": int(failed.sum()),
        "failure_rate": float(failed.mean()) if len(failed) else 0.0,
        "failure_policy": cfg.failure_policy,
        "parse_rate": fail_counts["parse_rate"],
        "n_fallback_used": fail_counts["n_fallback_used"],
        "failures_by_reason": fail_counts["failures_by_reason"],
        "methods": list(preds),
        "kept_ego_status": kinfo["ego_status"],
        "kept_input_protocol": kinfo["input_protocol"],
        "kept_gt_command": kinfo["gt_command"],
        "input_protocols": inputs,
        "kept_latency_s_mean": kinfo["latency_s_mean"],
        "report_clips": report_ids,
        "metrics": metrics,
    }
    for p in protocols:
        k = metrics[p.name][cfg.kept_label]
        summary[f"kept_{p.name}_L2_avg"] = k["L2_avg"]
        summary[f"kept_{p.name}_Col_avg"] = k["Col_avg"]
    if obj is not None:
        summary["object_level_ratio_avg"] = {r["method"]: r["ObjRatio_avg"] for r in obj_rows}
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
