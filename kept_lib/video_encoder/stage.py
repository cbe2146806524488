"""The ``encoder`` stage: train the TFSF encoder on the clips artifact and write the encoder artifact.

Outputs (docs/contracts.md, "encoder"): ``model.safetensors``, ``encoder_config.json`` (``artifact``),
``curves.parquet``, ``curves.png`` (``curves``). The training itself is ``train.train_encoder``; resuming
from ``ctx.checkpoint_dir`` is ``checkpoint``'s (docs/encoder.md, "Resume").
"""

# `kept plan` imports every stage module to read its declaration: torch, pandas and the encoder's algorithm
# modules are imported inside run_encoder_stage, so this module stays cheap to import.

from __future__ import annotations

from kept_lib.engine.stage_api import ArtifactView, StageContext, StageInputError, stage
from kept_lib.video_encoder.config import EncoderTrainConfig


@stage("encoder", sections=("encoder",),
       outputs=("model.safetensors", "encoder_config.json", "curves.parquet", "curves.png"), description="TFSF video encoder, self-supervised with hard negatives")
def run_encoder_stage(ctx: StageContext, dataset: ArtifactView, clips: ArtifactView) -> dict:
    """Stage ``encoder``: train the TFSF encoder on clips/encoder.parquet; save the best-validation checkpoint.

    Parents: ``dataset`` (the dataroot), ``clips`` (encoder.parquet, val.parquet; kb.parquet as the database of
    the validation retrieval metric when ``retrieval_database="kb"``).

    Returns:
        Summary: best_val_loss, best_epoch, untrained_val_loss, select_by, best_val_retrieval_ade,
        untrained_val_retrieval_ade (metres), final_train_loss, epochs, steps,
        train_clips, val_clips, parameters, seconds, resumed_from_epoch (0 = a fresh run; resumes from the
        newest compatible checkpoint in ``ctx.checkpoint_dir``).
    """
    from kept_lib.caching import MIB
    from kept_lib.dataset import get_dataroot
    from kept_lib.dataset.paths import check_table_paths
    from kept_lib.engine.parallel import torch_threads
    from kept_lib.video_encoder import train
    from kept_lib.video_encoder.artifact import save_encoder
    from kept_lib.video_encoder.curves import render_curves
    from kept_lib.video_encoder.splits import split_train_val

    cfg = ctx.config
    if not isinstance(cfg, EncoderTrainConfig):
        raise StageInputError(f"encoder stage needs an EncoderTrainConfig, got {type(cfg).__name__}")
    dataroot, _version = get_dataroot(dataset)
    clips_view = clips
    encoder_clips = clips_view.read_parquet("encoder.parquet")
    val_clips = clips_view.read_parquet("val.parquet") if cfg.val_source == "val_subset" else None
    train_clips, val = split_train_val(encoder_clips, val_clips, cfg)
    retrieval_db = clips_view.read_parquet("kb.parquet") if cfg.retrieval_database == "kb" else None
    for name, table in (("encoder.parquet", encoder_clips), ("val.parquet", val_clips), ("kb.parquet", retrieval_db)):
        if table is not None:  # every frame path stays inside the dataroot before one is opened
            check_table_paths(dataroot, table, f"clips/{clips_view.key}/{name}", columns=("front_paths",))
    with torch_threads(cfg.torch_threads):
        result = train.train_encoder(cfg, train_clips, val, dataroot, progress=ctx.progress,
                                     checkpoint_dir=ctx.checkpoint_dir, retrieval_db=retrieval_db,
                                     frame_cache_bytes=ctx.cache_mib.frames * MIB,
                                     loader_workers=ctx.loader_workers)

    save_encoder(result.model, ctx.out_dir)
    result.curves.to_parquet(ctx.out_dir / "curves.parquet", index=False)
    render_curves(result.curves, ctx.out_dir / "curves.png")
    trained = result.curves[result.curves["epoch"] > 0]
    return {
        "best_val_loss": round(result.best_val_loss, 6),
        "best_epoch": result.best_epoch,
        "untrained_val_loss": round(float(result.curves["val_loss"].iloc[0]), 6),
        "select_by": cfg.select_by,
        "best_val_retrieval_ade": round(result.best_val_retrieval_ade, 4),
        "untrained_val_retrieval_ade": round(float(result.curves["val_retrieval_ade"].iloc[0]), 4),
        "final_train_loss": round(float(trained["train_loss"].iloc[-1]), 6),
        "epochs": cfg.epochs,
        "steps": int(trained["step"].iloc[-1]),
        "train_clips": result.train_clips,
        "val_clips": result.val_clips,
        "val_source": cfg.val_source,
        "parameters": int(sum(p.numel() for p in result.model.parameters())),
        "seconds": round(result.seconds, 1),
        "resumed_from_epoch": result.resumed_from_epoch,
    }
