"""Generate the synthetic world: build, simulate and render every scene and write the nuScenes dataroot.

Layout of the dataroot (what ``nuscenes.nuscenes.NuScenes(version, dataroot)`` expects)::

    <dataroot>/<version>/{attribute,calibrated_sensor,...,visibility}.json   the 13 tables
    <dataroot>/<version>/synthetic_world.json                               splits + per-scene facts
    <dataroot>/samples/CAM_*/<log>__CAM_*__<timestamp>.jpg                  keyframe images
    <dataroot>/samples/LIDAR_TOP/<log>__LIDAR_TOP__<timestamp>.pcd.bin      keyframe point clouds
    <dataroot>/maps/<map token>.png                                         drivable-area masks (0.1 m/px)

Each scene is its own log and map (its roads exist only there), placed in positive global coordinates as
MapMask expects. Only keyframes (2 Hz) are written; every sample_data is a keyframe.
"""

from __future__ import annotations

import contextlib
import functools
import json
import multiprocessing
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from kept_lib.synthetic import agents as agents_mod
from kept_lib.synthetic import roads
from kept_lib.synthetic.config import SyntheticWorldConfig
from kept_lib.synthetic.render import Appearance, BoxSet, CameraRenderer, rain_layers
from kept_lib.synthetic.sensors import (
    CAMERA_CHANNELS, LIDAR_CHANNEL, LIDAR_TRANSLATION, box_visibility, camera_rig, cast_lidar, lidar_quaternion,
)
from kept_lib.synthetic.tables import make_token, static_tables, visibility_token, write_tables

KEYFRAME_US = 500_000  # 2 Hz
BASE_TIMESTAMP_US = 1_533_000_000_000_000  # 2018-07-31, the nuScenes collection period
MAP_RESOLUTION = 0.1  # m/px: the devkit's MapMask default
WORLD_JSON = "synthetic_world.json"
# The tables a scene adds records to (the others are static: categories, sensors, ...).
SCENE_TABLES = ("calibrated_sensor", "ego_pose", "instance", "log", "map", "sample", "sample_annotation",
                "sample_data", "scene")
ProgressFn = Callable[..., Iterable]

_SCENERY_GREY = (90, 90, 95)


@dataclass
class SceneWorld:
    """Everything about one simulated scene (before writing)."""

    index: int
    name: str
    rng_seed: tuple[int, int]
    layout: roads.RoadLayout
    traj: agents_mod.Trajectories
    look: Appearance
    palette: dict
    scenery: BoxSet
    light_heads: list[tuple[int, int, str]]  # per scenery box index of a signal head: (box, intersection, phase)
    mask: Image.Image
    description: str
    facts: dict


def _appearance(rng: np.random.Generator, cfg: SyntheticWorldConfig, start_heading: float) -> tuple[Appearance, dict]:
    u = rng.uniform()
    if u < cfg.night_fraction:
        lighting = "night"
    elif u < cfg.night_fraction + cfg.dusk_glare_fraction:
        lighting = "dusk"
    else:
        lighting = "day"
    weather = "rain" if rng.uniform() < cfg.rain_fraction else "clear"
    tint = rng.uniform(0.9, 1.1, size=3)
    palette = {
        "asphalt": (np.array([82, 82, 88]) * rng.uniform(0.85, 1.15)).astype(int),
        "sidewalk": (np.array([150, 148, 142]) * rng.uniform(0.9, 1.1)).astype(int),
        "grass": (np.array([72, 112, 52]) * tint).astype(int) if rng.uniform() < 0.7
        else (np.array([125, 118, 100]) * tint).astype(int),
        "white": np.array([235, 235, 230]),
        "yellow": np.array([225, 185, 40]),
    }
    if weather == "rain":
        palette = {k: (v * 0.75).astype(int) for k, v in palette.items()}
    palette = {k: tuple(int(c) for c in v) for k, v in palette.items()}
    if lighting == "day":
        elev, az = np.deg2rad(rng.uniform(30, 70)), rng.uniform(-np.pi, np.pi)
    elif lighting == "dusk":  # a low sun roughly ahead of the ego's start: glare in the front camera
        elev, az = np.deg2rad(rng.uniform(2, 8)), start_heading + np.deg2rad(rng.uniform(-35, 35))
    else:
        elev, az = np.deg2rad(-20), 0.0
    sun = np.array([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)])
    if lighting == "night":
        look = Appearance(lighting, weather, np.array([8.0, 10, 22]), np.array([25.0, 25, 40]),
                          np.array([18.0, 18, 28]), 140.0 if weather == "clear" else 70.0, 0.13, sun, 0.0, 0.0, True)
    else:
        zenith = np.array([70.0, 120, 200]) if weather == "clear" else np.array([120.0, 122, 128])
        horizon = np.array([185.0, 205, 230]) if weather == "clear" else np.array([165.0, 165, 168])
        if lighting == "dusk":
            zenith, horizon = np.array([90.0, 100, 160]), np.array([245.0, 170, 110])
        look = Appearance(lighting, weather, zenith, horizon, horizon.copy(),
                          450.0 if weather == "clear" else 110.0, 0.55, sun, 0.55 if weather == "clear" else 0.3,
                          (1.0 if lighting == "dusk" else 0.0) * (0.4 if weather == "rain" else 1.0), False)
    if weather == "rain" and cfg.render_images:
        look.rain_layers = rain_layers(rng, cfg.image_width, cfg.image_height)
    return look, palette


