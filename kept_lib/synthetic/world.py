"""Generate the synthetic world: build, simulate and render every scene and write the nuScenes dataroot
(``kept_lib.synthetic.scene`` builds a scene, ``kept_lib.synthetic.writer`` writes its records and files),
plus ``<dataroot>/<version>/synthetic_world.json`` (the official splits and per-scene facts).
"""

from __future__ import annotations

import contextlib
import functools
import json
import multiprocessing
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from kept_lib.synthetic.config import SyntheticWorldConfig
from kept_lib.synthetic.scene import build_scene
from kept_lib.synthetic.tables import write_tables
from kept_lib.synthetic.writer import SCENE_TABLES, WorldWriter

WORLD_JSON = "synthetic_world.json"
ProgressFn = Callable[..., Iterable]


def official_splits(cfg: SyntheticWorldConfig) -> dict[str, list[str]]:
    """The world's official splits: the last ``n_val_scenes`` scenes are 'val'; no 'test' scenes."""
    names = [f"scene-{i + 1:04d}" for i in range(cfg.n_scenes)]
    n_train = cfg.n_scenes - cfg.n_val_scenes
    return {"train": names[:n_train], "val": names[n_train:], "test": []}


def write_scene(cfg: SyntheticWorldConfig, out_dir: Path, index: int) -> tuple[dict[str, list[dict]], dict]:
    """Build scene ``index``, write its sensor files and map mask under ``out_dir``, and return its table
    records (``{table: [record, ...]}`` for ``SCENE_TABLES``) and its facts for ``synthetic_world.json``.

    Scenes are independent (each draws its generator from ``(cfg.seed, index)`` and writes files only it
    names), so they can be written in any order and in other processes; ``generate_world`` concatenates
    the records in scene order.
    """
    writer = WorldWriter(cfg, out_dir)
    scene = build_scene(cfg, index)
    writer.add_scene(scene)
    meta = {"name": scene.name, "description": scene.description, **scene.facts}
    return {name: writer.tables[name] for name in SCENE_TABLES}, meta


def generate_world(cfg: SyntheticWorldConfig, out_dir: Path, progress: ProgressFn | None = None,
                   processes: int = 1) -> Path:
    """Write the complete synthetic nuScenes dataroot for ``cfg`` at ``out_dir``.

    Args:
        cfg: the world's configuration.
        out_dir: the dataroot to write (created; existing files of the same names are overwritten).
        progress: optional wrapper for the scene loop, called as ``progress(iterable, total=, desc=)``
            (e.g. ``StageContext.progress``).
        processes: worker processes that write scenes at once (1: all in this process). The world does not
            depend on it: scene records are gathered in scene order, so tables and files are byte-identical.

    Returns:
        ``out_dir``. Same ``cfg`` -> byte-identical tables, images, point clouds and masks.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    writer = WorldWriter(cfg, out_dir)  # the static tables, and the folders before any worker writes
    write_one = functools.partial(write_scene, cfg, out_dir)
    with contextlib.ExitStack() as stack:
        if processes > 1 and cfg.n_scenes > 1:
            # spawn, not fork: the caller may hold threads (Prefect, torch) that a forked child would inherit
            pool = stack.enter_context(ProcessPoolExecutor(max_workers=min(processes, cfg.n_scenes),
                                                           mp_context=multiprocessing.get_context("spawn")))
            results: Iterable = pool.map(write_one, range(cfg.n_scenes))  # lazily, in scene order
        else:
            results = map(write_one, range(cfg.n_scenes))
        if progress is not None:
            results = progress(results, total=cfg.n_scenes, desc="synthetic world")
        scenes_meta = []
        for records, meta in results:
            for name in SCENE_TABLES:
                writer.tables[name].extend(records[name])
            scenes_meta.append(meta)
    table_dir = out_dir / cfg.version
    counts = write_tables(table_dir, writer.tables)
    meta = {
        "generator": "kept_lib.synthetic",
        "version": cfg.version,
        "config": cfg.model_dump(),
        "splits": official_splits(cfg),
        "table_counts": counts,
        "scenes": scenes_meta,
    }
    with open(table_dir / WORLD_JSON, "w", encoding="utf-8") as f:
        json.dump(meta, f, indent=1, sort_keys=True)
    return out_dir
