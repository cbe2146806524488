"""The LoRA supervised fine-tuning loop shared by Stage A, B and C.

A plain PyTorch loop (no ``transformers.Trainer``) made data-parallel by ``accelerate.Accelerator``:

- loss: token-level cross-entropy on the assistant answer only (``labels == -100`` elsewhere), normalised by
  the number of answer tokens in the whole accumulation window (so micro-batch size does not reweight);
- AdamW on the trainable parameters, linear warm-up then cosine (``kept_lib.training.lr_schedule.lr_scheduler``,
  transformers' schedules, as the encoder), gradient accumulation, gradient clipping;
- the sample order is a pure function of ``(seed, epoch)`` and the batch settings, so a run can be resumed
  exactly: every ``checkpoint_every_steps`` optimizer steps it writes, under ``checkpoint_dir``, a checkpoint in
  the format of ``kept_lib.training.checkpoints``: the trainable weights and the AdamW moments (safetensors), the
  scheduler / step counter / loss curves / RNG (JSON + safetensors). A rerun with the same
  ``checkpoint_dir`` continues from the newest complete checkpoint and reaches the same weights as an
  uninterrupted run (tested). No pickle anywhere.

Data parallel (every rank of ``torchrun`` / ``accelerate launch`` calls ``train_lora`` on the same data;
``flows/finetune_launch.py`` is the entry point that arranges this for the pipeline's stages). A run on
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

The pieces live beside this loop: batches (``batches``), the loss (``loss``), the micro-batch plan and
schedule (``batch_plan``), the rank collectives (``ranks``) and the curves file (``curves``).
"""


from __future__ import annotations

import functools
import logging
import math
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from kept_lib.finetune.batch_plan import build_scheduler, grad_accum_per_rank, micro_batch_plan, total_optimizer_steps
from kept_lib.finetune.batches import IGNORE_INDEX, SFTDataset, collate_items, model_inputs, to_device
from kept_lib.finetune.config import LoRAStageConfig
from kept_lib.finetune.lora import component_of
from kept_lib.finetune.loss import NumberTargets, answer_token_loss, evaluate_loss
from kept_lib.finetune.ranks import (
    broadcast_checkpoint_choice,
    max_abs_diff_to_rank0,
    null_context,
    ranks_agree,
    sum_over_ranks,
)
from kept_lib.training.checkpoints import newest_checkpoint, read_checkpoint, save_checkpoint
from kept_lib.training.loader import prepared

ProgressFn = Callable[..., Iterator[Any]]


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


@dataclass
class _Run:
    """One call of ``train_lora``, prepared: where it trains, what it trains, and its plan."""

    cfg: LoRAStageConfig
    accelerator: Any
    dtype: torch.dtype
    pad_token_id: int
    train_set: SFTDataset
    val_set: SFTDataset | None
    named: list[tuple[str, nn.Parameter]]  # the trainable parameters
    optimizer: torch.optim.Optimizer
    scheduler: Any
    single: list[tuple[int, list[int]]]  # the run's micro-batches as one process takes them
    plan: list[tuple[int, list[int]]]  # this rank's share: `accum` per step
    accum: int  # micro-batches this rank accumulates per optimizer step
    total_steps: int
    fingerprint: dict[str, Any]  # what a checkpoint must match to be resumed
    number_targets: NumberTargets | None  # value-smoothed targets of whole-number tokens (None: one-hot)

    @property
    def device(self) -> torch.device:
        return self.accelerator.device

    @property
    def rank(self) -> int:
        return self.accelerator.process_index

    @property
    def world(self) -> int:
        return self.accelerator.num_processes

    @property
    def has_val(self) -> bool:
        return self.val_set is not None and len(self.val_set) > 0


