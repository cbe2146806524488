"""The per-stage caches of the VLM inputs: decoded images, processed pixels, vision-tower features.

Exemplar frames recur across queries (a kb clip is the neighbour of many queries) and consecutive
stride-1 queries share 6 of 7 frames, so the predict stage (and the fine-tuning ``SFTEncoder``) keeps
each of these once per image key (``Image.info[IMAGE_KEY]``, set by ``load_image``). All three are
``kept_lib.caching.LRUCache``; each computes its misses in one batched call.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from PIL import Image

from kept_lib.caching import LRUCache
from kept_lib.vlm.images import IMAGE_KEY, load_image


class ImageCache(LRUCache[str, Image.Image]):
    """Loaded, resized, RGB images by (path, size), least-recently-used eviction.

    Exemplars come from the kb and recur across queries, so the predict stage keeps their frames here
    instead of decoding the same file again for every query.
    """

    def __init__(self, max_items: int = 4096) -> None:
        super().__init__(max_items)

    def get(self, path: Path, size: tuple[int, int]) -> Image.Image:
        return self.get_or_compute(f"{path}@{size[0]}x{size[1]}", lambda: load_image(path, size))


class PixelCache(LRUCache[str, tuple[Any, Any]]):
    """Processed ``pixel_values`` and ``image_grid_thw`` per image key (``Image.info[IMAGE_KEY]``).

    The Qwen2-VL image processor treats each image independently, so an exemplar frame seen by many
    queries is normalised and patchified once. Images without a key (not loaded through
    ``load_image``) are processed every time.
    """

    def __init__(self, max_items: int = 8192) -> None:
        super().__init__(max_items)

    def lookup(self, processor, images: Sequence[Image.Image]) -> list[tuple[Any, Any]]:
        """(pixel_values (n_i, D), grid_thw (3,)) for each image, processing only the misses in one call."""

        def process(firsts: list[int]) -> list[tuple[Any, Any]]:
            feats = processor.image_processor(images=[images[i] for i in firsts], return_tensors="pt")
            grids = feats["image_grid_thw"]  # (n, 3)
            pv = feats["pixel_values"].split(grids.prod(dim=1).tolist(), dim=0)  # n x (patches_i, C*T*P*P)
            return [(pv[j], grids[j]) for j in range(len(firsts))]

        return self.get_or_compute_many([img.info.get(IMAGE_KEY) for img in images], process)


class VisionFeatureCache(LRUCache[str, Any]):
    """The vision tower's output (merged visual tokens) per image key, for one model.

    A frame seen by many queries (kb exemplars, overlapping stride-1 windows) goes through the vision
    tower once; generate() then receives ``mm_encoder_outputs`` instead of ``pixel_values``.
    """

    def __init__(self, max_items: int = 8192) -> None:
        super().__init__(max_items)

    def features(self, model, keys: Sequence[str | None], pixels: Sequence[tuple[Any, Any]]):
        """Per image (n_tokens_i, hidden); runs the vision tower once on all misses."""
        import torch

        def encode(firsts: list[int]) -> list[Any]:
            pv = torch.cat([pixels[i][0] for i in firsts], dim=0).to(model.device, model.dtype)  # (sum patches, D)
            grid = torch.stack([pixels[i][1] for i in firsts], dim=0).to(model.device)  # (n, 3)
            with torch.inference_mode():
                return list(model.model.get_image_features(pv, grid, return_dict=True).pooler_output)  # n x (tokens, hidden)

        return self.get_or_compute_many(list(keys), encode)
