"""Bad input to the split and clips stages: each fails naming the thing, or is skipped and counted."""

from __future__ import annotations

import copy
import json
import logging
from pathlib import Path

import numpy as np
import pytest
from nuscenes_fixture import VERSION, build_fixture, read_tables

from kept_lib.clips.config import ClipsConfig, SplitConfig
from kept_lib.clips.extract import extract_clips, write_clips
from kept_lib.clips.schema import EmptySubsetError, read_clips, require_clips
from kept_lib.clips.split import make_split
from kept_lib.engine.stage_api import ArtifactView, StageInputError

CFG = ClipsConfig(eval_agents_subsets=["encoder"], vqa_subsets=["finetune"])


@pytest.fixture
def subsets():
    return {"encoder": ["scene-line"], "finetune": ["scene-circle"], "kb": ["scene-accel"], "val": [], "test": []}


@pytest.fixture(scope="module")
def tables(fixture_root):
    return read_tables(fixture_root)


def _front(root: Path, scene: str = "scene-line", k: int = 8) -> tuple[Path, str]:
    records = json.loads((root / VERSION / "sample_data.json").read_text())
    rel = [r["filename"] for r in records if f"{scene}-CAM_FRONT-{k:03d}" == r["token"]][0]
    return root / rel, rel


# ------------------------------------------------------------------------------------------ images


