"""A tiny, seeded set of parent artifacts for the evaluate stage (tests and the report screenshot).

Writes clips (finetune + test + eval_agents), retrieve, predict and a dataset artifact whose dataroot
holds one rendered CAM_FRONT image per test clip and the nuScenes tables the report and the LiDAR-frame
export read (``sample_data.json``, ``calibrated_sensor.json``, ``sensor.json``). Not a substitute for the synthetic world: it only
exercises this package's code end to end.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from kept_lib.evaluation.baselines import constant_velocity_yaw_rate
from kept_lib.engine.stage_api import ArtifactView

# nuScenes CAM_FRONT calibration (scene-0061), intrinsics halved for an 800 x 450 image.
CAM_FRONT_CALIB = {
    "token": "calib-cam-front",
    "sensor_token": "sensor-cam-front",
    "translation": [1.70079118954, 0.0159456324149, 1.51095763913],
    "rotation": [0.4998015430569128, -0.5030316162024876, 0.4997798114386805, -0.49737083824542755],
    "camera_intrinsic": [[633.2086, 0.0, 408.1335], [0.0, 633.2086, 245.7535], [0.0, 0.0, 1.0]],
}

# nuScenes LIDAR_TOP calibration (scene-0061): about 0.94 m ahead of the rear axle, x axis to the right.
LIDAR_TOP_CALIB = {
    "token": "calib-lidar-top",
    "sensor_token": "sensor-lidar-top",
    "translation": [0.943713, 0.0, 1.84023],
    "rotation": [0.7077955119163518, -0.006492242056004365, 0.010646214713995808, -0.7063073142877817],
    "camera_intrinsic": [],
}
SENSORS = [{"token": "sensor-cam-front", "channel": "CAM_FRONT", "modality": "camera"},
           {"token": "sensor-lidar-top", "channel": "LIDAR_TOP", "modality": "lidar"}]


def _view(root: Path, stage: str, config: dict | None = None) -> ArtifactView:
    path = root / stage / f"demo-{stage}"
    path.mkdir(parents=True, exist_ok=True)
    return ArtifactView(stage, f"demo-{stage}", path, {"stage": stage, "config": config or {}})


def _lidar_calibration() -> tuple[np.ndarray, np.ndarray]:
    """``LIDAR_TOP_CALIB`` as (translation (3,), rotation (3, 3)), sensor -> ego."""
    from pyquaternion import Quaternion

    return np.asarray(LIDAR_TOP_CALIB["translation"]), Quaternion(LIDAR_TOP_CALIB["rotation"]).rotation_matrix


def _to_lidar(xyz: np.ndarray) -> np.ndarray:
    """t0 ego-frame points [..., 3] -> the t0 LIDAR_TOP frame (the demo world is flat: the ego never tilts)."""
    t, r = _lidar_calibration()
    return (np.asarray(xyz, np.float64) - t) @ r


def _clip_rows(rng: np.random.RandomState, subset: str, n: int, scene_prefix: str) -> list[dict]:
    rows = []
    for i in range(n):
        v = float(rng.uniform(0.0, 12.0))
        w = float(rng.choice([0.0, rng.uniform(-0.25, 0.25)]))
        a = float(rng.normal(0, 0.8))
        t_fut = 0.5 * np.arange(1, 7)
        fut = constant_velocity_yaw_rate(np.array([v]), np.array([w]))[0]
        fut[:, 0] += 0.5 * a * t_fut**2  # accelerate along x
        fut += rng.normal(0, 0.05, fut.shape)
        t_hist = -0.5 * np.arange(6, -1, -1)  # -3.0 … 0
        hist_x = v * t_hist  # constant speed in the past, straight along x
        hist_y = np.zeros(7)
        fut_yaw = w * t_fut
        lever, _ = _lidar_calibration()
        origin = np.stack([fut[:, 0] + np.cos(fut_yaw) * lever[0] - np.sin(fut_yaw) * lever[1],
                           fut[:, 1] + np.sin(fut_yaw) * lever[0] + np.cos(fut_yaw) * lever[1],
                           np.full(6, lever[2])], -1)  # each future LIDAR_TOP origin, t0 ego frame
        fut_lidar = _to_lidar(origin)
        # UniAD's point: 0.78 m down each future sensor's z axis (the sensor turns with the ego by fut_yaw)
        t_l, r_l = _lidar_calibration()
        down = np.stack([np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]) @ r_l @ [0, 0, -0.78]
                         for a in fut_yaw])
        fut_sdc = _to_lidar(origin + down)
        scene = f"{scene_prefix}-{i // 3:04d}"
        cid = f"{scene}/{subset}{i:03d}"
        rows.append({
            "clip_id": cid, "subset": subset, "scene_name": scene, "scene_token": f"tok-{scene}",
            "sample_token": f"{subset}{i:03d}", "t0_timestamp": 1_000_000 * i,
            "front_paths": [f"samples/CAM_FRONT/{subset}{i:03d}.png"] * 7,
            "hist_x": list(hist_x), "hist_y": list(hist_y), "hist_speed": [v] * 7,
            "fut_x": list(fut[:, 0]), "fut_y": list(fut[:, 1]),
            "fut_speed": [v + a * t for t in t_fut], "fut_valid": [True] * 6,
            "speed_mps": v, "speed_kmh": 3.6 * v, "accel_forward": a, "accel_left": v * w, "yaw_rate": w,
            "nav_command": "forward", "nav_x": None, "nav_y": None,
            "fut_yaw": list(fut_yaw), "fut_lidar_x": list(fut_lidar[:, 0]), "fut_lidar_y": list(fut_lidar[:, 1]),
            "fut_sdc_x": list(fut_sdc[:, 0]), "fut_sdc_y": list(fut_sdc[:, 1]),
            "lidar_translation": list(LIDAR_TOP_CALIB["translation"]), "lidar_rotation": list(LIDAR_TOP_CALIB["rotation"]),
        })
    return rows


def _render_front(path: Path, seed: int) -> None:
    from PIL import Image, ImageDraw

    w, h = 800, 450
    img = Image.new("RGB", (w, h), (150, 185, 220))
    d = ImageDraw.Draw(img)
    d.rectangle([0, h // 2 + 20, w, h], fill=(95, 110, 90))
    d.polygon([(w // 2 - 30, h // 2 + 20), (w // 2 + 30, h // 2 + 20), (w - 40, h), (40, h)], fill=(70, 70, 75))
    d.line([(w // 2, h // 2 + 22), (w // 2, h)], fill=(235, 235, 235), width=3)
    rng = np.random.RandomState(seed)
    x = int(rng.uniform(300, 480))
    d.rectangle([x, h // 2 + 5, x + 60, h // 2 + 45], fill=(160, 30, 30))
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)


def build_demo_artifacts(root: Path, n_test: int = 8, n_finetune: int = 60, k: int = 3, seed: int = 0,
                         kept_input_protocol: str = "paper_no_ego") -> dict[str, ArtifactView]:
    """Write the demo parents under ``root`` and return their views by stage name.

    The test clips get: a lead vehicle ahead in lane, a vehicle in the adjacent lane, a pedestrian on the
    kerb; KEPT predictions are the GT plus noise with one parse failure (clip 1).
    """
    root = Path(root)
    rng = np.random.RandomState(seed)
    clips = _view(root, "clips")
    test = pd.DataFrame(_clip_rows(rng, "test", n_test, "scene-t"))
    fine = pd.DataFrame(_clip_rows(rng, "finetune", n_finetune, "scene-f"))
    test.to_parquet(clips.path / "test.parquet", index=False)
    fine.to_parquet(clips.path / "finetune.parquet", index=False)

    agents = []
    for _, r in test.iterrows():
        for step in range(1, 7):
            t = 0.5 * step
            lead_x = 12.0 + r.speed_mps * 0.6 * t  # a slower lead car
            agents.append({"clip_id": r.clip_id, "step": step, "instance_token": "lead", "category": "vehicle.car",
                           "x": lead_x, "y": 0.0, "width": 1.9, "length": 4.6, "yaw": 0.0})
            agents.append({"clip_id": r.clip_id, "step": step, "instance_token": "adjacent", "category": "vehicle.truck",
                           "x": 4.0 + 8.0 * t, "y": 3.5, "width": 2.5, "length": 8.0, "yaw": 0.0})
            agents.append({"clip_id": r.clip_id, "step": step, "instance_token": "ped", "category": "human.pedestrian.adult",
                           "x": 15.0, "y": -5.0 + 0.6 * t, "width": 0.6, "length": 0.6, "yaw": 1.57})
    agents = pd.DataFrame(agents)
    agents["z"], agents["height"] = 0.8, 1.6
    centre = _to_lidar(agents[["x", "y", "z"]].to_numpy())
    axis = np.stack([np.cos(agents["yaw"]), np.sin(agents["yaw"]), np.zeros(len(agents))], -1) @ _lidar_calibration()[1]
    agents["lidar_x"], agents["lidar_y"], agents["lidar_yaw"] = centre[:, 0], centre[:, 1], np.arctan2(axis[:, 1], axis[:, 0])
    agents["level_x"], agents["level_y"], agents["level_yaw"] = agents["x"], agents["y"], agents["yaw"]  # flat world
    agents["yaw_diff"] = agents["yaw"]
    agents.to_parquet(clips.path / "eval_agents.parquet", index=False)

    retrieve = _view(root, "retrieve")
    rrows = []
    for _, r in test.iterrows():
        fx = np.asarray(r.fut_x)[None] * rng.uniform(0.7, 1.3, (k, 1))
        fy = np.asarray(r.fut_y)[None] + rng.normal(0, 0.4, (k, 6))
        rrows.append({"clip_id": r.clip_id, "neighbor_ids": [f"kb/{j}" for j in range(k)],
                      "neighbor_scores": list(np.linspace(0.9, 0.7, k)),
                      "neighbor_fut_x": fx.tolist(), "neighbor_fut_y": fy.tolist(),
                      "neighbor_fut_speed": np.zeros((k, 6)).tolist(), "latency_us": 14.0})
    pd.DataFrame(rrows).to_parquet(retrieve.path / "test.parquet", index=False)

    predict = _view(root, "predict", {"vlm": {"input_protocol": kept_input_protocol}, "predict": {"top_k": 2}})
    prows = []
    for i, r in test.iterrows():
        failed = i == 1
        px = None if failed else list(np.asarray(r.fut_x) + rng.normal(0, 0.3, 6) * np.arange(1, 7) / 3)
        py = None if failed else list(np.asarray(r.fut_y) + rng.normal(0, 0.2, 6))
        prows.append({"clip_id": r.clip_id, "raw_text": "{}" if failed else "{...}", "parsed": not failed,
                      "failure_reason": "json_decode" if failed else None, "pred_x": px, "pred_y": py,
                      "pred_speed": None if failed else [float(r.speed_mps)] * 6, "fallback_used": False,
                      "prompt_tokens": 900, "generated_tokens": 120, "latency_s": float(rng.uniform(0.5, 1.5))})
    pd.DataFrame(prows).to_parquet(predict.path / "predictions.parquet", index=False)

    dataset = _view(root, "dataset")
    version = "v1.0-demo"
    (dataset.path / "dataroot.json").write_text(json.dumps(
        {"dataroot": "nuscenes", "relative": True, "version": version, "source": "synthetic"}))
    dr = dataset.path / "nuscenes"
    (dr / version).mkdir(parents=True, exist_ok=True)
    sd = []
    for i, r in test.iterrows():
        _render_front(dr / r.front_paths[-1], seed + i)
        sd.append({"token": f"sd-{i}", "sample_token": r.sample_token, "calibrated_sensor_token": CAM_FRONT_CALIB["token"],
                   "filename": r.front_paths[-1], "is_key_frame": True})
        sd.append({"token": f"sd-lidar-{i}", "sample_token": r.sample_token, "calibrated_sensor_token": LIDAR_TOP_CALIB["token"],
                   "filename": f"samples/LIDAR_TOP/{r.sample_token}.pcd.bin", "is_key_frame": True})
    (dr / version / "sample_data.json").write_text(json.dumps(sd))
    (dr / version / "calibrated_sensor.json").write_text(json.dumps([CAM_FRONT_CALIB, LIDAR_TOP_CALIB]))
    (dr / version / "sensor.json").write_text(json.dumps(SENSORS))
    return {"clips": clips, "retrieve": retrieve, "predict": predict, "dataset": dataset}
