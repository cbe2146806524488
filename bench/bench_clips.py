"""Benchmark: clips/s of metadata extraction (the ``clips`` stage's core) on a trainval-sized world.

Run:
    .venv/bin/python bench/bench_clips.py                      # synthetic trainval_metadata world
    .venv/bin/python bench/bench_clips.py --repeats 5 --world-dir /tmp/kept_bench_world
    .venv/bin/python bench/bench_clips.py --dataroot /data/sets/nuscenes --version v1.0-trainval

The synthetic world (``SyntheticWorldConfig.trainval_metadata()``: 850 scenes x ~40 keyframes, no
images) is generated once into ``--world-dir`` and reused. What is timed:

- ``devkit_load_s``: ``nuscenes.nuscenes.NuScenes(...)`` (once; not part of extraction);
- ``extract_s``: :func:`kept_lib.clips.extract.extract_clips` on the loaded object, every subset,
  eval agents (val, test) and VQA objects (finetune), images not checked (the world has none);
  ``clips_per_s`` = all clips written (stride-1 files + finetune_sft) / ``extract_s``, best and
  median of ``--repeats`` runs;
- ``write_s``: writing all Parquet files once.

Target (issue 4): >= 5,000 clips/s of metadata extraction. Results are in docs/data.md.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kept_lib.clips.config import ClipsConfig, SplitConfig  # noqa: E402
from kept_lib.clips.extract import extract_clips, write_clips  # noqa: E402
from kept_lib.clips.split import make_split, read_scene_samples  # noqa: E402


def _world(args) -> tuple[Path, str]:
    if args.dataroot:
        return Path(args.dataroot), args.version
    from kept_lib.synthetic import SyntheticWorldConfig, generate_world

    cfg = SyntheticWorldConfig.trainval_metadata()
    world_dir = Path(args.world_dir)
    marker = world_dir / "bench_world.json"
    if marker.exists() and json.loads(marker.read_text()) == cfg.model_dump(mode="json"):
        root = Path(json.loads((world_dir / "bench_root.txt").read_text()))
    else:
        t = time.perf_counter()
        root = Path(generate_world(cfg, world_dir))
        print(f"generated {cfg.n_scenes}-scene world in {time.perf_counter() - t:.1f} s", file=sys.stderr)
        (world_dir / "bench_root.txt").write_text(json.dumps(str(root)))
        marker.write_text(json.dumps(cfg.model_dump(mode="json")))
    return root, cfg.version


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--world-dir", default=str(Path(tempfile.gettempdir()) / "kept_bench_clips_world"))
    p.add_argument("--dataroot", default=None, help="a real nuScenes dataroot instead of the synthetic world")
    p.add_argument("--version", default="v1.0-trainval")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()

    from nuscenes.nuscenes import NuScenes

    from kept_lib.dataset import get_official_splits

    dataroot, version = _world(args)
    t = time.perf_counter()
    nusc = NuScenes(version, str(dataroot), verbose=False)
    load_s = time.perf_counter() - t
    split = make_split(read_scene_samples(dataroot, version), get_official_splits(dataroot, version), SplitConfig())
    cfg = ClipsConfig(on_missing_image="ignore")

    runs = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        result = extract_clips(nusc, split["subsets"], cfg, dataroot=dataroot)
        runs.append(time.perf_counter() - t)
    n = result.stats["clips_total"]
    with tempfile.TemporaryDirectory() as out:
        t = time.perf_counter()
        write_clips(result, Path(out))
        write_s = time.perf_counter() - t
    report = {
        "world": str(dataroot),
        "version": version,
        "scenes": len(nusc.scene),
        "keyframes": result.stats["keyframes"],
        "sample_annotations": len(nusc.sample_annotation),
        "clips_total": n,
        "clips": result.stats["clips"],
        "eval_agents_rows": result.stats["eval_agents_rows"],
        "vqa_objects_rows": result.stats["vqa_objects_rows"],
        "devkit_load_s": round(load_s, 2),
        "extract_s": [round(r, 3) for r in runs],
        "clips_per_s_best": round(n / min(runs)),
        "clips_per_s_median": round(n / statistics.median(runs)),
        "last_run_phases_s": {k: round(v, 3) for k, v in result.stats["timing_s"].items()},
        "write_s": round(write_s, 2),
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "python": platform.python_version(),
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
