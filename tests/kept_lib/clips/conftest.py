"""Shared fixtures of the clips tests: one analytic nuScenes dataroot per session, loaded by the devkit."""

from __future__ import annotations

import pytest
from nuscenes_fixture import VERSION, build_fixture

from kept_lib.clips.config import ClipsConfig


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


@pytest.fixture(scope="session")
def fixture_result(fixture_nusc, fixture_root):
    """``extract_clips`` on the devkit-loaded fixture: scene-line -> encoder, scene-circle -> finetune,
    scene-accel -> kb, scene-short -> val; eval agents of encoder, val and test."""
    from kept_lib.clips.extract import extract_clips

    subsets = {"encoder": ["scene-line"], "finetune": ["scene-circle"], "kb": ["scene-accel"],
               "val": ["scene-short"], "test": []}
    return extract_clips(fixture_nusc, subsets, ClipsConfig(eval_agents_subsets=["encoder", "val", "test"]),
                         dataroot=fixture_root)
