"""Stage functions ``stage_a``, ``stage_b``, ``stage_c``: read the clips (and retrieval), run the LoRA recipe.

Each adapter checks its config, reads its parents' tables and hands ``kept_lib.finetune.recipe.run_lora_stage``
the function that builds its SFT set (``kept_lib.finetune.samples``) and ``start``, the model it fine-tunes
(which stage that is, when Stage A or B is switched off, is the DAG's: kept_lib/pipeline.py); the recipe
trains and writes ``data/``, ``adapter/``, ``model/``, the curves, ``lineage.json`` and ``trainable.json``.
"""

# `kept plan` imports this module to read the stage declarations: every heavy module (pandas, torch, the
# package's algorithm modules) is imported inside the adapter that needs it, so the import stays cheap.

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from kept_lib.finetune.config import LoRAStageConfig, PretrainConfig, StageAConfig, StageBConfig, StageCConfig
from kept_lib.engine.stage_api import ArtifactView, StageContext, StageInputError, stage

if TYPE_CHECKING:
    import pandas as pd


def _check_config(ctx: StageContext, cls: type[LoRAStageConfig]) -> LoRAStageConfig:
    if not isinstance(ctx.config, cls):
        raise StageInputError(f"stage {ctx.stage!r} expects a {cls.__name__}, got {type(ctx.config).__name__}")
    return ctx.config


def _train_clips(clips_view: ArtifactView, name: str, stage: str) -> pd.DataFrame:
    """The training clips file; an empty one raises EmptySubsetError naming the subset."""
    from kept_lib.clips.schema import require_clips

    return require_clips(clips_view.read_parquet(name), clips_view, name, stage)


def _val_clips(clips_view: ArtifactView, limit: int) -> pd.DataFrame | None:
    if limit == 0 or not (clips_view.path / "val.parquet").is_file():
        return None
    return clips_view.read_parquet("val.parquet")


# What every artifact of the recipe has (the adapter and merged model depend on the trainable map and
# save_merged; data/ on the stage): kept_lib/finetune/recipe.py writes them.
LORA_OUTPUTS = ("lineage.json", "trainable.json", "curves.parquet", "curves.png")


# Only the tiny backbone is pretrained: a local checkpoint (real weights) arrives knowing numbers, so a
# `vlm.model` path (e.g. in `kept ablate backbones`) skips the stage whatever `pretrain.enabled` says.
@stage("pretrain", sections=("vlm", "pretrain"), outputs=LORA_OUTPUTS,
       enabled=lambda cfg: cfg.pretrain.enabled and cfg.vlm.model == "tiny",
       description="the tiny backbone's number prior: a generated kinematics corpus (never the dataset)")
def run_pretrain(ctx: StageContext, start: ArtifactView) -> dict[str, Any]:
    """Stage ``pretrain``: train the backbone on the generated kinematics corpus (``kept_lib.finetune.kinematics``).

    Its only parent is the backbone (``start``): no scene of the dataset reaches it. The prompts follow ``vlm``'s input
    protocol (ego status, command) so that they read as Stage C's; their frame slots hold generated noise
    frames, written to ``frames/`` in the artifact.
    """
    from kept_lib.finetune.kinematics import kinematics_samples, write_noise_frames
    from kept_lib.finetune.recipe import run_lora_stage
    from kept_lib.finetune.start_model import vlm_config

    cfg = _check_config(ctx, PretrainConfig)
    vlm_cfg = vlm_config(ctx)

    def build(artifact_dir: Path):
        # content-free frames in the image slots, so the number skills are learnt around image tokens
        names = write_noise_frames(artifact_dir / "frames", cfg.noise_frames, vlm_cfg.image_size, cfg.seed)
        kw = dict(top_k=cfg.top_k, include_ego_status=vlm_cfg.include_ego_status,
                  include_command=vlm_cfg.include_command, reference_spread=cfg.reference_spread,
                  change_probability=cfg.change_probability, stopped_fraction=cfg.stopped_fraction,
                  max_speed=cfg.max_speed, command_threshold_m=cfg.command_threshold_m, frame_paths=[f"frames/{n}" for n in names])
        train = kinematics_samples(cfg.max_samples, seed=cfg.seed, id_prefix="train", **kw)
        # validation draws from its own stream (seed + 1), so no validation sample is a training one
        val = kinematics_samples(cfg.val_limit, seed=cfg.seed + 1, id_prefix="val", **kw) if cfg.val_limit else []
        return train, val

    return run_lora_stage(ctx, cfg, build, start_from=start, dataset=None, export_name="kept_pretrain")


@stage("stage_a", sections=("vlm", "stage_a"), outputs=LORA_OUTPUTS, enabled=lambda cfg: cfg.stage_a.enabled,
       description="LoRA stage A: spatial VQA (class, size, distance)")
