"""The LiDAR-frame conversion of exported trajectories: geometry and exact round trip."""

import numpy as np
from pyquaternion import Quaternion

from _demo_artifacts import LIDAR_TOP_CALIB
from kept_lib.evaluation.planner_frames import ego_to_lidar, lidar_to_ego

T = 0.5 * np.arange(1, 7)


def _arc(v: float, w: float) -> tuple[np.ndarray, np.ndarray]:
    """(6, 2) rear-axle points of a constant speed / yaw-rate arc and (6,) headings."""
    psi = w * T
    if abs(w) < 1e-9:
        return np.stack([v * T, 0 * T], -1), psi
    return np.stack([v / w * np.sin(psi), v / w * (1 - np.cos(psi))], -1), psi


def test_straight_driving_is_forward_along_lidar_y():
    """Ideal rig (LiDAR d ahead, x to the right): the future LiDAR origin is d ahead of the rear axle,
    so in the t0 LiDAR frame (origin d ahead too) a straight path keeps its distances, along +y."""
    rot = Quaternion(axis=[0, 0, 1], degrees=-90).rotation_matrix
    p, _ = _arc(10.0, 0.0)
    q = ego_to_lidar(p, np.array([0.95, 0.0, 1.8]), rot)
    np.testing.assert_allclose(q, np.stack([0 * T, 10.0 * T], -1), atol=1e-12)
    creep = np.tile([0.3, 0.4], (6, 1))  # 0.3 m ahead, 0.4 m left: too short a chord to turn the heading
    np.testing.assert_allclose(ego_to_lidar(creep, np.array([0.95, 0.0, 1.8]), rot), np.tile([-0.4, 0.3], (6, 1)),
                               atol=1e-12)  # x right = -y left, y forward = x


def test_turning_uses_the_future_heading():
    """On an arc the LiDAR origin swings with the heading; the chord estimate is within d * dpsi / 2."""
    t, rot = np.asarray(LIDAR_TOP_CALIB["translation"]), Quaternion(LIDAR_TOP_CALIB["rotation"]).rotation_matrix
    p, psi = _arc(8.0, 0.4)
    origin = p + np.stack([np.cos(psi), np.sin(psi)], -1) * t[0]  # lever arm (d, 0) rotated by the true heading
    truth = (rot.T[:2, :2] @ (origin - t[:2]).T).T
    q = ego_to_lidar(p, t, rot)
    err = np.abs(q - truth).max()
    assert err <= t[0] * 0.4 * 0.5 / 2 + 1e-3  # d * (yaw change per step) / 2
    shifted_only = (rot.T[:2, :2] @ p.T).T  # the constant-shift approximation (planning-metrics §1.2)
    assert np.abs(shifted_only - truth).max() > 3 * err


def test_round_trip_is_exact_on_random_paths():
    t, rot = np.asarray(LIDAR_TOP_CALIB["translation"]), Quaternion(LIDAR_TOP_CALIB["rotation"]).rotation_matrix
    rng = np.random.RandomState(0)
    worst = 0.0
    for i in range(500):
        p, _ = _arc(rng.uniform(0, 15), rng.uniform(-0.6, 0.6))
        if i % 3 == 0:
            p = p + rng.normal(0, 0.3, p.shape)  # jittery, slow or reversing steps hold the heading
        if i % 7 == 0:
            p[3:] = p[2]  # stops
        worst = max(worst, float(np.abs(lidar_to_ego(ego_to_lidar(p, t, rot), t, rot) - p).max()))
    assert worst < 1e-9
