"""Bad input to the evaluation report: a corrupt CAM_FRONT image is named, not a PIL traceback."""

from __future__ import annotations

import numpy as np
import pytest

from kept_lib.evaluation.report_figures import render_camera
from kept_lib.engine.stage_api import StageInputError

CALIB = {"translation": [1.5, 0.0, 1.5], "rotation": [0.5, -0.5, 0.5, -0.5],
         "camera_intrinsic": [[50.0, 0.0, 32.0], [0.0, 50.0, 18.0], [0.0, 0.0, 1.0]]}


@pytest.mark.parametrize("content", [b"", b"\xff\xd8\xff\xe0 truncated", b"not an image at all"])
def test_render_camera_names_a_corrupt_image(tmp_path, content):
    p = tmp_path / "CAM_FRONT.jpg"
    p.write_bytes(content)
    traj = np.zeros((6, 2))
    with pytest.raises(StageInputError, match=rf"report image {p} is not a readable image"):
        render_camera(p, CALIB, traj, traj)


def test_render_camera_names_a_missing_image(tmp_path):
    with pytest.raises(StageInputError, match="does not exist"):
        render_camera(tmp_path / "gone.jpg", CALIB, np.zeros((6, 2)), np.zeros((6, 2)))
