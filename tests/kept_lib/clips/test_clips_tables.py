"""Table indexing: order, joins, and bad input that names the record."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from nuscenes_fixture import read_tables

from kept_lib.clips.annotation_index import gather_annotations, index_annotations
from kept_lib.clips.config import ClipsConfig
from kept_lib.clips.extract import extract_clips
from kept_lib.clips.keyframes import index_keyframes
from kept_lib.engine.stage_api import StageInputError


@pytest.fixture(scope="module")
def tables(fixture_root):
    return read_tables(fixture_root)


def test_keyframes_sorted_by_scene_then_time(tables):
    kf = index_keyframes(tables)
    assert len(kf) == 3 * 20 + 10
    for s in np.unique(kf.scene_start):
        rows = np.flatnonzero(kf.scene_start == s)
        assert (np.diff(kf.timestamp[rows]) == 500_000).all()
        assert (kf.scene_end[rows] == rows[-1]).all() and len(set(kf.scene_name[rows])) == 1
    np.testing.assert_array_equal(kf.pose_timestamp, kf.timestamp)


def test_annotation_ranges(tables):
    kf = index_keyframes(tables)
    ann = index_annotations(tables, kf)
    q, a = gather_annotations(ann, np.array([0, 0, 5]))
    assert len(q) == 15 and (ann.keyframe[a] == np.array([0, 0, 5])[q]).all()
    needed = np.zeros(len(kf), bool)
    needed[3] = True
    part = index_annotations(tables, kf, needed)
    assert len(part.keyframe) == 5 and (part.keyframe == 3).all()


def test_broken_prev_chain_names_the_scene(tables):
    t = copy.deepcopy(tables)
    recs = [r for r in t["sample"] if r["scene_token"] == "scene-circle-tok"]
    recs[3]["timestamp"], recs[4]["timestamp"] = recs[4]["timestamp"], recs[3]["timestamp"]
    with pytest.raises(StageInputError, match="scene 'scene-circle'.*prev chain"):
        index_keyframes(t)


def test_missing_camera_and_dangling_pose_are_named(tables):
    t = copy.deepcopy(tables)
    t["sample_data"] = [r for r in t["sample_data"] if r["token"] != "scene-accel-CAM_BACK-004"]
    with pytest.raises(StageInputError, match="scene-accel-s004.*CAM_BACK"):
        index_keyframes(t)
    t = copy.deepcopy(tables)
    next(r for r in t["sample_data"] if r["token"] == "scene-line-LIDAR_TOP-002")["ego_pose_token"] = "nope"
    with pytest.raises(StageInputError, match="ego_pose_token 'nope'"):
        index_keyframes(t)


def test_cam_front_pose_channel_gives_the_same_clips_here(tables, subsets):
    # every sensor of a fixture keyframe shares one pose, so the choice must not change anything
    a = extract_clips(tables, subsets, ClipsConfig(on_missing_image="ignore"))
    b = extract_clips(tables, subsets, ClipsConfig(on_missing_image="ignore", pose_channel="CAM_FRONT"))
    np.testing.assert_allclose(b.clips["finetune"]["fut_y"], a.clips["finetune"]["fut_y"], atol=1e-12)
