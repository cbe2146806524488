"""The generated dataroot, read back through the real nuscenes-devkit."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from nuscenes.utils.data_classes import LidarPointCloud
from nuscenes.utils.geometry_utils import BoxVisibility, points_in_box, transform_matrix
from pyquaternion import Quaternion

from kept_lib.dataset.constants import SURROUND_CAMERAS, TABLE_NAMES
from kept_lib.synthetic import SyntheticWorldConfig, generate_world


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_all_tables_and_files_exist(tiny_world, tiny_cfg):
    for name in TABLE_NAMES:
        assert (tiny_world / tiny_cfg.version / f"{name}.json").is_file()
    n_k = tiny_cfg.n_scenes * tiny_cfg.scene_keyframes
    for ch in (*SURROUND_CAMERAS, "LIDAR_TOP"):
        assert len(list((tiny_world / "samples" / ch).iterdir())) == n_k


def test_walk_scene_samples_sample_data_ego_pose(tiny_nusc, tiny_cfg):
    nusc = tiny_nusc
    assert len(nusc.scene) == tiny_cfg.n_scenes
    for scene in nusc.scene:
        tokens, token = [], scene["first_sample_token"]
        while token:
            sample = nusc.get("sample", token)
            assert sample["scene_token"] == scene["token"]
            tokens.append(token)
            token = sample["next"]
        assert tokens[-1] == scene["last_sample_token"] and len(tokens) == scene["nbr_samples"]
        stamps = [nusc.get("sample", t)["timestamp"] for t in tokens]
        assert np.all(np.diff(stamps) == 500_000)  # 2 Hz keyframes, microseconds
        for t in tokens:
            sample = nusc.get("sample", t)
            assert set(sample["data"]) == {*SURROUND_CAMERAS, "LIDAR_TOP"}
            for ch, sd_token in sample["data"].items():
                sd = nusc.get("sample_data", sd_token)
                pose = nusc.get("ego_pose", sd["ego_pose_token"])
                assert pose["timestamp"] == sd["timestamp"] == sample["timestamp"]
                assert sd["is_key_frame"]
                assert Path(nusc.get_sample_data_path(sd_token)).is_file()
                if sd["prev"]:
                    assert nusc.get("sample_data", sd["prev"])["next"] == sd_token
        # the ego drives on the drivable area of its map mask
        log = nusc.get("log", scene["log_token"])
        mask = nusc.get("map", log["map_token"])["mask"]
        xy = np.array([nusc.get("ego_pose", nusc.get("sample", t)["data"]["LIDAR_TOP"])["translation"][:2]
                       for t in tokens])
        assert mask.is_on_mask(xy[:, 0], xy[:, 1]).all()


def test_tokens_unique_and_instance_chains_consistent(tiny_nusc):
    nusc = tiny_nusc
    for table in nusc.table_names:
        tokens = [r["token"] for r in getattr(nusc, table)]
        assert len(tokens) == len(set(tokens)), table
    assert len(nusc.sample_annotation) > 0
    for inst in nusc.instance:
        chain, token = [], inst["first_annotation_token"]
        while token:
            ann = nusc.get("sample_annotation", token)
            assert ann["instance_token"] == inst["token"]
            chain.append(ann)
            token = ann["next"]
        assert chain[-1]["token"] == inst["last_annotation_token"]
        assert len(chain) == inst["nbr_annotations"]
        stamps = [nusc.get("sample", a["sample_token"])["timestamp"] for a in chain]
        assert stamps == sorted(stamps)
    names = {c["name"] for c in nusc.category}
    assert {"vehicle.car", "human.pedestrian.adult", "vehicle.bicycle"} <= names
    assert {v["token"] for v in nusc.visibility} == {"1", "2", "3", "4"}


def test_get_box_and_get_sample_data_with_intrinsic(tiny_nusc, tiny_cfg):
    nusc = tiny_nusc
    found = 0
    for sample in nusc.sample:
        path, boxes, intrinsic = nusc.get_sample_data(sample["data"]["CAM_FRONT"], box_vis_level=BoxVisibility.ANY)
        assert intrinsic.shape == (3, 3) and intrinsic[2, 2] == 1.0
        # the intrinsic is nuScenes' CAM_FRONT, scaled to the image width
        assert intrinsic[0, 0] == pytest.approx(1266.4 * tiny_cfg.image_width / 1600, abs=1e-3)
        found += len(boxes)
        for ann_token in sample["anns"]:
            box = nusc.get_box(ann_token)
            ann = nusc.get("sample_annotation", ann_token)
            assert np.allclose(box.center, ann["translation"]) and np.allclose(box.wlh, ann["size"])
            assert box.center[2] == pytest.approx(box.wlh[2] / 2, abs=1e-3)  # standing on the ground
    assert found > 0, "no annotated box in any CAM_FRONT frame"


def test_lidar_files_load_and_num_lidar_pts_counts_points_in_boxes(tiny_nusc):
    nusc = tiny_nusc
    total = 0
    for sample in nusc.sample:
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        pc = LidarPointCloud.from_file(nusc.get_sample_data_path(sd["token"]))
        assert pc.points.shape[0] == 4 and pc.points.shape[1] > 0
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        # lidar -> global with the devkit's transform_matrix
        to_ego = transform_matrix(cs["translation"], Quaternion(cs["rotation"]))
        to_global = transform_matrix(pose["translation"], Quaternion(pose["rotation"]))
        pts = (to_global @ to_ego @ np.vstack([pc.points[:3], np.ones(pc.points.shape[1])]))[:3]
        assert np.all(pts[2] > -0.05)  # nothing below the ground
        for ann_token in sample["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            inside = int(points_in_box(nusc.get_box(ann_token), pts, wlh_factor=1.02).sum())
            assert inside >= ann["num_lidar_pts"]
            total += ann["num_lidar_pts"]
    assert total > 0


def test_generation_is_deterministic(tmp_path):
    cfg = SyntheticWorldConfig.tiny().model_copy(update={"n_scenes": 1, "n_val_scenes": 0, "scene_keyframes": 3})
    a = _digest(generate_world(cfg, tmp_path / "a"))
    b = _digest(generate_world(cfg, tmp_path / "b"))
    assert a == b and any(k.endswith(".jpg") for k in a)
    other = _digest(generate_world(cfg.model_copy(update={"seed": 1}), tmp_path / "c"))
    assert other[f"{cfg.version}/scene.json"] != a[f"{cfg.version}/scene.json"]


def test_worker_processes_write_the_same_world_byte_for_byte(tmp_path):
    cfg = SyntheticWorldConfig.tiny().model_copy(update={"n_scenes": 3, "n_val_scenes": 1, "scene_keyframes": 3})
    seen = []

    def progress(items, total, desc):
        seen.append(total)
        return items

    one = _digest(generate_world(cfg, tmp_path / "one"))
    two = _digest(generate_world(cfg, tmp_path / "two", progress=progress, processes=2))
    assert one == two and any(k.endswith(".jpg") for k in one) and seen == [3]


def test_metadata_only_world_has_the_same_tables(tmp_path, tiny_world, tiny_cfg):
    meta_cfg = tiny_cfg.model_copy(update={"render_images": False})
    root = generate_world(meta_cfg, tmp_path / "meta")
    assert not (root / "samples").exists()
    for name in TABLE_NAMES:
        assert (root / meta_cfg.version / f"{name}.json").read_bytes() == \
            (tiny_world / tiny_cfg.version / f"{name}.json").read_bytes(), name


def test_world_json_lists_splits_and_scene_facts(tiny_world, tiny_cfg):
    meta = json.loads((tiny_world / tiny_cfg.version / "synthetic_world.json").read_text())
    assert meta["splits"] == {"train": ["scene-0001"], "val": ["scene-0002"], "test": []}
    assert [s["name"] for s in meta["scenes"]] == ["scene-0001", "scene-0002"]
    assert all(s["lighting"] in ("day", "dusk", "night") for s in meta["scenes"])
