import pytest
from PIL import Image

from kept_lib.synthetic.view import PANEL_HEIGHT, render_scene_preview


def test_png_sheet_and_gif(tiny_world, tiny_cfg, tmp_path):
    png = render_scene_preview(tiny_world, tiny_cfg.version, "scene-0001", tmp_path / "s.png", every=2)
    sheet = Image.open(png)
    frames = (tiny_cfg.scene_keyframes + 1) // 2
    rows = (frames + 1) // 2
    assert sheet.height == rows * PANEL_HEIGHT + (rows - 1) * 4
    gif = render_scene_preview(tiny_world, tiny_cfg.version, "scene-0002", tmp_path / "s.gif", every=4)
    assert Image.open(gif).n_frames == (tiny_cfg.scene_keyframes + 3) // 4


def test_bad_arguments(tiny_world, tiny_cfg, tmp_path):
    with pytest.raises(ValueError, match="scene-9999"):
        render_scene_preview(tiny_world, tiny_cfg.version, "scene-9999", tmp_path / "x.png")
    with pytest.raises(ValueError, match=".png or .gif"):
        render_scene_preview(tiny_world, tiny_cfg.version, "scene-0001", tmp_path / "x.jpg")
