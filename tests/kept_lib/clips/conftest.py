"""Shared fixtures of the clips tests: one analytic nuScenes dataroot per session, loaded by the devkit."""

from __future__ import annotations

import pytest
from nuscenes_fixture import VERSION, build_fixture


@pytest.fixture(scope="session")
def fixture_root(tmp_path_factory):
    """A read-only analytic dataroot (tests that delete files build their own)."""
    return build_fixture(tmp_path_factory.mktemp("nuscenes_fixture"))


@pytest.fixture(scope="session")
def fixture_nusc(fixture_root):
    """The fixture loaded through the real ``nuscenes.nuscenes.NuScenes``."""
    from nuscenes.nuscenes import NuScenes

    return NuScenes(VERSION, str(fixture_root), verbose=False)


@pytest.fixture
def subsets():
    """One analytic scene per subset; scene-short is too short for any clip."""
    return {
        "encoder": ["scene-line"],
        "finetune": ["scene-circle"],
        "kb": ["scene-accel"],
        "val": ["scene-short"],
        "test": [],
    }
