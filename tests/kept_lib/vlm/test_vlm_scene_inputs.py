"""scene_from_clip_row: a clips-table row to SceneInputs, its images loaded and resized."""

import pytest

from _vlm_helpers import scenes_of
from kept_lib.engine.stage_api import StageInputError
from kept_lib.vlm.images import IMAGE_KEY
from kept_lib.vlm.scene_inputs import scene_from_clip_row


def test_scene_from_clip_row(clip_rows):
    s = scenes_of(clip_rows, load_surround=True)[1]
    assert len(s.front_images) == 7 and len(s.surround_images) == 6
    assert all(im.size == (56, 56) and im.mode == "RGB" for im in s.front_images)
    assert s.front_images[0].info[IMAGE_KEY].endswith("_0.png@56x56")
    assert s.hist_x.shape == (7,) and s.future[0].shape == (6,) and s.nav_x == 30.0
    s0 = scenes_of(clip_rows)[0]
    assert s0.nav_x is None and s0.nav_command == "none" and s0.surround_images is None


def test_scene_errors_name_the_field_or_file(clip_rows):
    root, df = clip_rows
    row = df.iloc[0].to_dict()
    with pytest.raises(StageInputError, match="hist_x"):
        scene_from_clip_row({**row, "hist_x": [0.0] * 3}, root, (56, 56))
    with pytest.raises(StageInputError, match="speed_mps"):
        scene_from_clip_row({k: v for k, v in row.items() if k != "speed_mps"}, root, (56, 56))
    with pytest.raises(StageInputError, match="missing.png"):
        scene_from_clip_row({**row, "front_paths": ["missing.png"] * 7}, root, (56, 56))
