"""Agents of a synthetic scene and the traffic simulation that moves them (the ego included).

Every moving agent follows a :class:`~kept_lib.synthetic.roads.Path` at a lateral offset. Vehicles and
cyclists use the Intelligent Driver Model (IDM, Treiber et al. 2000) against the nearest agent ahead in
their corridor and against the stop line of a light that is red (or yellow, if they can still stop). Their
desired speed is capped by the curvature ahead (lateral acceleration limit with anticipatory braking), so
curves and turns slow them before they reach them. Some lead vehicles have a scheduled braking event;
parked and stalled vehicles and cones stand still; pedestrians walk along the sidewalks at their own pace.

The ego runs the same IDM with its own parameters plus one more behaviour: it changes lane around a slow or
stationary vehicle ahead when the other lane is free (and not near an intersection).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kept_lib.synthetic import roads

DT = 0.1  # simulation step, s (5 steps per 2 Hz keyframe)
STEPS_PER_KEYFRAME = 5
LATERAL_ACCEL = 2.5  # comfortable lateral acceleration in curves, m/s^2
ANTICIPATION_DECEL = 1.5  # deceleration used to slow down before a curve, m/s^2
MAX_DECEL = 8.0  # physical braking limit, m/s^2
LANE_CHANGE_S = 4.0  # duration of a lane change, s

# kind -> (nuScenes category, mean size (w, l, h) in m)
KINDS: dict[str, tuple[str, tuple[float, float, float]]] = {
    "car": ("vehicle.car", (1.95, 4.6, 1.7)),
    "truck": ("vehicle.truck", (2.5, 7.5, 3.2)),
    "bus": ("vehicle.bus.rigid", (2.9, 11.5, 3.4)),
    "motorcycle": ("vehicle.motorcycle", (0.8, 2.1, 1.5)),
    "bicycle": ("vehicle.bicycle", (0.6, 1.75, 1.3)),
    "pedestrian": ("human.pedestrian.adult", (0.67, 0.73, 1.75)),
    "child": ("human.pedestrian.child", (0.5, 0.5, 1.3)),
    "cone": ("movable_object.trafficcone", (0.41, 0.41, 1.0)),
}
VEHICLE_KINDS = ("car", "truck", "bus", "motorcycle")
CYCLE_KINDS = ("bicycle", "motorcycle")
HUMAN_KINDS = ("pedestrian", "child")

_VEHICLE_COLOURS = [(200, 30, 30), (30, 60, 170), (235, 235, 235), (25, 25, 25), (130, 130, 140),
                    (200, 170, 40), (40, 120, 60), (110, 40, 110), (90, 60, 40), (180, 90, 20)]
_CLOTHES = [(50, 50, 130), (140, 30, 30), (40, 90, 40), (200, 180, 60), (60, 60, 60), (220, 220, 220)]


@dataclass
class Agent:
    """One agent's fixed properties and its IDM parameters."""

    kind: str
    size: tuple[float, float, float]  # (w, l, h) m, nuScenes order
    colour: tuple[int, int, int]
    path: int  # index into RoadLayout.all_paths()
    s: float  # initial arc length of the box centre, m
    d: float  # lateral offset, m
    v: float  # initial speed, m/s
    v0: float  # desired speed, m/s (0 = stationary)
    static: bool = False  # never moves (parked car, stalled car, cone, standing pedestrian)
    parked: bool = False  # attribute vehicle.parked (else vehicle.stopped when still)
    a_max: float = 1.5  # IDM maximum acceleration, m/s^2
    b_comf: float = 2.0  # IDM comfortable deceleration, m/s^2
    headway: float = 1.4  # IDM time headway T, s
    gap_min: float = 2.0  # IDM jam distance s0, m
    brake_event: tuple[float, float, float] | None = None  # (start s, duration s, decel m/s^2)
    is_ego: bool = False
    role: str = "traffic"  # what the scenario placed it for (lead_brakes, obstacle, ...), for descriptions

    @property
    def category(self) -> str:
        return KINDS[self.kind][0]