@dataclass
class _Counts:
    """What this rank trained in this call."""

    visits: torch.Tensor  # (epochs, n_train) int32: how often each sample was trained in each epoch
    micro_batches: int = 0
    answer_tokens: int = 0
    samples: int = 0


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
    number_targets: NumberTargets | None = None,
    loader_workers: int = 0,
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
        number_targets: the whole-number tokens and the width of their value-smoothed training targets
            (``cfg.number_label_sigma``; ``answer_token_loss``); None: one-hot targets. The validation loss is
            the one-hot cross-entropy either way.
        loader_workers: processes that encode and collate the micro-batches ahead of the step
            (``kept_lib.training.loader.prepared``; 0: in this process); the same batches in the same order
            with any count (``run.loader_workers``).

    Returns:
        The ``TrainResult`` with the loss curves of the whole run (restored ones included on resume).

    Raises:
        RuntimeError: data-parallel ranks disagree on the data, the plan or the checkpoint to resume from.
    """
    log = log or logging.getLogger("kept.finetune")
    t_start = time.monotonic()
    if accelerator is None:
        accelerator = _default_accelerator(model, device)
    if (number_targets is None) != (cfg.number_label_sigma == 0):
        raise ValueError(f"number_label_sigma is {cfg.number_label_sigma} but number_targets is "
                         f"{'missing' if number_targets is None else 'given'}")
    run = _prepare(model, train_set, val_set, cfg, accelerator, dtype, pad_token_id, data_digest, number_targets)
    step, curves, resumed_from = _resume(run, checkpoint_dir, log)
    start_diff = max_abs_diff_to_rank0(accelerator, run.named) if run.world > 1 else 0.0
    if start_diff > 0:  # DDP overwrites them with rank 0's below; say so, it means unseeded init
        log.warning("ranks start from different trainable weights (max |diff| %.3g); using rank 0's", start_diff)
    ddp_model = accelerator.prepare_model(model) if run.world > 1 else model

    if step == 0 and run.has_val:
        curves.append({"step": 0, "epoch": 0.0, "lr": 0.0, "train_loss": float("nan"),
                       "val_loss": _val_loss(run, model)})
    counts = _Counts(visits=torch.zeros(run.single[-1][0] + 1, len(train_set), dtype=torch.int32))
    steps_iter: Iterable[int] = range(step, run.total_steps)
    if progress is not None:
        steps_iter = progress(steps_iter, total=run.total_steps - step, desc="lora steps",
                              status=lambda: f"loss {curves[-1]['train_loss']:.4f}" if len(curves) > 1 else "")
    # this rank's micro-batches from the resumed step on, in plan order; an empty one (rank padding) is sample 0
    micro = [idx or [0] for _, idx in run.plan[step * run.accum:]]
    batches = prepared(functools.partial(collate_items, train_set, pad_token_id), micro, loader_workers)
    for s in steps_iter:
        row = _train_step(run, ddp_model, s, counts, batches)
        done = s + 1
        if _validates_after(run, done):
            row["val_loss"] = _val_loss(run, model)
        curves.append(row)
        if (cfg.checkpoint_every_steps and done % cfg.checkpoint_every_steps == 0) or done == run.total_steps:
            _checkpoint(run, checkpoint_dir, done, curves)
    return _result(run, counts, curves, resumed_from, start_diff, t_start)


# ------------------------------------------------------------------------------------- the loop's steps


def _default_accelerator(model: nn.Module, device: torch.device | str) -> Any:
    """An ``Accelerator`` on ``device`` (one process unless launched under ``accelerate launch`` / ``torchrun``)."""
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs

    dev = torch.device(device)
    # A vision parameter gets no gradient from a text-only batch; DDP must then look for unused ones.
    vision = any(component_of(n) in ("vision_tower", "merger") for n, p in model.named_parameters()
                 if p.requires_grad)
    ddp = DistributedDataParallelKwargs(find_unused_parameters=vision)
    return Accelerator(cpu=dev.type == "cpu", kwargs_handlers=[ddp])


def _param_groups(named: list[tuple[str, nn.Parameter]], cfg: LoRAStageConfig) -> list[dict[str, Any]]:
    """AdamW's parameter groups: every trainable parameter at ``cfg.lr``, or, with ``cfg.head_lr``, the
    output head / token embeddings (one tensor when tied) in a second group at that rate. The scheduler
    scales each group's own peak rate."""
    if cfg.head_lr is None:
        return [{"params": [p for _, p in named]}]
    in_head = [component_of(n) in ("lm_head", "embed_tokens") for n, _ in named]
    head = [p for (_, p), h in zip(named, in_head) if h]
    rest = [p for (_, p), h in zip(named, in_head) if not h]
    return [g for g in ({"params": rest}, {"params": head, "lr": cfg.head_lr}) if g["params"]]


