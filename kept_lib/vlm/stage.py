"""The ``backbone`` and ``predict`` stages: StageContext in, the vlm package's functions, files and a summary out.

backbone artifact:
    model/               the tiny backbone's save_pretrained folder (``vlm.model: tiny`` only)
    model_source.json    {"kind": "tiny"|"local", "path": "model" or the absolute checkpoint folder, "model_type"}

predict artifact:
    predictions.parquet  one row per query clip (``kept_lib.vlm.prediction_table.predictions_schema``)

``kept plan`` imports this module to read the stage declarations, so at module level it imports only the
standard library, ``kept_lib.engine.stage_api`` and the package's config; the modules that pull in torch,
transformers, pandas, pyarrow or PIL are imported inside the stage functions.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from kept_lib.engine.stage_api import ArtifactView, StageContext, StageInputError, stage
from kept_lib.vlm.config import PredictConfig, VLMConfig

#: Columns of the clips tables the predict stage reads (kb rows add fut_x / fut_y / fut_speed).
_CLIP_COLUMNS = ("clip_id", "scene_name", "front_paths", "hist_x", "hist_y", "hist_speed", "speed_mps", "accel_forward", "accel_left", "yaw_rate")


# ----------------------------------------------------------------------------------------------- backbone


@stage("backbone", sections=("vlm",), outputs=("model_source.json",), description="the Qwen2-VL backbone: tiny or a grafted GGUF LM (built here), or local weights")
def run_backbone_stage(ctx: StageContext) -> dict[str, Any]:
    """Stage ``backbone``: build (tiny, a graft) or validate (local checkpoint) the VLM.

    Writes ``model/`` (tiny and graft: the save_pretrained folder) and ``model_source.json``
    ({"kind": "tiny"|"graft"|"local", "path": "model" or the absolute checkpoint folder, "model_type"; a
    graft adds "source", the GGUF file, with its "source_sha256" and "source_bytes").
    A local checkpoint is not copied (multi-GB): its config, processor and tokenizer are loaded and its
    parameters counted from the safetensors headers.

    Returns:
        summary: source, model_type, parameter counts, vocab size, hidden size, tokens per image.
    """
    from kept_lib.vlm.backbone import MODEL_SOURCE_FILE, checkpoint_summary, require_supported_model
    from kept_lib.vlm.graft import build_grafted_vlm, graft_gguf_path, graft_source_record
    from kept_lib.vlm.tiny_vlm import build_tiny_vlm

    cfg = ctx.sections.get("vlm", ctx.config)
    if not isinstance(cfg, VLMConfig):
        raise StageInputError(f"stage {ctx.stage!r} needs the 'vlm' config section (VLMConfig), got {type(cfg).__name__}")
    if cfg.model == "tiny":
        model_dir = build_tiny_vlm(ctx.out_dir / "model", cfg)
        record = {"kind": "tiny", "path": "model"}
    elif (gguf_file := graft_gguf_path(cfg.model)) is not None:
        model_dir = build_grafted_vlm(ctx.out_dir / "model", cfg, gguf_file)
        record = {"kind": "graft", "path": "model", **graft_source_record(gguf_file)}
    else:
        model_dir = Path(cfg.model).expanduser().resolve()
        record = {"kind": "local", "path": str(model_dir)}
    model_type = require_supported_model(model_dir)
    record["model_type"] = model_type
    facts = checkpoint_summary(model_dir, cfg)
    ctx.write_json(MODEL_SOURCE_FILE, record)
    summary = {"source": record["kind"], "path": record["path"], "model_type": model_type, **facts}
    ctx.log.info("backbone %s (%s): %d parameters", record["path"], model_type, facts["parameters"])
    return summary


# ----------------------------------------------------------------------------------------------- predict


def _predict_sections(ctx: StageContext) -> tuple[PredictConfig, VLMConfig]:
    cfg = ctx.config
    if not isinstance(cfg, PredictConfig):
        raise StageInputError(f"stage {ctx.stage!r} needs a PredictConfig, got {type(cfg).__name__}")
    vlm = ctx.sections.get("vlm")
    if not isinstance(vlm, VLMConfig):
        raise StageInputError(f"stage {ctx.stage!r} needs the 'vlm' config section (VLMConfig)")
    return cfg, vlm


def _read_queries_and_exemplars(ctx: StageContext, cfg: PredictConfig, clips: ArtifactView, retrieve: ArtifactView):
    """(query rows, their exemplar kb rows, exemplars skipped for a non-finite future) of ``cfg.subset``."""
    from kept_lib.clips.schema import require_clips
    from kept_lib.vlm.exemplars import choose_exemplars

    queries = clips.read_parquet(f"{cfg.subset}.parquet", _CLIP_COLUMNS)
    require_clips(queries, clips, f"{cfg.subset}.parquet", ctx.stage)
    if cfg.limit is not None:
        queries = queries.iloc[: cfg.limit]
    neighbors = kb = None
    if cfg.top_k > 0:
        neighbors = retrieve.read_parquet(f"{cfg.subset}.parquet", ("clip_id", "neighbor_ids"))
        kb = clips.read_parquet("kb.parquet", (*_CLIP_COLUMNS, "fut_x", "fut_y", "fut_speed"))
    # the one exemplar rule Stage C trains with (skip non-finite futures, own scene = leak error)
    choice = choose_exemplars(queries.to_dict("records"), neighbors, kb, cfg.top_k, f"retrieve/{cfg.subset}.parquet")
    return queries.to_dict("records"), choice.rows, choice.skipped_invalid_future


def _check_image_paths(cfg: PredictConfig, dataroot, rows, exemplars) -> None:
    """Every frame a query or exemplar row names stays inside the dataroot, checked before the model loads."""
    import pandas as pd

    from kept_lib.dataset.paths import check_table_paths

    check_table_paths(dataroot, pd.DataFrame(rows), f"the clips artifact's {cfg.subset}.parquet", columns=("front_paths",))
    shown = [r for chosen in exemplars for r in chosen]
    if shown:
        check_table_paths(dataroot, pd.DataFrame(shown), "the clips artifact's kb.parquet", columns=("front_paths",))


@stage("predict", sections=("vlm", "predict"), outputs=("predictions.parquet",), description="RAG generation on the evaluation subset, parsed to trajectories")
def run_predict_stage(ctx: StageContext, model: ArtifactView, dataset: ArtifactView, clips: ArtifactView,
                      retrieve: ArtifactView) -> dict[str, Any]:
    """Stage ``predict``: runs ``model``'s ``model/`` (Stage C in the DAG) on the clips, with ``retrieve``'s
    neighbours when ``top_k > 0``; images from ``dataset``.

    Writes ``predictions.parquet`` (schema: ``predictions_schema()``).

    Returns:
        summary: parse rate, failures by reason, fallbacks, samples/s, tokens/s, token counts, cache hits,
        ``shards`` (chunks of whole batches generated through ``ctx.map``; 1 on the sequential map or when
        sampling).

    Raises:
        StageInputError: a parent file or column is missing, a neighbour is unknown, too few neighbours.
    """
    from kept_lib.dataset import get_dataroot
    from kept_lib.engine.parallel import map_parallelism, shard_count, shard_slices
    from kept_lib.vlm.predict import inference_device, predict_rows, predict_shard, sum_cache_stats
    from kept_lib.vlm.prediction_table import PREDICTIONS_FILE, summarize_predictions, write_predictions

    cfg, vlm = _predict_sections(ctx)
    model_dir = model.file("model")
    dataroot, _version = get_dataroot(dataset)
    rows, exemplars, skipped = _read_queries_and_exemplars(ctx, cfg, clips, retrieve)
    _check_image_paths(cfg, dataroot, rows, exemplars)
    device, dtype, threads = inference_device(vlm)
    # Sampling draws from one seeded stream over all batches, so only greedy decoding is sharded.
    n_batches = -(-len(rows) // cfg.batch_size)
    n_shards = 1 if cfg.do_sample else shard_count(n_batches, map_parallelism(ctx.map))
    if n_shards > 1:  # chunks of whole batches, one model load per chunk
        slices = shard_slices(len(rows), n_shards, unit=cfg.batch_size)
        items = [(str(model_dir), str(dataroot), vlm, cfg, rows[sl], exemplars[sl], ctx.cache_mib) for sl in slices]
        t0 = time.perf_counter()
        parts = ctx.map(predict_shard, items)
        wall = time.perf_counter() - t0
        preds = [r for p in parts for r in p[0]]
        gen_time_s = sum(p[1] for p in parts)
        caches = sum_cache_stats([p[2] for p in parts])
        n_shards = len(items)
    else:
        def progress(it, n):
            return ctx.progress(it, total=n, desc="predict")

        preds, wall, gen_time_s, caches = predict_rows(model_dir, dataroot, vlm, cfg, rows, exemplars, progress,
                                                       cache_mib=ctx.cache_mib)
    write_predictions(preds, ctx.out_dir / PREDICTIONS_FILE)
    summary = summarize_predictions(preds, wall, gen_time_s)
    summary.update(
        subset=cfg.subset,
        top_k=cfg.top_k,
        constrained=cfg.constrained,
        on_failure=cfg.on_failure,
        decoding="sampling" if cfg.do_sample else "greedy",
        number_choice=cfg.number_choice,
        batch_size=cfg.batch_size,
        kv_cache=cfg.kv_cache,
        device=str(device),
        cpu_threads=threads,
        dtype=str(dtype).replace("torch.", ""),
        exemplars_skipped_invalid_future=skipped,
        shards=n_shards,
        **caches,
    )
    ctx.log.info(
        "predict %s: %d clips, parse rate %.3f, %d fallbacks, %.2f samples/s",
        cfg.subset, summary["n_clips"], summary["parse_rate"] or 0.0, summary["fallbacks"], summary["samples_per_s"] or 0.0,
    )
    return summary
