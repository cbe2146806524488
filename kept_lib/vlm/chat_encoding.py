"""Chats with their images to model inputs: one padded batch through a Qwen2-VL / Qwen2.5-VL processor.

``encode_batch`` is the processor call (``processor(text=..., images=...)``) for chats from
``kept_lib.vlm.prompts.build_messages``; with a ``PixelCache`` the pixels of images seen before are
taken from the cache and the image-pad expansion is done here, exactly as the processor does it
(tested equal). Training (``SFTEncoder``) and inference (``Predictor``) both encode through it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

from kept_lib.vlm.caches import PixelCache
from kept_lib.vlm.prompts import collect_images
from kept_lib.vlm.tokenizer import IMAGE_PAD

if TYPE_CHECKING:
    from PIL import Image


def encode_messages(processor, messages: Sequence[Mapping[str, Any]], images: Sequence[Image.Image] | None, add_generation_prompt: bool):
    """Tokenise one chat with its images through the processor.

    Args:
        processor: a Qwen2-VL / Qwen2.5-VL processor (``load_vlm``).
        messages: from ``build_messages``.
        images: ``collect_images(messages)`` (None: collected here).
        add_generation_prompt: end with ``<|im_start|>assistant\\n`` (inference); False for a training
            chat that already holds its assistant turn.

    Returns:
        BatchFeature with input_ids (1, T), attention_mask (1, T), mm_token_type_ids (1, T),
        pixel_values (N_patches, C*2*14*14) and image_grid_thw (N_images, 3) when there are images.
    """
    return encode_batch(processor, [messages], add_generation_prompt, images=[images] if images is not None else None)


def encode_batch(
    processor,
    batch_messages: Sequence[Sequence[Mapping[str, Any]]],
    add_generation_prompt: bool,
    *,
    images: Sequence[Sequence[Image.Image]] | None = None,
    pixel_cache: PixelCache | None = None,
):
    """Tokenise several chats into one padded batch (padding side: the tokenizer's).

    Without ``pixel_cache`` this is ``processor(text=..., images=...)``. With it, the pixels come from the
    cache and the image-pad expansion is done here, exactly as the processor does it (tested equal).

    Returns:
        BatchFeature: input_ids (B, T), attention_mask (B, T), mm_token_type_ids (B, T),
        pixel_values (sum N_patches, D), image_grid_thw (N_images, 3).
    """
    import torch
    from transformers import BatchFeature

    texts = [
        processor.apply_chat_template(list(m), tokenize=False, add_generation_prompt=add_generation_prompt)
        for m in batch_messages
    ]
    per_chat = [list(imgs) for imgs in images] if images is not None else [collect_images(m) for m in batch_messages]
    flat = [img for imgs in per_chat for img in imgs]
    for t, imgs in zip(texts, per_chat):
        if t.count(IMAGE_PAD) != len(imgs):
            raise ValueError(f"chat has {t.count(IMAGE_PAD)} image placeholders but {len(imgs)} images")
    if pixel_cache is None:
        return processor(text=texts, images=flat or None, return_tensors="pt", padding=True)
    items = pixel_cache.lookup(processor, flat)
    merge = processor.image_processor.merge_size
    expanded, k = [], 0
    for t in texts:
        parts = t.split(IMAGE_PAD)
        out = [parts[0]]
        for p in parts[1:]:
            n = int(items[k][1].prod().item()) // (merge * merge)
            out.append(IMAGE_PAD * n)
            out.append(p)
            k += 1
        expanded.append("".join(out))
    tok = processor.tokenizer(expanded, return_tensors="pt", padding=True)
    image_id = processor.image_token_id
    data = {
        "input_ids": tok["input_ids"],
        "attention_mask": tok["attention_mask"],
        "mm_token_type_ids": (tok["input_ids"] == image_id).to(torch.int64),
    }
    if items:
        data["pixel_values"] = torch.cat([pv for pv, _ in items], dim=0)
        data["image_grid_thw"] = torch.stack([g for _, g in items], dim=0)
    return BatchFeature(data=data)
