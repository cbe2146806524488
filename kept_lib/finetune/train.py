"""The LoRA supervised fine-tuning loop shared by Stage A, B and C.

A plain PyTorch loop (no ``transformers.Trainer``) made data-parallel by ``accelerate.Accelerator``:

- loss: token-level cross-entropy on the assistant answer only (``labels == -100`` elsewhere), normalised by
  the number of answer tokens in the whole accumulation window (so micro-batch size does not reweight);
- AdamW on the trainable parameters, linear warm-up then cosine (``kept_lib.training.lr_scheduler``,
  transformers' schedules, as the encoder), gradient accumulation, gradient clipping;
- the sample order is a pure function of ``(seed, epoch)`` and the batch settings, so a run can be resumed
  exactly: every ``checkpoint_every_steps`` optimizer steps it writes, under ``checkpoint_dir``, a checkpoint in
  the format of ``kept_lib.training``: the trainable weights and the AdamW moments (safetensors), the
  scheduler / step counter / loss curves / RNG (JSON + safetensors). A rerun with the same
  ``checkpoint_dir`` continues from the newest complete checkpoint and reaches the same weights as an
  uninterrupted run (tested). No pickle anywhere.

Data parallel (every rank of ``torchrun`` / ``accelerate launch`` calls ``train_lora`` on the same data;
``kept_lib.finetune.launch`` is the entry point that arranges this for the pipeline's stages). A run on
``W`` ranks trains what one process trains with the same config -- the same optimizer steps on the same
samples, the same schedule -- which is why the artifact key holds no world size:

- the effective batch is ``per_device_batch_size x grad_accum`` whatever ``W``: each rank accumulates
  ``grad_accum / W`` micro-batches per optimizer step (``grad_accum_per_rank``; a ``grad_accum`` that ``W``
  does not divide is refused before anything trains);
- the single-process plan (``micro_batch_plan(n, cfg)``) cuts each epoch's permutation into micro-batches of
  ``per_device_batch_size`` and chains the epochs; step ``s`` is its micro-batches ``s*a .. s*a + a-1``
  (``a = grad_accum``; a step may span an epoch end). Rank ``r`` of ``W`` takes its micro-batches
  ``r, r + W, r + 2W, ...``, so its step-``s`` window is ``s*a + r + W*k`` (``k < a/W``): over all ranks,
  the micro-batches of single-process step ``s``, at epoch ends and in the last, short step too; a rank left
  without one in the last step gets empty micro-batches (a zero-weight forward/backward, so every rank runs
  the same number of micro-batches and DDP collectives);
- DDP (``accelerator.prepare_model``) averages the gradients once per accumulation window (``no_sync`` on
  the other micro-batches); each rank's loss is divided by the answer tokens of the window summed over all
  ranks (times ``W``, undone by DDP's mean), so optimizer step ``s`` gets the single-process gradient of
  step ``s`` up to float summation order (tested: 2 ranks and 1 process of one config give the same
  weights and loss curves); the total steps, warm-up and LR schedule are the single-process ones;
- dropout (``lora_dropout``) draws from a generator seeded per micro-batch by ``(seed, index of the
  micro-batch in the single-process plan)``, so the same micro-batch gets the same mask on any rank;
- rank 0 chooses the checkpoint to resume from and every rank loads it; only rank 0 writes checkpoints;
- the ranks check that they agree on data and plan (else ``RuntimeError``), and measure how far their
  weights are from rank 0's before the first step (DDP then copies rank 0's) and at the end, and how often
  each sample was trained per epoch over all ranks (summary: ``world_size``, ``grad_accum_per_rank``,
  ``effective_batch_size``, ``rank_samples``, ``epoch_samples``, ``sample_visits_max``,
  ``rank_start_weight_max_abs_diff``, ``rank_weight_max_abs_diff``).

Without a launcher it is one process on one device.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch
from torch import nn

from kept_lib.finetune.config import LoRAStageConfig
from kept_lib.finetune.lora import component_of
from kept_lib.training import checkpoint_path, lr_scheduler, newest_checkpoint, read_checkpoint, save_checkpoint

IGNORE_INDEX = -100

ProgressFn = Callable[..., Iterator[Any]]


class SFTDataset(Protocol):
    """What the loop trains on: a sized, indexable set of encoded samples.

    Each item is a dict with ``input_ids`` and ``labels`` (1-D long tensors of equal length, labels
    ``-100`` outside the answer) and, for samples with images, ``pixel_values`` (N_patches, D) and
    ``image_grid_thw`` (N_images, 3).
    """

    def __len__(self) -> int: ...

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]: ...


@dataclass
class TrainResult:
    """What one training run did (all numbers measured)."""

    total_steps: int  # optimizer steps of the full schedule
    steps_done: int  # optimizer steps completed by the end of this call (== total_steps when finished)
    resumed_from_step: int  # 0 for a fresh run
    n_train: int
    n_val: int
    micro_batches: int  # micro-batches processed in this call (after resume)
    answer_tokens: int  # supervised tokens seen in this call
    wall_s: float
    curves: list[dict[str, float]] = field(default_factory=list)  # step, epoch, lr, train_loss, val_loss
    world_size: int = 1  # data-parallel ranks
    grad_accum_per_rank: int = 0  # micro-batches each rank accumulates per optimizer step (grad_accum / world)
    effective_batch_size: int = 0  # samples per optimizer step over all ranks: batch x grad_accum, any world
    rank_samples: list[int] = field(default_factory=list)  # samples each rank trained on in this call
    sample_visits_max: int = 0  # most trainings of one sample in one epoch, all ranks (1 = disjoint shards)
    epoch_samples: list[int] = field(default_factory=list)  # distinct samples trained per epoch in this call, all ranks
    rank_start_weight_max_abs_diff: float = 0.0  # the same before the first step of this call (after any resume)
    rank_weight_max_abs_diff: float = 0.0  # max |w_rank - w_rank0| over trainable weights at the end (0 = in sync)

    @property
    def train_losses(self) -> list[float]:
        return [r["train_loss"] for r in self.curves if not math.isnan(r["train_loss"])]

    @property
    def val_losses(self) -> list[float]:
        return [r["val_loss"] for r in self.curves if not math.isnan(r["val_loss"])]

    def summary(self) -> dict[str, Any]:
        tl, vl = self.train_losses, self.val_losses
        return {
            "total_steps": self.total_steps,
            "steps_done": self.steps_done,
            "resumed_from_step": self.resumed_from_step,
            "n_train": self.n_train,
            "n_val": self.n_val,
            "answer_tokens": self.answer_tokens,
            "wall_s": round(self.wall_s, 3),
            "world_size": self.world_size,
            "grad_accum_per_rank": self.grad_accum_per_rank,
            "effective_batch_size": self.effective_batch_size,
            "rank_samples": list(self.rank_samples),
            "sample_visits_max": self.sample_visits_max,
            "epoch_samples": list(self.epoch_samples),
            "rank_start_weight_max_abs_diff": self.rank_start_weight_max_abs_diff,
            "rank_weight_max_abs_diff": self.rank_weight_max_abs_diff,
            "first_train_loss": tl[0] if tl else None,
            "final_train_loss": float(sum(tl[-5:]) / len(tl[-5:])) if tl else None,
            "first_val_loss": vl[0] if vl else None,
            "final_val_loss": vl[-1] if vl else None,
            "best_val_loss": min(vl) if vl else None,
        }


# --------------------------------------------------------------------------------------------- batching


def collate(items: Sequence[dict[str, torch.Tensor]], pad_token_id: int) -> dict[str, torch.Tensor]:
    """Right-pad token tensors to the longest item and concatenate the vision tensors.

    Returns:
        ``input_ids`` (B, L), ``attention_mask`` (B, L), ``labels`` (B, L) and, when present,
        ``mm_token_type_ids`` (B, L),
        ``pixel_values`` (sum N_patches, D), ``image_grid_thw`` (sum N_images, 3) and the video equivalents.
    """
    if not items:
        raise ValueError("collate needs at least one item")
    length = max(int(it["input_ids"].shape[0]) for it in items)
    b = len(items)
    input_ids = torch.full((b, length), pad_token_id, dtype=torch.long)
    labels = torch.full((b, length), IGNORE_INDEX, dtype=torch.long)
    attention = torch.zeros((b, length), dtype=torch.long)
    for i, it in enumerate(items):
        n = int(it["input_ids"].shape[0])
        input_ids[i, :n] = it["input_ids"]
        labels[i, :n] = it["labels"]
        attention[i, :n] = 1
    out = {"input_ids": input_ids, "attention_mask": attention, "labels": labels}
    if any("mm_token_type_ids" in it for it in items):  # 0 text, 1 image, 2 video (Qwen2-VL M-RoPE)
        types = torch.zeros((b, length), dtype=torch.long)
        for i, it in enumerate(items):
            if "mm_token_type_ids" in it:
                types[i, : int(it["input_ids"].shape[0])] = it["mm_token_type_ids"]
        out["mm_token_type_ids"] = types
    for key in ("pixel_values", "image_grid_thw", "pixel_values_videos", "video_grid_thw"):
        parts = [it[key] for it in items if key in it and it[key] is not None and it[key].numel() > 0]
        if parts:
            out[key] = torch.cat(parts, dim=0)
    return out


def answer_token_loss(logits: torch.Tensor, labels: torch.Tensor) -> tuple[torch.Tensor, int]:
    """Summed next-token cross-entropy over supervised positions.

    Args:
        logits: (B, L, V) model output.
        labels: (B, L) with ``-100`` on masked positions (labels[t] is the token at t).

    Returns:
        (sum of token losses as a scalar tensor, number of supervised tokens).
    """
    shift_logits = logits[:, :-1, :].float()
    shift_labels = labels[:, 1:].to(shift_logits.device)
    n = int((shift_labels != IGNORE_INDEX).sum())
    loss = nn.functional.cross_entropy(
        shift_logits.reshape(-1, shift_logits.shape[-1]),
        shift_labels.reshape(-1),
        ignore_index=IGNORE_INDEX,
        reduction="sum",
    )
    return loss, n


def epoch_order(n: int, seed: int, epoch: int) -> list[int]:
    """The shuffled sample order of one epoch: a pure function of (n, seed, epoch)."""
    g = torch.Generator().manual_seed(int(seed) * 1_000_003 + int(epoch))
    return torch.randperm(n, generator=g).tolist()


def _grad_accum_field(cfg: LoRAStageConfig) -> str:
    """``stage_b.grad_accum`` for a ``StageBConfig`` (the pipeline's section names), else ``grad_accum``."""
    name = type(cfg).__name__
    if len(name) == len("StageXConfig") and name.startswith("Stage") and name.endswith("Config"):
        return f"stage_{name[5].lower()}.grad_accum"
    return "grad_accum"


def grad_accum_per_rank(cfg: LoRAStageConfig, world: int, field: str | None = None) -> int:
    """Micro-batches each of ``world`` data-parallel ranks accumulates per optimizer step: ``grad_accum / world``.

    So the effective batch is ``per_device_batch_size x grad_accum`` on any number of ranks, and a
    ``world``-rank run trains what one process trains with the same config (the artifact key, which holds
    no world size, names one result).

    Args:
        cfg: the stage config.
        world: the number of data-parallel ranks (1 = one process).
        field: the config field to name in the error (default ``stage_x.grad_accum`` from the config class).

    Raises:
        ValueError: ``world`` does not divide ``grad_accum``; the message says which ranks counts would.
    """
    if world < 1:
        raise ValueError(f"the world size must be >= 1, got {world}")
    accum = cfg.grad_accum
    if accum % world == 0:
        return accum // world
    field = field or _grad_accum_field(cfg)
    fits = [d for d in range(2, accum + 1) if accum % d == 0]
    ranks = (", ".join(map(str, fits[:-1])) + f" or {fits[-1]}" if len(fits) > 1 else str(fits[0])) if fits else ""
    use = f"use {ranks} ranks (or one process)" if fits else "run it in one process"
    raise ValueError(
        f"{field}={accum} cannot be split over {world} data-parallel ranks: each rank accumulates "
        f"{field} / ranks micro-batches per optimizer step, so that a step trains the same "
        f"{cfg.per_device_batch_size} x {accum} samples as one process does (the artifact key holds no world "
        f"size). Either {use}, or set {field} to a multiple of {world} (this changes the effective batch, "
        "hence the training and the artifact key)"
    )


def micro_batch_plan(n: int, cfg: LoRAStageConfig, rank: int = 0, world: int = 1) -> list[tuple[int, list[int]]]:
    """Every micro-batch of the run for one rank, as ``(epoch, sample indices)``, in order.

    The single-process plan (``world == 1``): each epoch's permutation (``epoch_order``; fractional
    ``epochs`` keep the leading fraction of the last epoch's) cut into micro-batches of
    ``per_device_batch_size`` (the last of an epoch may be short), epochs chained; optimizer step ``s`` is
    micro-batches ``s*a .. s*a + a - 1`` (``a = grad_accum``; a step may span an epoch end, the last may be
    short).

    Rank ``r`` of ``world`` gets the single-process micro-batches ``r, r + world, r + 2*world, ...``: with
    ``a' = a / world`` (``grad_accum_per_rank``) per step, its window of step ``s`` is ``s*a + r + world*k``
    (``k < a'``), so the windows of all ranks together are exactly single-process step ``s`` -- the same
    micro-batches, hence the same samples, in every step (epoch ends and the last step included). Every
    rank gets ``steps x a'`` micro-batches; a rank left short in the last step gets empty ones (``[]``),
    which the loop runs with zero weight.

    Raises:
        ValueError: empty training set, a rank outside the world, or ``world`` not dividing ``grad_accum``.
    """
    if n < 1:
        raise ValueError("the training set is empty")
    if not 0 <= rank < world:
        raise ValueError(f"rank {rank} is outside a world of {world}")
    per_rank = grad_accum_per_rank(cfg, world)
    plan: list[tuple[int, list[int]]] = []
    full = math.ceil(cfg.epochs)
    bs = cfg.per_device_batch_size
    for e in range(full):
        order = epoch_order(n, cfg.seed, e)
        if e == full - 1 and cfg.epochs < full:
            order = order[: max(1, round(len(order) * (cfg.epochs - e)))]
        plan += [(e, order[i : i + bs]) for i in range(0, len(order), bs)]
    if world == 1:
        return plan
    steps = math.ceil(len(plan) / cfg.grad_accum)  # all of them: a max_steps cap stops the loop, not the plan
    mine = plan[rank::world]
    return mine + [(plan[-1][0], [])] * (steps * per_rank - len(mine))


def total_optimizer_steps(n_micro: int, cfg: LoRAStageConfig, world: int = 1) -> int:
    """Optimizer steps of a plan of ``n_micro`` micro-batches per rank (``micro_batch_plan(n, cfg, r, world)``).

    The same for every world size that divides ``grad_accum``: ``ceil(single-process micro-batches /
    grad_accum)``, capped by ``max_steps``.
    """
    steps = math.ceil(n_micro / grad_accum_per_rank(cfg, world))
    return min(steps, cfg.max_steps) if cfg.max_steps else steps


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: LoRAStageConfig, total_steps: int):
    """``cfg.scheduler`` over ``total_steps`` with ``ceil(warmup_ratio * total_steps)`` warm-up steps."""
    return lr_scheduler(optimizer, cfg.scheduler, math.ceil(cfg.warmup_ratio * total_steps), total_steps)