def _light_structures(layout: roads.RoadLayout) -> tuple[list[BoxSet], list[tuple[int, int, str]]]:
    """Pole, mast arm and signal head for every arm of every intersection (head faces the arm's traffic)."""
    sets, heads = [], []
    count = 0
    for ii, it in enumerate(layout.intersections):
        for arm, phase in zip(it.arm_directions(), it.arm_phases()):
            left = np.array([-arm[1], arm[0]])  # the arm's incoming lanes lie on this side
            base = it.center - arm * (roads.BOX_HALF + 1.5)
            yaw = float(np.arctan2(arm[1], arm[0]))
            pole = base + left * (roads.ROAD_HALF_WIDTH + 0.8)
            head = base + left * 3.5
            mast_mid = (pole + head) / 2
            mast_len = float(np.linalg.norm(pole - head))
            centres = np.array([[*pole, 0.0], [*mast_mid, 6.3], [*head, 5.0]])
            sizes = np.array([[0.3, 0.3, 6.5], [mast_len, 0.2, 0.2], [0.6, 0.5, 1.3]])
            yaws = np.array([yaw, yaw + np.pi / 2, yaw])
            colours = np.array([[70, 70, 72], [70, 70, 72], [25, 25, 25]])
            sets.append(BoxSet(centres, yaws, sizes, colours, np.full((3, 3), -1), np.zeros(3, int), np.zeros(3, bool),
                               np.full(3, -1)))
            heads.append((count + 2, ii, phase))
            count += 3
    return sets, heads


def _buildings_and_trees(rng: np.random.Generator, layout: roads.RoadLayout, mask: np.ndarray) -> BoxSet:
    """Static scenery beside the route, kept off the drivable area (checked on the map mask)."""
    route = layout.route
    density = rng.uniform(0.0, 1.0)
    centres, yaws, sizes, colours = [], [], [], []
    placed: list[tuple[np.ndarray, float]] = []
    h_mask = mask.shape[0]

    def on_road(points: np.ndarray) -> bool:
        col = (points[:, 0] / MAP_RESOLUTION).astype(int)
        row = (h_mask - points[:, 1] / MAP_RESOLUTION).astype(int)
        ok = (col >= 0) & (col < mask.shape[1]) & (row >= 0) & (row < h_mask)
        return bool(np.any(mask[row[ok], col[ok]] > 0))

    s = rng.uniform(0, 10)
    while s < route.length:
        for side in (1.0, -1.0):
            if rng.uniform() > 0.35 + 0.55 * density:
                continue
            tree = rng.uniform() < 0.45
            if tree:
                w = l = rng.uniform(1.8, 3.0)
                h = rng.uniform(4.0, 7.0)
                d = side * (roads.ROAD_HALF_WIDTH + roads.SIDEWALK_WIDTH + 1.2)
                colour = (np.array([40, 95, 40]) * rng.uniform(0.7, 1.2)).astype(int)
            else:
                w, l, h = rng.uniform(7, 14), rng.uniform(8, 22), rng.uniform(5, 20)
                d = side * (roads.ROAD_HALF_WIDTH + roads.SIDEWALK_WIDTH + rng.uniform(2.5, 7.0) + w / 2)
                base = [(170, 150, 130), (150, 150, 160), (190, 180, 160), (120, 90, 80), (200, 200, 205)]
                colour = (np.array(base[rng.integers(len(base))]) * rng.uniform(0.8, 1.1)).astype(int)
            x, y, hd = route.pose_at(np.array([s]), np.array([d]))
            centre = np.array([x[0], y[0]])
            c, sn = np.cos(hd[0]), np.sin(hd[0])
            foot = np.array([[a * l / 2, b * w / 2] for a in (-1, 0, 1) for b in (-1, 0, 1)])
            foot_world = centre + foot @ np.array([[c, sn], [-sn, c]])
            radius = 0.5 * float(np.hypot(w, l))
            if on_road(foot_world) or any(np.hypot(*(centre - pc)) < radius + pr + 1.0 for pc, pr in placed):
                continue
            placed.append((centre, radius))
            centres.append([x[0], y[0], 0.0])
            yaws.append(hd[0])
            sizes.append([w, l, h])
            colours.append(np.clip(colour, 0, 255))
        s += rng.uniform(10.0, 26.0)
    n = len(centres)
    return BoxSet(np.array(centres).reshape(n, 3), np.array(yaws).reshape(n), np.array(sizes).reshape(n, 3),
                  np.array(colours).reshape(n, 3), np.full((n, 3), -1), np.zeros(n, int), np.zeros(n, bool),
                  np.full(n, -1))


