"""Stage functions ``stage_a``, ``stage_b``, ``stage_c``: build the SFT set, train LoRA, save adapter + merged model.

Each stage:

1. finds its starting model: the ``model/`` of the first parent present among ``stage_b``, ``stage_a``,
   ``backbone`` (so a disabled Stage A or B simply means the next stage gets the earlier parent);
2. builds its SFT set from the clips (and, for Stage C, the retrieval) and writes it under ``data/``
   (``train.jsonl``, ``val.jsonl``, and the LLaMA-Factory sharegpt export with its ``dataset_info.json``);
3. applies its freeze policy (``trainable`` map) -- a fresh LoRA on the parent's merged weights
   (``merge_previous=True``), or the parent's adapter continued on the parent's own base (``False``);
4. trains (``kept_lib.finetune.train.train_lora``), resuming from ``checkpoint_dir`` if a previous attempt
   was interrupted;
5. writes ``adapter/`` (peft save_pretrained), ``model/`` (merged weights + processor, the same layout as
   ``backbone/model``), ``curves.parquet`` / ``curves.png``, ``lineage.json`` and ``trainable.json``.

Checkpoints for resume go to ``ctx.checkpoint_dir`` when the store provides it (a stable per-key folder
outside the temporary artifact folder); otherwise to ``ctx.out_dir/checkpoints`` (which survives only a
successful run, so resume then does not work across failures; the folder is removed at the end).

Data parallel (``kept_lib.finetune.launch`` under ``torchrun`` / ``accelerate launch``): every rank runs the
same stage function on the same parents; each builds the SFT set itself (checked identical across ranks),
trains its shard of it (``train_lora``), and only rank 0 writes files (data, adapter, model, curves).
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from kept_lib.dataset import get_dataroot
from kept_lib.finetune.config import LoRAStageConfig, StageAConfig, StageBConfig, StageCConfig
from kept_lib.finetune.data import (
    EncodedSFTDataset,
    SFTEncoder,
    build_stage_a_samples,
    build_stage_b_samples,
    build_stage_c_samples,
    export_llamafactory,
    token_stats,
    write_jsonl,
)
from kept_lib.finetune.lora import apply_trainable, count_parameters, merge_lora, trainable_parameter_names
from kept_lib.finetune.train import save_curves, train_lora
from kept_lib.stage_api import ArtifactView, StageContext, StageInputError

#: Where a stage looks for the model it starts from, in order of preference.
PARENT_MODEL_ORDER = ("stage_b", "stage_a", "backbone")
LINEAGE_FILE = "lineage.json"


# ------------------------------------------------------------------------------------------ parents


def _vlm_config(ctx: StageContext):
    from kept_lib.vlm.config import VLMConfig

    cfg = ctx.sections.get("vlm")
    if not isinstance(cfg, VLMConfig):
        raise StageInputError(f"stage {ctx.stage!r} needs the 'vlm' config section (VLMConfig) in ctx.sections")
    return cfg


def _model_dir_of(view: ArtifactView, vlm_cfg) -> Path:
    if view.stage == "backbone":
        from kept_lib.vlm.backbone import resolve_model_source

        return resolve_model_source(vlm_cfg, view)
    return view.file("model")


def find_parent_model(ctx: StageContext, order: Sequence[str] = PARENT_MODEL_ORDER) -> tuple[ArtifactView, Path]:
    """(parent artifact, its model folder): the first of ``order`` present in ``ctx.parents``.

    Raises:
        StageInputError: none of them is a parent.
    """
    vlm_cfg = _vlm_config(ctx)
    for name in order:
        if name in ctx.parents:
            view = ctx.parents[name]
            return view, _model_dir_of(view, vlm_cfg)
    raise StageInputError(f"stage {ctx.stage!r} needs one of the parents {list(order)}; has {sorted(ctx.parents)}")


def _sibling(view: ArtifactView, stage: str, key: str) -> ArtifactView:
    """Another artifact of the same store (``<root>/<stage>/<key>``), for walking lineage."""
    path = view.path.parent.parent / stage / key
    if not path.is_dir():
        raise StageInputError(f"lineage names artifact {stage}/{key[:12]}, which is not in the store at {path}")
    manifest = {}
    if (path / "manifest.json").is_file():
        manifest = json.loads((path / "manifest.json").read_text(encoding="utf-8"))
    return ArtifactView(stage=stage, key=key, path=path, manifest=manifest)


def resolve_start(ctx: StageContext, cfg: LoRAStageConfig) -> dict[str, Any]:
    """Where training starts: the base model folder and (keep-one-adapter mode) the adapter to continue.

    Returns:
        {"parent": view, "base_view": view, "base_dir": Path, "adapter_dir": Path | None}
    """
    parent, parent_dir = find_parent_model(ctx)
    if cfg.merge_previous or not (parent.path / LINEAGE_FILE).is_file():
        return {"parent": parent, "base_view": parent, "base_dir": parent_dir, "adapter_dir": None}
    lineage = parent.read_json(LINEAGE_FILE)
    base = lineage["adapter_base"]
    base_view = _sibling(parent, base["stage"], base["key"])
    return {"parent": parent, "base_view": base_view, "base_dir": _model_dir_of(base_view, _vlm_config(ctx)),
            "adapter_dir": parent.file("adapter")}


def _checkpoint_dir(ctx: StageContext) -> tuple[Path, bool]:
    ck = getattr(ctx, "checkpoint_dir", None)
    if ck:
        return Path(ck), False
    return ctx.out_dir / "checkpoints", True


# ------------------------------------------------------------------------------------------ the common run


def run_lora_stage(
    ctx: StageContext,
    cfg: LoRAStageConfig,
    build_sets: Callable[[Path], tuple[list[dict[str, Any]], list[dict[str, Any]]]],
    *,
    export_name: str,
) -> dict[str, Any]:
    """Everything the three stages share (see the module docstring).

    Args:
        ctx: the stage context.
        cfg: the stage's config.
        build_sets: ``dataroot -> (train samples, val samples)``.
        export_name: dataset name in the LLaMA-Factory export (``kept_stage_a`` ...).

    Returns:
        The summary: data sizes, token statistics, parameter counts, losses, timings.
    """
    from accelerate import PartialState

    from kept_lib.parallel import torch_threads
    from kept_lib.store import digest
    from kept_lib.vlm.backbone import cpu_threads_for, load_vlm, resolve_dtype, select_device

    if not cfg.enabled:
        raise StageInputError(f"stage {ctx.stage!r} is disabled (enabled: false); the pipeline should skip it")
    t0 = time.monotonic()
    vlm_cfg = _vlm_config(ctx)
    device, dtype = select_device(vlm_cfg.device)
    dtype = resolve_dtype(vlm_cfg.dtype, device) if vlm_cfg.dtype != "auto" else dtype
    main = PartialState(cpu=device.type == "cpu").is_main_process  # True without a launcher
    dataroot, version = get_dataroot(ctx.parent("dataset"))
    train_samples, val_samples = build_sets(dataroot)
    if not train_samples:
        raise StageInputError(f"stage {ctx.stage!r}: the training set is empty (check the clips / VQA tables)")
    if main:
        data_dir = ctx.out_dir / "data"
        write_jsonl(train_samples, data_dir / "train.jsonl")
        write_jsonl(val_samples, data_dir / "val.jsonl")
        export_llamafactory(train_samples, data_dir / "llamafactory", export_name, media_dir=dataroot)
    data_digest = digest({"train": train_samples, "val": val_samples})
    t_data = time.monotonic() - t0

    start = resolve_start(ctx, cfg)
    model, processor = load_vlm(start["base_dir"], device="cpu", dtype=dtype, for_training=True)
    model = apply_trainable(model, cfg, adapter_dir=start["adapter_dir"])
    trainable = trainable_parameter_names(model)
    counts = count_parameters(model)
    if main:
        ctx.write_json("trainable.json", {"trainable": cfg.trainable, "target_modules": cfg.target_modules,
                                           "parameters": trainable, "counts": counts})

    encoder = SFTEncoder(processor, dataroot, vlm_cfg.image_size)
    train_set = EncodedSFTDataset(train_samples, encoder)
    val_set = EncodedSFTDataset(val_samples, encoder)
    stats = token_stats(train_set)
    ckpt_dir, ckpt_in_out = _checkpoint_dir(ctx)
    ctx.log.info("%s: %d train / %d val samples, %d trainable parameters, from %s",
                 ctx.stage, len(train_set), len(val_set), counts["trainable"], start["base_dir"])
    # The tiny backbone trains on 1 torch thread on CPU, like predict (vlm.cpu_threads; docs/vlm.md):
    # its ops are too small to gain from threads, and OpenMP spin-waits cost a lot on a busy machine.
    threads = cpu_threads_for(vlm_cfg) if device.type == "cpu" else None
    with torch_threads(threads):
        result = train_lora(
            model, train_set, val_set, cfg,
            pad_token_id=encoder.pad_id, checkpoint_dir=ckpt_dir, device=device, dtype=dtype,
            progress=ctx.progress, log=ctx.log, data_digest=data_digest,
        )
    t_train = time.monotonic() - t0 - t_data

    if main:
        if "lora" in cfg.trainable.values():
            model.save_pretrained(ctx.out_dir / "adapter")
        merged = merge_lora(model)
        if cfg.save_merged:
            merged.save_pretrained(ctx.out_dir / "model")
            processor.save_pretrained(ctx.out_dir / "model")
        save_curves(result.curves, ctx.out_dir, title=f"{ctx.stage}: {len(train_set)} samples")
        adapter_base = start["base_view"]
        ctx.write_json(LINEAGE_FILE, {
            "parent": {"stage": start["parent"].stage, "key": start["parent"].key},
            "adapter_base": {"stage": adapter_base.stage, "key": adapter_base.key},
            "merge_previous": cfg.merge_previous,
            "continued_adapter": start["adapter_dir"] is not None,
        })
    if ckpt_in_out and main:
        shutil.rmtree(ckpt_dir, ignore_errors=True)
    return {
        "start_from": f"{start['parent'].stage}/{start['parent'].key[:12]}",
        "dataset_version": version,
        "n_train": len(train_set),
        "n_val": len(val_set),
        "tasks": _task_counts(train_samples),
        **{f"tokens_{k}": round(v, 1) for k, v in stats.items()},
        "trainable_parameters": counts["trainable"],
        "total_parameters": counts["total"],
        "device": str(device),
        "cpu_threads": threads,
        "dtype": str(dtype).replace("torch.", ""),
        **result.summary(),
        "data_s": round(t_data, 2),
        "train_s": round(t_train, 2),
        "samples_per_s": round(sum(result.rank_samples) / max(t_train, 1e-9), 3),  # all ranks together
        "checkpoint_dir": str(ckpt_dir) if not ckpt_in_out else None,
    }


def _task_counts(samples: Sequence[dict[str, Any]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for s in samples:
        out[s["task"]] = out.get(s["task"], 0) + 1
    return out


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


# ------------------------------------------------------------------------------------------ the stages


def run_stage_a(ctx: StageContext) -> dict[str, Any]:
    """Stage A: spatial VQA (class, size, distance) on the CAM_FRONT t0 image of the finetune clips."""
    cfg = _check_config(ctx, StageAConfig)
    clips_view = ctx.parent("clips")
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

    return run_lora_stage(ctx, cfg, build, export_name="kept_stage_a")


def run_stage_b(ctx: StageContext) -> dict[str, Any]:
    """Stage B: surround-view (6 cameras at t0) trajectory SFT on the finetune clips."""
    cfg = _check_config(ctx, StageBConfig)
    vlm_cfg = _vlm_config(ctx)
    clips_view = ctx.parent("clips")

    def build(dataroot: Path):
        kw = dict(include_ego_status=vlm_cfg.include_ego_status, include_command=vlm_cfg.include_command, seed=cfg.seed)
        train = build_stage_b_samples(_train_clips(clips_view, cfg.clips_file, ctx.stage), max_samples=cfg.max_samples, **kw)
        val_clips = _val_clips(clips_view, cfg.val_limit)
        val = [] if val_clips is None else build_stage_b_samples(val_clips, max_samples=cfg.val_limit, **kw)
        return train, val

    return run_lora_stage(ctx, cfg, build, export_name="kept_stage_b")


def run_stage_c(ctx: StageContext) -> dict[str, Any]:
    """Stage C: front-view 7-frame trajectory SFT with top-K retrieved exemplars, as at inference."""
    cfg = _check_config(ctx, StageCConfig)
    vlm_cfg = _vlm_config(ctx)
    clips_view = ctx.parent("clips")
    retrieve = ctx.parent("retrieve") if cfg.top_k > 0 else None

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

    return run_lora_stage(ctx, cfg, build, export_name="kept_stage_c")


__all__ = [
    "PARENT_MODEL_ORDER",
    "find_parent_model",
    "resolve_start",
    "run_lora_stage",
    "run_stage_a",
    "run_stage_b",
    "run_stage_c",
]
