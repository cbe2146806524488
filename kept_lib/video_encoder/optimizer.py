"""The encoder's optimizer and learning-rate schedule (paper eq. 21; docs/encoder.md, "Learning-rate schedule").

AdamW with two parameter groups, the encoder theta at ``lr_encoder`` and the projection head phi at
``lr_head``. The schedule is the one both training loops share (``kept_lib.training.lr_schedule.lr_scheduler``,
transformers' ``get_scheduler``), counted in optimizer steps: ``epochs`` epochs of ``steps_per_epoch``
steps, a linear warm-up over ``warmup_epochs`` of them (rounded to whole steps).
"""

from __future__ import annotations

import torch

from kept_lib.training.lr_schedule import lr_scheduler
from kept_lib.video_encoder.config import EncoderTrainConfig
from kept_lib.video_encoder.model import TFSFEncoder


def build_optimizer(model: TFSFEncoder, cfg: EncoderTrainConfig) -> torch.optim.AdamW:
    """AdamW with two parameter groups: encoder theta at ``lr_encoder``, head phi at ``lr_head`` (eq. 21)."""
    enc, head = model.param_groups()
    return torch.optim.AdamW([{"params": enc, "lr": cfg.lr_encoder, "name": "encoder"},
                              {"params": head, "lr": cfg.lr_head, "name": "head"}],
                             weight_decay=cfg.weight_decay)


def build_lr_scheduler(optimizer: torch.optim.Optimizer, cfg: EncoderTrainConfig,
                       steps_per_epoch: int) -> torch.optim.lr_scheduler.LambdaLR:
    """``cfg.lr_schedule`` over ``cfg.epochs * steps_per_epoch`` optimizer steps, stepped once after each,
    with a warm-up of ``round(cfg.warmup_epochs * steps_per_epoch)`` steps."""
    total_steps, warmup_steps = cfg.epochs * steps_per_epoch, int(round(cfg.warmup_epochs * steps_per_epoch))
    return lr_scheduler(optimizer, cfg.lr_schedule, warmup_steps, total_steps)
