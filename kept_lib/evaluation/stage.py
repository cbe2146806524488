"""The ``baselines`` and ``evaluate`` stages: adapters from the StageContext to the evaluation modules.

``run_baselines_stage(ctx)`` (parents clips, retrieve; config ``BaselinesConfig``) writes under
``ctx.out_dir``: ``predictions/<method>.parquet`` (clip_id, subset, pred_x, pred_y), ``mlp/<method>.safetensors``,
``mlp/curves.parquet`` and ``baselines.json``.

``run_evaluate_stage(ctx)`` (parents predict, baselines, clips, dataset; config ``EvaluateConfig``) writes:

- ``table.parquet`` / ``table.md``: one row per (protocol, method): L2 (m) and grid collision (%) at
  1 / 2 / 3 s and Avg, the exact-geometry collision beside it, the row's input protocol with its ego-status
  (``*``) and GT-command (``†``) flags, sample counts.
- ``object_level.parquet``: the KEPT reference code's object-level cumulative ratio (comparison only).
- ``per_step.parquet``: per-step means (the primary vectors both protocols derive from).
- ``per_sample.parquet``: per clip, method and step: L2, raw prediction collision, GT collision.
- ``sample_set.json``: which clips were scored, counts, every failure with its reason.
- ``provenance.json``: what the result is: artifact key, config digest, dataset, backbone (demo banner).
- ``report.html`` (self-contained), ``report.md``, ``figures/``.

The work is in ``baselines`` / ``mlp_baseline`` / ``baseline_predictions`` (baselines) and ``predictions``,
``sample_set``, ``scoring``, ``tables``, ``per_step``, ``report``, ``summary`` (evaluate).
"""

# Only the standard library, typing, stage_api and this package's config at module level: `kept plan` imports
# every stage module to read its declaration, so numpy, pandas, torch and the evaluation modules that use
# them are imported inside the adapter functions.

from __future__ import annotations

from typing import Any

from kept_lib.evaluation.config import BaselinesConfig, EvaluateConfig, get_protocol
from kept_lib.engine.stage_api import ArtifactView, StageContext, StageInputError, stage

# ---------------------------------------------------------------------------------------------- baselines


@stage("baselines", sections=("baselines",), outputs=("baselines.json", "predictions/*.parquet"), description="stay-still, constant velocity (+yaw rate), ego MLP, retrieval-only")
def run_baselines_stage(ctx: StageContext, clips: ArtifactView, retrieve: ArtifactView) -> dict:
    """Predict every configured baseline for the configured subsets.

    Reads ``clips/{subset}.parquet`` (and ``clips/{mlp.train_subset}.parquet`` for the MLPs) and, for the
    retrieval baselines, ``retrieve/{subset}.parquet``. Writes ``predictions/<method>.parquet`` (clip_id, subset, pred_x, pred_y),
    ``mlp/<method>.safetensors``, ``mlp/curves.parquet`` and ``baselines.json``.

    Returns:
        summary: methods, clip counts per subset, MLP training loss and time, retrieval K.
    """
    from kept_lib.evaluation import data as D
    from kept_lib.evaluation.baseline_predictions import (
        RETRIEVAL_METHODS,
        analytic_predictions,
        predictions_table,
        retrieval_predictions,
    )
    from kept_lib.evaluation.baselines import BASELINE_INPUTS, USES_EGO_STATUS
    from kept_lib.evaluation.mlp_baseline import MLP_METHODS

    cfg: BaselinesConfig = ctx.config  # type: ignore[assignment]
    clips_view = clips
    subsets = {s: D.load_clips(clips_view, s) for s in cfg.subsets}
    summary: dict = {"methods": list(cfg.methods), "n_clips": {s: len(df) for s, df in subsets.items()},
                     "uses_ego_status": {m: USES_EGO_STATUS[m] for m in cfg.methods},
                     "input_protocol": {m: BASELINE_INPUTS[m] for m in cfg.methods}}
    preds: dict[str, dict[str, Any]] = {m: {} for m in cfg.methods}

    mlp_methods = [m for m in cfg.methods if m in MLP_METHODS]
    if mlp_methods:
        for method, by_subset in _train_mlp_baselines(ctx, clips_view, cfg, mlp_methods, subsets, summary).items():
            preds[method] = by_subset

    for s, df in ctx.progress(list(subsets.items()), desc="baselines"):
        for method, p in analytic_predictions(df, preds, cfg.yaw_rate_eps, f"clips/{clips_view.key}/{s}.parquet").items():
            preds[method][s] = p
        if set(RETRIEVAL_METHODS) & set(preds):
            nx, ny = D.neighbour_futures(retrieve, s, df["clip_id"].tolist())
            summary.setdefault("retrieval_k_available", {})[s] = int(nx.shape[1])
            retrieved, k = retrieval_predictions(nx, ny, preds, cfg.retrieval_mean_k)
            if k is not None:
                summary.setdefault("retrieval_mean_k", {})[s] = int(k)
            for method, p in retrieved.items():
                preds[method][s] = p

    (ctx.out_dir / "predictions").mkdir(parents=True, exist_ok=True)
    clip_ids = {s: df["clip_id"].to_numpy() for s, df in subsets.items()}
    for method, by_subset in preds.items():
        predictions_table(clip_ids, by_subset).to_parquet(ctx.out_dir / "predictions" / f"{method}.parquet", index=False)
    ctx.write_json("baselines.json", {"methods": list(cfg.methods), "uses_ego_status": summary["uses_ego_status"],
                                      "input_protocol": summary["input_protocol"]})
    return summary


