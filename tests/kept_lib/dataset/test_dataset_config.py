import pytest
from pydantic import ValidationError

from kept_lib.dataset.config import DatasetConfig


def test_default_is_the_synthetic_demo_world():
    cfg = DatasetConfig()
    assert cfg.source == "synthetic" and cfg.resolved_version == "v1.0-synth"
    assert cfg.synthetic.n_scenes == 40


def test_nuscenes_needs_a_dataroot_and_version():
    with pytest.raises(ValidationError, match="dataroot is required"):
        DatasetConfig(source="nuscenes", version="v1.0-mini")
    with pytest.raises(ValidationError, match="version is required"):
        DatasetConfig(source="nuscenes", dataroot="/data/nuscenes")
    cfg = DatasetConfig(source="nuscenes", dataroot="/data/nuscenes", version="v1.0-mini")
    assert cfg.resolved_version == "v1.0-mini"


def test_synthetic_rejects_a_dataroot_and_a_mismatched_version():
    with pytest.raises(ValidationError, match="dataroot must be unset"):
        DatasetConfig(dataroot="/data/nuscenes")
    with pytest.raises(ValidationError, match="synthetic.version"):
        DatasetConfig(version="v1.0-mini")
    with pytest.raises(ValidationError, match="extra"):
        DatasetConfig(sourc="synthetic")
