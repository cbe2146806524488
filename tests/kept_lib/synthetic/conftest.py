"""A tiny synthetic world generated once per test session (2 scenes x 8 keyframes, 64x36 images)."""

from __future__ import annotations

from pathlib import Path

import pytest

from kept_lib.synthetic import SyntheticWorldConfig, generate_world


@pytest.fixture(scope="session")
def tiny_cfg() -> SyntheticWorldConfig:
    return SyntheticWorldConfig.tiny()


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory, tiny_cfg) -> Path:
    return generate_world(tiny_cfg, tmp_path_factory.mktemp("tiny_world"))


@pytest.fixture(scope="session")
def tiny_nusc(tiny_world, tiny_cfg):
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version=tiny_cfg.version, dataroot=str(tiny_world), verbose=False)
