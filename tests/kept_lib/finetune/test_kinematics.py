"""The generated kinematics corpus of the ``pretrain`` stage: physics, commands, the prompt and its isolation."""

from __future__ import annotations

import numpy as np
import pytest

from kept_lib.config import PipelineConfig
from kept_lib.engine.dag import plan
from kept_lib.finetune.config import PretrainConfig
from kept_lib.dataset.constants import FUTURE_TIMES_S, HISTORY_TIMES_S
from kept_lib.finetune.kinematics import (
    Motion,
    draw_motion,
    kinematics_samples,
    motion_scene,
    write_noise_frames,
)
from kept_lib.pipeline import KEPT
from kept_lib.vlm.contract import parse_trajectory


def test_straight_constant_acceleration_matches_the_closed_form():
    m = Motion(speed=8.0, accel_past=0.5, accel_future=0.5, yaw_rate_past=0.0, yaw_rate_future=0.0)
    s = motion_scene(m)
    t_past = np.asarray(HISTORY_TIMES_S)  # (7,)
    t_fut = np.asarray(FUTURE_TIMES_S)  # (6,)
    np.testing.assert_allclose(s.hist_x, 8.0 * t_past + 0.25 * t_past**2, atol=1e-9)
    np.testing.assert_allclose(s.future[0], 8.0 * t_fut + 0.25 * t_fut**2, atol=1e-9)
    np.testing.assert_allclose(s.hist_speed_mps, 8.0 + 0.5 * t_past, atol=1e-12)
    assert np.all(s.hist_y == 0) and np.all(s.future[1] == 0)
    assert (s.hist_x[-1], s.hist_y[-1], s.speed_mps) == (0.0, 0.0, 8.0)


def test_constant_speed_and_turn_rate_mirror_the_past_into_the_future():
    # on a circle through the origin tangent to x, the point at -t is the point at +t mirrored in x
    m = Motion(speed=10.0, accel_past=0.0, accel_future=0.0, yaw_rate_past=0.3, yaw_rate_future=0.3)
    s = motion_scene(m)
    fx, fy, fv = s.future
    np.testing.assert_allclose(fx, -s.hist_x[-2::-1][: len(fx)], atol=1e-6)
    np.testing.assert_allclose(fy, s.hist_y[-2::-1][: len(fy)], atol=1e-6)
    np.testing.assert_allclose(fv, 10.0)
    radius = 10.0 / 0.3
    np.testing.assert_allclose(fx[-1], radius * np.sin(0.9), atol=1e-3)
    np.testing.assert_allclose(fy[-1], radius * (1 - np.cos(0.9)), atol=1e-3)
    assert s.accel_left == pytest.approx(3.0) and s.yaw_rate == 0.3


def test_a_braking_car_stops_and_stays():
    m = Motion(speed=3.0, accel_past=0.0, accel_future=-3.0, yaw_rate_past=0.0, yaw_rate_future=0.0)
    fx, _, fv = motion_scene(m).future
    assert fv[-1] == 0.0 and np.all(np.diff(fx) >= 0)
    assert fx[-1] == pytest.approx(1.5, abs=1e-3)  # v^2 / 2a = 9 / 6


def test_the_corpus_speed_mix_follows_its_knobs():
    def speeds(**kw):
        rng = np.random.default_rng(0)
        return np.array([draw_motion(rng, **kw).speed for _ in range(4000)])

    default = speeds()
    assert abs((default < 1.0).mean() - 0.2) < 0.03 and default.max() <= 14.0
    assert (speeds(stopped_fraction=0.0) >= 1.0).all()
    assert abs((speeds(stopped_fraction=0.5) < 1.0).mean() - 0.5) < 0.03
    rng = np.random.default_rng(0)
    constant = [draw_motion(rng, change_probability=0.0) for _ in range(200)]
    assert all(m.accel_future == m.accel_past and m.yaw_rate_future == m.yaw_rate_past for m in constant)


def test_the_command_comes_from_the_future_end_point():
    left = motion_scene(Motion(8.0, 0.0, 0.0, 0.2, 0.2), command_threshold_m=2.0)
    right = motion_scene(Motion(8.0, 0.0, 0.0, -0.2, -0.2), command_threshold_m=2.0)
    straight = motion_scene(Motion(8.0, 0.0, 0.0, 0.0, 0.0), command_threshold_m=2.0)
    assert (left.nav_command, right.nav_command, straight.nav_command) == ("TURN LEFT", "TURN RIGHT", "KEEP FORWARD")


