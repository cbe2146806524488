"""The encoder's resumable checkpoint (docs/encoder.md, "Resume"), in the format of ``kept_lib.training.checkpoints``.

With a ``checkpoint_dir`` (the stage's ``ctx.checkpoint_dir``) the training loop writes, every epoch end --
and every ``checkpoint_every_steps`` optimizer steps when that keyword is > 0 -- one atomic checkpoint:

- tensors: ``model`` (current weights + BN statistics), ``best`` (the best-so-far weights), ``queue`` (the
  FIFO embeddings, scene ids, t0), plus the shared optimizer, LR scheduler and torch RNG entries;
- state.json: the :class:`RunState` (curves so far, best epoch and scores, position in the epoch, seconds)
  and the run's fingerprint (:func:`train_digest`).

A rerun whose config and clips match the fingerprint continues from the newest one and ends with the same
weights and curves as an uninterrupted run; the numpy generators of the data are derived from (seed, epoch,
index) and need no state.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd
import torch

from kept_lib.training.checkpoints import CHECKPOINT_FORMAT, Checkpoint, newest_checkpoint, save_checkpoint
from kept_lib.video_encoder.config import EncoderTrainConfig
from kept_lib.video_encoder.losses import HardNegativeInfoNCE
from kept_lib.video_encoder.model import TFSFEncoder

log = logging.getLogger(__name__)

# what an encoder checkpoint's state.json holds besides the shared entries (kept_lib.training.checkpoints)
STATE_KEYS = ("epoch", "batch", "curves", "best_val_loss", "best_score", "best_epoch", "partial", "seconds")


def empty_partial() -> dict[str, list[float]]:
    """The per-step records of an epoch not yet begun."""
    return {"losses": [], "pos_sims": [], "neg_sims": []}


def weights_copy(model: TFSFEncoder) -> dict[str, torch.Tensor]:
    """A detached copy of the model's weights and BN statistics (the best-so-far checkpoint)."""
    return {k: t.detach().clone() for k, t in model.state_dict().items()}


@dataclass
class RunState:
    """Where an encoder training run stands: what its checkpoint's state.json stores, and the best weights."""

    curves: list[dict]  # the rows of curves.parquet so far (kept_lib.video_encoder.curves.curve_row), epoch 0 first
    best_val_loss: float  # validation loss of the best epoch
    best_score: float  # its ``select_by`` score (lower is better)
    best_epoch: int  # 0 = the untrained encoder
    best_weights: dict[str, torch.Tensor]  # the best epoch's model state
    epoch: int = 0  # completed epochs
    batch: int = 0  # batches done of epoch ``epoch + 1`` (a mid-epoch checkpoint; 0 at an epoch end)
    step: int = 0  # optimizer steps done
    # the epoch in progress: per-step losses, pos_sims, neg_sims (restored with a mid-epoch checkpoint)
    partial: dict[str, list[float]] = field(default_factory=empty_partial)
    prior_seconds: float = 0.0  # training seconds spent by earlier processes of this run (resumed from)

    @classmethod
    def from_checkpoint(cls, ck: Checkpoint) -> RunState:
        """The run state stored in ``ck`` (its state.json and best weights)."""
        st = ck.state
        return cls(curves=list(st["curves"]), best_val_loss=float(st["best_val_loss"]),
                   best_score=float(st["best_score"]), best_epoch=int(st["best_epoch"]),
                   best_weights=ck.tensors["best"], epoch=int(st["epoch"]), batch=int(st["batch"]),
                   step=int(st["step"]), partial=st["partial"], prior_seconds=float(st["seconds"]))


def train_digest(cfg: EncoderTrainConfig, train_clips: pd.DataFrame, val_clips: pd.DataFrame) -> str:
    """sha256 of what a checkpoint must match to be resumed: the train config (model config included) and the
    train / validation clip ids. Not the thread count: a run resumed on another machine's cores goes on."""
    payload = {"format": CHECKPOINT_FORMAT, "config": cfg.model_dump(mode="json", exclude={"torch_threads"}),
               "train_clips": [str(c) for c in train_clips["clip_id"]],
               "val_clips": [str(c) for c in val_clips["clip_id"]]}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode("utf-8")).hexdigest()


def save_run_checkpoint(checkpoint_dir: Path, state: RunState, fingerprint: str, seconds: float, *,
                        model: TFSFEncoder, loss_fn: HardNegativeInfoNCE, optimizer: torch.optim.Optimizer,
                        scheduler: torch.optim.lr_scheduler.LambdaLR) -> Path:
    """Write the checkpoint of ``state.step`` (kept_lib.training.checkpoints' ``save_checkpoint``, the newest one kept).

    Args:
        checkpoint_dir: the run's checkpoint folder.
        state: where the run stands.
        fingerprint: :func:`train_digest` of the run.
        seconds: training seconds so far, earlier processes included.
        model, loss_fn, optimizer, scheduler: the objects the run updates (the loss holds the FIFO queue).
    """
    return save_checkpoint(Path(checkpoint_dir), state.step,
                           tensors={"model": model.state_dict(), "best": state.best_weights,
                                    "queue": loss_fn.queue.state_tensors()},  # queue: embeddings, scene_ids, t0
                           optimizer=optimizer, scheduler=scheduler, state={
        "fingerprint": fingerprint, "epoch": state.epoch, "batch": state.batch, "curves": state.curves,
        "best_val_loss": state.best_val_loss, "best_score": state.best_score, "best_epoch": state.best_epoch,
        "partial": state.partial, "seconds": seconds, "queue_write_pointer": len(loss_fn.queue),
        "data_rng": "numpy default_rng([seed, epoch, index]) per clip view, [seed, epoch, 10**6] per batch "
                    "order: derived, nothing to store"})


def find_checkpoint(checkpoint_dir: Path, fingerprint: str) -> Checkpoint | None:
    """The newest complete encoder checkpoint made for ``fingerprint``, read; None (with a warning when one
    is there but unreadable or made for another run) when there is none to resume from."""
    return newest_checkpoint(Path(checkpoint_dir), fingerprint, log, STATE_KEYS)


def apply_checkpoint(ck: Checkpoint, *, model: TFSFEncoder, loss_fn: HardNegativeInfoNCE,
                     optimizer: torch.optim.Optimizer, scheduler: torch.optim.lr_scheduler.LambdaLR) -> None:
    """Load the checkpoint's model weights, FIFO queue, optimizer, LR scheduler and torch RNG.

    Raises whatever loading raises (e.g. a shape mismatch); the objects may then be half-restored.
    """
    model.load_state_dict(ck.tensors["model"], strict=True)
    loss_fn.queue.load_state_tensors(ck.tensors["queue"])
    ck.restore(optimizer, scheduler)
