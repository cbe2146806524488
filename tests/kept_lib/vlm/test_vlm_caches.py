"""The VLM stages' memo caches are bounded by bytes, and the image loader's draft decoding changes nothing at demo sizes."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from PIL import Image

from kept_lib.vlm.caches import ImageCache, PixelCache
from kept_lib.vlm.images import IMAGE_KEY, load_image


def _jpeg(path, width, height, seed=0):
    """A textured JPEG (seeded noise over a gradient), as a camera frame compresses."""
    rng = np.random.RandomState(seed)
    x = np.linspace(0, 200, width)[None, :, None] + rng.normal(0, 20, (height, width, 3))
    Image.fromarray(np.clip(x, 0, 255).astype(np.uint8)).save(path, quality=90)
    return path


def _full_decode(path, size):
    """``load_image`` as it was before draft decoding: full decode, then the bilinear resize."""
    with Image.open(path) as im:
        img = im.convert("RGB")
    return img.resize(size, Image.BILINEAR) if img.size != size else img


@pytest.mark.parametrize("size", [(56, 56), (96, 96), (84, 56), (192, 108)])
def test_draft_changes_nothing_when_the_file_is_under_twice_the_size(tmp_path, size):
    path = _jpeg(tmp_path / "f.jpg", 192, 108)  # the synthetic world's frames
    assert np.array_equal(np.asarray(load_image(path, size)), np.asarray(_full_decode(path, size)))


def test_draft_decodes_a_real_size_frame_at_half_scale(tmp_path):
    path = _jpeg(tmp_path / "cam.jpg", 1600, 900)
    with Image.open(path) as im:
        im.draft("RGB", (504, 280))
        assert im.size == (800, 450)  # what load_image decodes before its resize
    got, full = np.asarray(load_image(path, (504, 280))), np.asarray(_full_decode(path, (504, 280)))
    assert got.shape == full.shape == (280, 504, 3)
    assert np.abs(got.astype(int) - full.astype(int)).mean() < 3.0  # the same picture, a different decode


def _processor():
    from transformers import AutoImageProcessor

    from tests.support.vlm_standin import PUBLISHED_PREPROCESSOR

    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "preprocessor_config.json").write_text(
            json.dumps({**PUBLISHED_PREPROCESSOR, "image_processor_type": "Qwen2VLImageProcessor"}))
        return SimpleNamespace(image_processor=AutoImageProcessor.from_pretrained(d))


def test_pixel_cache_holds_compact_entries_within_its_byte_bound(tmp_path):
    processor = _processor()
    images = [load_image(_jpeg(tmp_path / f"{i}.jpg", 112, 84, seed=i), (112, 84)) for i in range(6)]
    entry = 112 * 84 // (14 * 14) * 3 * 2 * 14 * 14 * 4  # patches x (C x T x P x P) float32
    cache = PixelCache(max_bytes=3 * entry + 3 * 3 * 8)  # room for three entries (pixels + grid)
    got = cache.lookup(processor, images)
    fresh = processor.image_processor(images=images, return_tensors="pt")
    n = fresh["image_grid_thw"].prod(dim=1).tolist()
    for (pv, grid), want_pv, want_grid in zip(got, fresh["pixel_values"].split(n), fresh["image_grid_thw"]):
        assert torch.equal(pv, want_pv) and torch.equal(grid, want_grid)  # a cached value equals a recompute
        assert pv.untyped_storage().nbytes() == pv.numel() * pv.element_size()  # its own storage, not the batch's
    assert len(cache) == 3 and cache.nbytes <= cache.max_bytes
    assert [k for k in cache._items] == [im.info[IMAGE_KEY] for im in images[3:]]  # the newest three
    again = cache.lookup(processor, images[3:])
    assert cache.hits == 3 and all(torch.equal(a[0], b[0]) for a, b in zip(again, got[3:]))


def test_image_cache_counts_decoded_bytes(tmp_path):
    paths = [_jpeg(tmp_path / f"{i}.jpg", 192, 108, seed=i) for i in range(4)]
    cache = ImageCache(max_bytes=2 * 56 * 56 * 3)
    for p in paths:
        cache.get(p, (56, 56))
    assert len(cache) == 2 and cache.nbytes == 2 * 56 * 56 * 3
    assert np.array_equal(np.asarray(cache.get(paths[-1], (56, 56))), np.asarray(load_image(paths[-1], (56, 56))))
    assert cache.hits == 1
