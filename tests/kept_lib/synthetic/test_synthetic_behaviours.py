"""The ego controller shows the advertised behaviours over a demo-sized world, and traffic is physical."""

from __future__ import annotations

import numpy as np
import pytest

from kept_lib.synthetic import SyntheticWorldConfig
from kept_lib.synthetic.agents import KINDS
from kept_lib.synthetic.scene import simulate_scene

pytestmark = pytest.mark.slow  # a demo-sized world (40 scenes) simulated once per module


@pytest.fixture(scope="module")
def demo_scenes():
    cfg = SyntheticWorldConfig.demo().model_copy(update={"render_images": False})
    return [simulate_scene(cfg, i)[1:] for i in range(cfg.n_scenes)]


def _heading_change(yaw: np.ndarray) -> float:
    return float(np.sum((np.diff(yaw) + np.pi) % (2 * np.pi) - np.pi))


def test_ego_motion_is_diverse(demo_scenes):
    stops = turns = lane_changes = curves = brakes = fast = 0
    final_speeds = []
    for layout, traj in demo_scenes:
        speed = traj.speed[:, 0]
        moved = np.flatnonzero(speed > 1.0)
        if len(moved) and np.any(speed[moved[0]:] < 0.3):
            stops += 1
        change = abs(_heading_change(traj.yaw[:, 0]))
        turns += change > np.deg2rad(60)
        curves += np.deg2rad(15) < change <= np.deg2rad(60)
        lane_changes += np.ptp(traj.ego_lane_offset) > 3.0
        brakes += traj.accel[:, 0].min() < -2.0
        fast += speed.max() > 12.0
        final_speeds.append(speed[-1])
        assert speed.max() <= 15.5 and speed.min() >= 0.0
    n = len(demo_scenes)
    assert stops >= 2 and turns >= 2 and curves >= 3 and lane_changes >= 2 and brakes >= 5 and fast >= 3, \
        dict(stops=stops, turns=turns, curves=curves, lane_changes=lane_changes, brakes=brakes, fast=fast)
    # not one behaviour everywhere: the 3 s future is not trivial to guess
    assert stops < n / 2 and turns < n / 2 and np.std(final_speeds) > 2.0


def test_ego_never_overlaps_an_agent(demo_scenes):
    from shapely.geometry import Polygon

    def rect(x, y, yaw, w, l):
        c, s = np.cos(yaw), np.sin(yaw)
        pts = [(x + c * a * l / 2 - s * b * w / 2, y + s * a * l / 2 + c * b * w / 2)
               for a, b in ((1, 1), (1, -1), (-1, -1), (-1, 1))]
        return Polygon(pts)

    for layout, traj in demo_scenes:
        ego = traj.agents[0]
        for k in range(traj.x.shape[0]):
            d = np.hypot(traj.x[k, 1:] - traj.x[k, 0], traj.y[k, 1:] - traj.y[k, 0])
            ego_rect = rect(traj.x[k, 0], traj.y[k, 0], traj.yaw[k, 0], ego.size[0], ego.size[1])
            for j in np.flatnonzero(d < 10.0) + 1:
                a = traj.agents[j]
                other = rect(traj.x[k, j], traj.y[k, j], traj.yaw[k, j], a.size[0], a.size[1])
                assert ego_rect.intersection(other).area < 0.05, (k, a.kind, a.role)


def test_agents_use_nuscenes_categories_and_move_by_their_rules(demo_scenes):
    kinds = set()
    for _, traj in demo_scenes:
        for j, agent in enumerate(traj.agents[1:], start=1):
            kinds.add(agent.kind)
            assert agent.category == KINDS[agent.kind][0]
            if agent.static:
                assert np.ptp(traj.x[:, j]) == 0 and np.ptp(traj.y[:, j]) == 0
        assert np.all(np.abs(traj.accel) <= 8.0 + 1e-9)
    assert {"car", "truck", "bus", "bicycle", "pedestrian"} <= kinds
