"""SFT sets on disk: JSON lines round trip, the LLaMA-Factory export and its sharegpt rules."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from _finetune_helpers import make_world

from kept_lib.finetune.samples import build_stage_a_samples, build_stage_b_samples, build_stage_c_samples
from kept_lib.finetune.sft_files import export_llamafactory, read_jsonl, sharegpt_problems, write_jsonl


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("world")
    return root, make_world(root, n_scenes=3, clips_per_scene=2, seed=0)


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
    # a stage that supervises every assistant turn exports LLaMA-Factory's equivalent
    every = export_llamafactory(samples, tmp_path / "lf_every", "kept_stage_c", media_dir=root, mask_history=False)
    assert json.loads(every["args"].read_text())["mask_history"] is False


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