def run_stage_a(ctx: StageContext, start: ArtifactView, dataset: ArtifactView, clips: ArtifactView) -> dict[str, Any]:
    """Stage A: spatial VQA (class, size, distance) on the CAM_FRONT t0 image of the finetune clips."""
    from kept_lib.finetune.recipe import run_lora_stage
    from kept_lib.finetune.samples import build_stage_a_samples

    cfg = _check_config(ctx, StageAConfig)
    clips_view = clips
    vqa = clips_view.read_parquet("vqa_objects.parquet")

    def build(dataroot: Path):
        kw = dict(tasks=cfg.tasks, questions_per_object=cfg.questions_per_object,
                  min_visibility=cfg.min_visibility, max_distance_m=cfg.max_distance_m, seed=cfg.seed)
        train = build_stage_a_samples(vqa, _train_clips(clips_view, "finetune.parquet", ctx.stage), dataroot,
                                      max_samples=cfg.max_samples, **kw)
        val_clips = _val_clips(clips_view, cfg.val_limit)
        val = [] if val_clips is None else build_stage_a_samples(vqa, val_clips, dataroot,
                                                                 max_samples=cfg.val_limit, **kw)
        return train, val

    return run_lora_stage(ctx, cfg, build, start_from=start, dataset=dataset, export_name="kept_stage_a")


@stage("stage_b", sections=("vlm", "stage_b"), outputs=LORA_OUTPUTS, enabled=lambda cfg: cfg.stage_b.enabled,
       description="LoRA stage B: surround-view trajectory prediction")
def run_stage_b(ctx: StageContext, start: ArtifactView, dataset: ArtifactView, clips: ArtifactView) -> dict[str, Any]:
    """Stage B: surround-view (6 cameras at t0) trajectory SFT on the finetune clips."""
    from kept_lib.finetune.recipe import run_lora_stage
    from kept_lib.finetune.samples import build_stage_b_samples
    from kept_lib.finetune.start_model import vlm_config

    cfg = _check_config(ctx, StageBConfig)
    vlm_cfg = vlm_config(ctx)
    clips_view = clips

    def build(dataroot: Path):
        kw = dict(include_ego_status=vlm_cfg.include_ego_status, include_command=vlm_cfg.include_command, seed=cfg.seed)
        train = build_stage_b_samples(_train_clips(clips_view, cfg.clips_file, ctx.stage), max_samples=cfg.max_samples, **kw)
        val_clips = _val_clips(clips_view, cfg.val_limit)
        val = [] if val_clips is None else build_stage_b_samples(val_clips, max_samples=cfg.val_limit, **kw)
        return train, val

    return run_lora_stage(ctx, cfg, build, start_from=start, dataset=dataset, export_name="kept_stage_b")


@stage("stage_c", sections=("vlm", "stage_c"), outputs=LORA_OUTPUTS, description="LoRA stage C: 7 front frames with retrieved exemplars")
def run_stage_c(ctx: StageContext, start: ArtifactView, dataset: ArtifactView, clips: ArtifactView,
                retrieve: ArtifactView) -> dict[str, Any]:
    """Stage C: front-view 7-frame trajectory SFT with top-K retrieved exemplars, as at inference (``retrieve``
    is read only when ``top_k > 0``)."""
    from kept_lib.finetune.recipe import run_lora_stage
    from kept_lib.finetune.samples import build_stage_c_samples
    from kept_lib.finetune.start_model import vlm_config

    cfg = _check_config(ctx, StageCConfig)
    vlm_cfg = vlm_config(ctx)
    clips_view = clips
    retrieve = retrieve if cfg.top_k > 0 else None

    def build(dataroot: Path):
        kb = clips_view.read_parquet("kb.parquet") if cfg.top_k > 0 else None
        kw = dict(top_k=cfg.top_k, include_ego_status=vlm_cfg.include_ego_status,
                  include_command=vlm_cfg.include_command, seed=cfg.seed)
        train = build_stage_c_samples(
            _train_clips(clips_view, cfg.clips_file, ctx.stage),
            retrieve.read_parquet("finetune.parquet") if retrieve else None, kb,
            max_samples=cfg.max_samples, **kw,
        )
        val_clips = _val_clips(clips_view, cfg.val_limit)
        val = []
        if val_clips is not None:
            val = build_stage_c_samples(val_clips, retrieve.read_parquet("val.parquet") if retrieve else None,
                                        kb, max_samples=cfg.val_limit, **kw)
        return train, val

    return run_lora_stage(ctx, cfg, build, start_from=start, dataset=dataset, export_name="kept_stage_c")


__all__ = ["run_pretrain", "run_stage_a", "run_stage_b", "run_stage_c"]