# ------------------------------------------------------------------------------------------ checkpoints


def _load_trainable(weights: dict[str, torch.Tensor], named_params: Sequence[tuple[str, nn.Parameter]],
                    path: Path) -> None:
    """Copy a checkpoint's ``trainable`` tensors into the model's trainable parameters."""
    missing = [n for n, _ in named_params if n not in weights]
    if missing:
        raise ValueError(f"checkpoint {path} lacks trainable tensors {missing[:3]}...")
    with torch.no_grad():
        for n, p in named_params:
            p.copy_(weights[n].to(p.device, p.dtype))


# --------------------------------------------------------------------------------------------- the loop


def _to_device(batch: dict[str, torch.Tensor], device: torch.device, dtype: torch.dtype) -> dict[str, torch.Tensor]:
    out = {}
    for k, v in batch.items():
        v = v.to(device)
        if k.startswith("pixel_values"):
            v = v.to(dtype)
        out[k] = v
    return out


def _model_inputs(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v for k, v in batch.items() if k != "labels"}


@torch.no_grad()
def evaluate_loss(
    model: nn.Module,
    dataset: SFTDataset | None,
    pad_token_id: int,
    batch_size: int,
    device: torch.device,
    dtype: torch.dtype,
    accelerator: Any = None,
) -> float:
    """Token-weighted mean answer cross-entropy over ``dataset`` (NaN when empty)."""
    if dataset is None or len(dataset) == 0:
        return float("nan")
    rank, world = (accelerator.process_index, accelerator.num_processes) if accelerator else (0, 1)
    # Under DDP pass the unwrapped model: ranks may run different numbers of batches here, and a DDP
    # forward can itself be a collective (buffer broadcast).
    was_training = model.training
    model.eval()
    total = torch.zeros(2, dtype=torch.float64, device=device)
    idx = list(range(len(dataset)))[rank::world]
    for i in range(0, len(idx), batch_size):
        batch = _to_device(collate([dataset[j] for j in idx[i : i + batch_size]], pad_token_id), device, dtype)
        logits = model(**_model_inputs(batch)).logits
        loss, n = answer_token_loss(logits, batch["labels"])
        total += torch.tensor([float(loss), n], dtype=torch.float64, device=device)
    if accelerator is not None and world > 1:
        total = accelerator.reduce(total, reduction="sum")
    model.train(was_training)
    return float(total[0] / total[1]) if total[1] > 0 else float("nan")


