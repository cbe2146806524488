"""Collectives that keep data-parallel ranks in agreement (sums, digests, the resume choice, weight drift).

Each takes the run's ``accelerate.Accelerator``; with one process the loop does not call them.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from kept_lib.training.checkpoints import checkpoint_path


def sum_over_ranks(accelerator: Any, value: float | int) -> float | int:
    """``value`` summed over all ranks (float64 on the wire, the input's type back)."""
    t = torch.tensor([float(value)], dtype=torch.float64, device=accelerator.device)
    total = float(accelerator.reduce(t, reduction="sum")[0])
    return int(round(total)) if isinstance(value, int) else total


def ranks_agree(accelerator: Any, what: str, value: Any) -> None:
    """Raise on every rank unless all ranks hold the same JSON-able ``value``."""
    import hashlib

    h = hashlib.sha256(json.dumps(value, sort_keys=True, default=str).encode()).digest()
    mine = torch.tensor([int.from_bytes(h[:7], "big")], dtype=torch.int64, device=accelerator.device)
    every = [int(v) for v in accelerator.gather(mine).cpu()]
    if len(set(every)) > 1:
        raise RuntimeError(f"data-parallel ranks disagree on the {what} (digests {every}); every rank must "
                           "run the same stage with the same config and data")


def broadcast_checkpoint_choice(accelerator: Any, checkpoint_dir: Path, chosen: int | None) -> Path | None:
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
def max_abs_diff_to_rank0(accelerator: Any, named: Sequence[tuple[str, nn.Parameter]]) -> float:
    """max |w - w_rank0| over the trainable tensors, the same on every rank (0.0 = all ranks identical)."""
    from accelerate.utils import broadcast

    worst = torch.zeros(1, dtype=torch.float64, device=accelerator.device)
    for _, p in named:
        ref = broadcast(p.detach().clone(), from_process=0)
        worst = torch.maximum(worst, (p.detach() - ref).abs().max().to(torch.float64).reshape(1))
    return float(accelerator.reduce(worst, reduction="max")[0])


class null_context:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


__all__ = ["broadcast_checkpoint_choice", "max_abs_diff_to_rank0", "null_context", "ranks_agree", "sum_over_ranks"]