def _prepare(model: nn.Module, train_set: SFTDataset, val_set: SFTDataset | None, cfg: LoRAStageConfig,
             accelerator: Any, dtype: torch.dtype, pad_token_id: int, data_digest: str | None,
             number_targets: NumberTargets | None) -> _Run:
    """Check the world size, put the model on the device in training mode, make the optimizer, plan the run.

    Raises:
        ValueError: the world size does not divide ``grad_accum`` (before anything trains), or nothing is
            trainable.
        RuntimeError: the rank's plan does not take the single-process number of steps, or the ranks
            disagree on data, plan or trainable parameters.
    """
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
        _param_groups(named, cfg), lr=cfg.lr, betas=tuple(cfg.adam_betas), weight_decay=cfg.weight_decay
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
        ranks_agree(accelerator, "data, plan and trainable parameters",
                    {**fingerprint, "n_micro": len(plan), "n_val": len(val_set) if val_set is not None else 0,
                     "names": [n for n, _ in named], "data": data_digest})
    return _Run(cfg=cfg, accelerator=accelerator, dtype=dtype, pad_token_id=pad_token_id, train_set=train_set,
                val_set=val_set, named=named, optimizer=optimizer, scheduler=scheduler, single=single, plan=plan,
                accum=accum, total_steps=total_steps, fingerprint=fingerprint, number_targets=number_targets)


def _resume(run: _Run, checkpoint_dir: Path, log: logging.Logger) -> tuple[int, list[dict[str, float]], int]:
    """Load the newest checkpoint of this run, if any: rank 0 picks it, every rank loads that one.

    Returns:
        (optimizer steps done, the curves so far, the step resumed from); (0, [], 0) for a fresh run.
    """
    accelerator = run.accelerator
    ck = newest_checkpoint(checkpoint_dir, run.fingerprint, log, ("curves",)) if accelerator.is_main_process else None
    if run.world > 1:
        chosen = broadcast_checkpoint_choice(accelerator, checkpoint_dir, ck.step if ck is not None else None)
        if chosen is not None and ck is None:
            ck = read_checkpoint(chosen, ("curves",))
    if ck is None:
        return 0, [], 0
    _load_trainable(ck.tensors["trainable"], run.named, ck.path)
    ck.restore(run.optimizer, run.scheduler)
    step = int(ck.state["step"])
    log.info("resuming %s from step %d/%d", checkpoint_dir, step, run.total_steps)
    return step, list(ck.state["curves"]), step


def _train_step(run: _Run, ddp_model: nn.Module, s: int, counts: _Counts,
                batches_ahead: Iterator[dict[str, torch.Tensor]]) -> dict[str, float]:
    """Optimizer step ``s``: this rank's micro-batches of the step (the next ones of ``batches_ahead``, collated
    in plan order), forward / backward, clip, step.

    Returns:
        The step's curve row (``val_loss`` NaN: validation is the caller's).
    """
    cfg, accelerator, world, device = run.cfg, run.accelerator, run.world, run.device
    window = run.plan[s * run.accum : (s + 1) * run.accum]
    # an empty micro-batch (rank padding) runs sample 0 with weight 0: the rank still joins the collectives
    batches = [next(batches_ahead) for _ in window]
    weights = [1.0 if idx else 0.0 for _, idx in window]
    window_tokens = sum(int((b["labels"][:, 1:] != IGNORE_INDEX).sum()) for b, w in zip(batches, weights) if w)
    all_tokens = sum_over_ranks(accelerator, window_tokens) if world > 1 else window_tokens
    denom = max(all_tokens, 1) / world  # DDP averages over ranks: this makes it a sum over the window
    rng_devices = [device] if device.type == "cuda" else []
    loss_sum = 0.0
    for j, (batch, w) in enumerate(zip(batches, weights)):
        batch = to_device(batch, device, run.dtype)
        sync = j == len(batches) - 1
        ctx = accelerator.no_sync(ddp_model) if (world > 1 and not sync) else null_context()
        # dropout masks from the micro-batch's place in the single-process plan, not from this rank's stream
        with ctx, torch.random.fork_rng(devices=rng_devices):
            torch.manual_seed(_micro_batch_seed(cfg.seed, s * cfg.grad_accum + run.rank + world * j))
            logits = ddp_model(**model_inputs(batch)).logits
            loss, _ = answer_token_loss(logits, batch["labels"], run.number_targets)
            accelerator.backward((loss if w else loss * 0.0) / denom)
        loss_sum += float(loss.detach()) * w
        counts.micro_batches += 1
    for e, idx in window:
        counts.visits[e, idx] += 1
        counts.samples += len(idx)
    counts.answer_tokens += window_tokens
    if world > 1:
        loss_sum = sum_over_ranks(accelerator, loss_sum)
    if cfg.max_grad_norm > 0:
        accelerator.clip_grad_norm_([p for _, p in run.named], cfg.max_grad_norm)
    run.optimizer.step()
    run.scheduler.step()
    run.optimizer.zero_grad(set_to_none=True)
    done = s + 1
    micro_per_epoch = max(1, sum(1 for e, _ in run.single if e == 0))
    return {"step": done, "epoch": round((done * cfg.grad_accum) / micro_per_epoch, 4),
            "lr": float(run.scheduler.get_last_lr()[0]), "train_loss": loss_sum / max(all_tokens, 1),
            "val_loss": float("nan")}


