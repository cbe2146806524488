"""The fine-tuning run every LoRA stage makes: SFT set, start model, training, saved adapter and model.

``run_lora_stage`` (called by ``kept_lib.finetune.stage.run_stage_a / b / c`` with the stage's set builder):

1. resolves the model it starts from, the stage's ``start`` input (``kept_lib.finetune.start_model``);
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

Data parallel (``flows/finetune_launch.py`` under ``torchrun`` / ``accelerate launch``): every rank runs the
same stage function on the same parents; each builds the SFT set itself (checked identical across ranks),
trains its shard of it (``train_lora``), and only rank 0 writes files (data, adapter, model, curves).
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from kept_lib.caching import MIB
from kept_lib.dataset import get_dataroot
from kept_lib.dataset.paths import RootedPaths
from kept_lib.finetune.config import LoRAStageConfig
from kept_lib.finetune.curves import save_curves
from kept_lib.finetune.encoding import EncodedSFTDataset, SFTEncoder, token_stats
from kept_lib.finetune.lora import apply_trainable, count_parameters, merge_lora, trainable_parameter_names
from kept_lib.finetune.loss import NumberTargets
from kept_lib.finetune.sft_files import export_llamafactory, sample_images, write_jsonl
from kept_lib.finetune.start_model import LINEAGE_FILE, resolve_start, vlm_config
from kept_lib.finetune.train import train_lora
from kept_lib.engine.stage_api import ArtifactView, StageContext, StageInputError


def run_lora_stage(
    ctx: StageContext,
    cfg: LoRAStageConfig,
    build_sets: Callable[[Path], tuple[list[dict[str, Any]], list[dict[str, Any]]]],
    *,
    start_from: ArtifactView,
    dataset: ArtifactView | None,
    export_name: str,
) -> dict[str, Any]:
    """Everything the three stages share (see the module docstring).

    Args:
        ctx: the stage context.
        cfg: the stage's config.
        build_sets: ``media root -> (train samples, val samples)``: the dataset's dataroot, or, for a stage
            given no dataset (generated samples), the artifact folder ``ctx.out_dir``.
        start_from: the model artifact training starts from (the stage's ``start`` input).
        dataset: the dataset artifact whose images the samples name; None for generated samples.
        export_name: dataset name in the LLaMA-Factory export (``kept_stage_a`` ...).

    Returns:
        The summary: data sizes, token statistics, parameter counts, losses, timings.
    """
    from accelerate import PartialState

    from kept_lib.engine.parallel import torch_threads
    from kept_lib.engine.artifact_keys import digest
    from kept_lib.engine.store_errors import require_free_space
    from kept_lib.vlm.backbone import cpu_threads_for, load_vlm, resolve_dtype, select_device

    if not cfg.enabled:
        raise StageInputError(f"stage {ctx.stage!r} is disabled (enabled: false); the pipeline should skip it")
    t0 = time.monotonic()
    vlm_cfg = vlm_config(ctx)
    device, dtype = select_device(vlm_cfg.device)
    dtype = resolve_dtype(vlm_cfg.dtype, device) if vlm_cfg.dtype != "auto" else dtype
    main = PartialState(cpu=device.type == "cpu").is_main_process  # True without a launcher
    # A stage whose samples are generated (pretrain) is given no dataset: its media root is its own
    # artifact folder, where the set builder writes the frames it generates.
    generated = dataset is None
    dataroot, version = (ctx.out_dir, None) if generated else get_dataroot(dataset)
    train_samples, val_samples = build_sets(dataroot)
    if not train_samples:
        raise StageInputError(f"stage {ctx.stage!r}: the training set is empty (check the clips / VQA tables)")
    rooted = RootedPaths(dataroot)  # every image a sample names stays inside the dataroot, checked before training
    for sample in (*train_samples, *val_samples):
        rooted.check_all(sample_images(sample), f"stage {ctx.stage!r}, sample {sample.get('id')!r} "
                                                "(image paths from the clips artifact's front_paths / surround_paths)")
    if main:
        data_dir = ctx.out_dir / "data"
        write_jsonl(train_samples, data_dir / "train.jsonl")
        write_jsonl(val_samples, data_dir / "val.jsonl")
        # generated media live in the artifact (relative paths); the temporary folder's name would go stale
        export_llamafactory(train_samples, data_dir / "llamafactory", export_name,
                            media_dir=None if generated else dataroot,
                            mask_history=cfg.supervise == "last_answer")
    data_digest = digest({"train": train_samples, "val": val_samples})
    t_data = time.monotonic() - t0

    start = resolve_start(start_from, cfg, vlm_cfg)
    model, processor = load_vlm(start["base_dir"], device="cpu", dtype=dtype, for_training=True)
    try:
        model = apply_trainable(model, cfg, adapter_dir=start["adapter_dir"])
    except ValueError as e:  # a freeze policy this model cannot serve: the stage's config, before any step
        raise StageInputError(f"stage {ctx.stage!r}: {e}") from None
    trainable = trainable_parameter_names(model)
    counts = count_parameters(model)
    if main:  # what it will write is known now (the merged model's weights): refuse a too-full disk before training
        adapter = sum(p.numel() * p.element_size() for p in model.parameters() if p.requires_grad)
        merged = sum(p.numel() * p.element_size() for p in model.parameters()) if cfg.save_merged else 0
        require_free_space(ctx.out_dir, adapter + merged,
                           f"stage {ctx.stage!r}'s adapter{' and merged model' if cfg.save_merged else ''}")
    if main:
        ctx.write_json("trainable.json", {"trainable": cfg.trainable, "target_modules": cfg.target_modules,
                                           "parameters": trainable, "counts": counts})

    # the caches' budget (run.cache_mib) is the stage's: this process and each loader worker get an equal share
    share = ctx.loader_workers + 1
    encoder = SFTEncoder(processor, dataroot, vlm_cfg.image_size, supervise=cfg.supervise,
                         image_cache_bytes=ctx.cache_mib.images * MIB // share,
                         pixel_cache_bytes=ctx.cache_mib.pixels * MIB // share)
    train_set = EncodedSFTDataset(train_samples, encoder)
    val_set = EncodedSFTDataset(val_samples, encoder)
    stats = token_stats(train_set)
    ckpt_dir, ckpt_in_out = _checkpoint_dir(ctx)
    ctx.log.info("%s: %d train / %d val samples, %d trainable parameters, from %s",
                 ctx.stage, len(train_set), len(val_set), counts["trainable"], start["base_dir"])
    # The tiny backbone trains micro-batches of 1 on 1 torch thread on CPU, like predict (vlm.cpu_threads;
    # docs/vlm.md): their ops are too small to gain from threads, and OpenMP spin-waits cost a lot on a
    # busy machine; larger micro-batches (the defaults: 2 in Stage A/B/C, 8 in pretrain) get torch's default.
    threads = cpu_threads_for(vlm_cfg, cfg.per_device_batch_size) if device.type == "cpu" else None
    number_targets = (NumberTargets.of_tokenizer(processor.tokenizer, cfg.number_label_sigma)
                      if cfg.number_label_sigma > 0 else None)
    with torch_threads(threads):
        result = train_lora(
            model, train_set, val_set, cfg,
            pad_token_id=encoder.pad_id, checkpoint_dir=ckpt_dir, device=device, dtype=dtype,
            progress=ctx.progress, log=ctx.log, data_digest=data_digest, number_targets=number_targets,
            loader_workers=ctx.loader_workers,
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


def _checkpoint_dir(ctx: StageContext) -> tuple[Path, bool]:
    ck = getattr(ctx, "checkpoint_dir", None)
    if ck:
        return Path(ck), False
    return ctx.out_dir / "checkpoints", True


__all__ = ["run_lora_stage"]