def _describe(layout: roads.RoadLayout, traj: agents_mod.Trajectories, look: Appearance) -> tuple[str, dict]:
    ego_end_s = layout.ego_start_s + float(np.sum(np.hypot(np.diff(traj.x[:, 0]), np.diff(traj.y[:, 0]))))
    ahead = [(k, a, b) for k, a, b in layout.pieces if b > layout.ego_start_s and a < ego_end_s + 30.0]
    road_parts = sorted({k.replace("_", " ") for k, _, _ in ahead if k != "straight"})
    roles = sorted({a.role for a in traj.agents if a.role not in ("traffic", "ego")})
    parts = [look.lighting, look.weather] + road_parts + [r.replace("_", " ") for r in roles] + traj.events
    facts = {
        "lighting": look.lighting,
        "weather": look.weather,
        "road": road_parts,
        "scenario_agents": roles,
        "ego_behaviours": traj.events,
        "n_intersections": len(layout.intersections),
        "ego_speed_min_mps": round(float(traj.speed[:, 0].min()), 3),
        "ego_speed_max_mps": round(float(traj.speed[:, 0].max()), 3),
        "ego_distance_m": round(ego_end_s - layout.ego_start_s, 3),
    }
    return ", ".join(parts), facts


def simulate_scene(cfg: SyntheticWorldConfig, index: int) -> tuple[np.random.Generator, roads.RoadLayout,
                                                                    agents_mod.Trajectories]:
    """Roads and traffic of scene ``index`` (deterministic in (cfg.seed, index)), without any rendering.

    Returns:
        The scene's generator (to continue drawing from), its layout in global coordinates, its trajectories.
    """
    rng = np.random.default_rng([cfg.seed, index])
    duration = (cfg.scene_keyframes - 1) * KEYFRAME_US / 1e6
    style = {
        "p_intersection": rng.uniform(0.1, 0.6),
        "p_curve": rng.uniform(0.1, 0.5),
        "p_turn": rng.uniform(0.3, 0.8),
        "max_intersections": int(rng.integers(0, 4)),
    }
    layout = roads.build_layout(rng, forward_length=15.0 * duration + 140.0, style=style)
    lo, _ = roads.layout_bounds(layout, margin=roads.ROAD_HALF_WIDTH + roads.SIDEWALK_WIDTH + 40.0)
    # positive global coordinates, like nuScenes (and as MapMask's origin at the bottom-left needs)
    roads.shift_layout(layout, np.round(-lo, 3))
    agent_list = agents_mod.spawn_agents(layout, rng, cfg.agent_density, duration)
    traj = agents_mod.simulate(layout, agent_list, cfg.scene_keyframes)
    return rng, layout, traj


def build_scene(cfg: SyntheticWorldConfig, index: int) -> SceneWorld:
    """Build and simulate scene ``index`` of the world (deterministic in (cfg.seed, index))."""
    rng, layout, traj = simulate_scene(cfg, index)
    look, palette = _appearance(rng, cfg, float(layout.route.heading[int(layout.ego_start_s / roads.PATH_STEP)]))
    mask = roads.rasterise_drivable_mask(layout, MAP_RESOLUTION)
    scenery_sets, heads = _light_structures(layout)
    buildings = _buildings_and_trees(rng, layout, np.asarray(mask))
    scenery = BoxSet.concat([*scenery_sets, buildings]) if scenery_sets else buildings
    description, facts = _describe(layout, traj, look)
    return SceneWorld(index, f"scene-{index + 1:04d}", (cfg.seed, index), layout, traj, look, palette, scenery,
                      heads, mask, description, facts)


_LAMP = {roads.GREEN: (40, 255, 90), roads.YELLOW: (255, 200, 0), roads.RED: (255, 25, 20)}


