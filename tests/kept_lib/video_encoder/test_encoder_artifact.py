"""The encoder artifact's model files: save_encoder / load_encoder."""

from __future__ import annotations

import pytest
from _encoder_helpers import single_torch_thread, tiny_train_config

from kept_lib.engine.stage_api import StageInputError
from kept_lib.video_encoder.artifact import load_encoder, save_encoder
from kept_lib.video_encoder.model import _create_tfsf

__all__ = ["single_torch_thread"]  # autouse fixture: one torch thread per test


def test_load_encoder_errors(tmp_path):
    with pytest.raises(StageInputError, match="encoder_config.json"):
        load_encoder(tmp_path)
    save_encoder(_create_tfsf(tiny_train_config().model, seed=0), tmp_path)
    (tmp_path / "model.safetensors").unlink()
    with pytest.raises(StageInputError, match="model.safetensors"):
        load_encoder(tmp_path)
