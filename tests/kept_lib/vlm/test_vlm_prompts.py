import numpy as np
import pytest

from _vlm_helpers import scenes_of
from kept_lib.vlm.contract import format_trajectory, parse_trajectory
from kept_lib.vlm.prompts import build_messages, collect_images, messages_text


@pytest.mark.parametrize("k", [0, 1, 2])
def test_build_messages_structure(clip_rows, k):
    scenes = scenes_of(clip_rows)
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
def test_protocols_decide_what_the_prompt_shows(clip_rows, protocol):
    from kept_lib.input_protocol import INPUT_PROTOCOLS

    p = INPUT_PROTOCOLS[protocol]
    scenes = scenes_of(clip_rows)
    text = messages_text(build_messages(scenes[0], scenes[1:3], p.ego_status, include_command=p.command))
    # every t0 kinematic quantity appears only with ego status; past states always
    for marker in ("Current speed", "Ego status", "acceleration", "yaw rate"):
        assert (marker in text) == p.ego_status, marker
    assert text.count("Past states") == 3 and "0.5 s ago (" in text
    assert ("Navigation:" in text) == p.command and ("navigation" in text.lower()) == p.command
    assert "When planning:\n1." in text and ("\n5. " in text) == p.command  # the waypoint advice goes with it


def test_surround_task(clip_rows):
    s = scenes_of(clip_rows, load_surround=True)
    msgs = build_messages(s[0], [], include_ego_status=False, task="surround")
    assert collect_images(msgs) == s[0].surround_images
    with pytest.raises(ValueError, match="surround_images"):
        build_messages(scenes_of(clip_rows)[0], [], include_ego_status=False, task="surround")
    bad = scenes_of(clip_rows)[1]
    bad.future = None
    with pytest.raises(ValueError, match="future"):
        build_messages(s[0], [bad], include_ego_status=False)