def train_lora(
    model: nn.Module,
    train_set: SFTDataset,
    val_set: SFTDataset | None,
    cfg: LoRAStageConfig,
    *,
    pad_token_id: int,
    checkpoint_dir: Path,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
    progress: ProgressFn | None = None,
    log: logging.Logger | None = None,
    accelerator: Any = None,
    data_digest: str | None = None,
) -> TrainResult:
    """Train ``model``'s trainable parameters (already chosen by ``apply_trainable``) in place.

    Args:
        model: the (peft-wrapped) model on any device; moved to ``device`` (or the accelerator's).
        train_set: encoded training samples.
        val_set: encoded validation samples (None or empty: no validation loss).
        cfg: the stage config (epochs, lr, schedule, batch, accumulation, checkpointing, seed).
        pad_token_id: the tokenizer's pad id for right padding.
        checkpoint_dir: where resumable step checkpoints live; must survive a failed run (outside the
            artifact's temporary folder). An existing complete checkpoint here is resumed from.
        device: where to train when no accelerator is given.
        dtype: dtype of the frozen base weights (bf16 on GPU, fp32 on CPU); pixel values are cast to it.
        progress: ``ctx.progress``-like wrapper for the step loop.
        log: logger.
        accelerator: an ``accelerate.Accelerator``; one is made when None (single process unless launched
            under ``accelerate launch`` / ``torchrun``).
        data_digest: a digest of the training data; under data parallelism every rank must pass the same
            one (checked), so ranks that built different data fail instead of training on mixed sets.

    Returns:
        The ``TrainResult`` with the loss curves of the whole run (restored ones included on resume).

    Raises:
        RuntimeError: data-parallel ranks disagree on the data, the plan or the checkpoint to resume from.
    """
    log = log or logging.getLogger("kept.finetune")
    t_start = time.monotonic()
    if accelerator is None:
        from accelerate import Accelerator
        from accelerate.utils import DistributedDataParallelKwargs

        dev = torch.device(device)
        # A vision parameter gets no gradient from a text-only batch; DDP must then look for unused ones.
        vision = any(component_of(n) in ("vision_tower", "merger") for n, p in model.named_parameters()
                     if p.requires_grad)
        ddp = DistributedDataParallelKwargs(find_unused_parameters=vision)
        accelerator = Accelerator(cpu=dev.type == "cpu", kwargs_handlers=[ddp])
    device = accelerator.device
    rank, world = accelerator.process_index, accelerator.num_processes
    accum = grad_accum_per_rank(cfg, world)  # before anything trains: ValueError unless world divides grad_accum

    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    if not named:
        raise ValueError("no trainable parameters: apply_trainable first")
    if cfg.gradient_checkpointing:
        if hasattr(model, "activation_checkpointing_enable"):  # transformers 5.x name
            model.activation_checkpointing_enable(activation_checkpointing_kwargs={"use_reentrant": False})
        else:
            model.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
        if hasattr(model, "config"):
            model.config.use_cache = False
    model.to(device)
    model.train()
    optimizer = torch.optim.AdamW(
        [p for _, p in named], lr=cfg.lr, betas=tuple(cfg.adam_betas), weight_decay=cfg.weight_decay
    )
    single = micro_batch_plan(len(train_set), cfg)  # the run's steps as one process takes them
    plan = micro_batch_plan(len(train_set), cfg, rank, world)  # this rank's share: `accum` per step
    total_steps = total_optimizer_steps(len(plan), cfg, world)
    if total_steps != total_optimizer_steps(len(single), cfg):  # by construction; a wrong plan must not train
        raise RuntimeError(f"rank {rank}: {total_steps} optimizer steps, one process would take "
                           f"{total_optimizer_steps(len(single), cfg)}")
    scheduler = build_scheduler(optimizer, cfg, total_steps)
    fingerprint = {"n_train": len(train_set), "total_steps": total_steps, "world": world,
                   "n_trainable": sum(p.numel() for _, p in named)}
    if world > 1:
        _ranks_agree(accelerator, "data, plan and trainable parameters",
                     {**fingerprint, "n_micro": len(plan), "n_val": len(val_set) if val_set is not None else 0,
                      "names": [n for n, _ in named], "data": data_digest})

    # ---- resume: rank 0 picks the checkpoint, every rank loads that one
    step, curves, resumed_from = 0, [], 0
    ck = newest_checkpoint(checkpoint_dir, fingerprint, log, ("curves",)) if accelerator.is_main_process else None
    if world > 1:
        chosen = _broadcast_checkpoint_choice(accelerator, checkpoint_dir, ck.step if ck is not None else None)
        if chosen is not None and ck is None:
            ck = read_checkpoint(chosen, ("curves",))
    if ck is not None:
        _load_trainable(ck.tensors["trainable"], named, ck.path)
        ck.restore(optimizer, scheduler)
        state = ck.state
        step, curves, resumed_from = int(state["step"]), list(state["curves"]), int(state["step"])
        log.info("resuming %s from step %d/%d", checkpoint_dir, step, total_steps)
    start_diff = _max_abs_diff_to_rank0(accelerator, named) if world > 1 else 0.0
    if start_diff > 0:  # DDP overwrites them with rank 0's below; say so, it means unseeded init
        log.warning("ranks start from different trainable weights (max |diff| %.3g); using rank 0's", start_diff)
    ddp_model = accelerator.prepare_model(model) if world > 1 else model

    def checkpoint(at: int) -> None:
        if accelerator.is_main_process:
            save_checkpoint(checkpoint_dir, at, tensors={"trainable": dict(named)}, optimizer=optimizer,
                            scheduler=scheduler, state={"curves": curves, "fingerprint": fingerprint},
                            keep=cfg.keep_checkpoints)
        accelerator.wait_for_everyone()

    def val_loss() -> float:
        return evaluate_loss(model, val_set, pad_token_id, cfg.per_device_batch_size, device, dtype,
                             accelerator)

    if step == 0 and val_set is not None and len(val_set):
        curves.append({"step": 0, "epoch": 0.0, "lr": 0.0, "train_loss": float("nan"), "val_loss": val_loss()})

    n_micro, n_tokens, n_samples = 0, 0, 0
    n_epochs = single[-1][0] + 1
    visits = torch.zeros(n_epochs, len(train_set), dtype=torch.int32)  # this rank's (epoch, sample) visits
    steps_iter: Iterable[int] = range(step, total_steps)
    if progress is not None:
        steps_iter = progress(steps_iter, total=total_steps - step, desc="lora steps")
    micro_per_epoch = max(1, sum(1 for e, _ in single if e == 0))
    rng_devices = [device] if device.type == "cuda" else []
    for s in steps_iter:
        window = plan[s * accum : (s + 1) * accum]
        # an empty micro-batch (rank padding) runs sample 0 with weight 0: the rank still joins the collectives
        batches = [collate([train_set[i] for i in (idx or [0])], pad_token_id) for _, idx in window]
        weights = [1.0 if idx else 0.0 for _, idx in window]
        window_tokens = sum(int((b["labels"][:, 1:] != IGNORE_INDEX).sum()) for b, w in zip(batches, weights) if w)
        all_tokens = _sum_over_ranks(accelerator, window_tokens) if world > 1 else window_tokens
        denom = max(all_tokens, 1) / world  # DDP averages over ranks: this makes it a sum over the window
        loss_sum = 0.0
        for j, (batch, w) in enumerate(zip(batches, weights)):
            batch = _to_device(batch, device, dtype)
            sync = j == len(batches) - 1
            ctx = accelerator.no_sync(ddp_model) if (world > 1 and not sync) else _null()
            # dropout masks from the micro-batch's place in the single-process plan, not from this rank's stream
            with ctx, torch.random.fork_rng(devices=rng_devices):
                torch.manual_seed(_micro_batch_seed(cfg.seed, s * cfg.grad_accum + rank + world * j))
                logits = ddp_model(**_model_inputs(batch)).logits
                loss, _ = answer_token_loss(logits, batch["labels"])
                accelerator.backward((loss if w else loss * 0.0) / denom)
            loss_sum += float(loss.detach()) * w
            n_micro += 1
        for e, idx in window:
            visits[e, idx] += 1
            n_samples += len(idx)
        n_tokens += window_tokens
        if world > 1:
            loss_sum = _sum_over_ranks(accelerator, loss_sum)
        if cfg.max_grad_norm > 0:
            accelerator.clip_grad_norm_([p for _, p in named], cfg.max_grad_norm)
        optimizer.step()
        scheduler.step()
        optimizer.zero_grad(set_to_none=True)
        done = s + 1
        epoch_f = (done * cfg.grad_accum) / micro_per_epoch
        row = {"step": done, "epoch": round(epoch_f, 4), "lr": float(scheduler.get_last_lr()[0]),
               "train_loss": loss_sum / max(all_tokens, 1), "val_loss": float("nan")}
        next_micro = done * cfg.grad_accum  # in the single-process plan: the same decision on every rank
        epoch_end = (done == total_steps or next_micro >= len(single)
                     or single[next_micro][0] != single[next_micro - 1][0])
        if val_set is not None and len(val_set) and (
            (cfg.eval_every_steps and done % cfg.eval_every_steps == 0) or (not cfg.eval_every_steps and epoch_end)
            or done == total_steps
        ):
            row["val_loss"] = val_loss()
        curves.append(row)
        if (cfg.checkpoint_every_steps and done % cfg.checkpoint_every_steps == 0) or done == total_steps:
            checkpoint(done)
    rank_samples, weight_diff = [n_samples], 0.0
    if world > 1:
        rank_samples = [int(v) for v in accelerator.gather(torch.tensor([n_samples], device=device)).cpu()]
        visits = accelerator.reduce(visits.to(device), reduction="sum").cpu()
        n_tokens = int(_sum_over_ranks(accelerator, n_tokens))
        weight_diff = _max_abs_diff_to_rank0(accelerator, named)
    step_done = total_steps
    return TrainResult(
        total_steps=total_steps,
        steps_done=step_done,
        resumed_from_step=resumed_from,
        n_train=len(train_set),
        n_val=len(val_set) if val_set is not None else 0,
        micro_batches=n_micro,
        answer_tokens=n_tokens,
        wall_s=time.monotonic() - t_start,
        curves=curves,
        world_size=world,
        grad_accum_per_rank=accum,
        effective_batch_size=cfg.effective_batch_size,
        rank_samples=rank_samples,
        sample_visits_max=int(visits.max()) if visits.numel() else 0,
        epoch_samples=[int(v) for v in (visits > 0).sum(dim=1)],
        rank_start_weight_max_abs_diff=start_diff,
        rank_weight_max_abs_diff=weight_diff,
    )


