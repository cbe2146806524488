"""Writing scenes into a nuScenes dataroot: the table records of each scene and its sensor files.

Layout of the dataroot (what ``nuscenes.nuscenes.NuScenes(version, dataroot)`` expects)::

    <dataroot>/<version>/{attribute,calibrated_sensor,...,visibility}.json   the 13 tables
    <dataroot>/samples/CAM_*/<log>__CAM_*__<timestamp>.jpg                  keyframe images
    <dataroot>/samples/LIDAR_TOP/<log>__LIDAR_TOP__<timestamp>.pcd.bin      keyframe point clouds
    <dataroot>/maps/<map token>.png                                         drivable-area masks (0.1 m/px)

Each scene is its own log and map (its roads exist only there), placed in positive global coordinates as
MapMask expects. Only keyframes (2 Hz) are written; every sample_data is a keyframe.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from kept_lib.dataset.constants import LIDAR_CHANNEL, SURROUND_CAMERAS
from kept_lib.synthetic import roads
from kept_lib.synthetic.agents import HUMAN_KINDS, Agent
from kept_lib.synthetic.config import SyntheticWorldConfig
from kept_lib.synthetic.ground import GroundRaster
from kept_lib.synthetic.render import CameraRenderer
from kept_lib.synthetic.scene import KEYFRAME_US, SceneWorld, ground_texture, keyframe_boxes
from kept_lib.synthetic.sensors import LIDAR_TRANSLATION, box_visibility, camera_rig, cast_lidar, lidar_quaternion
from kept_lib.synthetic.tables import make_token, static_tables, visibility_token

BASE_TIMESTAMP_US = 1_533_000_000_000_000  # 2018-07-31, the nuScenes collection period
# The tables a scene adds records to (the others are static: categories, sensors, ...).
SCENE_TABLES = ("calibrated_sensor", "ego_pose", "instance", "log", "map", "sample", "sample_annotation",
                "sample_data", "scene")


def _quat_yaw(yaw: float) -> list[float]:
    """[w, x, y, z] of a rotation by ``yaw`` about z (pyquaternion's element order), rounded for the table."""
    return [round(float(np.cos(yaw / 2)), 8), 0.0, 0.0, round(float(np.sin(yaw / 2)), 8)]


def _yaw_of(q: list[float]) -> float:
    """The yaw the devkit reads back from a z-rotation quaternion (what the renderer must draw)."""
    return float(2.0 * np.arctan2(q[3], q[0]))


def _attribute(agent: Agent, speed: float) -> list[str]:
    if agent.kind in HUMAN_KINDS:
        return ["pedestrian.moving" if speed > 0.2 else "pedestrian.standing"]
    if agent.kind == "bicycle":
        return ["cycle.with_rider"]
    if agent.kind == "cone":
        return []
    names = ["vehicle.moving" if speed > 0.3 else ("vehicle.parked" if agent.parked else "vehicle.stopped")]
    if agent.kind == "motorcycle":
        names.append("cycle.with_rider")
    return names


class WorldWriter:
    """Accumulates table records scene by scene and writes the sensor files."""

    def __init__(self, cfg: SyntheticWorldConfig, out_dir: Path):
        self.cfg = cfg
        self.out_dir = out_dir
        seed = cfg.seed
        channels = [(c, "camera") for c in SURROUND_CAMERAS] + [(LIDAR_CHANNEL, "lidar")]
        self.tables = static_tables(seed, channels)
        for name in SCENE_TABLES:
            self.tables[name] = []
        self.sensor_token = {r["channel"]: r["token"] for r in self.tables["sensor"]}
        self.category_token = {r["name"]: r["token"] for r in self.tables["category"]}
        self.attribute_token = {r["name"]: r["token"] for r in self.tables["attribute"]}
        self.cameras = camera_rig(cfg.image_width, cfg.image_height)
        self.renderers = [CameraRenderer(c) for c in self.cameras] if cfg.render_images else []
        if cfg.render_images:
            for ch in (*SURROUND_CAMERAS, LIDAR_CHANNEL):
                (out_dir / "samples" / ch).mkdir(parents=True, exist_ok=True)
        (out_dir / "maps").mkdir(parents=True, exist_ok=True)
        self.n_files = 0
        self._ground: GroundRaster | None = None
        self._ground_of = -1

    def tok(self, *parts) -> str:
        return make_token(self.cfg.seed, *parts)

    def add_scene(self, scene: SceneWorld) -> None:
        cfg, t = self.cfg, self.tables
        i = scene.index
        log_token, map_token, scene_token = self.tok("log", i), self.tok("map", i), self.tok("scene", i)
        t0 = BASE_TIMESTAMP_US + i * 3_600_000_000  # scenes an hour apart
        logfile = f"synth{cfg.seed}-{time.strftime('%Y-%m-%d-%H-%M-%S', time.gmtime(t0 / 1e6))}+0000"
        t["log"].append({"token": log_token, "logfile": logfile, "vehicle": "synth-ego",
                         "date_captured": time.strftime("%Y-%m-%d", time.gmtime(t0 / 1e6)),
                         "location": f"synthetic-{scene.look.lighting}-{scene.look.weather}"})
        map_file = f"maps/{map_token}.png"
        scene.mask.save(self.out_dir / map_file, optimize=False, compress_level=1)
        t["map"].append({"token": map_token, "log_tokens": [log_token], "category": "semantic_prior",
                         "filename": map_file})
        calib = {}
        for cam in self.cameras:
            calib[cam.channel] = self.tok("calibrated_sensor", i, cam.channel)
            t["calibrated_sensor"].append({
                "token": calib[cam.channel], "sensor_token": self.sensor_token[cam.channel],
                "translation": [float(v) for v in cam.translation], "rotation": cam.quaternion,
                "camera_intrinsic": cam.intrinsic.tolist()})
        calib[LIDAR_CHANNEL] = self.tok("calibrated_sensor", i, LIDAR_CHANNEL)
        t["calibrated_sensor"].append({"token": calib[LIDAR_CHANNEL], "sensor_token": self.sensor_token[LIDAR_CHANNEL],
                                       "translation": list(LIDAR_TRANSLATION), "rotation": lidar_quaternion(),
                                       "camera_intrinsic": []})

        traj = scene.traj
        n_k = cfg.scene_keyframes
        sample_tokens = [self.tok("sample", i, k) for k in range(n_k)]
        channels = [*SURROUND_CAMERAS, LIDAR_CHANNEL]
        sd_tokens = {ch: [self.tok("sample_data", i, ch, k) for k in range(n_k)] for ch in channels}
        ann_by_agent: dict[int, list[dict]] = {}
        for k in range(n_k):
            ts = t0 + k * KEYFRAME_US
            t["sample"].append({"token": sample_tokens[k], "timestamp": ts, "scene_token": scene_token,
                                "prev": sample_tokens[k - 1] if k else "",
                                "next": sample_tokens[k + 1] if k + 1 < n_k else ""})
            ego_xy = np.array([round(float(traj.x[k, 0]), 4), round(float(traj.y[k, 0]), 4)])
            ego_q = _quat_yaw(traj.yaw[k, 0])
            ego_yaw = _yaw_of(ego_q)
            for ch in channels:
                is_cam = ch != LIDAR_CHANNEL
                fname = f"samples/{ch}/{logfile}__{ch}__{ts}.{'jpg' if is_cam else 'pcd.bin'}"
                # nuScenes gives every sample_data its own ego_pose, with the same token
                t["ego_pose"].append({"token": sd_tokens[ch][k], "timestamp": ts, "rotation": ego_q,
                                      "translation": [float(ego_xy[0]), float(ego_xy[1]), 0.0]})
                t["sample_data"].append({
                    "token": sd_tokens[ch][k], "sample_token": sample_tokens[k], "ego_pose_token": sd_tokens[ch][k],
                    "calibrated_sensor_token": calib[ch], "timestamp": ts, "fileformat": "jpg" if is_cam else "pcd",
                    "is_key_frame": True, "height": cfg.image_height if is_cam else 0,
                    "width": cfg.image_width if is_cam else 0, "filename": fname,
                    "prev": sd_tokens[ch][k - 1] if k else "", "next": sd_tokens[ch][k + 1] if k + 1 < n_k else ""})
            self._keyframe(scene, k, sample_tokens[k], ego_xy, ego_yaw, ts, logfile, ann_by_agent)

        for agent_idx, anns in sorted(ann_by_agent.items()):
            inst = self.tok("instance", i, agent_idx)
            for j, ann in enumerate(anns):
                ann["instance_token"] = inst
                ann["prev"] = anns[j - 1]["token"] if j else ""
                ann["next"] = anns[j + 1]["token"] if j + 1 < len(anns) else ""
            t["sample_annotation"].extend(anns)
            t["instance"].append({"token": inst, "category_token": self.category_token[traj.agents[agent_idx].category],
                                  "nbr_annotations": len(anns), "first_annotation_token": anns[0]["token"],
                                  "last_annotation_token": anns[-1]["token"]})
        t["scene"].append({"token": scene_token, "log_token": log_token, "nbr_samples": n_k,
                           "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1],
                           "name": scene.name, "description": scene.description})

    def _keyframe(self, scene: SceneWorld, k: int, sample_token: str, ego_xy: np.ndarray, ego_yaw: float, ts: int,
                  logfile: str, ann_by_agent: dict[int, list[dict]]) -> None:
        cfg, traj = self.cfg, scene.traj
        n = len(traj.agents)
        agent_idx = np.arange(1, n)
        # round exactly as the table stores it, so the renderer draws what the devkit reads back
        ax = np.round(traj.x[k, agent_idx], 4)
        ay = np.round(traj.y[k, agent_idx], 4)
        aq = [_quat_yaw(y) for y in traj.yaw[k, agent_idx]]
        ayaw = np.array([_yaw_of(q) for q in aq]).reshape(len(agent_idx))
        sizes = np.array([traj.agents[a].size for a in agent_idx]).reshape(len(agent_idx), 3)
        # occluders and lidar targets in the ego frame: agents near the ego plus nearby scenery
        c, s = np.cos(ego_yaw), np.sin(ego_yaw)
        rel_x, rel_y = ax - ego_xy[0], ay - ego_xy[1]
        dist = np.hypot(rel_x, rel_y)
        near = dist < roads.ARM_LENGTH + 10.0
        sc = scene.scenery
        srel_x, srel_y = sc.centre[:, 0] - ego_xy[0], sc.centre[:, 1] - ego_xy[1]
        s_near = (np.hypot(srel_x, srel_y) < roads.ARM_LENGTH + 30.0) & (sc.centre[:, 2] == 0.0)

        def to_ego(rx, ry, yaw, size):
            return np.stack([c * rx + s * ry, -s * rx + c * ry, yaw - ego_yaw, size[:, 0], size[:, 1], size[:, 2]], axis=1)

        boxes_ego = np.concatenate([to_ego(rel_x[near], rel_y[near], ayaw[near], sizes[near]),
                                    to_ego(srel_x[s_near], srel_y[s_near], sc.yaw[s_near], sc.size[s_near])])
        points, hits = cast_lidar(boxes_ego, cfg.lidar_rings, cfg.lidar_azimuth_steps)
        visible = box_visibility(boxes_ego)
        near_idx = np.flatnonzero(near)
        for j, local in enumerate(near_idx):
            if dist[local] > cfg.annotation_radius_m:
                continue
            a = int(agent_idx[local])
            agent = traj.agents[a]
            token = self.tok("sample_annotation", scene.index, a, k)
            ann_by_agent.setdefault(a, []).append({
                "token": token, "sample_token": sample_token, "instance_token": "",
                "visibility_token": visibility_token(float(visible[j])),
                "attribute_tokens": [self.attribute_token[n_] for n_ in _attribute(agent, float(traj.speed[k, a]))],
                "translation": [float(ax[local]), float(ay[local]), round(agent.size[2] / 2, 4)],
                "size": [float(v) for v in agent.size], "rotation": aq[local], "prev": "", "next": "",
                "num_lidar_pts": int(hits[j]), "num_radar_pts": 0})
        if not cfg.render_images:
            return
        points.tofile(self.out_dir / f"samples/{LIDAR_CHANNEL}/{logfile}__{LIDAR_CHANNEL}__{ts}.pcd.bin")
        boxes = keyframe_boxes(scene, k)
        boxes.centre[: len(agent_idx), 0] = ax
        boxes.centre[: len(agent_idx), 1] = ay
        boxes.yaw[: len(agent_idx)] = ayaw
        if self._ground_of != scene.index:  # one texture per scene, built when its first frame is drawn
            self._ground, self._ground_of = ground_texture(scene, cfg), scene.index
        ground = self._ground
        grass = np.array(scene.palette["grass"], dtype=np.float32)
        for renderer in self.renderers:
            image, _ = renderer.render(ego_xy, ego_yaw, ground, grass, boxes, scene.look, frame_index=k)
            ch = renderer.camera.channel
            image.save(self.out_dir / f"samples/{ch}/{logfile}__{ch}__{ts}.jpg", quality=cfg.jpeg_quality)
        self.n_files += len(self.renderers) + 1
