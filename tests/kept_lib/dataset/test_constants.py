"""One constants module (kept_lib/dataset/constants.py) for the nuScenes facts every stage shares: the
real-data path owns it, and no stage but the dataset stage depends on the synthetic world."""

import json

import pytest

from kept_lib.dataset import constants
from kept_lib.engine.codeversion import code_version


def test_no_stage_but_the_dataset_stage_reads_the_synthetic_world():
    from kept_lib.pipeline import KEPT

    readers = {s.name for s in KEPT.graph.stages
               if any(m.startswith("kept_lib.synthetic") for m in code_version(s.entry)[1])}
    assert readers == {"dataset"}


def test_every_user_holds_the_same_cameras_and_times():
    """The clips schema, the prompts, the output contract and the baselines read the one tuple."""
    import numpy as np

    from kept_lib.clips import annotation_index, clip_columns, keyframes, schema
    from kept_lib.dataset import check
    from kept_lib.evaluation import baselines, planner_files
    from kept_lib.vlm import contract, predict, prompts

    assert clip_columns.SURROUND_CAMERAS is keyframes.SURROUND_CAMERAS is prompts.SURROUND_CAMERAS is constants.SURROUND_CAMERAS
    assert clip_columns.FRONT_CAMERA is keyframes.FRONT_CAMERA is check.FRONT_CAMERA is constants.SURROUND_CAMERAS[0]
    assert schema.CLIPS_SCHEMA.field("surround_paths").type.list_size == len(constants.SURROUND_CAMERAS)
    assert schema.CLIPS_SCHEMA.field("hist_x").type.list_size == schema.N_FRONT == len(constants.HISTORY_TIMES_S)
    assert prompts.HISTORY_TIMES_S is constants.HISTORY_TIMES_S
    assert schema.CLIPS_SCHEMA.field("fut_x").type.list_size == schema.N_FUTURE == len(constants.FUTURE_TIMES_S)
    assert predict.FUTURE_TIMES_S is contract.FUTURE_TIMES_S is planner_files.FUTURE_TIMES_S is constants.FUTURE_TIMES_S
    assert contract.HORIZON_KEYS == tuple(f"{t:.1f} seconds" for t in constants.FUTURE_TIMES_S)
    np.testing.assert_array_equal(baselines.TIMES_S, constants.FUTURE_TIMES_S)
    assert annotation_index.NUSCENES_CATEGORIES is constants.NUSCENES_CATEGORIES


def test_the_synthetic_rig_is_the_constants_cameras():
    """The demo world's six cameras are the constants' (its rig holds their calibrations, no list of its own)."""
    from kept_lib.synthetic import sensors, writer

    assert [cam.channel for cam in sensors.camera_rig(160, 90)] == list(constants.SURROUND_CAMERAS)
    assert writer.SURROUND_CAMERAS is constants.SURROUND_CAMERAS and writer.LIDAR_CHANNEL is constants.LIDAR_CHANNEL


@pytest.mark.slow
def test_the_synthetic_world_writes_the_constants_tables_and_categories(tmp_path):
    """The demo world imports the facts it imitates: its table files and category names are the constants'."""
    from kept_lib.synthetic import SyntheticWorldConfig, generate_world

    cfg = SyntheticWorldConfig(n_scenes=2, n_val_scenes=1, scene_keyframes=8, render_images=False)
    generate_world(cfg, tmp_path)
    table_dir = tmp_path / cfg.version
    assert set(constants.TABLE_NAMES) <= {p.stem for p in table_dir.glob("*.json")}
    names = [c["name"] for c in json.loads((table_dir / "category.json").read_text())]
    assert names == list(constants.CATEGORIES)
    assert {c["channel"] for c in json.loads((table_dir / "sensor.json").read_text())} == {
        *constants.SURROUND_CAMERAS, constants.LIDAR_CHANNEL}