def _micro_batch_seed(seed: int, index: int) -> int:
    """The torch seed of micro-batch ``index`` of the single-process plan (any rank that trains it)."""
    return (int(seed) % 2**31) * 2**32 + int(index) % 2**32


# ------------------------------------------------------------------------------------ rank agreement


def _sum_over_ranks(accelerator: Any, value: float | int) -> float | int:
    """``value`` summed over all ranks (float64 on the wire, the input's type back)."""
    t = torch.tensor([float(value)], dtype=torch.float64, device=accelerator.device)
    total = float(accelerator.reduce(t, reduction="sum")[0])
    return int(round(total)) if isinstance(value, int) else total


def _ranks_agree(accelerator: Any, what: str, value: Any) -> None:
    """Raise on every rank unless all ranks hold the same JSON-able ``value``."""
    import hashlib

    h = hashlib.sha256(json.dumps(value, sort_keys=True, default=str).encode()).digest()
    mine = torch.tensor([int.from_bytes(h[:7], "big")], dtype=torch.int64, device=accelerator.device)
    every = [int(v) for v in accelerator.gather(mine).cpu()]
    if len(set(every)) > 1:
        raise RuntimeError(f"data-parallel ranks disagree on the {what} (digests {every}); every rank must "
                           "run the same stage with the same config and data")


