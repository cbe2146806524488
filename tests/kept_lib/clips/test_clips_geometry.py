"""Vectorised geometry against pyquaternion and analytic kinematics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pyquaternion import Quaternion

from kept_lib.clips.geometry import ego_kinematics, quaternion_to_matrix, to_frame, wrap_angle, yaw_of


def test_quaternion_matrix_matches_pyquaternion():
    rng = np.random.RandomState(0)
    q = rng.normal(size=(50, 4))
    got = quaternion_to_matrix(q)
    for qi, r in zip(q, got):
        np.testing.assert_allclose(r, Quaternion(qi / np.linalg.norm(qi)).rotation_matrix, atol=1e-12)


def test_to_frame_inverts_the_pose():
    rng = np.random.RandomState(1)
    rot = quaternion_to_matrix(rng.normal(size=(4, 4)))
    origin = rng.normal(size=(4, 3)) * 100
    body = rng.normal(size=(4, 5, 3))
    world = np.einsum("mij,mtj->mti", rot, body) + origin[:, None]
    np.testing.assert_allclose(to_frame(world, origin, rot), body, atol=1e-9)


def test_yaw_and_wrap():
    yaws = np.array([-3.0, -1.0, 0.0, 0.5, 3.1])
    rot = quaternion_to_matrix(np.array([Quaternion(axis=[0, 0, 1], angle=y).elements for y in yaws]))
    np.testing.assert_allclose(yaw_of(rot), yaws, atol=1e-12)
    assert wrap_angle(np.array([3 * math.pi / 2]))[0] == pytest.approx(-math.pi / 2)


def _one_scene(n):
    return np.zeros(n, dtype=int), np.full(n, n - 1)


def test_circle_gives_exact_speed_yaw_rate_lateral_accel():
    r, v, dt, n = 15.0, 7.0, 0.5, 12
    w = v / r
    phi = 0.2 + w * dt * np.arange(n)
    xy = np.stack([r * np.cos(phi), r * np.sin(phi)], 1)
    ts = (np.arange(n) * dt * 1e6).astype(np.int64)
    k = ego_kinematics(xy, wrap_angle(phi + math.pi / 2), ts, *_one_scene(n))
    np.testing.assert_allclose(k["speed"], v, atol=1e-9)  # ends included: the arc factor is exact here
    np.testing.assert_allclose(k["yaw_rate"], w, atol=1e-9)
    np.testing.assert_allclose(k["accel_left"], v * v / r, atol=1e-9)
    np.testing.assert_allclose(k["accel_forward"], 0.0, atol=1e-9)


def test_constant_acceleration_line_interior_exact_ends_one_sided():
    v0, a, dt, n = 2.0, 1.5, 0.5, 10
    t = np.arange(n) * dt
    s = v0 * t + 0.5 * a * t**2
    xy = np.stack([s, np.zeros(n)], 1)
    k = ego_kinematics(xy, np.zeros(n), (t * 1e6).astype(np.int64), *_one_scene(n))
    np.testing.assert_allclose(k["speed"][1:-1], v0 + a * t[1:-1], atol=1e-9)
    # one-sided chord speed = speed at the middle of the interval
    assert k["speed"][0] == pytest.approx(v0 + a * dt / 2, abs=1e-9)
    assert k["speed"][-1] == pytest.approx(v0 + a * (t[-1] - dt / 2), abs=1e-9)
    np.testing.assert_allclose(k["accel_forward"][2:-2], a, atol=1e-9)
    np.testing.assert_allclose(k["yaw_rate"], 0.0, atol=0)


def test_scenes_do_not_leak_into_each_other_and_duplicates_raise():
    # two scenes back to back; the second starts far away: a leak would show as a huge speed
    xy = np.array([[0, 0], [1, 0], [2, 0], [1000, 0], [1001, 0]], dtype=float)
    ts = np.array([0, 500_000, 1_000_000, 0, 500_000], dtype=np.int64)
    start = np.array([0, 0, 0, 3, 3])
    end = np.array([2, 2, 2, 4, 4])
    k = ego_kinematics(xy, np.zeros(5), ts, start, end)
    np.testing.assert_allclose(k["speed"], 2.0)
    with pytest.raises(ValueError, match="non-increasing"):
        ego_kinematics(xy, np.zeros(5), np.array([0, 0, 1, 0, 5], dtype=np.int64), start, end)
