"""Self-supervised training of the TFSF encoder (paper §3.2, Algorithm 1).

Per mini-batch: two clip-consistent augmented views per clip -> z^(1), z^(2) -> InfoNCE over the K hardest
of the in-batch negatives and the FIFO queue -> AdamW step (encoder lr, head lr; ``optimizer``) -> enqueue
z^(2).

Every epoch (epoch 0 = the untrained encoder) ends with a validation (``validation``: the contrastive loss
and the retrieval metric the kb is built for) and a row of the curves (``curves``); the weights with the best
``select_by`` score (default: the lowest validation loss) are the ones returned. With a ``checkpoint_dir``
the run writes resumable checkpoints and continues from a compatible one (``checkpoint``); a resumed run ends
with the same weights and curves as an uninterrupted one.

The ``encoder`` stage (``kept_lib.video_encoder.stage``) picks the clips (``splits``), calls
:func:`train_encoder` and writes the artifact (``artifact``, ``curves``).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from kept_lib.caching import MIB
from kept_lib.engine.run_config import CacheBudget
from kept_lib.engine.stage_api import StageInputError
from kept_lib.video_encoder.checkpoint import (RunState, apply_checkpoint, empty_partial, find_checkpoint,
                                               save_run_checkpoint, train_digest, weights_copy)
from kept_lib.video_encoder.config import EncoderTrainConfig
from kept_lib.video_encoder.curves import curve_row
from kept_lib.video_encoder.data import ClipViews, check_clips
from kept_lib.video_encoder.losses import HardNegativeInfoNCE
from kept_lib.video_encoder.model import TFSFEncoder, _create_tfsf
from kept_lib.video_encoder.optimizer import build_lr_scheduler, build_optimizer
from kept_lib.video_encoder.splits import subsample
from kept_lib.video_encoder.validation import RetrievalProbe, validate

log = logging.getLogger(__name__)

Progress = Callable  # progress(iterable, total=, desc=, status=) -> iterable, e.g. ctx.progress


@dataclass
class TrainResult:
    """What :func:`train_encoder` returns: the best-validation model and the curves."""

    model: TFSFEncoder  # with the best-validation weights loaded, in eval mode
    curves: pd.DataFrame  # epoch, step, train_loss, val_loss, pos_sim, hard_neg_sim, val_retrieval_ade, ...
    best_val_loss: float  # validation loss of the saved (best_epoch) checkpoint
    best_epoch: int  # epoch of the best ``select_by`` score (0 = the untrained encoder)
    seconds: float
    train_clips: int
    val_clips: int
    resumed_from_epoch: int = 0  # completed epochs restored from a checkpoint (0 = a fresh run)
    resumed_from_step: int = 0  # optimizer steps restored from a checkpoint (0 = a fresh run)
    best_val_retrieval_ade: float = math.nan  # val_retrieval_ade of the saved checkpoint, metres


@dataclass
class TrainParts:
    """The objects one training run updates."""

    model: TFSFEncoder
    loss_fn: HardNegativeInfoNCE  # holds the FIFO queue of negatives
    optimizer: torch.optim.AdamW
    scheduler: torch.optim.lr_scheduler.LambdaLR

    def objects(self) -> dict:
        """As keyword arguments of ``checkpoint.save_run_checkpoint`` / ``apply_checkpoint``."""
        return {"model": self.model, "loss_fn": self.loss_fn, "optimizer": self.optimizer,
                "scheduler": self.scheduler}


def build_parts(cfg: EncoderTrainConfig, steps_per_epoch: int) -> TrainParts:
    """Fresh model (seeded), loss with an empty queue, optimizer and LR schedule."""
    torch.manual_seed(cfg.seed)
    model = _create_tfsf(cfg.model, seed=cfg.seed)
    loss_fn = HardNegativeInfoNCE(cfg.model.embed_dim, cfg.temperature, cfg.hard_negatives, cfg.queue_size,
                                  cfg.negatives_include_positive,
                                  exclude_same_scene=cfg.exclude_same_scene_negatives, window=cfg.negative_window)
    optimizer = build_optimizer(model, cfg)
    return TrainParts(model, loss_fn, optimizer, build_lr_scheduler(optimizer, cfg, steps_per_epoch))


def train_encoder(cfg: EncoderTrainConfig, train_clips: pd.DataFrame, val_clips: pd.DataFrame, dataroot: Path, *,
                  progress: Progress | None = None, checkpoint_dir: Path | None = None,
                  checkpoint_every_steps: int = 0, retrieval_db: pd.DataFrame | None = None,
                  on_epoch_end: Callable[[int, TFSFEncoder], None] | None = None,
                  frame_cache_bytes: int = CacheBudget().frames * MIB, loader_workers: int = 0) -> TrainResult:
    """Train a TFSF encoder from scratch (or from local Swin weights) on ``train_clips``.

    Args:
        cfg: the training config.
        train_clips: clips table (clip_id, scene_name, front_paths) to train on.
        val_clips: clips table for the validation loss and retrieval metric (model selection); with
            ``fut_x``, ``fut_y`` like ``train_clips`` (the retrieval metric compares futures).
        dataroot: root the ``front_paths`` are relative to.
        progress: ``progress(iterable, total=, desc=)`` wrapper for the batch loop (e.g. ctx.progress).
        checkpoint_dir: where resumable checkpoints are written (every epoch end); a complete, compatible
            one found there is resumed from. None = no checkpoints.
        checkpoint_every_steps: also checkpoint every N optimizer steps mid-epoch (0 = epoch ends only; the
            results do not depend on it).
        retrieval_db: the clips the validation retrieval metric searches (the stage passes clips/kb.parquet when
            ``cfg.retrieval_database == "kb"``); None = ``train_clips``. Capped at ``cfg.retrieval_max_clips``.
        on_epoch_end: ``on_epoch_end(epoch, model)`` after each epoch's validation (epoch 0 = untrained), for
            benchmarks that score the model on other data; it must not change the model or draw from torch's
            RNG (e.g. it runs eval-mode inference). Not called for epochs restored from a checkpoint.
        frame_cache_bytes: the decoded frames' byte bound (``run.cache_mib.frames``), shared by the train and
            val clips in proportion to their counts (the train share split between the loader workers when
            there are any); speed only, never a result.
        loader_workers: processes that decode and augment the training batches ahead of the step
            (``run.loader_workers["encoder"]``; 0: in this process); the same batches with any count.

    Returns:
        The best-validation model and the curves.
    """
    _check_inputs(cfg, train_clips, val_clips)
    progress = progress or (lambda it, total=None, desc=None, status=None: it)
    start = time.monotonic()

    train_share = frame_cache_bytes * len(train_clips) // max(len(train_clips) + len(val_clips), 1)
    train_data = ClipViews(train_clips, dataroot, cfg.model.image_size, cfg.augment, seed=cfg.seed,
                           cache_bytes=train_share // max(loader_workers, 1))  # each worker holds its own copy
    val_data = ClipViews(val_clips, dataroot, cfg.model.image_size, cfg.augment, seed=cfg.seed + 1,
                         cache_bytes=frame_cache_bytes - train_share)
    n_batches = train_data.num_batches(cfg.batch_size, drop_last=True)
    parts = build_parts(cfg, n_batches)
    database = train_clips if retrieval_db is None else retrieval_db
    check_clips(database, cfg.model.frames, "retrieval database clips")
    probe = RetrievalProbe(val_clips, subsample(database, cfg.retrieval_max_clips, cfg.seed + 2), dataroot,
                           cfg.model.image_size, k=cfg.retrieval_k)
    digest = train_digest(cfg, train_clips, val_clips)

    def validate_parts() -> dict[str, float]:
        return validate(parts.model, val_data, parts.loss_fn, probe, cfg)

    parts, state = _resume(cfg, n_batches, parts, checkpoint_dir, digest)
    if state is None:
        state = _start(parts, validate_parts(), len(train_data), len(val_data))
        if on_epoch_end is not None:
            on_epoch_end(0, parts.model)
    resumed_epoch, resumed_step = state.epoch, state.step

    def save() -> None:
        if checkpoint_dir is not None:
            save_run_checkpoint(checkpoint_dir, state, digest, state.prior_seconds + time.monotonic() - start,
                                **parts.objects())

    for epoch in range(state.epoch + 1, cfg.epochs + 1):
        lr_encoder = _train_epoch(parts, train_data, cfg, state, epoch, n_batches, progress,
                                  checkpoint_every_steps, save, loader_workers)
        v = validate_parts()
        _close_epoch(state, epoch, v, lr_encoder, parts.model)
        if on_epoch_end is not None:
            on_epoch_end(epoch, parts.model)
        row = state.curves[-1]
        log.info("encoder epoch %d/%d: train %.4f val %.4f, val retrieval %.3f m, eff. rank %.1f (best %s %.4f "
                 "@ %d), pos sim %.3f, hard-neg sim %.3f, queue %d, %.0fs", epoch, cfg.epochs, row["train_loss"],
                 v["val_loss"], v["val_retrieval_ade"], v["val_eff_rank"], cfg.select_by, state.best_score,
                 state.best_epoch, row["pos_sim"], row["hard_neg_sim"], len(parts.loss_fn.queue),
                 time.monotonic() - start)
        save()
    parts.model.load_state_dict(state.best_weights)
    parts.model.eval()
    curves = pd.DataFrame(state.curves)
    return TrainResult(model=parts.model, curves=curves, best_val_loss=float(state.best_val_loss),
                       best_epoch=state.best_epoch, seconds=state.prior_seconds + time.monotonic() - start,
                       train_clips=len(train_data), val_clips=len(val_data), resumed_from_epoch=resumed_epoch,
                       resumed_from_step=resumed_step,
                       best_val_retrieval_ade=float(curves["val_retrieval_ade"].iloc[state.best_epoch]))


# ------------------------------------------------------------------------------------------------ steps


def _check_inputs(cfg: EncoderTrainConfig, train_clips: pd.DataFrame, val_clips: pd.DataFrame) -> None:
    check_clips(train_clips, cfg.model.frames, "train clips")
    check_clips(val_clips, cfg.model.frames, "validation clips")
    if len(train_clips) < cfg.batch_size:
        raise StageInputError(f"encoder clips: {len(train_clips)} clips, fewer than batch_size={cfg.batch_size}")
    if len(val_clips) < 1:
        raise StageInputError("validation clips: empty")


def _resume(cfg: EncoderTrainConfig, steps_per_epoch: int, parts: TrainParts, checkpoint_dir: Path | None,
            digest: str) -> tuple[TrainParts, RunState | None]:
    """Restore ``parts`` from the newest compatible checkpoint -> (parts, its run state); (parts, None) when
    there is none, and (fresh parts, None) when one fails to apply halfway."""
    ck = find_checkpoint(checkpoint_dir, digest) if checkpoint_dir is not None else None
    if ck is None:
        return parts, None
    try:
        apply_checkpoint(ck, **parts.objects())
    except Exception as e:  # applying failed halfway: start over from a clean state
        log.warning("ignoring encoder checkpoint %s: cannot be restored (%s: %s); training from scratch",
                    ck.path, type(e).__name__, e)
        return build_parts(cfg, steps_per_epoch), None
    state = RunState.from_checkpoint(ck)
    log.info("resumed encoder training from epoch %d step %d (%s)", state.epoch, state.step, checkpoint_dir)
    return parts, state


def _start(parts: TrainParts, v0: dict[str, float], train_clips: int, val_clips: int) -> RunState:
    """The run state of a fresh run, from the untrained encoder's validation ``v0`` (epoch 0)."""
    log.info("encoder: %d train / %d val clips, untrained val loss %.4f, val retrieval %.3f m",
             train_clips, val_clips, v0["val_loss"], v0["val_retrieval_ade"])
    return RunState(curves=[curve_row(0, 0, v0)], best_val_loss=v0["val_loss"], best_score=v0["score"],
                    best_epoch=0, best_weights=weights_copy(parts.model))


