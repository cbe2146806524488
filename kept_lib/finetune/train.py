"""The LoRA supervised fine-tuning loop shared by Stage A, B and C.

A plain PyTorch loop (no ``transformers.Trainer``) made data-parallel by ``accelerate.Accelerator``:

- loss: token-level cross-entropy on the assistant answer only (``labels == -100`` elsewhere), normalised by
  the number of answer tokens in the whole accumulation window (so micro-batch size does not reweight);
- AdamW on the trainable parameters, linear warm-up then cosine (``transformers.get_*_schedule_with_warmup``),
  gradient accumulation, gradient clipping;
- the sample order is a pure function of ``(seed, epoch, rank, world size)``, so a run can be resumed
  exactly: every ``checkpoint_every_steps`` optimizer steps it writes, under ``checkpoint_dir``, the trainable
  weights and the AdamW moments (safetensors), the scheduler / step counter / loss curves / RNG (JSON +
  safetensors). A rerun with the same ``checkpoint_dir`` continues from the newest complete checkpoint and
  reaches the same weights as an uninterrupted run (tested). No pickle anywhere.

Multi-GPU: launch the pipeline (or a stage flow) under ``accelerate launch`` / ``torchrun``; each rank takes
every ``world_size``-th micro-batch and DDP averages the gradients. Without a launcher it runs on one device.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch
from torch import nn

from kept_lib.finetune.config import LoRAStageConfig

IGNORE_INDEX = -100
_CKPT_PREFIX = "step_"

ProgressFn = Callable[..., Iterator[Any]]


class SFTDataset(Protocol):
    """What the loop trains on: a sized, indexable set of encoded samples.

    Each item is a dict with ``input_ids`` and ``labels`` (1-D long tensors of equal length, labels
    ``-100`` outside the answer) and, for samples with images, ``pixel_values`` (N_patches, D) and
    ``image_grid_thw`` (N_images, 3).
    """

    def __len__(self) -> int: ...

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]: ...


class StopTraining(RuntimeError):
    """Raised by the ``stop_after_step`` test hook to simulate an interrupted run."""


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


def micro_batch_plan(n: int, cfg: LoRAStageConfig, rank: int = 0, world: int = 1) -> list[tuple[int, list[int]]]:
    """Every micro-batch of the run for one rank, as ``(epoch, sample indices)``, in order.

    Each epoch's permutation is split round-robin across ranks, then cut into micro-batches of
    ``per_device_batch_size``; fractional ``epochs`` keep the leading fraction of the last epoch.
    """
    if n < 1:
        raise ValueError("the training set is empty")
    plan: list[tuple[int, list[int]]] = []
    full = math.ceil(cfg.epochs)
    for e in range(full):
        order = epoch_order(n, cfg.seed, e)[rank::world]
        if e == full - 1 and cfg.epochs < full:
            order = order[: max(1, round(len(order) * (cfg.epochs - e)))]
        bs = cfg.per_device_batch_size
        plan += [(e, order[i : i + bs]) for i in range(0, len(order), bs)]
    return plan


def total_optimizer_steps(n_micro: int, cfg: LoRAStageConfig) -> int:
    steps = math.ceil(n_micro / cfg.grad_accum)
    return min(steps, cfg.max_steps) if cfg.max_steps else steps


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: LoRAStageConfig, total_steps: int):
    from transformers import (
        get_constant_schedule_with_warmup,
        get_cosine_schedule_with_warmup,
        get_linear_schedule_with_warmup,
    )

    warmup = math.ceil(cfg.warmup_ratio * total_steps)
    if cfg.scheduler == "cosine":
        return get_cosine_schedule_with_warmup(optimizer, warmup, total_steps)
    if cfg.scheduler == "linear":
        return get_linear_schedule_with_warmup(optimizer, warmup, total_steps)
    return get_constant_schedule_with_warmup(optimizer, warmup)


# ------------------------------------------------------------------------------------------ checkpoints


def _optimizer_to_flat(state: dict[str, Any]) -> tuple[dict[str, torch.Tensor], list[dict[str, Any]]]:
    tensors: dict[str, torch.Tensor] = {}
    for idx, pstate in state["state"].items():
        for k, v in pstate.items():
            t = v if isinstance(v, torch.Tensor) else torch.tensor(v)
            tensors[f"{idx}.{k}"] = t.detach().cpu().contiguous()
    groups = [{k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()} for g in state["param_groups"]]
    return tensors, groups


def _optimizer_from_flat(tensors: dict[str, torch.Tensor], groups: list[dict[str, Any]]) -> dict[str, Any]:
    state: dict[int, dict[str, torch.Tensor]] = {}
    for name, t in tensors.items():
        idx, k = name.split(".", 1)
        state.setdefault(int(idx), {})[k] = t
    groups = [{k: (tuple(v) if k == "betas" else v) for k, v in g.items()} for g in groups]
    return {"state": state, "param_groups": groups}


def list_checkpoints(checkpoint_dir: Path) -> list[Path]:
    """Complete step checkpoints under ``checkpoint_dir``, oldest first."""
    if not checkpoint_dir.is_dir():
        return []
    done = [p for p in checkpoint_dir.glob(f"{_CKPT_PREFIX}*") if (p / "state.json").is_file()]
    return sorted(done, key=lambda p: int(p.name[len(_CKPT_PREFIX) :]))


def save_checkpoint(
    checkpoint_dir: Path,
    step: int,
    named_params: Sequence[tuple[str, nn.Parameter]],
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    state: dict[str, Any],
    keep: int,
) -> Path:
    """Write ``step_<n>/`` atomically (temp folder + rename) and prune to the newest ``keep``."""
    from safetensors.torch import save_file

    checkpoint_dir.mkdir(parents=True, exist_ok=True)
    final = checkpoint_dir / f"{_CKPT_PREFIX}{step:07d}"
    tmp = checkpoint_dir / f".tmp_{final.name}_{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_file({n: p.detach().cpu().contiguous() for n, p in named_params}, str(tmp / "trainable.safetensors"))
    opt_tensors, groups = _optimizer_to_flat(optimizer.state_dict())
    save_file(opt_tensors, str(tmp / "optimizer.safetensors"))
    save_file({"cpu": torch.get_rng_state()}, str(tmp / "rng.safetensors"))
    sched = {k: v for k, v in scheduler.state_dict().items() if k != "lr_lambdas"}
    payload = {"step": step, "optimizer_param_groups": groups, "scheduler": sched, **state}
    (tmp / "state.json").write_text(json.dumps(payload, indent=1, default=float), encoding="utf-8")
    shutil.rmtree(final, ignore_errors=True)
    tmp.rename(final)
    for old in list_checkpoints(checkpoint_dir)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def load_checkpoint(
    path: Path,
    named_params: Sequence[tuple[str, nn.Parameter]],
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
) -> dict[str, Any]:
    """Restore weights, optimizer, scheduler and RNG from ``path``; returns its state.json."""
    from safetensors.torch import load_file

    state = json.loads((path / "state.json").read_text(encoding="utf-8"))
    weights = load_file(str(path / "trainable.safetensors"))
    missing = [n for n, _ in named_params if n not in weights]
    if missing:
        raise ValueError(f"checkpoint {path} lacks trainable tensors {missing[:3]}...")
    with torch.no_grad():
        for n, p in named_params:
            p.copy_(weights[n].to(p.device, p.dtype))
    opt = _optimizer_from_flat(load_file(str(path / "optimizer.safetensors")), state["optimizer_param_groups"])
    optimizer.load_state_dict(opt)
    scheduler.load_state_dict({**state["scheduler"], "lr_lambdas": [None] * len(optimizer.param_groups)})
    torch.set_rng_state(load_file(str(path / "rng.safetensors"))["cpu"])
    return state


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
    stop_after_step: int | None = None,
    accelerator: Any = None,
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
        stop_after_step: test hook -- raise ``StopTraining`` right after this optimizer step (and its
            checkpoint, if one is due) to simulate an interrupted run.
        accelerator: an ``accelerate.Accelerator``; one is made when None (single process unless launched
            under ``accelerate launch`` / ``torchrun``).

    Returns:
        The ``TrainResult`` with the loss curves of the whole run (restored ones included on resume).
    """
    log = log or logging.getLogger("kept.finetune")
    t_start = time.monotonic()
    if accelerator is None:
        from accelerate import Accelerator

        dev = torch.device(device)
        accelerator = Accelerator(cpu=dev.type == "cpu")
    device = accelerator.device
    rank, world = accelerator.process_index, accelerator.num_processes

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
    optimizer = torch.optim.AdamW(
        [p for _, p in named], lr=cfg.lr, betas=tuple(cfg.adam_betas), weight_decay=cfg.weight_decay
    )
    plan = micro_batch_plan(len(train_set), cfg, rank, world)
    total_steps = total_optimizer_steps(len(plan), cfg)
    scheduler = build_scheduler(optimizer, cfg, total_steps)
    model.to(device)
    model.train()
    ddp_model = accelerator.prepare_model(model) if world > 1 else model
    fingerprint = {"n_train": len(train_set), "total_steps": total_steps, "world": world,
                   "n_trainable": sum(p.numel() for _, p in named)}

    # ---- resume
    step, curves, resumed_from = 0, [], 0
    ckpts = list_checkpoints(checkpoint_dir)
    if ckpts:
        state = json.loads((ckpts[-1] / "state.json").read_text(encoding="utf-8"))
        if state.get("fingerprint") == fingerprint:
            state = load_checkpoint(ckpts[-1], named, optimizer, scheduler)
            step, curves, resumed_from = int(state["step"]), list(state["curves"]), int(state["step"])
            log.info("resuming %s from step %d/%d", checkpoint_dir, step, total_steps)
        else:
            log.warning("ignoring checkpoint %s: it was made for %s, this run is %s",
                        ckpts[-1], state.get("fingerprint"), fingerprint)

    def checkpoint(at: int) -> None:
        if accelerator.is_main_process:
            save_checkpoint(checkpoint_dir, at, named, optimizer, scheduler,
                            {"curves": curves, "fingerprint": fingerprint}, cfg.keep_checkpoints)
        accelerator.wait_for_everyone()

    def val_loss() -> float:
        return evaluate_loss(ddp_model, val_set, pad_token_id, cfg.per_device_batch_size, device, dtype,
                             accelerator)

    if step == 0 and val_set is not None and len(val_set):
        curves.append({"step": 0, "epoch": 0.0, "lr": 0.0, "train_loss": float("nan"), "val_loss": val_loss()})

    n_micro, n_tokens = 0, 0
    steps_iter: Iterable[int] = range(step, total_steps)
    if progress is not None:
        steps_iter = progress(steps_iter, total=total_steps - step, desc="lora steps")
    micro_per_epoch = max(1, sum(1 for e, _ in plan if e == 0))
    for s in steps_iter:
        window = plan[s * cfg.grad_accum : (s + 1) * cfg.grad_accum]
        batches = [collate([train_set[i] for i in idx], pad_token_id) for _, idx in window]
        window_tokens = sum(int((b["labels"][:, 1:] != IGNORE_INDEX).sum()) for b in batches)
        loss_sum = 0.0
        for j, batch in enumerate(batches):
            batch = _to_device(batch, device, dtype)
            sync = j == len(batches) - 1
            ctx = accelerator.no_sync(ddp_model) if (world > 1 and not sync) else _null()
            with ctx:
                logits = ddp_model(**_model_inputs(batch)).logits
                loss, _ = answer_token_loss(logits, batch["labels"])
                accelerator.backward(loss / max(window_tokens, 1))
            loss_sum += float(loss.detach())
            n_micro += 1
        n_tokens += window_tokens
        if cfg.max_grad_norm > 0:
            accelerator.clip_grad_norm_([p for _, p in named], cfg.max_grad_norm)
        optimizer.step()
        scheduler.step()
        optimizer.zero_grad(set_to_none=True)
        done = s + 1
        epoch_f = (done * cfg.grad_accum) / micro_per_epoch
        row = {"step": done, "epoch": round(epoch_f, 4), "lr": float(scheduler.get_last_lr()[0]),
               "train_loss": loss_sum / max(window_tokens, 1), "val_loss": float("nan")}
        next_micro = (s + 1) * cfg.grad_accum
        epoch_end = done == total_steps or next_micro >= len(plan) or plan[next_micro][0] != window[-1][0]
        if val_set is not None and len(val_set) and (
            (cfg.eval_every_steps and done % cfg.eval_every_steps == 0) or (not cfg.eval_every_steps and epoch_end)
            or done == total_steps
        ):
            row["val_loss"] = val_loss()
        curves.append(row)
        if (cfg.checkpoint_every_steps and done % cfg.checkpoint_every_steps == 0) or done == total_steps:
            checkpoint(done)
        if stop_after_step is not None and done >= stop_after_step and done < total_steps:
            raise StopTraining(f"stopped after step {done} (test hook)")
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
    )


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
    "StopTraining",
    "TrainResult",
    "answer_token_loss",
    "collate",
    "epoch_order",
    "evaluate_loss",
    "list_checkpoints",
    "load_checkpoint",
    "micro_batch_plan",
    "save_checkpoint",
    "save_curves",
    "total_optimizer_steps",
    "train_lora",
]
