import numpy as np
import pytest
import torch

from _vlm_helpers import make_clip_rows
from kept_lib.stage_api import StageInputError
from kept_lib.vlm.contract import format_trajectory, parse_trajectory
from kept_lib.vlm.prompts import (
    IMAGE_KEY,
    ImageCache,
    PixelCache,
    build_messages,
    collect_images,
    encode_batch,
    encode_messages,
    messages_text,
    scene_from_clip_row,
)


@pytest.fixture(scope="module")
def rows(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    return root, make_clip_rows(root, 4, "test", seed=0)


def _scenes(rows, **kw):
    root, df = rows
    return [scene_from_clip_row(r, root, (56, 56), **kw) for r in df.to_dict("records")]


def test_scene_from_clip_row(rows):
    s = _scenes(rows, load_surround=True)[1]
    assert len(s.front_images) == 7 and len(s.surround_images) == 6
    assert all(im.size == (56, 56) and im.mode == "RGB" for im in s.front_images)
    assert s.front_images[0].info[IMAGE_KEY].endswith("_0.png@56x56")
    assert s.hist_x.shape == (7,) and s.future[0].shape == (6,) and s.nav_x == 30.0
    s0 = _scenes(rows)[0]
    assert s0.nav_x is None and s0.nav_command == "none" and s0.surround_images is None


def test_scene_errors_name_the_field_or_file(rows):
    root, df = rows
    row = df.iloc[0].to_dict()
    with pytest.raises(StageInputError, match="hist_x"):
        scene_from_clip_row({**row, "hist_x": [0.0] * 3}, root, (56, 56))
    with pytest.raises(StageInputError, match="speed_mps"):
        scene_from_clip_row({k: v for k, v in row.items() if k != "speed_mps"}, root, (56, 56))
    with pytest.raises(StageInputError, match="missing.png"):
        scene_from_clip_row({**row, "front_paths": ["missing.png"] * 7}, root, (56, 56))


@pytest.mark.parametrize("k", [0, 1, 2])
def test_build_messages_structure(rows, k):
    scenes = _scenes(rows)
    target, ex = scenes[0], scenes[1 : 1 + k]
    msgs = build_messages(target, ex, include_ego_status=True)
    assert [m["role"] for m in msgs] == ["system"] + ["user", "assistant"] * k + ["user"]  # few-shot pairs
    imgs = collect_images(msgs)
    assert len(imgs) == 7 * (k + 1)
    assert imgs[:7] == (ex[0].front_images if k else target.front_images)  # exemplars first, oldest frame first
    assert imgs[-7:] == target.front_images
    text = messages_text(msgs)
    assert "<image>" not in text and "<|image_pad|>" not in text
    assert ("reference scene" in msgs[0]["content"][0]["text"]) == (k > 0)
    assert "Ego status" in text
    for i in range(k):  # each exemplar's answer turn is its ground truth, exactly the contract format
        user, answer = msgs[1 + 2 * i], msgs[2 + 2 * i]
        assert "{" not in messages_text([user]) and collect_images([user]) == ex[i].front_images
        r = parse_trajectory(messages_text([answer]))
        assert r.ok and messages_text([answer]) == format_trajectory(*ex[i].future)
        np.testing.assert_allclose(r.x, ex[i].future[0], atol=0.051)
    assert "{" not in messages_text([msgs[-1]])  # the target's future is never in the prompt
    no_ego = build_messages(target, ex, include_ego_status=False)
    assert "Ego status" not in messages_text(no_ego)
    train = build_messages(target, ex, include_ego_status=True, with_answer=True)
    assert train[-1]["role"] == "assistant" and parse_trajectory(train[-1]["content"][0]["text"]).ok


@pytest.mark.parametrize("protocol", ["paper_ego", "paper_no_ego", "ego_no_command", "no_command"])
def test_protocols_decide_what_the_prompt_shows(rows, protocol):
    from kept_lib.input_protocol import INPUT_PROTOCOLS

    p = INPUT_PROTOCOLS[protocol]
    scenes = _scenes(rows)
    text = messages_text(build_messages(scenes[0], scenes[1:3], p.ego_status, include_command=p.command))
    # every t0 kinematic quantity appears only with ego status; past states always
    for marker in ("Current speed", "Ego status", "acceleration", "yaw rate"):
        assert (marker in text) == p.ego_status, marker
    assert text.count("Past states") == 3 and "0.5 s ago (" in text
    assert ("Navigation:" in text) == p.command and ("navigation" in text.lower()) == p.command
    assert "When planning:\n1." in text and ("\n5. " in text) == p.command  # the waypoint advice goes with it


def test_surround_task(rows):
    s = _scenes(rows, load_surround=True)
    msgs = build_messages(s[0], [], include_ego_status=False, task="surround")
    assert collect_images(msgs) == s[0].surround_images
    with pytest.raises(ValueError, match="surround_images"):
        build_messages(_scenes(rows)[0], [], include_ego_status=False, task="surround")
    bad = _scenes(rows)[1]
    bad.future = None
    with pytest.raises(ValueError, match="future"):
        build_messages(s[0], [bad], include_ego_status=False)


def test_encoding_uses_real_image_inputs(rows, tiny_vlm):
    _, processor = tiny_vlm
    scenes = _scenes(rows)
    msgs = build_messages(scenes[0], scenes[1:3], include_ego_status=True)
    enc = encode_messages(processor, msgs, collect_images(msgs), add_generation_prompt=True)
    image_id = processor.image_token_id
    n_img_tokens = int((enc["input_ids"] == image_id).sum())
    assert n_img_tokens == 21 * 4  # 21 frames x (56/28)^2 visual tokens
    assert enc["image_grid_thw"].shape == (21, 3) and enc["pixel_values"].shape[0] == 21 * 16
    assert torch.equal(enc["mm_token_type_ids"].bool(), enc["input_ids"] == image_id)
    text = processor.tokenizer.decode(enc["input_ids"][0])
    assert text.endswith("<|im_start|>assistant\n")


def test_cached_encoding_equals_processor(rows, tiny_vlm):
    _, processor = tiny_vlm
    root, df = rows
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
