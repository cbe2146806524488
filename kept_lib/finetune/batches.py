"""SFT batches: what the loop trains on, padded into model inputs.

``IGNORE_INDEX`` marks the label positions the loss skips (every prompt and image token).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import torch

IGNORE_INDEX = -100


class SFTDataset(Protocol):
    """What the loop trains on: a sized, indexable set of encoded samples.

    Each item is a dict with ``input_ids`` and ``labels`` (1-D long tensors of equal length, labels
    ``-100`` outside the answer) and, for samples with images, ``pixel_values`` (N_patches, D) and
    ``image_grid_thw`` (N_images, 3).
    """

    def __len__(self) -> int: ...

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]: ...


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


def collate_items(dataset: SFTDataset, pad_token_id: int, indices: Sequence[int]) -> dict[str, torch.Tensor]:
    """The micro-batch of ``dataset``'s items at ``indices``, collated (module level: a loader worker runs it)."""
    return collate([dataset[i] for i in indices], pad_token_id)


def to_device(batch: dict[str, torch.Tensor], device: torch.device, dtype: torch.dtype) -> dict[str, torch.Tensor]:
    out = {}
    for k, v in batch.items():
        v = v.to(device)
        if k.startswith("pixel_values"):
            v = v.to(dtype)
        out[k] = v
    return out


def model_inputs(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v for k, v in batch.items() if k != "labels"}


__all__ = ["IGNORE_INDEX", "SFTDataset", "collate", "collate_items", "model_inputs", "to_device"]
