"""Seeded nuScenes-format dataroots built the way the official planning pipelines see real data.

Every pose is 3-D (the ego pitches and rolls up to ~1.5°), every scene has its own LIDAR_TOP calibration
(~0.94 m lever, yaw near -90°, ~1.4° tilt, as scene-0061's), some scenes even a different calibration per
sample, the ego turns (yaw rates up to 0.5 rad/s), and each keyframe's annotated boxes (yaw-only
rotations, as nuScenes annotates them) sit around where the ego is, overlapping one another and its
footprint. ``build_official_dataroot`` writes the 13 tables so that ``nuscenes.nuscenes.NuScenes`` loads
them; the oracles then read the tables the way UniAD, VAD, ST-P3 and the KEPT authors' scripts do, while
the project goes through its own clips extraction.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from pyquaternion import Quaternion

VERSION = "v1.0-official-scenes"
DT_US = 500_000
CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
CATEGORIES = (
    "vehicle.car", "vehicle.car", "vehicle.car", "vehicle.truck", "vehicle.bus.rigid", "vehicle.trailer",
    "vehicle.construction", "vehicle.motorcycle", "vehicle.bicycle", "vehicle.emergency.police",
    "human.pedestrian.adult", "human.pedestrian.child", "movable_object.barrier", "movable_object.trafficcone",
    "animal", "static_object.bicycle_rack",
)
INTRINSIC = [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]]


def ypr_quaternion(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> Quaternion:
    """Z-Y-X rotation (the devkit's ``yaw_pitch_roll`` convention)."""
    return (Quaternion(axis=[0, 0, 1], angle=yaw) * Quaternion(axis=[0, 1, 0], angle=pitch)
            * Quaternion(axis=[1, 0, 0], angle=roll))


def _lidar_calibration(rng: np.random.Generator) -> dict:
    q = ypr_quaternion(-math.pi / 2 + rng.normal(0, 0.01), rng.normal(0, 0.02), rng.normal(0, 0.02))
    return {"translation": [0.94 + rng.normal(0, 0.02), rng.normal(0, 0.01), 1.84 + rng.normal(0, 0.02)],
            "rotation": list(q.elements)}


def build_official_dataroot(root: Path, n_scenes: int, seed: int, n_keyframes: int = 19) -> Path:
    """Write a seeded dataroot of ``n_scenes`` turning scenes (``scene-0000`` …) under ``root``; returns ``root``."""
    rng = np.random.default_rng(seed)
    root = Path(root)
    tab: dict[str, list] = {k: [] for k in (
        "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
        "scene", "sample", "sample_data", "sample_annotation", "map")}
    for i, c in enumerate(sorted(set(CATEGORIES))):
        tab["category"].append({"token": f"cat-{c}", "name": c, "description": c, "index": i})
    tab["attribute"].append({"token": "attr", "name": "vehicle.moving", "description": "moving"})
    tab["visibility"].append({"token": "4", "level": "v80-100", "description": "v80-100"})
    for ch in (*CAMERAS, "LIDAR_TOP"):
        tab["sensor"].append({"token": f"sensor-{ch}", "channel": ch, "modality": "lidar" if ch == "LIDAR_TOP" else "camera"})
    for ch in CAMERAS:
        tab["calibrated_sensor"].append({"token": f"cs-{ch}", "sensor_token": f"sensor-{ch}", "translation": [1.7, 0.0, 1.5],
                                         "rotation": [0.5, -0.5, 0.5, -0.5], "camera_intrinsic": INTRINSIC})
    tab["log"].append({"token": "log-0", "logfile": "official", "vehicle": "ego", "date_captured": "2020-01-01",
                       "location": "official-town"})
    (root / "maps").mkdir(parents=True, exist_ok=True)
    (root / "maps" / "m.png").write_bytes(b"")
    tab["map"].append({"token": "map-0", "log_tokens": ["log-0"], "category": "semantic_prior", "filename": "maps/m.png"})

    ts = 1_600_000_000_000_000
    for s in range(n_scenes):
        name = f"scene-{s:04d}"
        n = n_keyframes
        speed = rng.uniform(0.0, 15.0)
        yaw_rate = rng.choice([0.0, rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5)])
        accel = rng.normal(0, 0.8)
        yaw, xy = rng.uniform(-math.pi, math.pi), rng.uniform(-800, 800, 2)
        poses = []
        for _ in range(n):
            poses.append((xy.copy(), yaw))
            step = max(speed, 0.0) * 0.5
            xy = xy + step * np.array([math.cos(yaw + 0.25 * yaw_rate), math.sin(yaw + 0.25 * yaw_rate)])
            yaw += 0.5 * yaw_rate + rng.normal(0, 0.01)
            speed += 0.5 * accel
        per_sample_calibration = rng.random() < 0.25  # the converters read each sample's own record
        scene_calib = _lidar_calibration(rng)
        samples = [f"{name}-s{k:03d}" for k in range(n)]
        tab["scene"].append({"token": f"{name}-tok", "log_token": "log-0", "nbr_samples": n, "first_sample_token": samples[0],
                             "last_sample_token": samples[-1], "name": name, "description": "official"})
        for k in range(n):
            t_k = ts + k * DT_US
            tab["sample"].append({"token": samples[k], "timestamp": t_k, "scene_token": f"{name}-tok",
                                  "prev": samples[k - 1] if k else "", "next": samples[k + 1] if k < n - 1 else ""})
            (x, y), yaw_k = poses[k]
            q_ego = ypr_quaternion(yaw_k, rng.normal(0, 0.012), rng.normal(0, 0.012))
            z_ego = rng.normal(0, 0.3)
            calib = _lidar_calibration(rng) if per_sample_calibration else scene_calib
            cs_token = f"cs-lidar-{name}-{k}" if per_sample_calibration else f"cs-lidar-{name}"
            if per_sample_calibration or k == 0:
                tab["calibrated_sensor"].append({"token": cs_token, "sensor_token": "sensor-LIDAR_TOP",
                                                 "camera_intrinsic": [], **calib})
            for ch in (*CAMERAS, "LIDAR_TOP"):
                ep = f"{name}-ep-{ch}-{k}"
                tab["ego_pose"].append({"token": ep, "timestamp": t_k, "translation": [x, y, z_ego],
                                        "rotation": list(q_ego.elements)})
                cam = ch != "LIDAR_TOP"
                tab["sample_data"].append({
                    "token": f"{name}-{ch}-{k}", "sample_token": samples[k], "ego_pose_token": ep,
                    "calibrated_sensor_token": f"cs-{ch}" if cam else cs_token, "timestamp": t_k,
                    "fileformat": "jpg" if cam else "pcd", "is_key_frame": True, "height": 480 if cam else 0,
                    "width": 640 if cam else 0, "filename": f"samples/{ch}/{name}_{k}.{'jpg' if cam else 'pcd.bin'}",
                    "prev": f"{name}-{ch}-{k - 1}" if k else "", "next": f"{name}-{ch}-{k + 1}" if k < n - 1 else ""})
            # boxes around the ego at this keyframe: beside and ahead of it, overlapping, some far away
            for a in range(int(rng.integers(2, 8))):
                fwd = rng.uniform(-4, 10) if rng.random() < 0.8 else rng.uniform(-45, 45)
                lat = rng.choice([-1, 1]) * rng.uniform(0, 3.5) if rng.random() < 0.8 else rng.uniform(-45, 45)
                c, s_ = math.cos(yaw_k), math.sin(yaw_k)
                cx, cy = x + c * fwd - s_ * lat, y + s_ * fwd + c * lat
                box_yaw = yaw_k + (rng.choice([0.0, math.pi / 2]) if rng.random() < 0.5 else rng.uniform(-math.pi, math.pi))
                size = [float(rng.uniform(0.5, 2.8)), float(rng.uniform(0.5, 8.0)), float(rng.uniform(0.8, 3.5))]
                cz = z_ego + rng.uniform(-1.5, 2.5)  # some boxes above or below the ego's 1.5 m (height test)
                inst = f"{name}-i{k}-{a}"
                cat = CATEGORIES[int(rng.integers(len(CATEGORIES)))]
                tab["instance"].append({"token": inst, "category_token": f"cat-{cat}", "nbr_annotations": 1,
                                        "first_annotation_token": f"{inst}-a", "last_annotation_token": f"{inst}-a"})
                tab["sample_annotation"].append({
                    "token": f"{inst}-a", "sample_token": samples[k], "instance_token": inst, "visibility_token": "4",
                    "attribute_tokens": ["attr"], "translation": [cx, cy, cz], "size": size,
                    "rotation": list(ypr_quaternion(box_yaw).elements), "prev": "", "next": "",
                    "num_lidar_pts": 5, "num_radar_pts": 0})
        ts += 100_000_000_000
    (root / VERSION).mkdir(parents=True, exist_ok=True)
    for name, records in tab.items():
        with open(root / VERSION / f"{name}.json", "w", encoding="utf-8") as f:
            json.dump(records, f)
    return root
