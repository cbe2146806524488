"""Road layout of one synthetic scene: the ego's route, intersections and traffic lights.

A scene's road network is the route the ego drives (a centreline built from straight pieces, curves and
intersections, where it goes straight or turns), plus at each intersection the crossing road and the
straight-ahead stub. Every road has two 3.5 m lanes per direction (right-hand traffic), a 2.5 m
parking/bike strip and a 3 m sidewalk on each side. Agents move along :class:`Path` objects (the route,
the route driven backwards by oncoming traffic, and the crossing roads) at a lateral offset ``d``
(metres, positive to the left of the path's direction).

``kept_lib.synthetic.ground`` paints the layout into the ground texture and the drivable-area mask.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

LANE_WIDTH = 3.5  # m
INNER_LANE = -1.75  # lateral offset of the inner (left) lane centre of a path's direction, m
OUTER_LANE = -5.25  # lateral offset of the outer (right) lane centre, m
LANE_CENTRES = (INNER_LANE, OUTER_LANE)
EDGE_LINE = 7.0  # solid edge line between the outer lane and the parking/bike strip, m
ROAD_HALF_WIDTH = 9.5  # asphalt half width: 2 lanes + 2.5 m parking/bike strip, m
SIDEWALK_WIDTH = 3.0  # m
PARKING_OFFSET = -8.3  # lateral offset of parked cars (in the strip), m
CYCLIST_OFFSET = -6.3  # cyclists ride in the right part of the outer lane, m
SIDEWALK_OFFSET = -(ROAD_HALF_WIDTH + SIDEWALK_WIDTH / 2)  # pedestrians walk here, m
BOX_HALF = 12.0  # half size of an intersection box = turn radius of the road centreline, m
ARM_LENGTH = 70.0  # length of a crossing road arm drawn beyond the intersection centre, m
PATH_STEP = 0.5  # sampling step of every path, m
BACK_LENGTH = 70.0  # route length behind the ego's start (what the rear cameras see), m
STOP_LINE_GAP = 1.0  # stop line distance before the box edge, m

# Light phases: 'R' = the route's axis (the ego's approach and the opposite one), 'C' = the crossing road.
GREEN, YELLOW, RED = "green", "yellow", "red"
YELLOW_S = 3.0
ALL_RED_S = 1.5


@dataclass
class StopLine:
    """A stop line on a path: where an agent of that path waits while its light is not green."""

    s: float  # arc length of the line along the path, m
    intersection: int  # index into RoadLayout.intersections
    phase: str  # 'R' or 'C'


@dataclass
class Path:
    """A drivable polyline sampled every PATH_STEP metres; agents move along it at a lateral offset."""

    name: str
    xy: np.ndarray  # (N, 2) global m
    heading: np.ndarray  # (N,) rad, unwrapped (continuous), so linear interpolation is valid
    curvature: np.ndarray  # (N,) 1/m, positive = turning left
    stops: list[StopLine] = field(default_factory=list)

    @property
    def length(self) -> float:
        return (len(self.xy) - 1) * PATH_STEP

    def _interp(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pos = np.clip(np.asarray(s, dtype=np.float64) / PATH_STEP, 0.0, len(self.xy) - 1.000001)
        i = pos.astype(np.int64)
        frac = pos - i
        return i, frac, pos

    def pose_at(self, s: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Global x, y and heading of points at arc length ``s`` and lateral offset ``d`` (arrays)."""
        i, frac, _ = self._interp(s)
        xy = self.xy[i] * (1 - frac)[..., None] + self.xy[i + 1] * frac[..., None]
        h = self.heading[i] * (1 - frac) + self.heading[i + 1] * frac
        d = np.asarray(d, dtype=np.float64)
        x = xy[..., 0] - np.sin(h) * d
        y = xy[..., 1] + np.cos(h) * d
        return x, y, h

    def curvature_at(self, s: np.ndarray) -> np.ndarray:
        i, _, _ = self._interp(s)
        return self.curvature[i]

    def next_stop(self, s_front: float) -> StopLine | None:
        """The first stop line at or ahead of arc length ``s_front`` (the agent's front bumper)."""
        for stop in self.stops:
            if stop.s >= s_front - 0.5:
                return stop
        return None


