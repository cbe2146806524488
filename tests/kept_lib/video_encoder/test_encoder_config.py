"""The encoder training config: presets and validation."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from kept_lib.video_encoder.config import EncoderTrainConfig, encoder_train_config_paper



def test_train_config_presets_and_validation():
    paper = encoder_train_config_paper()
    assert (paper.epochs, paper.batch_size, paper.lr_encoder, paper.lr_head) == (50, 8, 1e-5, 1e-4)
    assert (paper.temperature, paper.queue_size, paper.hard_negatives) == (0.07, 1024, 10)
    assert paper.model.swin == "tiny"
    assert (paper.exclude_same_scene_negatives, paper.batch_sampler) == (False, "random")  # the literal pool
    assert (paper.lr_schedule, paper.warmup_epochs, paper.select_by) == ("constant", 0.0, "val_loss")
    demo = EncoderTrainConfig()
    assert (demo.epochs, demo.lr_schedule, demo.warmup_epochs, demo.select_by) == (10, "cosine", 0.5, "val_loss")
    with pytest.raises(ValidationError, match="warmup_epochs"):
        EncoderTrainConfig(warmup_epochs=-1)
    with pytest.raises(ValidationError, match="retrieval_k"):
        EncoderTrainConfig(retrieval_k=0)
    with pytest.raises(ValidationError, match="negative_window"):
        EncoderTrainConfig(negative_window=-1)
    with pytest.raises(ValidationError, match="batch_size"):
        EncoderTrainConfig(batch_size=1)
    with pytest.raises(ValidationError, match="temperature"):
        EncoderTrainConfig(temperature=0)
    with pytest.raises(ValidationError, match="torch_threads"):
        EncoderTrainConfig(torch_threads=0)
    with pytest.raises(ValidationError, match="extra"):
        EncoderTrainConfig(unknown=1)
    assert EncoderTrainConfig.model_validate_json(paper.model_dump_json()) == paper