@pytest.mark.parametrize("damage", ["truncated", "random", "empty"])
def test_corrupt_cam_front_jpeg_fails_naming_the_file(tmp_path, subsets, damage):
    root = build_fixture(tmp_path / "root")
    path, rel = _front(root)
    good = path.read_bytes()
    path.write_bytes({"truncated": good[: len(good) // 2], "random": np.random.RandomState(0).bytes(600),
                      "empty": b""}[damage])
    with pytest.raises(StageInputError, match=rel.replace(".", r"\.")) as e:
        extract_clips(read_tables(root), subsets, CFG, dataroot=root)
    assert "verify_images" in str(e.value) and "on_missing_image='skip'" in str(e.value)


def test_corrupt_image_skip_is_counted_in_the_summary(tmp_path, subsets):
    root = build_fixture(tmp_path / "root")
    path, _ = _front(root, k=8)
    path.write_bytes(path.read_bytes()[:100])
    full = extract_clips(read_tables(root), subsets, CFG.model_copy(update={"verify_images": "none"}), dataroot=root)
    res = extract_clips(read_tables(root), subsets, CFG.model_copy(update={"on_missing_image": "skip"}), dataroot=root)
    assert res.stats["corrupt_images"] == 1
    # keyframe 8 of scene-line is a front frame of every encoder clip whose window holds it (t0 = 8 ... 13)
    assert res.stats["skipped_corrupt_image"]["encoder"] == 6
    assert res.stats["clips"]["encoder"] == full.stats["clips"]["encoder"] - 6
    assert res.stats["skipped_missing_image"]["encoder"] == 0


def test_missing_image_fails_naming_the_path_or_is_skipped(tmp_path, subsets):
    root = build_fixture(tmp_path / "root")
    path, rel = _front(root)
    path.unlink()
    with pytest.raises(StageInputError, match=f"image .*{rel}.* is missing"):
        extract_clips(read_tables(root), subsets, CFG, dataroot=root)
    res = extract_clips(read_tables(root), subsets, CFG.model_copy(update={"on_missing_image": "skip"}), dataroot=root)
    assert res.stats["missing_images"] == 1 and res.stats["skipped_missing_image"]["encoder"] == 6


# ------------------------------------------------------------------------------------------ tables


def test_nan_in_an_ego_pose_names_the_pose_token_and_scene(tables, fixture_root, subsets):
    bad = copy.deepcopy(tables)
    rec = next(r for r in bad["ego_pose"] if r["token"] == "scene-circle-ep-LIDAR_TOP-004")
    rec["translation"][0] = float("nan")
    with pytest.raises(StageInputError, match=r"ego_pose 'scene-circle-ep-LIDAR_TOP-004' .*scene 'scene-circle'"):
        extract_clips(bad, subsets, CFG, dataroot=fixture_root)


def test_zero_quaternion_in_a_cam_front_pose_is_refused(tables, fixture_root, subsets):
    bad = copy.deepcopy(tables)
    next(r for r in bad["ego_pose"] if r["token"] == "scene-line-ep-CAM_FRONT-002")["rotation"] = [0, 0, 0, 0]
    with pytest.raises(StageInputError, match=r"ego_pose 'scene-line-ep-CAM_FRONT-002' \(CAM_FRONT keyframe"):
        extract_clips(bad, subsets, CFG, dataroot=fixture_root)


def test_nan_in_an_annotation_box_names_the_annotation(tables, fixture_root, subsets):
    bad = copy.deepcopy(tables)
    next(r for r in bad["sample_annotation"] if r["token"] == "scene-line-inst-lead-a010")["size"][1] = float("inf")
    with pytest.raises(StageInputError, match="sample_annotation 'scene-line-inst-lead-a010'"):
        extract_clips(bad, subsets, CFG, dataroot=fixture_root)


def test_unknown_category_fails_by_default_and_maps_to_unknown_when_asked(tables, fixture_root, subsets):
    bad = copy.deepcopy(tables)
    next(c for c in bad["category"] if c["name"] == "vehicle.truck")["name"] = "vehicle.hovercraft"
    with pytest.raises(StageInputError, match=r"unknown category 'vehicle.hovercraft' \(instance 'scene-\w+-inst-rear'"):
        extract_clips(bad, subsets, CFG, dataroot=fixture_root)
    res = extract_clips(bad, subsets, CFG.model_copy(update={"on_unknown_category": "unknown"}), dataroot=fixture_root)
    cats = set(res.eval_agents["category"])
    assert "unknown" in cats and "vehicle.hovercraft" not in cats
    # counted once per annotation (eval_agents repeats an annotation for every clip whose future holds it)
    assert 0 < res.stats["unknown_category_annotations"] <= int((res.eval_agents["category"] == "unknown").sum())


# ------------------------------------------------------------------------------------------ empty subsets


def test_zero_weight_leaves_finetune_empty_and_its_reader_names_the_subset(tmp_path, fixture_nusc, fixture_root):
    scene_samples = {s["name"]: s["nbr_samples"] for s in fixture_nusc.scene}
    official = {"train": ["scene-line", "scene-circle", "scene-accel"], "val": ["scene-short"], "test": []}
    props = {"encoder": 1.0, "finetune": 0.0, "kb": 1.0, "val": 1.0}
    split = make_split(scene_samples, official, SplitConfig(proportions=props))
    assert split["subsets"]["finetune"] == [] and split["empty_subsets"] == ["finetune"]
    res = extract_clips(fixture_nusc, split["subsets"], ClipsConfig(require_full_future=False), dataroot=fixture_root)
    out = tmp_path / "clips"
    out.mkdir()
    write_clips(res, out)
    view = ArtifactView("clips", "abc123", out, {"summary": res.stats})
    df = read_clips(out / "finetune.parquet")
    with pytest.raises(EmptySubsetError, match=r"stage 'stage_a' needs the 'finetune' clips.*finetune\.parquet has no rows"
                                               r".*split\.proportions\.finetune"):
        require_clips(df, view, "finetune.parquet", "stage_a")
    assert len(require_clips(read_clips(out / "kb.parquet"), view, "kb.parquet", "kb")) > 0


def test_a_scene_list_filtered_to_nothing_names_the_split():
    with pytest.raises(StageInputError, match="official 'train' split is empty"):
        make_split({"scene-a": 20}, {"train": [], "val": ["scene-a"], "test": []}, SplitConfig())
    with pytest.raises(StageInputError, match="official 'val' split is empty"):
        make_split({"scene-a": 20}, {"train": ["scene-a"], "val": [], "test": []}, SplitConfig())


def test_split_stage_names_a_truncated_scene_table(tmp_path):
    from kept_lib.clips.stage import run_split_stage
    from kept_lib.engine.stage_api import StageContext

    art = tmp_path / "dataset"
    root = build_fixture(art / "nuscenes", write_images=False)
    (art / "dataroot.json").write_text(json.dumps({"dataroot": "nuscenes", "relative": True, "version": VERSION}))
    (root / VERSION / "synthetic_world.json").unlink()  # devkit-style: splits from scene.json
    scene = root / VERSION / "scene.json"
    scene.write_text(scene.read_text()[:50])
    ctx = StageContext("split", SplitConfig(), {"dataset": ArtifactView("dataset", "k", art)}, tmp_path / "out",
                       log=logging.getLogger("t"), show_progress=False)
    with pytest.raises(StageInputError, match=f"{scene}.* is not valid JSON"):
        run_split_stage(ctx)
