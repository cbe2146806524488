"""encode_messages / encode_batch: chats with real image inputs, and the cached path equal to the processor's."""

import torch

from _vlm_helpers import scenes_of
from kept_lib.vlm.caches import ImageCache, PixelCache
from kept_lib.vlm.chat_encoding import encode_batch, encode_messages
from kept_lib.vlm.prompts import build_messages, collect_images
from kept_lib.vlm.scene_inputs import scene_from_clip_row


def test_encoding_uses_real_image_inputs(clip_rows, tiny_vlm):
    _, processor = tiny_vlm
    scenes = scenes_of(clip_rows)
    msgs = build_messages(scenes[0], scenes[1:3], include_ego_status=True)
    enc = encode_messages(processor, msgs, collect_images(msgs), add_generation_prompt=True)
    image_id = processor.image_token_id
    n_img_tokens = int((enc["input_ids"] == image_id).sum())
    assert n_img_tokens == 21 * 4  # 21 frames x (56/28)^2 visual tokens
    assert enc["image_grid_thw"].shape == (21, 3) and enc["pixel_values"].shape[0] == 21 * 16
    assert torch.equal(enc["mm_token_type_ids"].bool(), enc["input_ids"] == image_id)
    text = processor.tokenizer.decode(enc["input_ids"][0])
    assert text.endswith("<|im_start|>assistant\n")


def test_cached_encoding_equals_processor(clip_rows, tiny_vlm):
    _, processor = tiny_vlm
    root, df = clip_rows
    cache = ImageCache()
    recs = df.to_dict("records")
    chats = []
    for i in range(3):
        t = scene_from_clip_row(recs[i], root, (56, 56), with_future=False, image_cache=cache)
        ex = [scene_from_clip_row(recs[3], root, (56, 56), image_cache=cache)]
        chats.append(build_messages(t, ex, include_ego_status=True))
    assert cache.hits == 14 and cache.misses == 28  # the shared exemplar is decoded once
    ref = encode_batch(processor, chats, add_generation_prompt=True)
    pc = PixelCache()
    got = encode_batch(processor, chats, add_generation_prompt=True, pixel_cache=pc)
    again = encode_batch(processor, chats, add_generation_prompt=True, pixel_cache=pc)
    assert pc.misses == 28 and pc.hits == 14 + 42
    for k in ref:
        assert torch.equal(ref[k], got[k]) and torch.equal(ref[k], again[k]), k
    assert (ref["attention_mask"][:, 0] == 0).any() or ref["attention_mask"].all()  # left padding
