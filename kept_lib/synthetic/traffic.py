"""The traffic simulation of a synthetic scene: it moves the agents (the ego included) and keeps their
states at the 2 Hz keyframes.

Vehicles and cyclists use the Intelligent Driver Model (IDM, Treiber et al. 2000) against the nearest agent
ahead in their corridor and against the stop line of a light that is red (or yellow, if they can still
stop). Their desired speed is capped by the curvature ahead (lateral acceleration limit with anticipatory
braking), so curves and turns slow them before they reach them. Some lead vehicles have a scheduled braking
event; parked and stalled vehicles and cones stand still; pedestrians walk along the sidewalks at their own
pace.

The ego runs the same IDM with its own parameters plus one more behaviour: it changes lane around a slow or
stationary vehicle ahead when the other lane is free (and not near an intersection).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kept_lib.synthetic import roads
from kept_lib.synthetic.agents import HUMAN_KINDS, VEHICLE_KINDS, Agent

DT = 0.1  # simulation step, s (5 steps per 2 Hz keyframe)
STEPS_PER_KEYFRAME = 5
LATERAL_ACCEL = 2.5  # comfortable lateral acceleration in curves, m/s^2
ANTICIPATION_DECEL = 1.5  # deceleration used to slow down before a curve, m/s^2
MAX_DECEL = 8.0  # physical braking limit, m/s^2
LANE_CHANGE_S = 4.0  # duration of a lane change, s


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
