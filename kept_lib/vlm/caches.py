"""The per-stage caches of the VLM inputs: decoded images, processed pixels, vision-tower features.

Exemplar frames recur across queries (a kb clip is the neighbour of many queries) and consecutive
stride-1 queries share 6 of 7 frames, so the predict stage (and the fine-tuning ``SFTEncoder``) keeps
each of these once per image key (``Image.info[IMAGE_KEY]``, set by ``load_image``). All three are
``kept_lib.caching.LRUCache``; each computes its misses in one batched call, and each is bounded by
**bytes** (``max_bytes``; the defaults are ``run.cache_mib``'s, ``kept_lib.engine.run_config.CacheBudget``): a
504x280 frame is 0.40 MiB decoded and 3.23 MiB as Qwen2-VL pixels, so a count bound would say nothing about
memory. Values are stored as compact tensors (a view of a batch's tensor would keep the whole batch alive
behind one entry's count). docs/data-path.md has the sizes at paper scale.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from PIL import Image

from kept_lib.caching import MIB, LRUCache
from kept_lib.engine.run_config import CacheBudget
from kept_lib.vlm.images import IMAGE_KEY, load_image

_DEFAULT = CacheBudget()


class ImageCache(LRUCache[str, Image.Image]):
    """Loaded, resized, RGB images by (path, size), least-recently-used eviction.

    Exemplars come from the kb and recur across queries, so the predict stage keeps their frames here
    instead of decoding the same file again for every query.
    """

    def __init__(self, max_bytes: int = _DEFAULT.images * MIB) -> None:
        super().__init__(max_bytes=max_bytes)

    def get(self, path: Path, size: tuple[int, int]) -> Image.Image:
        return self.get_or_compute(f"{path}@{size[0]}x{size[1]}", lambda: load_image(path, size))


class PixelCache(LRUCache[str, tuple[Any, Any]]):
    """Processed ``pixel_values`` and ``image_grid_thw`` per image key (``Image.info[IMAGE_KEY]``).

    The Qwen2-VL image processor treats each image independently, so an exemplar frame seen by many
    queries is normalised and patchified once. Images without a key (not loaded through
    ``load_image``) are processed every time.
    """

    def __init__(self, max_bytes: int = _DEFAULT.pixels * MIB) -> None:
        super().__init__(max_bytes=max_bytes)

    def lookup(self, processor, images: Sequence[Image.Image]) -> list[tuple[Any, Any]]:
        """(pixel_values (n_i, D), grid_thw (3,)) for each image, processing only the misses in one call."""

        def process(firsts: list[int]) -> list[tuple[Any, Any]]:
            feats = processor.image_processor(images=[images[i] for i in firsts], return_tensors="pt")
            grids = feats["image_grid_thw"]  # (n, 3)
            pv = feats["pixel_values"].split(grids.prod(dim=1).tolist(), dim=0)  # n x (patches_i, C*T*P*P)
            return [(pv[j].clone(), grids[j].clone()) for j in range(len(firsts))]  # compact: own storage

        return self.get_or_compute_many([img.info.get(IMAGE_KEY) for img in images], process)


class VisionFeatureCache(LRUCache[str, Any]):
    """The vision tower's output (merged visual tokens) per image key, for one model.

    A frame seen by many queries (kb exemplars, overlapping stride-1 windows) goes through the vision
    tower once; generate() then receives ``mm_encoder_outputs`` instead of ``pixel_values``.
    """

    def __init__(self, max_bytes: int = _DEFAULT.features * MIB) -> None:
        super().__init__(max_bytes=max_bytes)

    def features(self, model, keys: Sequence[str | None], pixels: Sequence[tuple[Any, Any]]):
        """Per image (n_tokens_i, hidden); runs the vision tower once on all misses."""
        import torch

        def encode(firsts: list[int]) -> list[Any]:
            pv = torch.cat([pixels[i][0] for i in firsts], dim=0).to(model.device, model.dtype)  # (sum patches, D)
            grid = torch.stack([pixels[i][1] for i in firsts], dim=0).to(model.device)  # (n, 3)
            with torch.inference_mode():
                out = model.model.get_image_features(pv, grid, return_dict=True).pooler_output  # n x (tokens, hidden)
                return [f.clone() for f in out]  # compact: a split of one output would hold all of it

        return self.get_or_compute_many(list(keys), encode)