def _train_mlp_baselines(ctx: StageContext, clips_view: ArtifactView, cfg: BaselinesConfig, methods: list[str],
                         subsets: dict, summary: dict) -> dict[str, dict]:
    """Train each MLP baseline on ``mlp.train_subset``, save it under ``mlp/``, and predict every subset.

    Adds ``<method>_train_l1_m`` / ``_train_s`` / ``_n_train`` to ``summary``; returns method -> subset ->
    [N, 6, 2].
    """
    import pandas as pd

    from kept_lib.evaluation import data as D
    from kept_lib.evaluation.mlp_baseline import mlp_features, predict_mlp, save_mlp, train_mlp

    train = D.load_clips(clips_view, cfg.mlp.train_subset)
    where = f"clips/{clips_view.key}/{cfg.mlp.train_subset}.parquet"
    Y, mask = D.gt_arrays(train, where)
    curves, preds = [], {}
    (ctx.out_dir / "mlp").mkdir(parents=True, exist_ok=True)
    for method in methods:
        ego = method == "ego_mlp"
        fit = train_mlp(mlp_features(train, ego, where), Y, mask, cfg.mlp)
        save_mlp(fit.model, ctx.out_dir / "mlp" / f"{method}.safetensors", cfg.mlp, ego)
        curves += [{"method": method, "epoch": i + 1, "train_l1_m": v} for i, v in enumerate(fit.losses)]
        summary[f"{method}_train_l1_m"] = fit.losses[-1]
        summary[f"{method}_train_s"] = round(fit.train_s, 3)
        summary[f"{method}_n_train"] = fit.n_train
        preds[method] = {s: predict_mlp(fit.model, mlp_features(df, ego, f"clips/{s}.parquet"))
                         for s, df in subsets.items()}
    pd.DataFrame(curves).to_parquet(ctx.out_dir / "mlp" / "curves.parquet", index=False)
    return preds


# ----------------------------------------------------------------------------------------------- evaluate


@stage("evaluate", sections=("evaluate",),
       outputs=("table.parquet", "table.md", "per_step.parquet", "sample_set.json", "provenance.json", "report.html",
                "report.md"), description="L2 / collision tables (NoAvg and TemAvg) and the HTML report")