def keyframe_boxes(scene: SceneWorld, k: int) -> BoxSet:
    """Every box to draw at keyframe ``k``: the agents (ids = agent index) and the scenery with lit signals."""
    traj = scene.traj
    idx = np.arange(1, len(traj.agents))  # the ego is not drawn (the cameras sit on it)
    agents = [traj.agents[i] for i in idx]
    n = len(idx)
    size = np.array([a.size for a in agents]).reshape(n, 3)
    agent_boxes = BoxSet(
        centre=np.stack([traj.x[k, idx], traj.y[k, idx], np.zeros(n)], axis=1),
        yaw=traj.yaw[k, idx],
        size=size,
        colour=np.array([a.colour for a in agents]).reshape(n, 3),
        lamp=np.full((n, 3), -1),
        lights=np.array([a.kind in ("car", "truck", "bus", "motorcycle") for a in agents], dtype=int),
        # brake lamps: decelerating, or standing with the brake held (a stopped car, not a parked one);
        # the stalled obstacle shows its hazard lights
        braking=(traj.accel[k, idx] < -0.8)
        | ((traj.speed[k, idx] < 0.3) & np.array([not a.parked and not a.static for a in agents], bool))
        | np.array([a.static and a.role == "obstacle" for a in agents], bool),
        ids=idx.copy(),
    )
    scenery = scene.scenery
    lamp = scenery.lamp.copy()
    for box, inter, phase in scene.light_heads:
        lamp[box] = _LAMP[traj.lights[k][inter][phase]]
    scenery = BoxSet(scenery.centre, scenery.yaw, scenery.size, scenery.colour, lamp, scenery.lights,
                     scenery.braking, scenery.ids)
    return BoxSet.concat([agent_boxes, scenery])


def _quat_yaw(yaw: float) -> list[float]:
    """[w, x, y, z] of a rotation by ``yaw`` about z (pyquaternion's element order), rounded for the table."""
    return [round(float(np.cos(yaw / 2)), 8), 0.0, 0.0, round(float(np.sin(yaw / 2)), 8)]


def _yaw_of(q: list[float]) -> float:
    """The yaw the devkit reads back from a z-rotation quaternion (what the renderer must draw)."""
    return float(2.0 * np.arctan2(q[3], q[0]))


def _attribute(agent: agents_mod.Agent, speed: float) -> list[str]:
    if agent.kind in agents_mod.HUMAN_KINDS:
        return ["pedestrian.moving" if speed > 0.2 else "pedestrian.standing"]
    if agent.kind == "bicycle":
        return ["cycle.with_rider"]
    if agent.kind == "cone":
        return []
    names = ["vehicle.moving" if speed > 0.3 else ("vehicle.parked" if agent.parked else "vehicle.stopped")]
    if agent.kind == "motorcycle":
        names.append("cycle.with_rider")
    return names


class _WorldWriter:
    """Accumulates table records scene by scene and writes the sensor files."""

    def __init__(self, cfg: SyntheticWorldConfig, out_dir: Path):
        self.cfg = cfg
        self.out_dir = out_dir
        seed = cfg.seed
        channels = [(c, "camera") for c in CAMERA_CHANNELS] + [(LIDAR_CHANNEL, "lidar")]
        self.tables = static_tables(seed, channels)
        for name in SCENE_TABLES:
            self.tables[name] = []
        self.sensor_token = {r["channel"]: r["token"] for r in self.tables["sensor"]}
        self.category_token = {r["name"]: r["token"] for r in self.tables["category"]}
        self.attribute_token = {r["name"]: r["token"] for r in self.tables["attribute"]}
        self.cameras = camera_rig(cfg.image_width, cfg.image_height)
        self.renderers = [CameraRenderer(c) for c in self.cameras] if cfg.render_images else []
        if cfg.render_images:
            for ch in (*CAMERA_CHANNELS, LIDAR_CHANNEL):
                (out_dir / "samples" / ch).mkdir(parents=True, exist_ok=True)
        (out_dir / "maps").mkdir(parents=True, exist_ok=True)
        self.n_files = 0
        self._ground: roads.GroundRaster | None = None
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
        channels = [*CAMERA_CHANNELS, LIDAR_CHANNEL]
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


def ground_texture(scene: SceneWorld, cfg: SyntheticWorldConfig) -> roads.GroundRaster:
    """The scene's ground texture at a resolution that matches the image size."""
    res = 0.25 if cfg.image_width <= 480 else 0.1
    rng = np.random.default_rng([cfg.seed, scene.index, 1])
    return roads.rasterise_ground(scene.layout, scene.palette, res, margin=roads.ROAD_HALF_WIDTH + 40.0, rng=rng)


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
    writer = _WorldWriter(cfg, out_dir)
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
    writer = _WorldWriter(cfg, out_dir)  # the static tables, and the folders before any worker writes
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