def _broadcast_checkpoint_choice(accelerator: Any, checkpoint_dir: Path, chosen: int | None) -> Path | None:
    """Rank 0's resume decision (``chosen``: its checkpoint's step, None = fresh) on every rank; the folder must
    be visible to all."""
    from accelerate.utils import broadcast

    step = chosen if chosen is not None else -1
    step = int(broadcast(torch.tensor([step], dtype=torch.int64, device=accelerator.device), from_process=0)[0])
    if step < 0:
        return None
    path = checkpoint_path(checkpoint_dir, step)
    if not (path / "state.json").is_file():
        raise RuntimeError(f"rank {accelerator.process_index}: rank 0 resumes from {path}, which this rank cannot "
                           "read; checkpoint_dir (the artifact store) must be on a filesystem shared by all ranks")
    return path


@torch.no_grad()
def _max_abs_diff_to_rank0(accelerator: Any, named: Sequence[tuple[str, nn.Parameter]]) -> float:
    """max |w - w_rank0| over the trainable tensors, the same on every rank (0.0 = all ranks identical)."""
    from accelerate.utils import broadcast

    worst = torch.zeros(1, dtype=torch.float64, device=accelerator.device)
    for _, p in named:
        ref = broadcast(p.detach().clone(), from_process=0)
        worst = torch.maximum(worst, (p.detach() - ref).abs().max().to(torch.float64).reshape(1))
    return float(accelerator.reduce(worst, reduction="max")[0])


