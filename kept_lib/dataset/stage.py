"""The dataset stage: generate the synthetic world, or check a nuScenes dataroot on disk (the adapter;
the checks are in ``kept_lib.dataset.check``).

Writes ``dataroot.json`` ({"dataroot", "relative", "version", "source"}) and, for the synthetic source,
the world itself under ``nuscenes/``. Either way the dataroot is loaded once with the real devkit, so a
dataset artifact that exists is one that ``nuscenes.nuscenes.NuScenes`` reads.
"""

# Only the standard library, typing, stage_api and this package's config at module level: `kept plan` imports
# every stage module to read its declaration, so the devkit checks and the world generator are imported
# inside the adapter.

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from kept_lib.dataset.config import DatasetConfig
from kept_lib.engine.stage_api import StageContext, stage

SYNTHETIC_SUBDIR = "nuscenes"


@stage("dataset", sections=("dataset",), outputs=("dataroot.json",), description="synthetic nuScenes-format world, or a checked nuScenes dataroot")
def run_dataset_stage(ctx: StageContext) -> dict[str, Any]:
    """Produce the dataset artifact.

    synthetic: generate the world into ``ctx.out_dir / "nuscenes"`` and load it with the devkit.
    nuscenes: check the configured dataroot (folder, the 13 tables, devkit load, spot-checked files)
    and reference it by absolute path.

    Returns:
        Summary: source, version, scene/sample/sample_annotation/instance counts, image size, official
        split sizes, and generation (or check) seconds; for synthetic also the world's size on disk.
    """
    from kept_lib.dataset.check import check_dataroot, describe_dataset, folder_bytes
    from kept_lib.dataset.dataroot import DATAROOT_JSON

    cfg: DatasetConfig = ctx.config  # type: ignore[assignment]
    start = time.perf_counter()
    if cfg.source == "synthetic":
        from kept_lib.synthetic import generate_world

        world_dir = ctx.out_dir / SYNTHETIC_SUBDIR
        version = cfg.synthetic.version
        ctx.log.info("generating the synthetic world (%d scenes x %d keyframes, images %s)", cfg.synthetic.n_scenes,
                     cfg.synthetic.scene_keyframes, "on" if cfg.synthetic.render_images else "off")
        generate_world(cfg.synthetic, world_dir, progress=ctx.progress, processes=ctx.processes)
        generation_s = time.perf_counter() - start
        # images off = metadata-only: there are no sensor files to spot-check
        nusc = check_dataroot(world_dir, version, cfg.spot_check_files if cfg.synthetic.render_images else 0)
        ctx.write_json(DATAROOT_JSON, {"dataroot": SYNTHETIC_SUBDIR, "relative": True, "version": version,
                                       "source": "synthetic"})
        summary = {"source": "synthetic", **describe_dataset(nusc, world_dir, version),
                   "generation_seconds": round(generation_s, 3), "generation_processes": ctx.processes,
                   "check_seconds": round(time.perf_counter() - start - generation_s, 3),
                   "size_bytes": folder_bytes(world_dir)}
    else:
        dataroot = Path(cfg.dataroot).expanduser().resolve()  # type: ignore[arg-type]
        version = str(cfg.version)
        nusc = check_dataroot(dataroot, version, cfg.spot_check_files)
        ctx.write_json(DATAROOT_JSON, {"dataroot": str(dataroot), "relative": False, "version": version,
                                       "source": "nuscenes"})
        summary = {"source": "nuscenes", **describe_dataset(nusc, dataroot, version), "generation_seconds": 0.0,
                   "check_seconds": round(time.perf_counter() - start, 3)}
    ctx.log.info("dataset: %d scenes, %d samples, %d annotations", summary["scenes"], summary["samples"],
                 summary["sample_annotations"])
    return summary
