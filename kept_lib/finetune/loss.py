"""The answer-token loss: summed next-token cross-entropy on supervised positions, and its validation mean."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from kept_lib.finetune.batches import IGNORE_INDEX, SFTDataset, collate, model_inputs, to_device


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
        batch = to_device(collate([dataset[j] for j in idx[i : i + batch_size]], pad_token_id), device, dtype)
        logits = model(**model_inputs(batch)).logits
        loss, n = answer_token_loss(logits, batch["labels"])
        total += torch.tensor([float(loss), n], dtype=torch.float64, device=device)
    if accelerator is not None and world > 1:
        total = accelerator.reduce(total, reduction="sum")
    model.train(was_training)
    return float(total[0] / total[1]) if total[1] > 0 else float("nan")


__all__ = ["answer_token_loss", "evaluate_loss"]