def _train_epoch(parts: TrainParts, data: ClipViews, cfg: EncoderTrainConfig, state: RunState, epoch: int,
                 n_batches: int, progress: Progress, checkpoint_every_steps: int, save: Callable[[], None],
                 loader_workers: int = 0) -> float:
    """The optimizer steps of ``epoch``, from batch ``state.batch + 1`` (a run resumed mid-epoch skips the
    batches done: the order is a function of the epoch); each step's loss and similarities go to
    ``state.partial``. Checkpoints every ``checkpoint_every_steps`` steps before the epoch's last batch.

    Returns:
        The encoder group's learning rate of the epoch's last step.
    """
    model, loss_fn, optimizer, scheduler = parts.model, parts.loss_fn, parts.optimizer, parts.scheduler
    model.train()
    loss_fn.train()
    skip = state.batch
    state.partial = {k: list(v) for k, v in state.partial.items()} if skip else empty_partial()
    losses, pos_sims, neg_sims = state.partial["losses"], state.partial["pos_sims"], state.partial["neg_sims"]
    batches = data.batches(cfg.batch_size, epoch, shuffle=True, drop_last=True, sampler=cfg.batch_sampler,
                           with_index=True, skip=skip, workers=loader_workers)
    lr_encoder = math.nan
    shown = progress(batches, total=n_batches - skip, desc=f"encoder epoch {epoch}/{cfg.epochs}",
                     status=lambda: f"loss {losses[-1]:.4f}" if losses else "")
    for b, (v1, v2, idx) in enumerate(shown, start=skip + 1):
        out = loss_fn(model(v1), model(v2), groups=data.scene_codes[idx], times=data.times[idx])  # z1, z2: (B, m)
        optimizer.zero_grad(set_to_none=True)
        out["loss"].backward()
        lr_encoder = next(g["lr"] for g in optimizer.param_groups if g["name"] == "encoder")
        optimizer.step()
        scheduler.step()
        losses.append(out["loss"].item())
        pos_sims.append(out["pos_sim"].item())
        neg_sims.append(out["hard_neg_sim"].item())
        state.step += 1
        state.batch = b
        if b < n_batches and checkpoint_every_steps and state.step % checkpoint_every_steps == 0:
            save()
    return lr_encoder


def _close_epoch(state: RunState, epoch: int, v: dict[str, float], lr_encoder: float, model: TFSFEncoder) -> None:
    """Record ``epoch`` (its curve row from ``state.partial`` and validation ``v``; the best weights when its
    score is lower than the best so far) and move ``state`` to the epoch's end."""
    p = state.partial
    neg = np.asarray(p["neg_sims"])[~np.isnan(p["neg_sims"])]  # NaN: a step whose every candidate was masked
    state.curves.append(curve_row(epoch, state.step, v, train_loss=float(np.mean(p["losses"])),
                                  pos_sim=float(np.mean(p["pos_sims"])),
                                  hard_neg_sim=float(neg.mean()) if len(neg) else math.nan,
                                  lr_encoder=float(lr_encoder)))
    if v["score"] < state.best_score:
        state.best_val_loss, state.best_score, state.best_epoch = v["val_loss"], v["score"], epoch
        state.best_weights = weights_copy(model)
    state.epoch, state.batch, state.partial = epoch, 0, empty_partial()