def test_samples_are_seeded_text_only_stage_c_prompts_whose_answer_is_the_future():
    kw = dict(top_k=2, include_ego_status=True, include_command=True)
    a = kinematics_samples(20, seed=3, **kw)
    assert a == kinematics_samples(20, seed=3, **kw) and a != kinematics_samples(20, seed=4, **kw)
    for s in a:
        roles = [m["role"] for m in s["messages"]]
        assert roles == ["system", "user", "assistant", "user", "assistant", "user"]  # 2 references, the target
        items = [it for m in s["messages"][1:] for it in m["content"]]
        assert not any(it["type"] == "image" for it in items)
        assert "Reference scene 1 of 2." in items[0]["text"] and len(s["exemplar_ids"]) == 2
        parsed = parse_trajectory(s["answer"])
        assert parsed.ok
    # the answer is the target's own future (one decimal), and the target's past is in its prompt
    rng = np.random.default_rng(3)
    m = draw_motion(rng)
    target = motion_scene(m)
    np.testing.assert_allclose(parse_trajectory(a[0]["answer"]).x, target.future[0], atol=0.051)
    text = a[0]["messages"][-1]["content"][-1]["text"]
    assert f"({target.hist_x[0]:.1f}, " in text
    none = kinematics_samples(3, seed=0, top_k=0, include_ego_status=False, include_command=False)
    assert [m["role"] for m in none[0]["messages"]] == ["system", "user"]
    assert "Navigation" not in none[0]["messages"][-1]["content"][-1]["text"]
    assert "Ego status" not in none[0]["messages"][-1]["content"][-1]["text"]


def test_the_references_are_near_the_target_but_not_the_target():
    a = kinematics_samples(200, seed=0, top_k=2, include_ego_status=True, include_command=True)
    gaps = []
    for s in a:
        target = parse_trajectory(s["answer"]).x
        ref = parse_trajectory(s["messages"][2]["content"][0]["text"]).x
        gaps.append(abs(ref[-1] - target[-1]))
    other = [parse_trajectory(b["answer"]).x[-1] for b in a[1:]]
    target_spread = [abs(parse_trajectory(s["answer"]).x[-1] - o) for s, o in zip(a, other)]
    assert 0 < np.median(gaps) < 0.5 * np.median(target_spread)


def test_pretrain_reads_only_the_backbone_and_feeds_stage_a():
    on = plan(KEPT.graph, PipelineConfig())
    assert list(on.get("pretrain").parents) == ["backbone"]  # no dataset: no scene reaches the corpus
    assert list(on.get("stage_a").parents)[0] == "pretrain"
    head_full = {"vision_tower": "frozen", "merger": "frozen", "language_model": "lora", "lm_head": "full"}
    off = plan(KEPT.graph, PipelineConfig(pretrain=PretrainConfig(enabled=False), stage_a={"trainable": head_full}))
    assert "pretrain" not in off and list(off.get("stage_a").parents)[0] == "backbone"
    real = plan(KEPT.graph, PipelineConfig(vlm={"model": "/models/Qwen2-VL-2B-Instruct"}))
    assert "pretrain" not in real and list(real.get("stage_a").parents)[0] == "backbone"  # real weights: never


def test_a_frozen_random_head_is_refused_without_pretrain():
    """Without `pretrain` the tiny head is random: LoRA behind it cannot learn, so the config says so."""
    lora_only = {"vision_tower": "frozen", "merger": "frozen", "language_model": "lora", "lm_head": "frozen"}
    head_full = {**lora_only, "lm_head": "full"}
    with pytest.raises(ValueError, match=r"stage_a\.trainable: .*pretrain\.enabled=false"):
        PipelineConfig(pretrain=PretrainConfig(enabled=False))
    with pytest.raises(ValueError, match=r"stage_c\.trainable"):  # Stage C alone starts from the random backbone
        PipelineConfig(pretrain=PretrainConfig(enabled=False), stage_a={"enabled": False}, stage_b={"enabled": False})
    # a stage that trains the head fixes it for the later ones; pretrain on, or real weights, need nothing
    PipelineConfig(pretrain=PretrainConfig(enabled=False), stage_a={"trainable": head_full})
    PipelineConfig(stage_a={"trainable": lora_only})
    PipelineConfig(pretrain=PretrainConfig(enabled=False), vlm={"model": "/models/Qwen2-VL-2B-Instruct"})


@pytest.mark.parametrize("preset", ["configs/nuscenes.yaml", "configs/rehearsal.yaml"])
def test_real_weight_presets_do_not_pretrain(preset):
    assert PretrainConfig().enabled is False
    assert KEPT.load_config([preset]).pretrain.enabled is False


def test_an_empty_corpus_is_refused():
    # max_samples is the corpus size: a PositiveInt here, where the other stages' 0 means "no cap"
    with pytest.raises(ValueError, match=r"max_samples\n  Input should be greater than or equal to 1"):
        PretrainConfig(max_samples=0)


def test_frames_fill_every_frame_slot_and_carry_no_scene(tmp_path):
    names = write_noise_frames(tmp_path, 4, (56, 56), seed=0)
    assert names == sorted(names) and len(set(names)) == 4
    assert [p.name for p in sorted(tmp_path.iterdir())] == names
    a = kinematics_samples(5, seed=0, top_k=2, include_ego_status=True, include_command=True, frame_paths=names)
    for s in a:
        for m in s["messages"][1:]:
            if m["role"] == "user":
                images = [it["image"] for it in m["content"] if it["type"] == "image"]
                assert len(images) == 7 and set(images) <= set(names)
    assert write_noise_frames(tmp_path / "again", 4, (56, 56), seed=0) == names
    assert (tmp_path / names[0]).read_bytes() == (tmp_path / "again" / names[0]).read_bytes()