def run_evaluate_stage(ctx: StageContext, predict: ArtifactView, baselines: ArtifactView, clips: ArtifactView,
                       dataset: ArtifactView) -> dict:
    """Score KEPT and the baselines on the evaluated subset; write the tables and the report.

    Returns:
        summary: headline numbers (``kept_<protocol>_L2_avg`` …), ``metrics[protocol][method]`` for every
        row, the sample-set counts and the failure count.
    """
    from kept_lib.evaluation import data as D
    from kept_lib.evaluation.per_step import per_sample_frame, per_step_frame
    from kept_lib.evaluation.predictions import load_baseline_predictions, load_kept_predictions
    from kept_lib.evaluation.provenance import provenance_markdown
    from kept_lib.evaluation.report import render_report
    from kept_lib.evaluation.sample_set import apply_sample_set, choose_report_clips, sample_set_record
    from kept_lib.evaluation.scoring import object_level_frame, score_methods
    from kept_lib.evaluation.summary import evaluate_summary
    from kept_lib.evaluation.tables import metric_table, table_document

    cfg: EvaluateConfig = ctx.config  # type: ignore[assignment]
    protocols = [get_protocol(p) for p in cfg.protocols]
    clips_view = clips
    clips_where = f"clips/{clips_view.key}/{cfg.subset}.parquet"

    # 1. the sample set: KEPT's predictions of the subset, failures scored as the policy says
    subset_clips = D.load_clips(clips_view, cfg.subset)
    clips, kept_raw, reasons, fallback, kinfo = load_kept_predictions(predict, cfg, subset_clips)
    samples = apply_sample_set(cfg, clips, kept_raw, reasons, fallback, clips_where)
    if samples.clips.empty:
        raise StageInputError(f"predict/{predict.key}: every prediction failed; nothing to score under failure_policy='exclude'")
    ids = samples.ids

    # 2. every method scored under every protocol
    baselines, base_inputs = load_baseline_predictions(baselines, cfg, ids)
    preds = {cfg.kept_label: samples.kept, **baselines}
    inputs = {cfg.kept_label: kinfo["input_protocol"], **base_inputs}
    agents = D.load_agents(clips_view, ids)
    lidar = D.load_lidar_frames(clips_view, cfg.subset, ids, samples.valid) if any(
        p.trajectory_point != "rear_axle" for p in protocols) else None
    scores = score_methods(preds, samples.gt, samples.valid, agents, protocols, cfg.include_pedestrians,
                           cfg.exact_collision, lambda it: ctx.progress(it, desc="evaluate: collisions"), lidar)

    # 3. the tables
    table = metric_table(scores["rows"], inputs, cfg.kept_label, samples.counts, cfg.failure_policy)
    table.to_parquet(ctx.out_dir / "table.parquet", index=False)
    per_step = per_step_frame(scores, samples.valid, protocols, list(preds))
    per_step.to_parquet(ctx.out_dir / "per_step.parquet", index=False)
    grid_protocols = [p.name for p in protocols if p.collision_metric == "grid"]
    if grid_protocols:
        per_sample_frame(scores, ids, samples.valid, grid_protocols[0], list(preds)).to_parquet(
            ctx.out_dir / "per_sample.parquet", index=False)
    obj = None
    if cfg.object_level_ratio:
        obj = object_level_frame(preds, agents, samples.valid, cfg.object_level_categories, cfg.object_level_inflate_m)
        obj.to_parquet(ctx.out_dir / "object_level.parquet", index=False)
    sample_set = sample_set_record(cfg, samples, protocols, n_subset_clips=len(subset_clips),
                                   n_predicted=kinfo["n_predicted"], table=table, scores=scores)
    ctx.write_json("sample_set.json", sample_set)
    provenance = _provenance(ctx, cfg)
    ctx.write_json("provenance.json", provenance)
    (ctx.out_dir / "table.md").write_text(
        table_document(table, subset=cfg.subset, provenance_md=provenance_markdown(provenance), n_evaluated=len(ids),
                       n_subset_clips=len(subset_clips), n_predicted=kinfo["n_predicted"], kept_label=cfg.kept_label,
                       kept_protocol=kinfo["input_protocol"]),
        encoding="utf-8")

    # 4. the report
    report_ids = choose_report_clips(cfg, ids, scores["err"][cfg.kept_label])
    render_report(
        ctx.out_dir,
        table=table,
        per_step=per_step,
        object_level=obj,
        sample_set=sample_set,
        clips=samples.clips,
        preds=preds,
        agents=agents,
        report_clip_ids=report_ids,
        overlay_methods=[m for m in cfg.report_overlay_methods if m in preds],
        kept_label=cfg.kept_label,
        dataset_view=dataset,
        kept_info=kinfo,
        provenance=provenance,
    )
    return evaluate_summary(cfg, protocols, samples, rows=scores["rows"], methods=list(preds), inputs=inputs,
                            kept_info=kinfo, report_clips=report_ids, object_level=obj)


def _provenance(ctx: StageContext, cfg: EvaluateConfig) -> dict[str, Any]:
    """What this result is (key, config digest, dataset, backbone), from the manifests the stage was given."""
    from kept_lib.evaluation.provenance import evaluation_provenance

    sections = {name: section.model_dump(mode="json") for name, section in ctx.sections.items()} or {
        "evaluate": cfg.model_dump(mode="json")}  # the manifest's `config`, as planned
    return evaluation_provenance(ctx.key, sections, {name: view.manifest for name, view in ctx.parents.items()},
                                 run=ctx.run)