@dataclass
class Intersection:
    """A four-arm signalised intersection on the route."""

    center: np.ndarray  # (2,) global m
    heading_in: float  # heading of the route arriving at it, rad
    turn: str  # 'straight', 'left' or 'right': what the route does here
    route_s_in: float  # route arc length where it enters the box
    route_s_out: float  # route arc length where it leaves the box
    cycle_s: float  # light cycle length, s
    green_r_s: float  # green time of the route axis, s
    green_c_s: float  # green time of the crossing road, s
    offset_s: float  # phase offset: cycle position at scene time 0, s

    def light(self, phase: str, t: float) -> str:
        """State of the lights of ``phase`` ('R' or 'C') at scene time ``t`` seconds."""
        tau = (t + self.offset_s) % self.cycle_s
        start = 0.0 if phase == "R" else self.green_r_s + YELLOW_S + ALL_RED_S
        green = self.green_r_s if phase == "R" else self.green_c_s
        rel = (tau - start) % self.cycle_s
        if rel < green:
            return GREEN
        if rel < green + YELLOW_S:
            return YELLOW
        return RED

    def arm_directions(self) -> list[np.ndarray]:
        """Unit vectors from the centre out along the four arms (route-in side first, counter-clockwise)."""
        h = self.heading_in
        return [np.array([np.cos(h + a), np.sin(h + a)]) for a in (np.pi, -np.pi / 2, 0.0, np.pi / 2)]

    @staticmethod
    def arm_phases() -> tuple[str, str, str, str]:
        """Light phase of each arm of :meth:`arm_directions`."""
        return ("R", "C", "R", "C")


@dataclass
class RoadLayout:
    """Everything static about a scene's roads."""

    route: Path
    reverse: Path  # the route driven backwards (oncoming traffic)
    cross_paths: list[Path]  # two per intersection (both directions of the crossing road)
    intersections: list[Intersection]
    ribbons: list[Path]  # centrelines of every road piece to draw (route, crossing roads, stubs)
    ego_start_s: float  # route arc length where the ego starts
    pieces: list[tuple[str, float, float]]  # (kind, start s, end s) along the route, for descriptions

    def all_paths(self) -> list[Path]:
        return [self.route, self.reverse, *self.cross_paths]

    def intersection_ranges(self) -> list[tuple[float, float]]:
        return [(it.route_s_in, it.route_s_out) for it in self.intersections]


def _integrate(curvature: np.ndarray, start_xy: np.ndarray, start_heading: float):
    """Positions and headings of a path given its curvature every PATH_STEP (midpoint rule)."""
    heading = start_heading + np.concatenate([[0.0], np.cumsum(curvature[:-1] * PATH_STEP)])
    mid = heading[:-1] + 0.5 * curvature[:-1] * PATH_STEP
    steps = np.stack([np.cos(mid), np.sin(mid)], axis=1) * PATH_STEP
    xy = start_xy + np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
    return xy, heading


def _straight_path(name: str, start: np.ndarray, heading: float, length: float) -> Path:
    n = int(round(length / PATH_STEP)) + 1
    s = np.arange(n) * PATH_STEP
    xy = start + s[:, None] * np.array([np.cos(heading), np.sin(heading)])
    return Path(name, xy, np.full(n, heading), np.zeros(n))


def _reverse(path: Path, name: str) -> Path:
    return Path(name, path.xy[::-1].copy(), (path.heading[::-1] + np.pi).copy(), -path.curvature[::-1].copy())


def _self_overlaps(xy: np.ndarray) -> bool:
    """Whether the route comes back near itself (it would draw roads on top of each other)."""
    coarse = xy[:: int(5 / PATH_STEP)]
    diff = coarse[:, None, :] - coarse[None, :, :]
    dist = np.hypot(diff[..., 0], diff[..., 1])
    idx = np.arange(len(coarse))
    far_along = np.abs(idx[:, None] - idx[None, :]) * 5.0 > 80.0
    return bool(np.any(dist[far_along] < 2 * ROAD_HALF_WIDTH + 2 * SIDEWALK_WIDTH + 25.0))


