"""One scene of the synthetic world, built and simulated before anything is written: its roads and
traffic (``simulate_scene``), its look (lighting, weather, palette), its scenery (signal structures,
buildings and trees kept off the drivable area), its drivable-area mask and description, and the boxes to
draw at each keyframe. Deterministic in ``(cfg.seed, index)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image

from kept_lib.synthetic import roads
from kept_lib.synthetic.agents import spawn_agents
from kept_lib.synthetic.config import SyntheticWorldConfig
from kept_lib.synthetic.ground import GroundRaster, rasterise_drivable_mask, rasterise_ground
from kept_lib.synthetic.render import Appearance, BoxSet, rain_layers
from kept_lib.synthetic.traffic import Trajectories, simulate

KEYFRAME_US = 500_000  # 2 Hz
MAP_RESOLUTION = 0.1  # m/px: the devkit's MapMask default


@dataclass
class SceneWorld:
    """Everything about one simulated scene (before writing)."""

    index: int
    name: str
    rng_seed: tuple[int, int]
    layout: roads.RoadLayout
    traj: Trajectories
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


def _describe(layout: roads.RoadLayout, traj: Trajectories, look: Appearance) -> tuple[str, dict]:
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
                                                                    Trajectories]:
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
    agent_list = spawn_agents(layout, rng, cfg.agent_density, duration)
    traj = simulate(layout, agent_list, cfg.scene_keyframes)
    return rng, layout, traj


def build_scene(cfg: SyntheticWorldConfig, index: int) -> SceneWorld:
    """Build and simulate scene ``index`` of the world (deterministic in (cfg.seed, index))."""
    rng, layout, traj = simulate_scene(cfg, index)
    look, palette = _appearance(rng, cfg, float(layout.route.heading[int(layout.ego_start_s / roads.PATH_STEP)]))
    mask = rasterise_drivable_mask(layout, MAP_RESOLUTION)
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


def ground_texture(scene: SceneWorld, cfg: SyntheticWorldConfig) -> GroundRaster:
    """The scene's ground texture at a resolution that matches the image size."""
    res = 0.25 if cfg.image_width <= 480 else 0.1
    rng = np.random.default_rng([cfg.seed, scene.index, 1])
    return rasterise_ground(scene.layout, scene.palette, res, margin=roads.ROAD_HALF_WIDTH + 40.0, rng=rng)
