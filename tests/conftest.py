"""Shared test setup: offline, quiet, deterministic; the toy pipeline package importable."""

import os
import sys
import tempfile
from pathlib import Path

import pytest

ASSETS = Path(__file__).parent / "assets"
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("DO_NOT_TRACK", "1")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
# The store's verified-hash cache (kept_lib.hashcache) of this test session, not the user's ~/.cache/kept.
os.environ.setdefault("KEPT_HASH_CACHE", os.path.join(tempfile.mkdtemp(prefix="kept-test-hashes-"), "verified.sqlite"))
if str(ASSETS) not in sys.path:
    sys.path.insert(0, str(ASSETS))


def _has_cuda() -> bool:
    try:
        import torch

        return torch.cuda.is_available()
    except Exception:
        return False


def pytest_collection_modifyitems(config, items):
    skip_gpu = pytest.mark.skip(reason="needs a CUDA device")
    skip_nusc = pytest.mark.skip(reason="set KEPT_NUSCENES_DATAROOT to a nuScenes v1.0-mini dataroot")
    for item in items:
        if "gpu" in item.keywords and not _has_cuda():
            item.add_marker(skip_gpu)
        if "nuscenes" in item.keywords and not os.environ.get("KEPT_NUSCENES_DATAROOT"):
            item.add_marker(skip_nusc)
