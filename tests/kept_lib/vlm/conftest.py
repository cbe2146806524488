"""Fixtures of the VLM tests: one tiny backbone built per session (a few seconds on CPU)."""

from __future__ import annotations

import os

import pytest

os.environ["HF_HUB_OFFLINE"] = "1"
os.environ["TRANSFORMERS_OFFLINE"] = "1"


@pytest.fixture(scope="session")
def tiny_cfg():
    from kept_lib.vlm.config import VLMConfig

    return VLMConfig(seed=0)


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory, tiny_cfg):
    from kept_lib.vlm.tiny_vlm import build_tiny_vlm

    return build_tiny_vlm(tmp_path_factory.mktemp("tiny") / "model", tiny_cfg)


@pytest.fixture(scope="session")
def tiny_vlm(tiny_model_dir):
    import torch

    from kept_lib.vlm.backbone import load_vlm

    return load_vlm(tiny_model_dir, device=torch.device("cpu"), dtype=torch.float32)


@pytest.fixture(scope="module")
def clip_rows(tmp_path_factory):
    """(dataroot, 4 test clip rows with real PNG frames): the prompt, scene and encoding tests' inputs."""
    from _vlm_helpers import make_clip_rows

    root = tmp_path_factory.mktemp("data")
    return root, make_clip_rows(root, 4, "test", seed=0)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """The tiny model's ops are tiny: one thread avoids OpenMP spin-waits on the shared 2-core CI box."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
