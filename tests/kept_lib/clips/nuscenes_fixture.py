"""A hand-built, minimal nuScenes dataroot with analytic ego motion, loadable by the real devkit.

``build_fixture(root)`` writes the 13 tables (plus a tiny map mask and, optionally, empty camera
files) for scenes whose ego follows a known path:

- ``scene-line``: constant speed on a straight line (heading not axis-aligned, so the t0-frame
  rotation is exercised);
- ``scene-circle``: constant speed on a left-hand circle (yaw rate v/r, lateral accel v^2/r);
- ``scene-accel``: constant acceleration on a straight line;
- ``scene-short``: too few keyframes for a clip.

Every scene carries agents at known offsets from the ego so eval-agent and VQA rows have
analytic answers. All keyframes are exactly ``DT`` apart; every sensor of a keyframe shares the
sample's timestamp and ego pose, so the analytic values need no interpolation.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image
from pyquaternion import Quaternion

VERSION = "v1.0-fixture"
DT = 0.5  # s between keyframes
T0_US = 1_600_000_000_000_000  # µs, first keyframe
EGO_Z = 0.3  # a constant, non-zero ego height (ignored by the planar metrics)
CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
CAM_YAW = {  # camera optical axis direction in the ego frame (rad, left positive)
    "CAM_FRONT": 0.0, "CAM_FRONT_RIGHT": -0.96, "CAM_FRONT_LEFT": 0.96,
    "CAM_BACK": math.pi, "CAM_BACK_LEFT": 1.9, "CAM_BACK_RIGHT": -1.9,
}
IMAGE_W, IMAGE_H = 640, 480
INTRINSIC = [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]]
CAM_FRONT_T = [1.7, 0.0, 1.5]  # CAM_FRONT position in the ego frame
LIDAR_T = [0.95, 0.0, 1.8]


@dataclass
class Agent:
    """An agent rigidly attached to the ego: box centre at (dx, dy, dz) in the ego frame, yaw dyaw."""

    name: str
    category: str
    dx: float
    dy: float
    dyaw: float
    size: tuple[float, float, float] = (2.0, 4.5, 1.6)  # w, l, h
    dz: float = 0.8
    visibility: str = "4"


@dataclass
class SceneSpec:
    """One scene: ego poses (x, y, yaw) per keyframe and attached agents."""

    name: str
    poses: np.ndarray  # (n, 3)
    agents: list[Agent] = field(default_factory=list)


def line_poses(n: int, x0: float, y0: float, heading: float, v0: float, accel: float = 0.0) -> np.ndarray:
    """Ego at s(t) = v0 t + a t^2 / 2 along a fixed heading, keyframes every DT."""
    t = np.arange(n) * DT
    s = v0 * t + 0.5 * accel * t**2
    return np.stack([x0 + s * math.cos(heading), y0 + s * math.sin(heading), np.full(n, heading)], axis=1)


def circle_poses(n: int, cx: float, cy: float, radius: float, v: float, phi0: float) -> np.ndarray:
    """Ego counter-clockwise on a circle at constant speed v (heading = polar angle + pi/2)."""
    phi = phi0 + (v / radius) * np.arange(n) * DT
    return np.stack([cx + radius * np.cos(phi), cy + radius * np.sin(phi), phi + math.pi / 2], axis=1)


def default_agents() -> list[Agent]:
    return [
        Agent("lead", "vehicle.car", dx=15.0, dy=0.0, dyaw=0.1),  # visible in CAM_FRONT
        Agent("ped", "human.pedestrian.adult", dx=10.0, dy=3.0, dyaw=1.2, size=(0.6, 0.7, 1.8), dz=0.9),
        Agent("rear", "vehicle.truck", dx=-12.0, dy=0.5, dyaw=0.0, size=(2.5, 8.0, 3.0), dz=1.5),  # behind
        Agent("far", "vehicle.car", dx=70.0, dy=0.0, dyaw=0.0),  # beyond the VQA distance
        Agent("hidden", "vehicle.car", dx=25.0, dy=-2.0, dyaw=0.0, visibility="1"),  # 0-40 % visible
    ]


def default_scenes(n: int = 20) -> list[SceneSpec]:
    agents = default_agents()
    return [
        SceneSpec("scene-line", line_poses(n, 100.0, 50.0, heading=0.3, v0=5.0), agents),
        SceneSpec("scene-circle", circle_poses(n, 400.0, 300.0, radius=20.0, v=8.0, phi0=-0.4), agents),
        SceneSpec("scene-accel", line_poses(n, -50.0, 20.0, heading=-2.0, v0=2.0, accel=1.0), agents),
        SceneSpec("scene-short", line_poses(10, 0.0, 0.0, heading=0.0, v0=3.0), agents),
    ]


def _quat_yaw(yaw: float) -> list[float]:
    return list(Quaternion(axis=[0, 0, 1], angle=yaw).elements)


def _camera_quat(yaw: float) -> list[float]:
    # Camera frame: z forward (optical axis), x right, y down. Columns = camera axes in the ego frame.
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    return list(Quaternion(matrix=np.stack([right, down, fwd], axis=1)).elements)


def tiny_jpeg() -> bytes:
    """The bytes of a valid 8x8 grey JPEG (every fixture camera file; the clips stage checks the markers)."""
    import io

    buf = io.BytesIO()
    Image.new("RGB", (8, 8), (128, 128, 128)).save(buf, format="JPEG")
    return buf.getvalue()


def build_fixture(root: Path, scenes: list[SceneSpec] | None = None, write_images: bool = True,
                  version: str = VERSION, splits: dict[str, list[str]] | None = None) -> Path:
    """Write a nuScenes dataroot under ``root``; returns ``root``.

    Args:
        root: the dataroot to create.
        scenes: the scenes (default :func:`default_scenes`).
        write_images: write a tiny valid JPEG (not the image size of the tables) at every camera keyframe path.
        version: the table folder name.
        splits: official ``{"train", "val", "test"}`` scene lists, written where
            ``kept_lib.dataset.get_official_splits`` reads a non-devkit world's splits
            (``<version>/synthetic_world.json``); default: every scene but the first in train, the first in val.
    """
    root = Path(root)
    scenes = default_scenes() if scenes is None else scenes
    tab: dict[str, list] = {k: [] for k in (
        "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
        "scene", "sample", "sample_data", "sample_annotation", "map")}
    cats = sorted({a.category for s in scenes for a in s.agents})
    for i, c in enumerate(cats):
        tab["category"].append({"token": f"cat-{c}", "name": c, "description": c, "index": i})
    tab["attribute"].append({"token": "attr-moving", "name": "vehicle.moving", "description": "moving"})
    for lvl, desc in (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100")):
        tab["visibility"].append({"token": lvl, "level": desc, "description": desc})
    for ch in (*CAMERAS, "LIDAR_TOP"):
        tab["sensor"].append({"token": f"sensor-{ch}", "channel": ch,
                              "modality": "lidar" if ch == "LIDAR_TOP" else "camera"})
        if ch == "LIDAR_TOP":
            tab["calibrated_sensor"].append({"token": f"cs-{ch}", "sensor_token": f"sensor-{ch}",
                                             "translation": LIDAR_T, "rotation": _quat_yaw(-math.pi / 2),
                                             "camera_intrinsic": []})
        else:
            yaw = CAM_YAW[ch]
            t = CAM_FRONT_T if ch == "CAM_FRONT" else [1.0 * math.cos(yaw), 1.0 * math.sin(yaw), 1.5]
            tab["calibrated_sensor"].append({"token": f"cs-{ch}", "sensor_token": f"sensor-{ch}", "translation": t,
                                             "rotation": _camera_quat(yaw), "camera_intrinsic": INTRINSIC})
    tab["log"].append({"token": "log-0", "logfile": "fixture", "vehicle": "ego", "date_captured": "2020-01-01",
                       "location": "fixture-town"})
    (root / "maps").mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.zeros((8, 8), dtype=np.uint8)).save(root / "maps" / "fixture.png")
    tab["map"].append({"token": "map-0", "log_tokens": ["log-0"], "category": "semantic_prior",
                       "filename": "maps/fixture.png"})

    ts_base = T0_US
    for spec in scenes:
        n = len(spec.poses)
        sample_tokens = [f"{spec.name}-s{k:03d}" for k in range(n)]
        ts = [ts_base + int(round(k * DT * 1e6)) for k in range(n)]
        ts_base += 10_000_000_000  # scenes far apart in time
        tab["scene"].append({"token": f"{spec.name}-tok", "log_token": "log-0", "nbr_samples": n,
                             "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1],
                             "name": spec.name, "description": "analytic"})
        for k in range(n):
            tab["sample"].append({"token": sample_tokens[k], "timestamp": ts[k], "scene_token": f"{spec.name}-tok",
                                  "prev": sample_tokens[k - 1] if k else "",
                                  "next": sample_tokens[k + 1] if k < n - 1 else ""})
        for ch in (*CAMERAS, "LIDAR_TOP"):
            sd_tokens = [f"{spec.name}-{ch}-{k:03d}" for k in range(n)]
            for k in range(n):
                x, y, yaw = spec.poses[k]
                ep = f"{spec.name}-ep-{ch}-{k:03d}"
                tab["ego_pose"].append({"token": ep, "timestamp": ts[k], "translation": [x, y, EGO_Z],
                                        "rotation": _quat_yaw(yaw)})
                is_cam = ch != "LIDAR_TOP"
                fname = (f"samples/{ch}/{spec.name}__{ch}__{ts[k]}.jpg" if is_cam
                         else f"samples/{ch}/{spec.name}__{ch}__{ts[k]}.pcd.bin")
                tab["sample_data"].append({
                    "token": sd_tokens[k], "sample_token": sample_tokens[k], "ego_pose_token": ep,
                    "calibrated_sensor_token": f"cs-{ch}", "timestamp": ts[k],
                    "fileformat": "jpg" if is_cam else "pcd", "is_key_frame": True,
                    "height": IMAGE_H if is_cam else 0, "width": IMAGE_W if is_cam else 0, "filename": fname,
                    "prev": sd_tokens[k - 1] if k else "", "next": sd_tokens[k + 1] if k < n - 1 else ""})
                if write_images and is_cam:
                    p = root / fname
                    p.parent.mkdir(parents=True, exist_ok=True)
                    p.write_bytes(tiny_jpeg())
        for agent in spec.agents:
            inst = f"{spec.name}-inst-{agent.name}"
            ann_tokens = [f"{inst}-a{k:03d}" for k in range(n)]
            tab["instance"].append({"token": inst, "category_token": f"cat-{agent.category}", "nbr_annotations": n,
                                    "first_annotation_token": ann_tokens[0], "last_annotation_token": ann_tokens[-1]})
            for k in range(n):
                x, y, yaw = spec.poses[k]
                c, s_ = math.cos(yaw), math.sin(yaw)
                gx = x + c * agent.dx - s_ * agent.dy
                gy = y + s_ * agent.dx + c * agent.dy
                tab["sample_annotation"].append({
                    "token": ann_tokens[k], "sample_token": sample_tokens[k], "instance_token": inst,
                    "visibility_token": agent.visibility, "attribute_tokens": ["attr-moving"],
                    "translation": [gx, gy, EGO_Z + agent.dz], "size": list(agent.size),
                    "rotation": _quat_yaw(yaw + agent.dyaw), "prev": ann_tokens[k - 1] if k else "",
                    "next": ann_tokens[k + 1] if k < n - 1 else "", "num_lidar_pts": 10, "num_radar_pts": 0})
    (root / version).mkdir(parents=True, exist_ok=True)
    if splits is None:
        names = [spec.name for spec in scenes]
        splits = {"train": names[1:], "val": names[:1], "test": []}
    with open(root / version / "synthetic_world.json", "w", encoding="utf-8") as f:
        json.dump({"generator": "tests/kept_lib/clips/nuscenes_fixture.py", "splits": splits}, f)
    for name, records in tab.items():
        with open(root / version / f"{name}.json", "w", encoding="utf-8") as f:
            json.dump(records, f)
    return root


def read_tables(root: Path, version: str = VERSION) -> dict[str, list]:
    """The fixture's tables as plain ``{name: records}`` (the JSON files, no devkit decoration)."""
    out = {}
    for p in sorted((Path(root) / version).glob("*.json")):
        if p.stem == "synthetic_world":
            continue
        with open(p, encoding="utf-8") as f:
            out[p.stem] = json.load(f)
    return out
