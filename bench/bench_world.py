"""Benchmark the synthetic world: generation time and size on disk.

Run:
    .venv/bin/python bench/bench_world.py --preset demo
    .venv/bin/python bench/bench_world.py --preset trainval_metadata
    .venv/bin/python bench/bench_world.py --preset demo --n-scenes 8      # a quick subset

Prints one JSON line: preset, scenes, keyframes, wall and CPU seconds of generate_world, seconds to load
the result with nuscenes.nuscenes.NuScenes, table record counts and bytes on disk (tables, images, lidar,
maps). The world is written to a temporary folder that is removed afterwards unless --keep is given.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import tempfile
import time
from pathlib import Path

from kept_lib.synthetic import SyntheticWorldConfig, generate_world


def _bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file()) if root.exists() else 0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=["demo", "trainval_metadata", "tiny"], default="demo")
    parser.add_argument("--n-scenes", type=int, default=None, help="override the preset's scene count")
    parser.add_argument("--keep", type=Path, default=None, help="write the world here and keep it")
    args = parser.parse_args()
    cfg = getattr(SyntheticWorldConfig, args.preset)()
    if args.n_scenes is not None:
        cfg = cfg.model_copy(update={"n_scenes": args.n_scenes, "n_val_scenes": min(cfg.n_val_scenes, args.n_scenes - 1)})
    root = args.keep or Path(tempfile.mkdtemp(prefix="kept_world_"))
    try:
        wall, cpu = time.perf_counter(), time.process_time()
        generate_world(cfg, root)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        from nuscenes.nuscenes import NuScenes

        load = time.perf_counter()
        nusc = NuScenes(version=cfg.version, dataroot=str(root), verbose=False)
        load = time.perf_counter() - load
        result = {
            "preset": args.preset, "scenes": cfg.n_scenes, "keyframes_per_scene": cfg.scene_keyframes,
            "images": cfg.render_images, "image_size": [cfg.image_width, cfg.image_height],
            "generate_wall_s": round(wall, 2), "generate_cpu_s": round(cpu, 2), "devkit_load_s": round(load, 2),
            "samples": len(nusc.sample), "sample_annotations": len(nusc.sample_annotation),
            "instances": len(nusc.instance), "sample_data": len(nusc.sample_data),
            "bytes_tables": _bytes(root / cfg.version), "bytes_samples": _bytes(root / "samples"),
            "bytes_maps": _bytes(root / "maps"), "bytes_total": _bytes(root),
            "machine": f"{platform.machine()} {platform.processor() or ''} python {platform.python_version()}".strip(),
        }
        print(json.dumps(result))
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