@dataclass
class Trajectories:
    """Keyframe states of every agent (index 0 is the ego) from the simulation.

    Arrays are (K, N): K keyframes, N agents.
    """

    agents: list[Agent]
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    ego_lane_offset: np.ndarray  # (K,) ego lateral offset on the route, m
    lights: list[dict[int, dict[str, str]]] = field(default_factory=list)  # per keyframe: {inter: {phase: state}}
    events: list[str] = field(default_factory=list)  # behaviours the ego showed (for the scene description)


def _jitter_size(rng: np.random.Generator, kind: str) -> tuple[float, float, float]:
    w, l, h = KINDS[kind][1]
    k = rng.uniform(0.92, 1.08, size=3)
    return (round(w * k[0], 3), round(l * k[1], 3), round(h * k[2], 3))


class _Spawner:
    """Places agents without overlapping the ones already placed."""

    def __init__(self, layout: roads.RoadLayout, rng: np.random.Generator):
        self.layout = layout
        self.paths = layout.all_paths()
        self.rng = rng
        self.agents: list[Agent] = []
        self._xy: list[np.ndarray] = []
        self._radius: list[float] = []

    def in_box(self, path: int, s: float, margin: float) -> bool:
        """Whether arc length s of a path is inside (or within margin of) an intersection box."""
        p = self.paths[path]
        x, y, _ = p.pose_at(np.array([s]), np.array([0.0]))
        for it in self.layout.intersections:
            if np.hypot(x[0] - it.center[0], y[0] - it.center[1]) < roads.BOX_HALF * 1.42 + margin:
                return True
        return False

    def try_add(self, agent: Agent, clearance: float = 2.0, allow_box: bool = False) -> bool:
        p = self.paths[agent.path]
        if not 2.0 < agent.s < p.length - 2.0:
            return False
        if not allow_box and self.in_box(agent.path, agent.s, 3.0):
            return False
        x, y, _ = p.pose_at(np.array([agent.s]), np.array([agent.d]))
        xy = np.array([x[0], y[0]])
        radius = 0.5 * float(np.hypot(agent.size[0], agent.size[1]))
        need = clearance + (agent.v * 1.2 if agent.kind in VEHICLE_KINDS + CYCLE_KINDS else 0.0)
        for other_xy, other_r in zip(self._xy, self._radius):
            if np.hypot(*(xy - other_xy)) < radius + other_r + need:
                return False
        self.agents.append(agent)
        self._xy.append(xy)
        self._radius.append(radius)
        return True


def _vehicle(rng: np.random.Generator, kind: str, path: int, s: float, d: float, v0: float, **kw) -> Agent:
    return Agent(kind=kind, size=_jitter_size(rng, kind), colour=_VEHICLE_COLOURS[rng.integers(len(_VEHICLE_COLOURS))],
                 path=path, s=s, d=d, v=kw.pop("v", v0), v0=v0, a_max=rng.uniform(1.0, 2.2),
                 headway=rng.uniform(1.1, 1.7), **kw)


