"""run_dataset_stage on both sources, the accessors, and clear errors on damaged dataroots."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from kept_lib.dataset import get_dataroot, get_official_splits, load_nuscenes
from kept_lib.dataset.config import DatasetConfig
from kept_lib.dataset.stage import run_dataset_stage
from kept_lib.engine.stage_api import StageInputError


def test_synthetic_stage_generates_a_world_the_devkit_loads(tmp_path, tiny_world_cfg, make_ctx, finished_view):
    cfg = DatasetConfig(synthetic=tiny_world_cfg)
    out = tmp_path / "artifact"
    summary = run_dataset_stage(make_ctx(cfg, out))
    json.dumps(summary)  # JSON-serialisable
    record = json.loads((out / "dataroot.json").read_text())
    assert record == {"dataroot": "nuscenes", "relative": True, "version": "v1.0-synth", "source": "synthetic"}
    view = finished_view(out, summary)
    root, version = get_dataroot(view)
    assert root == (out / "nuscenes").resolve() and version == "v1.0-synth"
    nusc = load_nuscenes(view)
    assert load_nuscenes(view) is nusc  # cached per process
    assert summary["scenes"] == len(nusc.scene) == tiny_world_cfg.n_scenes
    assert summary["samples"] == len(nusc.sample) == tiny_world_cfg.n_scenes * tiny_world_cfg.scene_keyframes
    assert summary["sample_annotations"] == len(nusc.sample_annotation) > 0
    assert summary["instances"] == len(nusc.instance)
    assert (summary["image_width"], summary["image_height"]) == (tiny_world_cfg.image_width, tiny_world_cfg.image_height)
    assert summary["generation_seconds"] > 0 and summary["size_bytes"] > 0
    assert summary["official_split_sizes"] == {"train": 1, "val": 1, "test": 0}
    assert get_official_splits(root, version) == {"train": ["scene-0001"], "val": ["scene-0002"], "test": []}


def test_nuscenes_stage_references_the_dataroot(tmp_path, pristine_world, tiny_world_cfg, make_ctx, finished_view):
    cfg = DatasetConfig(source="nuscenes", dataroot=str(pristine_world), version=tiny_world_cfg.version)
    out = tmp_path / "artifact"
    summary = run_dataset_stage(make_ctx(cfg, out))
    assert summary["source"] == "nuscenes" and summary["scenes"] == tiny_world_cfg.n_scenes
    assert not (out / "nuscenes").exists()  # not copied
    root, version = get_dataroot(finished_view(out, summary))
    assert root == pristine_world.resolve() and version == tiny_world_cfg.version


@pytest.fixture()
def damaged(tmp_path, pristine_world) -> Path:
    copy = tmp_path / "damaged"
    shutil.copytree(pristine_world, copy)
    return copy


@pytest.fixture()
def run_on(tmp_path, make_ctx):
    def run(root: Path, version: str, **kw):
        cfg = DatasetConfig(source="nuscenes", dataroot=str(root), version=version, **kw)
        return run_dataset_stage(make_ctx(cfg, tmp_path / "out"))

    return run


@pytest.mark.parametrize("table", ["sample_annotation", "ego_pose", "map"])
def test_missing_table_is_named(damaged, tiny_world_cfg, run_on, table):
    (damaged / tiny_world_cfg.version / f"{table}.json").unlink()
    with pytest.raises(StageInputError, match=f"{table}.json"):
        run_on(damaged, tiny_world_cfg.version)


def test_missing_image_is_named(damaged, tiny_world_cfg, run_on):
    victim = sorted((damaged / "samples" / "CAM_FRONT").iterdir())[1]
    victim.unlink()
    with pytest.raises(StageInputError, match=re.escape(victim.name)):
        run_on(damaged, tiny_world_cfg.version, spot_check_files=10_000)


def test_missing_map_mask_and_folders_are_named(damaged, tiny_world_cfg, tmp_path, run_on):
    with pytest.raises(StageInputError, match="does not exist"):
        run_on(tmp_path / "nowhere", tiny_world_cfg.version)
    with pytest.raises(StageInputError, match="v1.0-mini"):
        run_on(damaged, "v1.0-mini")
    for mask in (damaged / "maps").iterdir():
        mask.unlink()
    with pytest.raises(StageInputError, match="map mask"):
        run_on(damaged, tiny_world_cfg.version)


def test_real_splits_come_from_the_devkit_filtered_to_present_scenes(tmp_path):
    for version, present, expected in [
        ("v1.0-mini", ["scene-0061", "scene-0103", "scene-9999"],
         {"train": ["scene-0061"], "val": ["scene-0103"], "test": []}),
        ("v1.0-trainval", ["scene-0001", "scene-0003"], {"train": ["scene-0001"], "val": ["scene-0003"], "test": []}),
    ]:
        table_dir = tmp_path / version
        table_dir.mkdir()
        (table_dir / "scene.json").write_text(json.dumps([{"token": str(i), "name": n} for i, n in enumerate(present)]))
        assert get_official_splits(tmp_path, version) == expected
    with pytest.raises(StageInputError, match="scene.json"):
        get_official_splits(tmp_path, "v1.0-test")
