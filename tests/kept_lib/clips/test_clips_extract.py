"""Clip extraction on the analytic fixture, loaded by the real devkit."""

from __future__ import annotations

import numpy as np
import pytest
from nuscenes_fixture import DT, build_fixture, read_tables

from kept_lib.clips.config import ClipsConfig
from kept_lib.clips.extract import extract_clips, write_clips
from kept_lib.clips.schema import read_clips, read_eval_agents, read_vqa_objects, stack_column
from kept_lib.clips.split import SplitLeakError
from kept_lib.engine.stage_api import StageInputError

N = 20  # keyframes per analytic scene
T0_POS = np.arange(6, N - 6)  # t0 positions of the stride-1 clips
TAU = (np.arange(-6, 7) * DT)  # frame offsets of a window, s


def test_counts_strides_and_short_scenes(fixture_result):
    st = fixture_result.stats
    assert st["clips"] == {"encoder": 8, "finetune": 8, "finetune_sft": 2, "kb": 8, "val": 0, "test": 0}
    assert st["clips_total"] == 26
    assert st["short_scenes"] == {"encoder": 0, "finetune": 0, "kb": 0, "val": 1, "test": 0}
    assert st["short_scene_names"] == {"val": ["scene-short"]}
    assert st["skipped_missing_image"] == dict.fromkeys(st["clips"], 0)
    assert st["leak_check"]["passed"] is True
    # finetune_sft: t0 every 7 keyframes, a subset of finetune's rows, subset label kept
    sft = fixture_result.clips["finetune_sft"]
    assert list(sft["sample_token"]) == ["scene-circle-s006", "scene-circle-s013"]
    assert set(sft["clip_id"]) <= set(fixture_result.clips["finetune"]["clip_id"])
    assert set(sft["subset"]) == {"finetune"}