def spawn_agents(layout: roads.RoadLayout, rng: np.random.Generator, density: float, duration: float) -> list[Agent]:
    """Place the ego and the scenario agents (lead that brakes, slow/stalled obstacle, cyclist), then the
    background traffic, parked cars and pedestrians.

    Args:
        layout: the scene's roads.
        rng: the scene's generator.
        density: multiplier on background agents per 100 m.
        duration: scene length in seconds (pedestrians are placed so they do not walk into a box).

    Returns:
        The agents; index 0 is the ego.
    """
    sp = _Spawner(layout, rng)
    route, reverse = 0, 1
    ego_lane = roads.OUTER_LANE if rng.uniform() < 0.6 else roads.INNER_LANE
    ego_v0 = rng.uniform(6.0, 15.0)
    ego_v = 0.0 if rng.uniform() < 0.2 else ego_v0 * rng.uniform(0.3, 1.0)
    ego = Agent(kind="car", size=(1.73, 4.08, 1.56), colour=(0, 0, 0), path=route, s=layout.ego_start_s,
                d=ego_lane, v=ego_v, v0=ego_v0, a_max=rng.uniform(1.2, 2.5), headway=rng.uniform(1.0, 1.6),
                is_ego=True, role="ego")
    sp.try_add(ego, allow_box=True)

    if rng.uniform() < 0.35:  # a lead vehicle that will brake (to a stop) and go again
        gap = rng.uniform(10.0, 22.0) + ego_v * 1.0
        lead = _vehicle(rng, "car", route, ego.s + gap, ego_lane, ego_v0 * rng.uniform(0.8, 1.0), v=ego_v,
                        brake_event=(rng.uniform(2.0, 12.0), rng.uniform(1.5, 6.0), rng.uniform(2.5, 5.0)),
                        role="lead_brakes")
        sp.try_add(lead, clearance=1.0)
    if rng.uniform() < 0.3:  # something slow or stalled in the ego's lane: a reason to change lane
        ahead = ego.s + rng.uniform(35.0, 90.0)
        if rng.uniform() < 0.5:
            stalled = _vehicle(rng, "car", route, ahead, ego_lane, 0.0, v=0.0, static=True, role="obstacle")
            if sp.try_add(stalled):
                for k, back in enumerate((3.0, 6.0)):
                    cone = Agent(kind="cone", size=KINDS["cone"][1], colour=(255, 110, 0), path=route,
                                 s=ahead - stalled.size[1] / 2 - back, d=ego_lane + 0.6 * (k - 0.5), v=0.0,
                                 v0=0.0, static=True, role="obstacle")
                    sp.try_add(cone, clearance=0.2)
        else:
            kind = "bus" if rng.uniform() < 0.5 else "truck"
            v0 = rng.uniform(2.0, 4.5)
            sp.try_add(_vehicle(rng, kind, route, ahead, ego_lane, v0, role="obstacle"))
    if rng.uniform() < 0.25:  # a cyclist ahead in the outer lane
        v0 = rng.uniform(3.0, 6.0)
        sp.try_add(Agent(kind="bicycle", size=_jitter_size(rng, "bicycle"), colour=_CLOTHES[rng.integers(6)],
                         path=route, s=ego.s + rng.uniform(20.0, 70.0), d=roads.CYCLIST_OFFSET, v=v0, v0=v0,
                         a_max=1.0, role="cyclist"))

    paths = layout.all_paths()
    # Background traffic on every path and lane.
    for pi, path in enumerate(paths):
        per_100m = (0.7 if pi == route else 1.0) * density * rng.uniform(0.4, 1.6)
        for lane in roads.LANE_CENTRES:
            n = rng.poisson(per_100m * path.length / 100.0)
            for _ in range(n):
                kind = rng.choice(["car", "car", "car", "car", "truck", "bus", "motorcycle"])
                v0 = rng.uniform(5.0, 14.0) if kind != "bus" else rng.uniform(5.0, 10.0)
                s = rng.uniform(0.0, path.length)
                sp.try_add(_vehicle(rng, str(kind), pi, s, lane, v0, v=v0 * rng.uniform(0.5, 1.0)))
        if rng.uniform() < 0.3 * density:
            v0 = rng.uniform(3.0, 6.0)
            sp.try_add(Agent(kind="bicycle", size=_jitter_size(rng, "bicycle"), colour=_CLOTHES[rng.integers(6)],
                             path=pi, s=rng.uniform(0.0, path.length), d=roads.CYCLIST_OFFSET, v=v0, v0=v0,
                             a_max=1.0))
    # Parked cars along the route's both sides (the reverse path's right side is the route's left side).
    for pi in (route, reverse):
        n = rng.poisson(2.0 * density * paths[pi].length / 100.0)
        for _ in range(n):
            sp.try_add(_vehicle(rng, "car", pi, rng.uniform(0.0, paths[pi].length), roads.PARKING_OFFSET, 0.0,
                                v=0.0, static=True, parked=True), clearance=1.0, allow_box=False)
    # Pedestrians on the sidewalks of every road; walkers start where they will not reach a box.
    for pi, path in enumerate(paths):
        n = rng.poisson(3.0 * density * path.length / 100.0)
        for _ in range(n):
            kind = "child" if rng.uniform() < 0.12 else "pedestrian"
            walking = rng.uniform() < 0.7
            v0 = rng.uniform(0.9, 1.7) if walking else 0.0
            s = rng.uniform(0.0, path.length)
            if walking and any(sp.in_box(pi, s + f * v0 * duration, 2.0) for f in (0.5, 1.0)):
                continue
            sp.try_add(Agent(kind=kind, size=_jitter_size(rng, kind), colour=_CLOTHES[rng.integers(6)], path=pi,
                             s=s, d=roads.SIDEWALK_OFFSET + rng.uniform(-0.8, 0.8), v=v0, v0=v0, static=not walking),
                       clearance=0.3)
    return sp.agents


