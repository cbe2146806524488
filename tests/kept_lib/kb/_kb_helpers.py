"""Shared fixtures for the kb tests: seeded clustered embeddings, fake clip tables and artifact views."""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np
import pandas as pd

from kept_lib.kb.config import KBConfig
from tests.support.kb_vectors import clustered_unit_vectors
from kept_lib.engine.stage_api import ArtifactView, StageContext


def clustered(n: int = 2000, n_queries: int = 200, dim: int = 128, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    return clustered_unit_vectors(n, dim=dim, intrinsic_dim=8, n_components=12, seed=seed, n_queries=n_queries)


def items_for(n: int, n_scenes: int = 20, seed: int = 0) -> pd.DataFrame:
    """Items table: scene i % n_scenes, futures that encode the row so lookups are checkable."""
    rng = np.random.RandomState(seed)
    scenes = [f"scene-{i % n_scenes:04d}" for i in range(n)]
    return pd.DataFrame({
        "clip_id": [f"{s}/tok{i}" for i, s in enumerate(scenes)],
        "scene_name": scenes,
        "fut_x": [list(np.arange(1, 7) * 0.5 * (i + 1)) for i in range(n)],
        "fut_y": [list(rng.randn(6)) for _ in range(n)],
        "fut_speed": [list(np.full(6, float(i))) for i in range(n)],
    })


def small_config(**kw) -> KBConfig:
    base = dict(n_clusters=4, n_init=2, ef_search=32, num_threads=1)
    base.update(kw)
    return KBConfig(**base)


def clips_table(subset: str, n_scenes: int, per_scene: int, scene_offset: int = 0) -> pd.DataFrame:
    rows = []
    for s in range(scene_offset, scene_offset + n_scenes):
        scene = f"scene-{s:04d}"
        for t in range(per_scene):
            rows.append({
                "clip_id": f"{scene}/{subset}{t}", "subset": subset, "scene_name": scene,
                "front_paths": [f"samples/CAM_FRONT/{scene}_{t + j}.jpg" for j in range(7)],
                "fut_x": [0.5 * (j + 1) * (s + 1) for j in range(6)],
                "fut_y": [0.1 * t] * 6,
                "fut_speed": [float(s)] * 6,
            })
    return pd.DataFrame(rows)


def fake_embed(dim: int = 128, n_modes: int = 5):
    """clips -> (N, dim) unit rows: one mode per scene (scene number % n_modes), plus per-clip noise."""
    modes = np.random.RandomState(123).randn(n_modes, dim)

    def embed(clips: pd.DataFrame) -> np.ndarray:
        out = []
        for cid, scene in zip(clips["clip_id"], clips["scene_name"]):
            rng = np.random.RandomState(zlib.crc32(cid.encode()))
            v = modes[int(scene.split("-")[1]) % n_modes] + 0.3 * rng.randn(dim)
            out.append(v / np.linalg.norm(v))
        return np.asarray(out, dtype=np.float32)

    return embed


def write_clips_artifact(root: Path, tables: dict[str, pd.DataFrame]) -> ArtifactView:
    path = root / "clips" / "k0"
    path.mkdir(parents=True)
    for subset, df in tables.items():
        df.to_parquet(path / f"{subset}.parquet", index=False)
    return ArtifactView(stage="clips", key="k0", path=path, manifest={})


def context(stage: str, config, parents: dict[str, ArtifactView], out_dir: Path) -> StageContext:
    out_dir.mkdir(parents=True, exist_ok=True)
    return StageContext(stage=stage, config=config, parents=parents, out_dir=out_dir, show_progress=False)


def recall(ids: np.ndarray, truth: np.ndarray) -> float:
    k = truth.shape[1]
    return float(np.mean([len(set(a.tolist()) & set(b.tolist())) / k for a, b in zip(ids, truth)]))
