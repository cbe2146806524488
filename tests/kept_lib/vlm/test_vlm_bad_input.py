"""Bad input to the VLM readers: corrupt or missing images, a wrong model path."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from _vlm_helpers import make_clip_rows
from PIL import Image

from kept_lib.engine.stage_api import StageContext, StageInputError
from kept_lib.vlm.backbone import read_model_type
from kept_lib.vlm.config import VLMConfig
from kept_lib.vlm.images import load_image
from kept_lib.vlm.scene_inputs import scene_from_clip_row
from kept_lib.vlm.stage import run_backbone_stage


def _jpeg(path, size=(16, 12)):
    Image.new("RGB", size, (90, 120, 150)).save(path, format="JPEG")
    return path.read_bytes()


@pytest.mark.parametrize("damage", ["truncated", "random", "empty"])
def test_load_image_names_a_corrupt_file(tmp_path, damage):
    p = tmp_path / "CAM_FRONT.jpg"
    good = _jpeg(p)
    p.write_bytes({"truncated": good[: len(good) // 2], "random": np.random.RandomState(1).bytes(500), "empty": b""}[damage])
    with pytest.raises(StageInputError, match=rf"image file {p} is not a readable image"):
        load_image(p, (16, 12))


def test_load_image_names_a_missing_file(tmp_path):
    with pytest.raises(StageInputError, match=rf"image file {tmp_path / 'nope.jpg'} does not exist"):
        load_image(tmp_path / "nope.jpg", (16, 12))


def test_scene_from_clip_row_names_the_corrupt_front_frame(tmp_path):
    row = make_clip_rows(tmp_path, 1, "test", seed=0).iloc[0]
    victim = tmp_path / row["front_paths"][3]
    victim.write_bytes(victim.read_bytes()[:40])
    with pytest.raises(StageInputError, match=str(victim)):
        scene_from_clip_row(row, tmp_path, (32, 32))


def test_wrong_model_path_is_named(tmp_path):
    with pytest.raises(StageInputError, match=f"VLM checkpoint directory {tmp_path / 'missing'} does not exist"):
        read_model_type(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(StageInputError, match=f"{tmp_path / 'empty'} has no config.json"):
        read_model_type(tmp_path / "empty")
    (tmp_path / "empty" / "config.json").write_text('{"model_type": ')
    with pytest.raises(StageInputError, match="config.json is not valid JSON"):
        read_model_type(tmp_path / "empty")


def test_backbone_stage_refuses_a_missing_model_dir(tmp_path):
    cfg = VLMConfig(model=str(tmp_path / "Qwen2-VL-2B-Instruct"))
    ctx = StageContext("backbone", cfg, {}, tmp_path / "out", sections={"vlm": cfg}, log=logging.getLogger("t"),
                       show_progress=False)
    with pytest.raises(StageInputError, match="Qwen2-VL-2B-Instruct does not exist .*vlm.model"):
        run_backbone_stage(ctx)
