"""Checking a nuScenes dataroot on disk (tables, devkit load, spot-checked sensor files) and describing it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from kept_lib.dataset.constants import FRONT_CAMERA
from kept_lib.dataset.dataroot import check_nuscenes_paths, get_official_splits, load_devkit
from kept_lib.dataset.paths import RootedPaths
from kept_lib.engine.stage_api import StageInputError


def check_dataroot(dataroot: Path, version: str, spot_check_files: int) -> Any:
    """Check that a dataroot holds a loadable nuScenes version and (a spread of) its sensor files.

    Args:
        dataroot: the folder holding samples/, maps/ and the version folder.
        version: the table folder name, e.g. "v1.0-mini".
        spot_check_files: how many sample_data files to check for existence, spread evenly over the table.

    Returns:
        The loaded devkit NuScenes object.

    Raises:
        StageInputError: naming the missing folder, the missing or damaged (not valid JSON) table file,
            the map mask, the sample_data file, or a sample_data filename that leaves the dataroot.
    """
    check_nuscenes_paths(dataroot, version)  # every missing folder / table at once
    nusc = load_devkit(dataroot, version)
    records = nusc.sample_data
    if spot_check_files and records:
        step = max(1, len(records) // spot_check_files)
        checked = records[::step][:spot_check_files]
        rooted = RootedPaths(dataroot)
        where = f"{dataroot / version / 'sample_data.json'}"
        missing = [r for r in checked
                   if not rooted.join(r["filename"], f"{where}, token {r['token']!r}, field filename").is_file()]
        if missing:
            shown = ", ".join(f"{r['filename']} (token {r['token']})" for r in missing[:5])
            raise StageInputError(
                f"{len(missing)} of {len(checked)} spot-checked sample_data files are missing under {dataroot}: "
                f"{shown}{', ...' if len(missing) > 5 else ''} (are the samples/ and sweeps/ archives unpacked?)"
            )
    return nusc


def describe_dataset(nusc, dataroot: Path, version: str) -> dict[str, Any]:
    """The dataset summary: version, table counts, CAM_FRONT image size, official split sizes."""
    cams = [r for r in nusc.sample_data if r["channel"] == FRONT_CAMERA]
    splits = get_official_splits(dataroot, version)
    return {
        "version": version,
        "scenes": len(nusc.scene),
        "samples": len(nusc.sample),
        "sample_annotations": len(nusc.sample_annotation),
        "instances": len(nusc.instance),
        "sample_data": len(nusc.sample_data),
        "image_width": int(cams[0]["width"]) if cams else None,
        "image_height": int(cams[0]["height"]) if cams else None,
        "official_split_sizes": {name: len(scenes) for name, scenes in splits.items()},
    }


def folder_bytes(root: Path) -> int:
    """Total size of the files under ``root``."""
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
