"""Agents of a synthetic scene: their kinds (nuScenes category and size), their fixed properties and IDM
parameters, and where a scene places them (the ego, the scenario agents, background traffic, parked cars
and pedestrians). ``kept_lib.synthetic.traffic`` moves them.

Every moving agent follows a :class:`~kept_lib.synthetic.roads.Path` at a lateral offset.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kept_lib.synthetic import roads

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
