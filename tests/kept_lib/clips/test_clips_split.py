"""Scene-level split: deterministic, proportional, never a scene in two subsets."""

from __future__ import annotations

import json

import numpy as np
import pytest

from kept_lib.clips.config import TRAIN_SUBSETS, SplitConfig
from kept_lib.clips.split import SplitLeakError, check_split_leaks, make_split, read_split, split_scenes


def _scenes(n, seed=0):
    rng = np.random.RandomState(seed)
    return {f"scene-{i:04d}": int(rng.randint(30, 42)) for i in range(n)}


def test_split_is_deterministic_by_seed_and_disjoint():
    scenes = _scenes(200)
    props = SplitConfig().proportions
    a, b = split_scenes(scenes, props, seed=3), split_scenes(scenes, props, seed=3)
    assert a == b
    assert split_scenes(scenes, props, seed=4) != a
    all_scenes = [s for k in TRAIN_SUBSETS for s in a[k]]
    assert sorted(all_scenes) == sorted(scenes)  # every scene once
    check_split_leaks(a)


def test_sample_shares_follow_the_proportions():
    scenes = _scenes(700, seed=1)  # trainval-sized
    props = SplitConfig().proportions
    out = split_scenes(scenes, props, seed=0)
    total = sum(scenes.values())
    for k in TRAIN_SUBSETS:
        share = sum(scenes[s] for s in out[k]) / total
        assert share == pytest.approx(props[k] / sum(props.values()), abs=0.005), k


def test_every_subset_non_empty_when_possible_and_zero_weight_empty():
    scenes = _scenes(4)
    out = split_scenes(scenes, {"encoder": 1000, "finetune": 1000, "kb": 1000, "val": 1}, seed=0)
    assert all(len(out[k]) == 1 for k in TRAIN_SUBSETS)
    out = split_scenes(_scenes(10), {"encoder": 0, "finetune": 1, "kb": 1, "val": 1}, seed=0)
    assert out["encoder"] == [] and all(out[k] for k in ("finetune", "kb", "val"))


def test_planted_leak_names_the_scene():
    with pytest.raises(SplitLeakError, match="scene-0007.*'kb'.*'test'"):
        check_split_leaks({"kb": ["scene-0001", "scene-0007"], "test": ["scene-0007"]})
    with pytest.raises(SplitLeakError, match="scene-0002.*twice"):
        check_split_leaks({"val": ["scene-0002", "scene-0002"]})


def test_make_split_uses_official_train_and_val(tmp_path):
    scenes = _scenes(30)
    names = sorted(scenes)
    official = {"train": names[:24], "val": names[24:], "test": []}
    split = make_split(scenes, official, SplitConfig(seed=1))
    assert split["subsets"]["test"] == names[24:]
    assert not set(split["subsets"]["test"]) & {s for k in TRAIN_SUBSETS for s in split["subsets"][k]}
    assert split["leak_check"]["passed"] is True
    assert sum(split["counts"][k]["scenes"] for k in TRAIN_SUBSETS) == 24
    assert split["counts"]["test"]["samples"] == sum(scenes[s] for s in names[24:])
    path = tmp_path / "split.json"
    path.write_text(json.dumps(split))
    assert read_split(path)["test"] == names[24:]
    # a planted leak in a stored split is caught on read, naming the scene
    split["subsets"]["kb"].append(names[25])
    path.write_text(json.dumps(split))
    with pytest.raises(SplitLeakError, match=names[25]):
        read_split(path)


def test_make_split_rejects_scenes_missing_from_the_dataroot():
    from kept_lib.engine.stage_api import StageInputError

    with pytest.raises(StageInputError, match="not in the dataroot"):
        make_split({"a": 40}, {"train": ["a", "b"], "val": []}, SplitConfig())
    with pytest.raises(StageInputError, match="'val' split is empty"):
        make_split({"a": 40}, {"train": ["a"], "val": []}, SplitConfig())
