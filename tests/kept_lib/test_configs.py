"""The shipped YAML configs validate, and configs/default.yaml is exactly the class defaults."""

from pathlib import Path

import yaml

from kept_lib.config import PipelineConfig
from kept_lib.configuration import load_config

REPO = Path(__file__).parents[2]


def test_default_yaml_equals_the_class_defaults():
    shipped = yaml.safe_load((REPO / "configs" / "default.yaml").read_text())
    assert shipped == PipelineConfig().model_dump(mode="json"), "regenerate with `kept config > configs/default.yaml`"


def test_nuscenes_example_validates():
    cfg = load_config(PipelineConfig, [REPO / "configs" / "nuscenes.yaml"])
    assert cfg.dataset.source == "nuscenes" and cfg.encoder.epochs == 50 and cfg.stage_c.epochs == 10
    assert cfg.vlm.model.startswith("/models/")


def test_smoke_config_validates():
    load_config(PipelineConfig, [REPO / "tests" / "assets" / "smoke.yaml"])