def test_frame_order_oldest_first(fixture_result, fixture_nusc):
    c = fixture_result.clips["encoder"]
    for i, pos in enumerate(T0_POS):
        # CAM_FRONT files of keyframes pos-6 .. pos, in time order; the last is t0's own frame
        sample = fixture_nusc.get("sample", c["sample_token"][i])
        t0_front = fixture_nusc.get("sample_data", sample["data"]["CAM_FRONT"])["filename"]
        assert c["front_paths"][i, -1] == t0_front
        stamps = [int(p.rsplit("__", 1)[1].split(".")[0]) for p in c["front_paths"][i]]
        assert stamps == sorted(stamps) and len(set(stamps)) == 7
        assert stamps[-1] == c["t0_timestamp"][i]
        assert c["surround_paths"][i, 0] == t0_front
        assert [p.split("/")[1] for p in c["surround_paths"][i]] == [
            "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]
    # history is oldest first: driving forward, x grows to 0 at t0
    assert (np.diff(c["hist_x"], axis=1) > 0).all()
    np.testing.assert_allclose(c["hist_x"][:, -1], 0.0, atol=1e-9)
    np.testing.assert_allclose(c["hist_y"][:, -1], 0.0, atol=1e-9)


def test_straight_line_constant_speed(fixture_result):
    c = fixture_result.clips["encoder"]
    v = 5.0
    np.testing.assert_allclose(c["hist_x"], np.broadcast_to(v * TAU[:7], (8, 7)), atol=1e-6)
    np.testing.assert_allclose(c["fut_x"], np.broadcast_to(v * TAU[7:], (8, 6)), atol=1e-6)
    np.testing.assert_allclose(c["hist_y"], 0.0, atol=1e-6)
    np.testing.assert_allclose(c["fut_y"], 0.0, atol=1e-6)
    for k in ("hist_speed", "fut_speed", "speed_mps"):
        np.testing.assert_allclose(c[k], v, atol=1e-6)
    np.testing.assert_allclose(c["speed_kmh"], 18.0, atol=1e-6)
    for k in ("accel_forward", "accel_left", "yaw_rate"):
        np.testing.assert_allclose(c[k], 0.0, atol=1e-6)
    assert c["fut_valid"].all()
    assert set(c["nav_command"]) == {"KEEP FORWARD"}


def test_circle_constant_speed(fixture_result):
    c = fixture_result.clips["finetune"]
    r, v = 20.0, 8.0
    w = v / r
    # on a left-hand circle the ego at +tau, seen from t0, is at (r sin(w tau), r (1 - cos(w tau)))
    ex, ey = r * np.sin(w * TAU), r * (1 - np.cos(w * TAU))
    np.testing.assert_allclose(c["hist_x"], np.broadcast_to(ex[:7], (8, 7)), atol=1e-6)
    np.testing.assert_allclose(c["hist_y"], np.broadcast_to(ey[:7], (8, 7)), atol=1e-6)
    np.testing.assert_allclose(c["fut_x"], np.broadcast_to(ex[7:], (8, 6)), atol=1e-6)
    np.testing.assert_allclose(c["fut_y"], np.broadcast_to(ey[7:], (8, 6)), atol=1e-6)
    np.testing.assert_allclose(c["hist_speed"], v, atol=1e-6)  # arc-corrected: exact on a circle
    np.testing.assert_allclose(c["fut_speed"], v, atol=1e-6)
    np.testing.assert_allclose(c["yaw_rate"], w, atol=1e-6)
    np.testing.assert_allclose(c["accel_left"], v * v / r, atol=1e-6)
    np.testing.assert_allclose(c["accel_forward"], 0.0, atol=1e-6)
    # 3 s ahead the ego is 12.8 m to the left: the GT-derived command says so
    assert ey[-1] > 2.0 and set(c["nav_command"]) == {"TURN LEFT"}


def test_constant_acceleration_line(fixture_result):
    c = fixture_result.clips["kb"]
    v0, a = 2.0, 1.0
    for i, pos in enumerate(T0_POS):
        t = (pos + np.arange(-6, 7)) * DT  # time since the scene's first keyframe
        s = v0 * t + 0.5 * a * t**2
        np.testing.assert_allclose(c["hist_x"][i], s[:7] - s[6], atol=1e-6)
        np.testing.assert_allclose(c["fut_x"][i], s[7:] - s[6], atol=1e-6)
        speed = v0 + a * t
        # the scene's first two keyframes (oldest frames of the clips at pos 6, 7) have one interval before
        # them at most: the first interval's speed (ego_kinematics docstring); from the third on it is exact
        speed[t < 1.5 * DT] = v0 + a * DT / 2
        np.testing.assert_allclose(np.r_[c["hist_speed"][i], c["fut_speed"][i]], speed, atol=1e-6)
    np.testing.assert_allclose(c["accel_forward"], a, atol=1e-6)
    np.testing.assert_allclose(c["hist_y"], 0.0, atol=1e-6)


def test_plain_tables_give_the_same_clips_as_the_devkit(fixture_result, fixture_root, subsets):
    cfg = ClipsConfig(eval_agents_subsets=["encoder", "val", "test"])
    again = extract_clips(read_tables(fixture_root), subsets, cfg, dataroot=fixture_root)
    def same(a, b, msg):
        if np.asarray(b).dtype.kind == "f":
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12, err_msg=msg)
        else:
            np.testing.assert_array_equal(a, b, err_msg=msg)

    for stem, cols in fixture_result.clips.items():
        for k, v in cols.items():
            same(again.clips[stem][k], v, f"{stem}.{k}")
    for k, v in fixture_result.vqa_objects.items():
        same(again.vqa_objects[k], v, k)