class _null:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


# ---------------------------------------------------------------------------------------------- curves


def save_curves(curves: list[dict[str, float]], out_dir: Path, title: str = "") -> dict[str, Path]:
    """Write ``curves.parquet`` (step, epoch, lr, train_loss, val_loss) and ``curves.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    out_dir.mkdir(parents=True, exist_ok=True)
    df = pd.DataFrame(curves, columns=["step", "epoch", "lr", "train_loss", "val_loss"])
    df = df.astype({"step": "int64", "epoch": "float64", "lr": "float64", "train_loss": "float64", "val_loss": "float64"})
    pq = out_dir / "curves.parquet"
    df.to_parquet(pq, index=False)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    tr = df.dropna(subset=["train_loss"])
    va = df.dropna(subset=["val_loss"])
    ax.plot(tr["step"], tr["train_loss"], label="train", lw=1)
    if len(va):
        ax.plot(va["step"], va["val_loss"], "o-", label="val", ms=3)
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("answer-token cross-entropy")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    png = out_dir / "curves.png"
    fig.savefig(png, dpi=100)
    plt.close(fig)
    return {"parquet": pq, "png": png}


__all__ = [
    "IGNORE_INDEX",
    "SFTDataset",
    "TrainResult",
    "answer_token_loss",
    "collate",
    "epoch_order",
    "evaluate_loss",
    "grad_accum_per_rank",
    "micro_batch_plan",
    "save_curves",
    "total_optimizer_steps",
    "train_lora",
]
