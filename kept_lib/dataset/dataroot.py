"""Reading a dataset artifact: where its nuScenes dataroot is, the devkit handle on it, its official splits."""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import TYPE_CHECKING

from kept_lib.stage_api import ArtifactView, StageInputError

if TYPE_CHECKING:
    from nuscenes.nuscenes import NuScenes

DATAROOT_JSON = "dataroot.json"
WORLD_JSON = "synthetic_world.json"  # written by kept_lib.synthetic into <dataroot>/<version>/

_cache: dict[tuple[str, str], NuScenes] = {}
_cache_lock = threading.Lock()


def get_dataroot(view: ArtifactView) -> tuple[Path, str]:
    """The dataroot and devkit version of a dataset artifact.

    Args:
        view: the finished dataset artifact.

    Returns:
        (absolute dataroot path, version). A relative dataroot (the synthetic world inside the artifact)
        is resolved against ``view.path``.

    Raises:
        StageInputError: dataroot.json is missing or lacks a field.
    """
    record = view.read_json(DATAROOT_JSON)
    for key in ("dataroot", "version"):
        if key not in record:
            raise StageInputError(f"{view.path / DATAROOT_JSON} has no field {key!r}")
    root = Path(record["dataroot"])
    if record.get("relative", not root.is_absolute()):
        root = view.path / root
    return root.resolve(), str(record["version"])


def load_nuscenes(view: ArtifactView) -> NuScenes:
    """The devkit's NuScenes object for a dataset artifact, loaded once per process (verbose off)."""
    root, version = get_dataroot(view)
    key = (str(root), version)
    with _cache_lock:
        if key not in _cache:
            from nuscenes.nuscenes import NuScenes

            _cache[key] = NuScenes(version=version, dataroot=str(root), verbose=False)
        return _cache[key]


def get_official_splits(dataroot: Path, version: str) -> dict[str, list[str]]:
    """Official train/val/test scene names of a dataroot, restricted to the scenes it holds.

    Synthetic worlds list their own splits in ``<dataroot>/<version>/synthetic_world.json``. Real nuScenes
    uses the devkit's ``nuscenes.utils.splits.create_splits_scenes()``: ``mini_train``/``mini_val`` for
    v1.0-mini, ``train``/``val``/``test`` otherwise.

    Args:
        dataroot: the nuScenes dataroot.
        version: the table folder name.

    Returns:
        {"train": [...], "val": [...], "test": [...]} in the order the split lists them.

    Raises:
        StageInputError: the version folder or its scene table is missing.
    """
    table_dir = Path(dataroot) / version
    world = table_dir / WORLD_JSON
    if world.exists():
        with open(world, encoding="utf-8") as f:
            splits = json.load(f)["splits"]
        return {name: list(splits.get(name, [])) for name in ("train", "val", "test")}
    scene_file = table_dir / "scene.json"
    if not scene_file.exists():
        raise StageInputError(f"nuScenes table {scene_file} is missing")
    with open(scene_file, encoding="utf-8") as f:
        present = {r["name"] for r in json.load(f)}
    from nuscenes.utils.splits import create_splits_scenes

    devkit = create_splits_scenes()
    if "mini" in version:
        wanted = {"train": devkit["mini_train"], "val": devkit["mini_val"], "test": []}
    else:
        wanted = {"train": devkit["train"], "val": devkit["val"], "test": devkit["test"]}
    return {name: [s for s in scenes if s in present] for name, scenes in wanted.items()}
