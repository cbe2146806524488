"""Shared builders for the VLM tests: synthetic clip rows with image files, hand-built artifact views."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
from PIL import Image

from kept_lib.dataset.constants import SURROUND_CAMERAS
from kept_lib.engine.stage_api import ArtifactView


def make_clip_rows(dataroot: Path, n: int, subset: str, seed: int, image_px: int = 64) -> pd.DataFrame:
    """``n`` clips of one scene each, with real PNG frames under ``dataroot`` (clips schema columns)."""
    rng = np.random.RandomState(seed)
    rows = []
    for i in range(n):
        scene = f"{subset}-scene-{i:03d}"
        front, surround = [], []
        for f in range(7):
            rel = f"samples/CAM_FRONT/{scene}_{f}.png"
            front.append(rel)
        for cam in SURROUND_CAMERAS:
            surround.append(f"samples/{cam}/{scene}.png")
        for rel in front + surround:
            p = dataroot / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            if not p.exists():
                Image.fromarray(rng.randint(0, 255, (image_px, image_px, 3), dtype=np.uint8)).save(p)
        v = float(rng.uniform(2, 12))
        t_hist = np.arange(-6, 1) * 0.5
        t_fut = np.arange(1, 7) * 0.5
        rows.append(
            {
                "clip_id": f"{scene}/tok{i}",
                "subset": subset,
                "scene_name": scene,
                "front_paths": front,
                "surround_paths": surround,
                "hist_x": (v * t_hist).tolist(),
                "hist_y": (0.1 * t_hist).tolist(),
                "hist_speed": [v] * 7,
                "fut_x": (v * t_fut).tolist(),
                "fut_y": (0.05 * t_fut**2).tolist(),
                "fut_speed": [v] * 6,
                "fut_valid": [True] * 6,
                "speed_mps": v,
                "speed_kmh": v * 3.6,
                "accel_forward": float(rng.normal(0, 0.5)),
                "accel_left": float(rng.normal(0, 0.2)),
                "yaw_rate": float(rng.normal(0, 0.02)),
                "nav_command": "straight" if i % 2 else None,
                "nav_x": 30.0 if i % 2 else None,
                "nav_y": 1.0 if i % 2 else None,
            }
        )
    return pd.DataFrame(rows)


def scenes_of(clip_rows: tuple[Path, pd.DataFrame], **kw) -> list:
    """SceneInputs (56x56 images) of every row of the ``clip_rows`` fixture; ``kw`` go to ``scene_from_clip_row``."""
    from kept_lib.vlm.scene_inputs import scene_from_clip_row

    root, df = clip_rows
    return [scene_from_clip_row(r, root, (56, 56), **kw) for r in df.to_dict("records")]


def view(root: Path, stage: str, key: str = "k0") -> ArtifactView:
    path = root / stage / key
    path.mkdir(parents=True, exist_ok=True)
    return ArtifactView(stage=stage, key=key, path=path, manifest={"stage": stage, "key": key})


def make_dataset_view(root: Path) -> tuple[ArtifactView, Path]:
    v = view(root, "dataset")
    (v.path / "nuscenes").mkdir(exist_ok=True)
    (v.path / "dataroot.json").write_text(
        json.dumps({"dataroot": "nuscenes", "relative": True, "version": "v1.0-mini", "source": "synthetic"})
    )
    return v, v.path / "nuscenes"


def make_retrieve(queries: pd.DataFrame, kb: pd.DataFrame, k: int, seed: int) -> pd.DataFrame:
    rng = np.random.RandomState(seed)
    out = []
    kb_ids = kb["clip_id"].tolist()
    for cid in queries["clip_id"]:
        idx = rng.choice(len(kb_ids), size=k, replace=False)
        out.append(
            {
                "clip_id": cid,
                "neighbor_ids": [kb_ids[j] for j in idx],
                "neighbor_scores": [float(0.9 - 0.1 * j) for j in range(k)],
                "neighbor_fut_x": [kb.iloc[j]["fut_x"] for j in idx],
                "neighbor_fut_y": [kb.iloc[j]["fut_y"] for j in idx],
                "neighbor_fut_speed": [kb.iloc[j]["fut_speed"] for j in idx],
                "latency_us": 10.0,
            }
        )
    return pd.DataFrame(out)
