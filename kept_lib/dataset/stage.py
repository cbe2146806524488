"""The dataset stage: generate the synthetic world, or check a nuScenes dataroot on disk.

Writes ``dataroot.json`` ({"dataroot", "relative", "version", "source"}) and, for the synthetic source,
the world itself under ``nuscenes/``. Either way the dataroot is loaded once with the real devkit, so a
dataset artifact that exists is one that ``nuscenes.nuscenes.NuScenes`` reads.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from kept_lib.dataset.config import DatasetConfig
from kept_lib.dataset.dataroot import DATAROOT_JSON, check_nuscenes_paths, get_official_splits, load_devkit
from kept_lib.stage_api import StageContext, StageInputError

SYNTHETIC_SUBDIR = "nuscenes"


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
            the map mask or the sample_data file.
    """
    check_nuscenes_paths(dataroot, version)  # every missing folder / table at once
    nusc = load_devkit(dataroot, version)
    records = nusc.sample_data
    if spot_check_files and records:
        step = max(1, len(records) // spot_check_files)
        checked = records[::step][:spot_check_files]
        missing = [r for r in checked if not (dataroot / r["filename"]).is_file()]
        if missing:
            shown = ", ".join(f"{r['filename']} (token {r['token']})" for r in missing[:5])
            raise StageInputError(
                f"{len(missing)} of {len(checked)} spot-checked sample_data files are missing under {dataroot}: "
                f"{shown}{', ...' if len(missing) > 5 else ''} (are the samples/ and sweeps/ archives unpacked?)"
            )
    return nusc


def _summary(nusc, dataroot: Path, version: str) -> dict[str, Any]:
    cams = [r for r in nusc.sample_data if r["channel"] == "CAM_FRONT"]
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


def _folder_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def run_dataset_stage(ctx: StageContext) -> dict[str, Any]:
    """Produce the dataset artifact.

    synthetic: generate the world into ``ctx.out_dir / "nuscenes"`` and load it with the devkit.
    nuscenes: check the configured dataroot (folder, the 13 tables, devkit load, spot-checked files)
    and reference it by absolute path.

    Returns:
        Summary: source, version, scene/sample/sample_annotation/instance counts, image size, official
        split sizes, and generation (or check) seconds; for synthetic also the world's size on disk.
    """
    cfg: DatasetConfig = ctx.config  # type: ignore[assignment]
    start = time.perf_counter()
    if cfg.source == "synthetic":
        from kept_lib.synthetic import generate_world

        world_dir = ctx.out_dir / SYNTHETIC_SUBDIR
        version = cfg.synthetic.version
        ctx.log.info("generating the synthetic world (%d scenes x %d keyframes, images %s)", cfg.synthetic.n_scenes,
                     cfg.synthetic.scene_keyframes, "on" if cfg.synthetic.render_images else "off")
        generate_world(cfg.synthetic, world_dir, progress=ctx.progress)
        generation_s = time.perf_counter() - start
        # images off = metadata-only: there are no sensor files to spot-check
        nusc = check_dataroot(world_dir, version, cfg.spot_check_files if cfg.synthetic.render_images else 0)
        ctx.write_json(DATAROOT_JSON, {"dataroot": SYNTHETIC_SUBDIR, "relative": True, "version": version,
                                       "source": "synthetic"})
        summary = {"source": "synthetic", **_summary(nusc, world_dir, version),
                   "generation_seconds": round(generation_s, 3),
                   "check_seconds": round(time.perf_counter() - start - generation_s, 3),
                   "size_bytes": _folder_bytes(world_dir)}
    else:
        dataroot = Path(cfg.dataroot).expanduser().resolve()  # type: ignore[arg-type]
        version = str(cfg.version)
        nusc = check_dataroot(dataroot, version, cfg.spot_check_files)
        ctx.write_json(DATAROOT_JSON, {"dataroot": str(dataroot), "relative": False, "version": version,
                                       "source": "nuscenes"})
        summary = {"source": "nuscenes", **_summary(nusc, dataroot, version), "generation_seconds": 0.0,
                   "check_seconds": round(time.perf_counter() - start, 3)}
    ctx.log.info("dataset: %d scenes, %d samples, %d annotations", summary["scenes"], summary["samples"],
                 summary["sample_annotations"])
    return summary