def _validates_after(run: _Run, done: int) -> bool:
    """Whether the validation loss is measured after optimizer step ``done`` (the same on every rank).

    Every ``eval_every_steps`` steps, or (when 0) at each epoch end of the single-process plan; and after
    the last step.
    """
    if not run.has_val:
        return False
    cfg, single = run.cfg, run.single
    next_micro = done * cfg.grad_accum  # in the single-process plan: the same decision on every rank
    epoch_end = (done == run.total_steps or next_micro >= len(single)
                 or single[next_micro][0] != single[next_micro - 1][0])
    return bool((cfg.eval_every_steps and done % cfg.eval_every_steps == 0) or (not cfg.eval_every_steps and epoch_end)
                or done == run.total_steps)


def _val_loss(run: _Run, model: nn.Module) -> float:
    """The validation loss of the unwrapped ``model`` (all ranks take part)."""
    return evaluate_loss(model, run.val_set, run.pad_token_id, run.cfg.per_device_batch_size, run.device, run.dtype,
                         run.accelerator)


def _checkpoint(run: _Run, checkpoint_dir: Path, done: int, curves: list[dict[str, float]]) -> None:
    """Rank 0 writes the checkpoint of step ``done``; every rank waits for it."""
    if run.accelerator.is_main_process:
        save_checkpoint(checkpoint_dir, done, tensors={"trainable": dict(run.named)}, optimizer=run.optimizer,
                        scheduler=run.scheduler, state={"curves": curves, "fingerprint": run.fingerprint},
                        keep=run.cfg.keep_checkpoints)
    run.accelerator.wait_for_everyone()


def _result(run: _Run, counts: _Counts, curves: list[dict[str, float]], resumed_from: int, start_diff: float,
            t_start: float) -> TrainResult:
    """The ``TrainResult`` of this call (``t_start``: its ``time.monotonic()`` start), counts summed over all ranks."""
    accelerator, visits = run.accelerator, counts.visits
    rank_samples, n_tokens, weight_diff = [counts.samples], counts.answer_tokens, 0.0
    if run.world > 1:
        rank_samples = [int(v) for v in accelerator.gather(torch.tensor([counts.samples], device=run.device)).cpu()]
        visits = accelerator.reduce(visits.to(run.device), reduction="sum").cpu()
        n_tokens = int(sum_over_ranks(accelerator, n_tokens))
        weight_diff = max_abs_diff_to_rank0(accelerator, run.named)
    return TrainResult(
        total_steps=run.total_steps,
        steps_done=run.total_steps,
        resumed_from_step=resumed_from,
        n_train=len(run.train_set),
        n_val=len(run.val_set) if run.val_set is not None else 0,
        micro_batches=counts.micro_batches,
        answer_tokens=n_tokens,
        wall_s=time.monotonic() - t_start,
        curves=curves,
        world_size=run.world,
        grad_accum_per_rank=run.accum,
        effective_batch_size=run.cfg.effective_batch_size,
        rank_samples=rank_samples,
        sample_visits_max=int(visits.max()) if visits.numel() else 0,
        epoch_samples=[int(v) for v in (visits > 0).sum(dim=1)],
        rank_start_weight_max_abs_diff=start_diff,
        rank_weight_max_abs_diff=weight_diff,
    )


def _load_trainable(weights: dict[str, torch.Tensor], named_params: Sequence[tuple[str, nn.Parameter]],
                    path: Path) -> None:
    """Copy a checkpoint's ``trainable`` tensors into the model's trainable parameters."""
    missing = [n for n, _ in named_params if n not in weights]
    if missing:
        raise ValueError(f"checkpoint {path} lacks trainable tensors {missing[:3]}...")
    with torch.no_grad():
        for n, p in named_params:
            p.copy_(weights[n].to(p.device, p.dtype))


def _micro_batch_seed(seed: int, index: int) -> int:
    """The torch seed of micro-batch ``index`` of the single-process plan (any rank that trains it)."""
    return (int(seed) % 2**31) * 2**32 + int(index) % 2**32


__all__ = ["ProgressFn", "TrainResult", "train_lora"]