def test_partial_future_for_test_and_waypoint_navigation(fixture_nusc, fixture_root):
    subsets = {"encoder": [], "finetune": [], "kb": [], "val": [], "test": ["scene-line", "scene-short"]}
    cfg = ClipsConfig(require_full_future=False, navigation="waypoint", waypoint_steps=4, on_missing_image="ignore")
    r = extract_clips(fixture_nusc, subsets, cfg)
    c = r.clips["test"]
    assert len(c["clip_id"]) == (N - 6) + (10 - 6)  # every t0 with a full history
    n_valid = c["fut_valid"].sum(axis=1)
    assert n_valid.max() == 6 and n_valid.min() == 0
    assert r.stats["partial_future_clips"] == int((n_valid < 6).sum()) == 6 + 4
    assert np.isnan(c["fut_x"][~c["fut_valid"]]).all() and not np.isnan(c["fut_x"][c["fut_valid"]]).any()
    # waypoint: 4 keyframes (2 s) ahead on the 5 m/s line, capped at the scene's last keyframe
    line = c["scene_name"] == "scene-line"
    steps = np.minimum(4, (N - 1) - (np.arange(6, N)))
    np.testing.assert_allclose(c["nav_x"][line], 2.5 * steps, atol=1e-6)
    assert r.stats["short_scenes"]["test"] == 0  # with partial futures 7 keyframes suffice
    # training subsets never take partial futures
    r2 = extract_clips(fixture_nusc, {**subsets, "test": [], "kb": ["scene-line"]}, cfg)
    assert r2.clips["kb"]["fut_valid"].all() and len(r2.clips["kb"]["clip_id"]) == 8


def test_navigation_none_is_null(fixture_nusc, subsets):
    r = extract_clips(fixture_nusc, subsets, ClipsConfig(navigation="none", on_missing_image="ignore"))
    c = r.clips["encoder"]
    assert all(x is None for x in c["nav_command"]) and np.isnan(c["nav_x"]).all()
    assert r.stats["navigation_leaks_future"] is False


def test_missing_image_fails_with_path_or_is_skipped(tmp_path, subsets):
    from nuscenes.nuscenes import NuScenes

    root = build_fixture(tmp_path / "root")
    stamps = sorted(int(p.name.rsplit("__", 1)[1].split(".")[0]) for p in (root / "samples" / "CAM_FRONT").glob(
        "scene-line__*"))
    gone = root / "samples" / "CAM_FRONT" / f"scene-line__CAM_FRONT__{stamps[10]}.jpg"  # keyframe 10
    gone.unlink()
    nusc = NuScenes("v1.0-fixture", str(root), verbose=False)
    with pytest.raises(StageInputError, match=str(gone)):
        extract_clips(nusc, subsets, ClipsConfig(), dataroot=root)
    r = extract_clips(nusc, subsets, ClipsConfig(on_missing_image="skip"), dataroot=root)
    # keyframe 10 is a front frame of the clips with t0 at 10..13 (of 6..13): 4 dropped
    assert r.stats["skipped_missing_image"]["encoder"] == 4
    assert r.stats["clips"]["encoder"] == 4 and r.stats["missing_images"] == 1
    assert r.stats["skipped_missing_image"]["finetune"] == 0
    assert list(r.clips["encoder"]["sample_token"]) == [f"scene-line-s{k:03d}" for k in (6, 7, 8, 9)]
    # ignore does not look at the files at all
    r = extract_clips(nusc, subsets, ClipsConfig(on_missing_image="ignore"))
    assert r.stats["clips"]["encoder"] == 8


def test_bad_split_input(fixture_nusc, subsets):
    with pytest.raises(StageInputError, match="scene-nope"):
        extract_clips(fixture_nusc, {**subsets, "kb": ["scene-nope"]}, ClipsConfig(on_missing_image="ignore"))
    with pytest.raises(SplitLeakError, match="scene-line"):
        extract_clips(fixture_nusc, {**subsets, "test": ["scene-line"]}, ClipsConfig(on_missing_image="ignore"))


def test_written_files_round_trip(fixture_result, tmp_path):
    rows = write_clips(fixture_result, tmp_path)
    assert rows["encoder.parquet"] == 8 and rows["val.parquet"] == 0
    df = read_clips(tmp_path / "finetune.parquet")
    np.testing.assert_array_equal(stack_column(df, "fut_y"), fixture_result.clips["finetune"]["fut_y"])
    assert list(df["clip_id"]) == list(fixture_result.clips["finetune"]["clip_id"])
    assert len(read_eval_agents(tmp_path / "eval_agents.parquet")) == len(fixture_result.eval_agents["clip_id"])
    assert len(read_vqa_objects(tmp_path / "vqa_objects.parquet")) == 16
