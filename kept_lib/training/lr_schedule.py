"""The learning-rate schedule both training loops share (the TFSF encoder and the LoRA fine-tuning loop).

Both take their schedule from transformers (``get_scheduler``): a linear warm-up from 0 over
``warmup_steps`` optimizer steps, then a cosine or linear decay to 0 at ``total_steps``, or a constant.
"""

from __future__ import annotations

from typing import Literal

import torch

Schedule = Literal["cosine", "linear", "constant"]


def lr_scheduler(optimizer: torch.optim.Optimizer, schedule: Schedule, warmup_steps: int, total_steps: int):
    """transformers' LR schedule for ``total_steps`` optimizer steps, stepped once after each of them.

    The learning rate of optimizer step ``s`` (0-based) is the base rate of each param group times
    ``s / warmup_steps`` during the warm-up, then 1 (``constant``) or a decay that reaches 0 at
    ``total_steps`` (``cosine``: half a cosine; ``linear``). Returns a ``torch.optim.lr_scheduler.LambdaLR``.
    """
    from transformers import get_scheduler

    if schedule not in ("cosine", "linear", "constant"):
        raise ValueError(f"schedule must be 'cosine', 'linear' or 'constant', got {schedule!r}")
    name = "constant_with_warmup" if schedule == "constant" else schedule
    return get_scheduler(name, optimizer, num_warmup_steps=warmup_steps, num_training_steps=max(total_steps, 1))