def _allowed_speed_profiles(paths: list[roads.Path]) -> dict[tuple[int, float], np.ndarray]:
    """Per (path, lane offset): the highest speed at each sample from which a vehicle can slow down with
    ANTICIPATION_DECEL to respect every later curvature limit: v(s)^2 = min_{s'>=s} v_lim(s')^2 + 2 b (s'-s)."""
    profiles = {}
    for pi, path in enumerate(paths):
        s = np.arange(len(path.xy)) * roads.PATH_STEP
        for d in (*roads.LANE_CENTRES, roads.CYCLIST_OFFSET):
            kappa = np.abs(path.curvature / np.maximum(1.0 - path.curvature * d, 0.1))
            v_lim_sq = np.where(kappa > 1e-6, LATERAL_ACCEL / np.maximum(kappa, 1e-6), 1e4)
            cost = v_lim_sq + 2 * ANTICIPATION_DECEL * s
            v_sq = np.minimum.accumulate(cost[::-1])[::-1] - 2 * ANTICIPATION_DECEL * s
            profiles[(pi, d)] = np.sqrt(np.clip(v_sq, 0.0, None))
    return profiles


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def simulate(layout: roads.RoadLayout, agents: list[Agent], n_keyframes: int) -> Trajectories:
    """Run the traffic simulation and keep the states at the 2 Hz keyframes.

    Args:
        layout: the scene's roads.
        agents: from :func:`spawn_agents` (index 0 is the ego).
        n_keyframes: keyframes to record; the simulation runs (n_keyframes - 1) * 0.5 s.

    Returns:
        The keyframe states of every agent.
    """
    paths = layout.all_paths()
    n = len(agents)
    path_of = np.array([a.path for a in agents])
    s = np.array([a.s for a in agents], dtype=np.float64)
    d = np.array([a.d for a in agents], dtype=np.float64)
    v = np.array([a.v for a in agents], dtype=np.float64)
    v0 = np.array([a.v0 for a in agents])
    width = np.array([a.size[0] for a in agents])
    length = np.array([a.size[1] for a in agents])
    static = np.array([a.static for a in agents])
    is_human = np.array([a.kind in HUMAN_KINDS for a in agents])
    drives = ~static & ~is_human  # agents that run the IDM
    a_max = np.array([a.a_max for a in agents])
    b_comf = np.array([a.b_comf for a in agents])
    headway = np.array([a.headway for a in agents])
    gap_min = np.array([a.gap_min for a in agents])
    length_route = paths[0].length
    turns = [(it.route_s_in, it.route_s_out) for it in layout.intersections if it.turn != "straight"]
    turn_ranges = {0: turns, 1: [(length_route - b, length_route - a) for a, b in turns]}
    margin = np.full(n, 0.6)
    margin[0] = 1.0
    profiles = _allowed_speed_profiles(paths)
    lane_keys = [min((*roads.LANE_CENTRES, roads.CYCLIST_OFFSET), key=lambda o: abs(o - a.d)) for a in agents]
    # Only vehicles that are themselves slow or still by intent make the ego change lanes.
    slow_by_intent = np.array([(a.static and a.kind in VEHICLE_KINDS + ("cone",)) or (0 < a.v0 < 5.0)
                               for a in agents])
    ego_v0 = agents[0].v0

    lane_change: dict | None = None
    events: set[str] = set()
    n_steps = (n_keyframes - 1) * STEPS_PER_KEYFRAME + 1
    K = n_keyframes
    out = {k: np.zeros((K, n)) for k in ("x", "y", "yaw", "speed", "accel")}
    ego_offset = np.zeros(K)
    lights: list[dict[int, dict[str, str]]] = []
    accel = np.zeros(n)
    prev_ego_heading = None
    ego_heading_total = 0.0

    for step in range(n_steps):
        t = step * DT
        # --- world poses
        x = np.zeros(n)
        y = np.zeros(n)
        h = np.zeros(n)
        for pi, path in enumerate(paths):
            idx = np.flatnonzero(path_of == pi)
            if len(idx):
                x[idx], y[idx], h[idx] = path.pose_at(s[idx], d[idx])
        if lane_change is not None and v[0] > 0.1:
            # heading of the ego while it drifts sideways: path heading plus the slope of its offset
            tau = (t - lane_change["t0"]) / LANE_CHANGE_S
            if 0.0 <= tau <= 1.0:
                dd_dt = (lane_change["to"] - lane_change["from"]) * np.pi / (2 * LANE_CHANGE_S) * np.sin(np.pi * tau)
                h[0] += np.arctan2(dd_dt, v[0])
        if step % STEPS_PER_KEYFRAME == 0:
            k = step // STEPS_PER_KEYFRAME
            out["x"][k], out["y"][k], out["yaw"][k] = x, y, _wrap(h)
            out["speed"][k], out["accel"][k] = v, accel
            ego_offset[k] = d[0]
            lights.append({i: {ph: it.light(ph, t) for ph in ("R", "C")} for i, it in enumerate(layout.intersections)})
            if prev_ego_heading is not None:
                ego_heading_total += float(_wrap(np.array(h[0] - prev_ego_heading)))
            prev_ego_heading = h[0]
        if step == n_steps - 1:
            break

        # --- leaders: nearest agent ahead inside each agent's corridor
        fwd = np.stack([np.cos(h), np.sin(h)], axis=1)
        rel_x = x[None, :] - x[:, None]
        rel_y = y[None, :] - y[:, None]
        dx = rel_x * fwd[:, None, 0] + rel_y * fwd[:, None, 1]
        dy = -rel_x * fwd[:, None, 1] + rel_y * fwd[:, None, 0]
        same = path_of[:, None] == path_of[None, :]
        dx = np.where(same, s[None, :] - s[:, None], dx)
        dy = np.where(same, d[None, :] - d[:, None], dy)
        dh = np.abs(_wrap(h[None, :] - h[:, None]))
        near = same | (np.hypot(rel_x, rel_y) < 40.0)
        # lateral clearance that still counts as "in my way": wider for the ego, whose box turns a little
        # while it changes lanes, so it keeps following a slow vehicle until it is clear of it
        corridor = (width[:, None] + width[None, :]) / 2 + margin[:, None]
        # Through a turn long boxes sweep across the next lane (off-tracking): there, anyone ahead on the
        # same path is in the way, so vehicles turn single file instead of side by side.
        in_turn = np.zeros(n, dtype=bool)
        for pi, ranges in turn_ranges.items():
            on = path_of == pi
            for a, b in ranges:
                in_turn |= on & (s + length / 2 > a - 6.0) & (s - length / 2 < b + 6.0)
        corridor = np.where(same & (in_turn[:, None] | in_turn[None, :]), 2 * roads.LANE_WIDTH - 0.5, corridor)
        cand = near & (dx > 0) & (np.abs(dy) < corridor) & ((dh < 0.9) | (v[None, :] < 0.3)) & (dx < 120.0)
        np.fill_diagonal(cand, False)
        gap = np.where(cand, dx - (length[:, None] + length[None, :]) / 2, np.inf)
        leader = np.argmin(gap, axis=1)
        lead_gap = gap[np.arange(n), leader]
        lead_v = np.where(np.isfinite(lead_gap), v[leader] * np.cos(dh[np.arange(n), leader]), 0.0)

        # --- red lights act as a standing obstacle at the stop line
        for i in np.flatnonzero(drives):
            path = paths[path_of[i]]
            front = s[i] + length[i] / 2
            stop = path.next_stop(front)
            if stop is None:
                continue
            state = layout.intersections[stop.intersection].light(stop.phase, t)
            dist = stop.s - front
            if dist > 80.0 or state == roads.GREEN:
                continue
            if state == roads.YELLOW and dist < v[i] ** 2 / (2 * 3.5) + 1.0:
                continue  # too close to stop comfortably: go through on yellow
            if dist < lead_gap[i]:
                lead_gap[i], lead_v[i] = max(dist, 0.0), 0.0
                if i == 0:
                    events.add("waits at a red light" if v[0] < 0.5 else "slows for a light")

        # --- IDM
        allowed = np.array([profiles[(path_of[i], lane_keys[i])][min(int(s[i] / roads.PATH_STEP),
                            len(paths[path_of[i]].xy) - 1)] for i in range(n)])
        v_des = np.maximum(np.minimum(v0, allowed), 0.1)
        free = 1.0 - (v / v_des) ** 4
        dv = v - lead_v
        s_star = gap_min + np.maximum(0.0, v * headway + v * dv / (2 * np.sqrt(a_max * b_comf)))
        inter = np.where(np.isfinite(lead_gap), (s_star / np.maximum(lead_gap, 0.1)) ** 2, 0.0)
        accel = np.clip(a_max * (free - inter), -MAX_DECEL, a_max)
        for i, agent in enumerate(agents):
            if agent.brake_event is not None:
                start, dur, decel = agent.brake_event
                if start <= t < start + dur:
                    accel[i] = min(accel[i], -decel if v[i] > 0 else 0.0)
        accel = np.where(drives, accel, 0.0)
        accel = np.where(is_human, 0.0, accel)
        v_new = np.maximum(0.0, v + accel * DT)
        accel = (v_new - v) / DT  # the acceleration actually applied (0 once stopped)
        s = s + 0.5 * (v + v_new) * DT
        v = np.where(is_human & ~static, v0, v_new)

        # --- ego lane change around a slow or stationary vehicle
        if lane_change is None:
            lead = leader[0]
            route_ranges = layout.intersection_ranges()
            near_box = any(a - 25.0 < s[0] < b + 5.0 for a, b in route_ranges)
            if (np.isfinite(gap[0, lead]) and gap[0, lead] < 45.0 and slow_by_intent[lead]
                    and v0[lead] < 0.6 * ego_v0 and not near_box):
                target = roads.INNER_LANE if d[0] < (roads.INNER_LANE + roads.OUTER_LANE) / 2 else roads.OUTER_LANE
                on_route = (path_of == 0) & (np.abs(d - target) < 1.6)
                on_route[0] = False
                ds = s - s[0]
                free_lane = not np.any(on_route & (ds > -15.0) & (ds < 25.0))
                if free_lane:
                    lane_change = {"t0": t, "from": d[0], "to": target}
                    events.add("changes lane around a slow vehicle" if not static[lead]
                               else "changes lane around a stopped vehicle")
        if lane_change is not None:
            tau = min(1.0, (t + DT - lane_change["t0"]) / LANE_CHANGE_S)
            d[0] = lane_change["from"] + (lane_change["to"] - lane_change["from"]) * (1 - np.cos(np.pi * tau)) / 2
            lane_keys[0] = min(roads.LANE_CENTRES, key=lambda o: abs(o - d[0]))

    speed = out["speed"][:, 0]
    if speed.max() - speed.min() < 1.0:
        events.add("cruises")
    if np.any(np.diff(speed) > 0.5):
        events.add("accelerates")
    if np.any(out["accel"][:, 0] < -1.5):
        events.add("brakes")
    moved = speed > 1.0
    if np.any(moved) and np.any(speed[np.argmax(moved):] < 0.3):
        events.add("stops")
    if abs(ego_heading_total) > np.deg2rad(20):
        events.add(f"turns {'left' if ego_heading_total > 0 else 'right'} ({np.rad2deg(ego_heading_total):.0f} deg)")
    return Trajectories(agents=agents, x=out["x"], y=out["y"], yaw=out["yaw"], speed=out["speed"],
                        accel=out["accel"], ego_lane_offset=ego_offset, lights=lights, events=sorted(events))
