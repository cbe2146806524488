"""Clip-consistent augmentation and deterministic preprocessing."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch
from _encoder_helpers import single_torch_thread, write_world

from kept_lib.engine.stage_api import StageInputError
from kept_lib.video_encoder.config import AugmentConfig
from kept_lib.video_encoder.data import (
    ClipViews,
    ViewParams,
    apply_view,
    check_clips,
    normalize,
    preprocess_frame,
    sample_view_params,
)

ALWAYS = AugmentConfig(hflip_p=1.0, jitter_p=1.0, blur_p=1.0)

__all__ = ["single_torch_thread"]  # autouse fixture: one torch thread per test


def test_view_params_shared_by_all_frames():
    gen = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 256, (7, 3, 40, 48), dtype=torch.uint8, generator=gen)
    rng = np.random.default_rng(0)
    for _ in range(5):
        params = sample_view_params(rng, (40, 48), ALWAYS)
        clip = apply_view(frames, params, (32, 32))
        assert clip.shape == (7, 3, 32, 32)
        for t in range(7):  # the clip view equals each frame augmented alone with the same parameters
            torch.testing.assert_close(clip[t], apply_view(frames[t:t + 1], params, (32, 32))[0])


def test_identical_frames_stay_identical():
    frame = torch.randint(0, 256, (1, 3, 40, 48), dtype=torch.uint8, generator=torch.Generator().manual_seed(1))
    clip = apply_view(frame.expand(7, -1, -1, -1), sample_view_params(np.random.default_rng(1), (40, 48), ALWAYS),
                      (32, 32))
    assert all(torch.equal(clip[0], clip[t]) for t in range(1, 7))


def test_sampled_params_are_in_range():
    cfg = AugmentConfig(crop_scale=(0.5, 1.0), hflip_p=0.5, brightness=0.4, contrast=0.4, saturation=0.4,
                        hue=0.1)
    rng = np.random.default_rng(2)
    flips = 0
    for _ in range(200):
        p = sample_view_params(rng, (60, 80), cfg)
        top, left, h, w = p.crop
        assert 0 <= top and 0 <= left and top + h <= 60 and left + w <= 80 and h > 0 and w > 0
        assert 0.5 * 4800 * 0.9 <= h * w <= 4800
        if p.jitter_order is not None:
            assert sorted(p.jitter_order) == [0, 1, 2, 3]
            b, c, s, hue = p.jitter
            assert 0.6 <= b <= 1.4 and 0.6 <= c <= 1.4 and 0.6 <= s <= 1.4 and -0.1 <= hue <= 0.1
        if p.blur_sigma is not None:
            assert cfg.blur_sigma[0] <= p.blur_sigma <= cfg.blur_sigma[1]
        flips += p.flip
    assert 60 < flips < 140


def test_identity_view_is_plain_resize():
    frames = torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8, generator=torch.Generator().manual_seed(3))
    ident = ViewParams(crop=(0, 0, 32, 32), flip=False, jitter_order=None, jitter=(1, 1, 1, 0), blur_sigma=None)
    torch.testing.assert_close(apply_view(frames, ident, (32, 32)), normalize(frames))
    flipped = ViewParams(crop=(0, 0, 32, 32), flip=True, jitter_order=None, jitter=(1, 1, 1, 0), blur_sigma=None)
    torch.testing.assert_close(apply_view(frames, flipped, (32, 32)), normalize(frames).flip(-1))


def test_clip_views_are_deterministic_and_two_views_differ(tmp_path):
    root, clips = write_world(tmp_path)
    data = ClipViews(clips, root, (32, 32), AugmentConfig(), seed=4)
    a1, a2 = data.views(0, epoch=1)
    b1, b2 = data.views(0, epoch=1)
    assert torch.equal(a1, b1) and torch.equal(a2, b2)
    assert a1.shape == (3, 3, 32, 32)
    assert not torch.equal(a1, a2)
    assert data.view_params(0, 1) != data.view_params(0, 2)
    v1, v2 = next(data.batches(4, epoch=1, shuffle=True, drop_last=True))
    assert v1.shape == v2.shape == (4, 3, 3, 32, 32)
    assert sum(1 for _ in data.batches(4, 1, shuffle=True, drop_last=True)) == len(clips) // 4 == \
        data.num_batches(4, drop_last=True)


def test_preprocess_is_deterministic_and_normalised(tmp_path):
    root, clips = write_world(tmp_path)
    path = root / clips["front_paths"][0][0]
    a, b = preprocess_frame(path, (32, 64)), preprocess_frame(path, (32, 64))
    assert a.shape == (3, 32, 64) and a.dtype == torch.float32
    assert torch.equal(a, b)
    assert -2.2 < a.min() and a.max() < 2.7  # ImageNet-normalised [0, 1] pixels
    with pytest.raises(StageInputError, match="does not exist"):
        preprocess_frame(root / "missing.jpg", (32, 32))


def test_check_clips_names_the_problem(tmp_path):
    _, clips = write_world(tmp_path)
    check_clips(clips, 3)
    with pytest.raises(StageInputError, match="front_paths"):
        check_clips(clips.drop(columns=["front_paths"]), 3)
    with pytest.raises(StageInputError, match="7 frames"):
        check_clips(clips, 7)


def test_scene_codes_times_and_scene_diverse_order():
    from kept_lib.video_encoder.data import scene_codes_and_times, scene_diverse_order

    clips = pd.DataFrame({"scene_name": ["b", "b", "a", "b", "a", "c"],
                          "t0_timestamp": [30, 10, 5, 20, 1, 7]})
    codes, times = scene_codes_and_times(clips)
    assert codes.tolist() == [0, 0, 1, 0, 1, 2] and times.tolist() == [2, 0, 1, 1, 0, 0]
    codes = np.repeat(np.arange(4), [5, 5, 5, 3])
    order = scene_diverse_order(codes, np.random.default_rng(0))
    assert sorted(order.tolist()) == list(range(len(codes)))
    for start in range(0, 12, 4):  # while every scene has clips left, a batch of 4 holds 4 scenes
        assert len(set(codes[order[start:start + 4]])) == 4


def test_corrupt_frame_is_named(tmp_path):
    from kept_lib.engine.stage_api import StageInputError
    from kept_lib.video_encoder.data import load_frame

    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"\xff\xd8\xff\xe0 this is not a jpeg body")
    with pytest.raises(StageInputError, match="broken.jpg.*not a readable image"):
        load_frame(bad, (16, 16))


def _textured_jpeg(path, width, height, seed=0):
    from PIL import Image

    rng = np.random.RandomState(seed)
    x = np.linspace(0, 200, width)[None, :, None] + rng.normal(0, 20, (height, width, 3))
    Image.fromarray(np.clip(x, 0, 255).astype(np.uint8)).save(path, quality=90)
    return path


@pytest.mark.parametrize("size", [(56, 56), (84, 84), (96, 96)])  # (H, W): the demo's sizes and 1.5x load sizes
def test_load_frame_draft_changes_nothing_on_demo_frames(tmp_path, size):
    from PIL import Image

    from kept_lib.video_encoder.data import load_frame

    path = _textured_jpeg(tmp_path / "f.jpg", 192, 108)  # the synthetic world's frame size
    with Image.open(path) as im:  # the decode without draft, then the same resize
        full = np.asarray(im.convert("RGB").resize((size[1], size[0]), Image.BILINEAR))
    assert np.array_equal(load_frame(path, size).permute(1, 2, 0).numpy(), full)


def test_frame_cache_stays_within_its_byte_bound_and_hits_equal_a_decode(tmp_path):
    from kept_lib.video_encoder.data import FrameCache, load_frame

    for i in range(5):
        _textured_jpeg(tmp_path / f"{i}.jpg", 192, 108, seed=i)
    frame = 3 * 24 * 32
    cache = FrameCache(tmp_path, (24, 32), max_bytes=3 * frame)
    rng = np.random.RandomState(0)
    for i in rng.randint(0, 5, 40):
        got = cache.get(f"{i}.jpg")
        assert torch.equal(got, load_frame(tmp_path / f"{i}.jpg", (24, 32)))
        assert cache.frames.nbytes <= 3 * frame and len(cache.frames) <= 3
    assert cache.frames.hits > 0 and cache.frames.misses > 5  # it evicted and decoded again


def test_loader_workers_give_the_same_encoder_batches(tmp_path):
    """run.loader_workers["encoder"]: 2 spawned workers (1 torch thread each) yield this process's batches, from a
    resumed batch on too; the reference is made on 2 threads, so thread count does not change them either."""
    root, clips = write_world(tmp_path)
    data = ClipViews(clips, root, (32, 32), AugmentConfig(hflip_p=0.5, jitter_p=0.8, blur_p=0.5), seed=4)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        ref = list(data.batches(4, 1, shuffle=True, drop_last=True, with_index=True))
    finally:
        torch.set_num_threads(before)
    got = list(data.batches(4, 1, shuffle=True, drop_last=True, with_index=True, workers=2))
    later = list(data.batches(4, 1, shuffle=True, drop_last=True, with_index=True, skip=1, workers=2))
    assert len(ref) == len(got) == len(later) + 1 >= 2
    for a, b in zip(ref, got):
        assert all(torch.equal(x, y) for x, y in zip(a, b))
    assert all(torch.equal(x, y) for x, y in zip(ref[1], later[0]))
