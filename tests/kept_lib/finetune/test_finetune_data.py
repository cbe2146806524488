"""SFT set builders, the LLaMA-Factory export and answer-only label masking."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from _finetune_helpers import make_world, tiny_vlm_dir

from kept_lib.finetune.data import (
    STAGE_A_TEMPLATES,
    EncodedSFTDataset,
    SFTEncoder,
    build_stage_a_samples,
    build_stage_b_samples,
    build_stage_c_samples,
    export_llamafactory,
    read_jsonl,
    sample_images,
    sharegpt_problems,
    write_jsonl,
)
from kept_lib.finetune.train import IGNORE_INDEX
from kept_lib.stage_api import StageInputError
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


def test_jsonl_and_llamafactory_export_round_trip(world, tmp_path):
    root, t = world
    samples = build_stage_c_samples(t["finetune_sft"], t["retrieve_finetune"], t["kb"], top_k=1,
                                    include_ego_status=True)
    write_jsonl(samples, tmp_path / "train.jsonl")
    assert read_jsonl(tmp_path / "train.jsonl") == samples
    paths = export_llamafactory(samples, tmp_path / "lf", "kept_stage_c", media_dir=root)
    info = json.loads(paths["dataset_info"].read_text())
    assert info["kept_stage_c"]["formatting"] == "sharegpt"
    assert info["kept_stage_c"]["columns"] == {"messages": "messages", "images": "images"}
    args = json.loads(paths["args"].read_text())
    assert args["mask_history"] is True and args["media_dir"] == str(root) and args["dataset"] == "kept_stage_c"
    data = json.loads(paths["data"].read_text())
    for rec, s in zip(data, samples):
        text = "".join(m["content"] for m in rec["messages"])
        assert text.count("<image>") == len(rec["images"]) == 14
        assert rec["messages"][-1] == {"role": "assistant", "content": s["answer"]}
        assert all((Path(args["media_dir"]) / p).is_file() for p in rec["images"])  # as LLaMA-Factory resolves them


@pytest.mark.parametrize("stage", ["a", "b", "c0", "c2"])
def test_every_exported_sample_passes_llamafactory_rules(world, tmp_path, stage):
    """LLaMA-Factory's sharegpt converter and multimodal check (written out in sharegpt_problems) accept
    every exported sample of every stage: alternating user/assistant after the system turn, an even count,
    one <image> per image."""
    root, t = world
    samples = {
        "a": lambda: build_stage_a_samples(t["vqa"], t["finetune"], root),
        "b": lambda: build_stage_b_samples(t["finetune"], include_ego_status=True),
        "c0": lambda: build_stage_c_samples(t["finetune_sft"], None, None, top_k=0, include_ego_status=True),
        "c2": lambda: build_stage_c_samples(t["finetune_sft"], t["retrieve_finetune"], t["kb"], top_k=2,
                                            include_ego_status=True),
    }[stage]()
    paths = export_llamafactory(samples, tmp_path / "lf", f"kept_stage_{stage}", media_dir=root)
    data = json.loads(paths["data"].read_text())
    assert len(data) == len(samples) > 0
    for rec in data:
        assert sharegpt_problems(rec) == []
        roles = [m["role"] for m in rec["messages"]]
        assert roles[0] == "system" and roles[-1] == "assistant"


def test_sharegpt_rules_reject_what_llamafactory_drops():
    ok = {"messages": [{"role": "system", "content": "s"}, {"role": "user", "content": "<image>q"},
                       {"role": "assistant", "content": "a"}], "images": ["x.jpg"]}
    assert sharegpt_problems(ok) == []
    old_stage_c = {"messages": [{"role": "system", "content": "s"}] + [{"role": "user", "content": "u"}] * 3
                   + [{"role": "assistant", "content": "a"}], "images": []}  # the former exemplar layout
    assert any("expects 'assistant'" in p for p in sharegpt_problems(old_stage_c))
    odd = {"messages": ok["messages"] + [{"role": "user", "content": "more"}], "images": ["x.jpg"]}
    assert any("even count" in p for p in sharegpt_problems(odd))
    assert any("1 <image> tags but 2 images" in p for p in sharegpt_problems({**ok, "images": ["x.jpg", "y.jpg"]}))
    with pytest.raises(ValueError, match="not valid LLaMA-Factory sharegpt"):
        export_llamafactory([{"id": "bad", "messages": old_stage_c["messages"][:-1], "answer": "a"}],
                            Path("/nonexistent-never-written"), "bad")


@pytest.fixture(scope="module")
def processor():
    from kept_lib.vlm.backbone import load_vlm

    _, proc = load_vlm(tiny_vlm_dir(), device="cpu", for_training=True)
    return proc


@pytest.mark.parametrize("stage", ["a", "b", "c"])
def test_labels_mask_everything_but_the_answer(world, processor, stage):
    from kept_lib.vlm.chat_encoding import encode_messages

    root, t = world
    samples = {
        "a": lambda: build_stage_a_samples(t["vqa"], t["finetune"], root),
        "b": lambda: build_stage_b_samples(t["finetune"], include_ego_status=True),
        "c": lambda: build_stage_c_samples(t["finetune_sft"], t["retrieve_finetune"], t["kb"], top_k=2,
                                           include_ego_status=True),
    }[stage]()
    enc = SFTEncoder(processor, root, (56, 56))
    ds = EncodedSFTDataset(samples[:3], enc)
    for s, item in zip(samples[:3], (ds[i] for i in range(3))):
        ids, labels = item["input_ids"], item["labels"]
        prompt = encode_messages(processor, enc.chat(s), None, add_generation_prompt=True)["input_ids"][0]
        n = prompt.shape[0]
        assert torch.equal(ids[:n], prompt)  # exactly the inference prompt, then the answer
        assert (labels[:n] == IGNORE_INDEX).all()  # system, user text, image tokens: all masked
        assert (labels[n:] != IGNORE_INDEX).all() and torch.equal(labels[n:], ids[n:])
        assert processor.tokenizer.decode(ids[n:]) == s["answer"] + "<|im_end|>"
        # only the last assistant turn is supervised: the exemplars' answer turns sit in the masked prompt
        turns = processor.tokenizer.decode(ids[:n]).count("<|im_start|>assistant")
        assert turns == len(s["exemplar_ids"]) + 1
        image_id = processor.image_token_id
        n_img = len(sample_images(s))
        assert int((ids == image_id).sum()) == 4 * n_img  # 56x56 -> 2x2 visual tokens per image
        assert not (labels == image_id).any()
        assert item["image_grid_thw"].shape == (n_img, 3)
        assert torch.equal(item["mm_token_type_ids"].bool(), ids == image_id)
