"""Hand-built stage contexts for the dataset stage, and a tiny synthetic world to damage."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest

from kept_lib.dataset.config import DatasetConfig
from kept_lib.engine.stage_api import ArtifactView, StageContext
from kept_lib.synthetic import SyntheticWorldConfig, generate_world


def _make_ctx(cfg: DatasetConfig, out_dir: Path) -> StageContext:
    out_dir.mkdir(parents=True, exist_ok=True)
    return StageContext(stage="dataset", config=cfg, parents={}, out_dir=out_dir, sections={"dataset": cfg},
                        log=logging.getLogger("test.dataset"), show_progress=False)


def _finished_view(out_dir: Path, summary: dict) -> ArtifactView:
    """What the store hands later stages once the stage returned (manifest reduced to the summary)."""
    manifest = {"stage": "dataset", "key": "test", "summary": summary}
    (out_dir / "manifest.json").write_text(json.dumps(manifest))
    return ArtifactView(stage="dataset", key="test", path=out_dir, manifest=manifest)


@pytest.fixture(scope="session")
def tiny_world_cfg() -> SyntheticWorldConfig:
    return SyntheticWorldConfig.tiny().model_copy(update={"scene_keyframes": 4})


@pytest.fixture(scope="session")
def pristine_world(tmp_path_factory, tiny_world_cfg) -> Path:
    return generate_world(tiny_world_cfg, tmp_path_factory.mktemp("pristine"))


@pytest.fixture()
def make_ctx():
    return _make_ctx


@pytest.fixture()
def finished_view():
    return _finished_view
