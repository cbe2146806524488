"""The frame-level leak check of the clip windows (the columns themselves: test_clips_extract.py)."""

from __future__ import annotations

import numpy as np
import pytest

from kept_lib.clips.clip_columns import check_clip_leaks
from kept_lib.clips.split import SplitLeakError


def test_planted_clip_leak_names_the_scenes():
    row_subset = np.array(["kb"] * 5 + ["val"] * 5, dtype=object)
    row_scene = np.array(["scene-a"] * 5 + ["scene-b"] * 5, dtype=object)
    ok = np.array([[0, 1, 2], [2, 3, 4]])
    check_clip_leaks(ok, "kb", row_subset, row_scene, ok[:, 1])
    leaky = np.array([[0, 1, 2], [3, 4, 5]])  # second clip reaches into scene-b (val)
    with pytest.raises(SplitLeakError, match="scene 'scene-a'.*scene 'scene-b'.*'val'"):
        check_clip_leaks(leaky, "kb", row_subset, row_scene, leaky[:, 1])