def build_layout(rng: np.random.Generator, forward_length: float, style: dict) -> RoadLayout:
    """Draw a random route with curves and intersections and build its paths.

    Args:
        rng: the scene's generator.
        forward_length: route length needed ahead of the ego's start (its travel plus camera range), m.
        style: per-scene probabilities {'p_curve', 'p_intersection', 'p_turn'} and 'max_intersections'.

    Returns:
        The scene's layout, in a local frame (the caller shifts it into positive global coordinates).
    """
    for _attempt in range(40):
        kinds: list[tuple[str, float, float]] = []  # (kind, length, curvature)
        first_straight = BACK_LENGTH + rng.uniform(5.0, 40.0)
        kinds.append(("straight", first_straight, 0.0))
        total = first_straight
        n_inter = 0
        while total < BACK_LENGTH + forward_length:
            u = rng.uniform()
            if u < style["p_intersection"] and n_inter < style["max_intersections"]:
                if kinds[-1][0] != "straight" or kinds[-1][1] < 30.0:
                    kinds.append(("straight", rng.uniform(30.0, 50.0), 0.0))
                if rng.uniform() < style["p_turn"]:
                    sign = 1.0 if rng.uniform() < 0.5 else -1.0
                    kinds.append(("turn_left" if sign > 0 else "turn_right", BOX_HALF * np.pi / 2, sign / BOX_HALF))
                else:
                    kinds.append(("through", 2 * BOX_HALF, 0.0))
                kinds.append(("straight", rng.uniform(30.0, 60.0), 0.0))
                n_inter += 1
            elif u < style["p_intersection"] + style["p_curve"]:
                radius = rng.uniform(35.0, 150.0)
                angle = np.deg2rad(rng.uniform(25.0, 90.0))
                sign = 1.0 if rng.uniform() < 0.5 else -1.0
                kinds.append(("curve_left" if sign > 0 else "curve_right", radius * angle, sign / radius))
                kinds.append(("straight", rng.uniform(15.0, 40.0), 0.0))
            else:
                kinds.append(("straight", rng.uniform(30.0, 100.0), 0.0))
            total = sum(k[1] for k in kinds)
        counts = [max(1, int(round(length / PATH_STEP))) for _, length, _ in kinds]
        curvature = np.concatenate([np.full(c, k) for c, (_, _, k) in zip(counts, kinds)] + [[0.0]])
        heading0 = rng.uniform(-np.pi, np.pi)
        xy, heading = _integrate(curvature, np.zeros(2), heading0)
        if not _self_overlaps(xy):
            break
    # (after 40 tries the last route is kept: overlapping roads look odd but break nothing)

    route = Path("route", xy, heading, curvature)
    starts = np.concatenate([[0], np.cumsum(counts)]) * PATH_STEP
    pieces = [(k[0], float(starts[i]), float(starts[i + 1])) for i, k in enumerate(kinds)]
    ribbons = [route]
    intersections: list[Intersection] = []
    cross_paths: list[Path] = []
    for kind, s_in, s_out in pieces:
        if kind not in ("through", "turn_left", "turn_right"):
            continue
        i_in = int(round(s_in / PATH_STEP))
        h_in = float(heading[i_in])
        fwd = np.array([np.cos(h_in), np.sin(h_in)])
        center = xy[i_in] + BOX_HALF * fwd
        green_r, green_c = rng.uniform(7.0, 13.0), rng.uniform(7.0, 13.0)
        cycle = green_r + green_c + 2 * (YELLOW_S + ALL_RED_S)
        inter = Intersection(
            center=center,
            heading_in=h_in,
            turn={"through": "straight", "turn_left": "left", "turn_right": "right"}[kind],
            route_s_in=s_in,
            route_s_out=s_out,
            cycle_s=cycle,
            green_r_s=green_r,
            green_c_s=green_c,
            offset_s=rng.uniform(0.0, cycle),
        )
        index = len(intersections)
        intersections.append(inter)
        left = np.array([-fwd[1], fwd[0]])
        # The crossing road, both directions; where the route turns it is the route's exit arm.
        for sign in (1.0, -1.0):
            direction = sign * left
            h = float(np.arctan2(direction[1], direction[0]))
            path = _straight_path(f"cross{index}{'+' if sign > 0 else '-'}", center - ARM_LENGTH * direction, h,
                                  2 * ARM_LENGTH)
            path.stops.append(StopLine(ARM_LENGTH - BOX_HALF - STOP_LINE_GAP, index, "C"))
            cross_paths.append(path)
        ribbons.append(cross_paths[-2])
        if kind != "through":
            ribbons.append(_straight_path(f"stub{index}", center, h_in, ARM_LENGTH))
        route.stops.append(StopLine(s_in - STOP_LINE_GAP, index, "R"))
    reverse = _reverse(route, "reverse")
    length = route.length
    # Lights are per arm: the route's entry arm and the arm opposite it show phase 'R', the two crossing
    # arms phase 'C'. Oncoming traffic enters through the route's exit arm, which is a crossing arm where
    # the route turns.
    reverse.stops = sorted(
        (StopLine(length - it.route_s_out - STOP_LINE_GAP, i, "R" if it.turn == "straight" else "C")
         for i, it in enumerate(intersections)),
        key=lambda st: st.s,
    )
    return RoadLayout(route, reverse, cross_paths, intersections, ribbons, BACK_LENGTH, pieces)


def shift_layout(layout: RoadLayout, offset: np.ndarray) -> None:
    """Translate the whole layout by ``offset`` (2,) metres, in place."""
    seen: set[int] = set()
    for path in [*layout.all_paths(), *layout.ribbons]:
        if id(path) in seen:
            continue
        seen.add(id(path))
        path.xy = path.xy + offset
    for inter in layout.intersections:
        inter.center = inter.center + offset


def layout_bounds(layout: RoadLayout, margin: float) -> tuple[np.ndarray, np.ndarray]:
    pts = np.concatenate([p.xy for p in layout.ribbons])
    return pts.min(axis=0) - margin, pts.max(axis=0) + margin
