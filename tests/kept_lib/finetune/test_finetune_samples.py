"""The SFT sample sets of the three stages: tasks, cameras, exemplars, the trajectory contract, bad retrieval."""

from __future__ import annotations

import json

import pytest
from _finetune_helpers import make_world

from kept_lib.finetune.samples import (
    STAGE_A_TEMPLATES,
    build_stage_a_samples,
    build_stage_b_samples,
    build_stage_c_samples,
)
from kept_lib.finetune.sft_files import sample_images
from kept_lib.engine.stage_api import StageInputError
from kept_lib.vlm.contract import format_trajectory, parse_trajectory


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("world")
    return root, make_world(root, n_scenes=3, clips_per_scene=2, seed=0)


def test_stage_a_samples_cover_tasks_deterministically(world):
    root, t = world
    a = build_stage_a_samples(t["vqa"], t["finetune"], root, seed=1)
    b = build_stage_a_samples(t["vqa"], t["finetune"], root, seed=1)
    c = build_stage_a_samples(t["vqa"], t["finetune"], root, seed=2)
    assert a == b and a != c
    assert len(a) == 6 * 2 * 3  # 6 clips x 2 objects x 3 tasks
    assert {s["task"] for s in a} == {"classify", "size", "distance"}
    questions = {s["messages"][1]["content"][1]["text"] for s in a}
    assert len(questions) > 10
    t0 = dict(zip(t["finetune"]["clip_id"], t["finetune"]["front_paths"]))
    for s in a:
        assert sample_images(s) == [t0[s["clip_id"]][-1]]  # the CAM_FRONT t0 frame
        ans = json.loads(s["answer"])
        assert set(ans) == {"classify": {"category"}, "size": {"width", "length", "height"},
                            "distance": {"distance"}}[s["task"]]
        if s["task"] == "classify":
            assert ans["category"] in ("car", "pedestrian")
    capped = build_stage_a_samples(t["vqa"], t["finetune"], root, seed=1, max_samples=10, tasks=["distance"])
    assert len(capped) == 10 and {s["task"] for s in capped} == {"distance"}


def test_stage_a_box_is_scaled_to_0_1000(world):
    root, t = world
    s = next(s for s in build_stage_a_samples(t["vqa"], t["finetune"].iloc[:1], root, tasks=["size"], seed=0))
    obj = t["vqa"][t["vqa"]["clip_id"] == s["clip_id"]].iloc[0]
    box = [round(obj.box2d_x0 * 1000 / 64), round(10 * 1000 / 36), round(obj.box2d_x1 * 1000 / 64), round(30 * 1000 / 36)]
    q = s["messages"][1]["content"][1]["text"]
    assert ("[" + ", ".join(map(str, box)) + "]") in q or "size" != s["task"]
    assert all(len(v) > 0 for v in STAGE_A_TEMPLATES.values())


def test_stage_b_samples_use_six_cameras_and_the_contract(world):
    _, t = world
    samples = build_stage_b_samples(t["finetune"], include_ego_status=True, seed=0)
    assert len(samples) == 6
    row = t["finetune"].set_index("clip_id").loc[samples[0]["clip_id"]]
    assert sample_images(samples[0]) == list(row["surround_paths"])
    assert samples[0]["answer"] == format_trajectory(row["fut_x"], row["fut_y"], row["fut_speed"])
    assert parse_trajectory(samples[0]["answer"]).ok
    assert "Ego status" in json.dumps(samples[0]["messages"])
    assert "Ego status" not in json.dumps(build_stage_b_samples(t["finetune"], include_ego_status=False)[0]["messages"])


@pytest.mark.parametrize("k", [0, 1, 2])
def test_stage_c_samples_put_k_exemplars_first(world, k):
    _, t = world
    samples = build_stage_c_samples(t["finetune_sft"], t["retrieve_finetune"], t["kb"], top_k=k,
                                    include_ego_status=False, seed=0)
    assert len(samples) == len(t["finetune_sft"])
    for s in samples:
        assert len(s["exemplar_ids"]) == k
        assert len(sample_images(s)) == 7 * (k + 1)
        assert [m["role"] for m in s["messages"]] == ["system"] + ["user", "assistant"] * k + ["user"]
        ret = t["retrieve_finetune"].set_index("clip_id").loc[s["clip_id"], "neighbor_ids"]
        assert s["exemplar_ids"] == list(ret)[:k]
        kb = t["kb"].set_index("clip_id")
        for i, e in enumerate(s["exemplar_ids"]):  # each exemplar's answer turn is its own ground-truth future
            fut = format_trajectory(kb.loc[e, "fut_x"], kb.loc[e, "fut_y"], kb.loc[e, "fut_speed"])
            assert s["messages"][2 + 2 * i]["content"] == [{"type": "text", "text": fut}]


def test_stage_c_rejects_missing_or_leaking_retrieval(world):
    _, t = world
    with pytest.raises(StageInputError, match="retrieval"):
        build_stage_c_samples(t["finetune_sft"], t["retrieve_finetune"].iloc[:1], t["kb"], top_k=2,
                              include_ego_status=False)
    bad = t["retrieve_finetune"].copy()
    bad["neighbor_ids"] = [["nope/x", "nope/y"]] * len(bad)
    with pytest.raises(StageInputError, match="not in the kb"):
        build_stage_c_samples(t["finetune_sft"], bad, t["kb"], top_k=2, include_ego_status=False)
    leak = t["retrieve_finetune"].copy()
    leak["neighbor_ids"] = [[cid] for cid in leak["clip_id"]]
    with pytest.raises(StageInputError, match="own scene"):
        build_stage_c_samples(t["finetune_sft"], leak, t["finetune"], top_k=1, include_ego_status=False)
