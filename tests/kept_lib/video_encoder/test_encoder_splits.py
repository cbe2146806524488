"""The train / validation clips of the encoder: val_source and the caps."""

from __future__ import annotations

import pandas as pd
import pytest
from _encoder_helpers import single_torch_thread, tiny_train_config

from kept_lib.engine.stage_api import StageInputError
from kept_lib.video_encoder.splits import split_train_val

__all__ = ["single_torch_thread"]  # autouse fixture: one torch thread per test


def test_holdout_split_is_scene_wise():
    clips = pd.DataFrame({"clip_id": [f"c{i}" for i in range(40)], "scene_name": [f"s{i // 4}" for i in range(40)],
                          "front_paths": [["a"] * 3] * 40})
    train, val = split_train_val(clips, None, tiny_train_config(val_source="holdout", val_fraction=0.2))
    assert len(train) + len(val) == 40 and val["scene_name"].nunique() == 2
    assert not set(train["scene_name"]) & set(val["scene_name"])
    with pytest.raises(StageInputError, match="val.parquet"):
        split_train_val(clips, clips.iloc[:0], tiny_train_config())
    capped, _ = split_train_val(clips, clips, tiny_train_config(max_train_clips=10))
    assert len(capped) == 10
